"""tools/experiments/scaling.py and attitude_rig.py: the scaling laws of sect. 2, eq. 1-2's
limits, the Froude-scaled airframe, and one attitude-level flight against eq. 6's design."""
import math
import re
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools" / "experiments"))
import attitude_rig as rig  # noqa: E402
import scaling  # noqa: E402

from microswarm.airframe import DEFAULT_AIRFRAME, load_airframe  # noqa: E402

AIRFRAMES = DEFAULT_AIRFRAME.parent


def test_scaling_exponents_are_those_of_the_similitudes():
    """GIVEN the sect. 2 argument written out for a family of vehicles of length L = 1, 2:
    m = L^3, I = L^5, F = w^2 L^4, the moment F L, and w = L^-k
    WHEN a = F / m and alpha = F L / I are computed and their log-log slopes taken, for Froude
    (k = 1/2) and Mach (k = 1)
    THEN scaling.scaling_exponents(k) gives the same slopes: Froude a ~ L^0, alpha ~ L^-1;
    Mach a ~ L^-1 (the paper prints a ~ L, which its own a ~ w^2 L contradicts), alpha ~ L^-2;
    and scaled() applies them to a size ratio."""
    assert scaling.FROUDE == 0.5 and scaling.MACH == 1.0
    for k, expected in ((scaling.FROUDE, (0.0, -1.0)), (scaling.MACH, (-1.0, -2.0))):
        L = np.array([1.0, 2.0])
        w = L ** -k
        F = w**2 * L**4
        a, alpha = F / L**3, F * L / L**5
        slopes = tuple(float(np.diff(np.log(x))[0] / np.log(2.0)) for x in (a, alpha))
        assert slopes == pytest.approx(expected, abs=1e-12)
        assert scaling.scaling_exponents(k) == pytest.approx(expected, abs=1e-12)
    # a vehicle 3 times micro75's size: Froude keeps a, divides alpha by 3; Mach by 3 and 9
    assert scaling.scaled(1.0, 3.0, scaling.FROUDE) == pytest.approx((1.0, 1 / 3))
    assert scaling.scaled(1.0, 3.0, scaling.MACH) == pytest.approx((1 / 3, 1 / 9))


def test_eq2_limits_of_micro75_match_a_hand_calculation():
    """GIVEN micro75's constants: m 0.075 kg, k_F 1.23e-7 N s^2, L 0.065 m, w in [150, 1800]
    rad/s, I_yy 6.06e-5 kg m^2, g 9.81
    WHEN eq2_limits computes the climb and pitch limits
    THEN a_max = 4 k_F w_max^2 / m - g = 4 * 1.23e-7 * 3.24e6 / 0.075 - 9.81 = 11.444 m/s^2 and
    alpha_max = k_F L (w_max^2 - w_min^2) / I_yy = 1.23e-7 * 0.065 * 3.2175e6 / 6.06e-5 =
    424.49 rad/s^2 (a wrong implementation that ignores w_min, 427.4, or leaves out g, 21.25,
    misses by more than the 1e-4 tolerance)."""
    af = load_airframe()
    a_max, alpha_max = scaling.eq2_limits(af)
    assert a_max == pytest.approx(11.4441, rel=1e-4)
    assert alpha_max == pytest.approx(424.49, rel=1e-4)


def test_flip_prediction_and_settling_time_closed_forms():
    """GIVEN alpha 100 rad/s^2 and the eq. 6 design of a second-order system
    WHEN flip_prediction runs uncapped (cap above sqrt(2 pi alpha) = 25.07 rad/s) and capped at
    20 rad/s, and settling_time at zeta 0.9, wn 40 rad/s
    THEN uncapped: peak sqrt(2 pi alpha), time 2 peak / alpha; capped: 2 cap / alpha to spin up
    and down plus the rest of the turn at the cap, (2 pi - cap^2 / alpha) / cap; and the
    settling time is the last exit from the 5 % band of the closed-form step response."""
    peak, t = rig.flip_prediction(100.0, 30.0)
    assert peak == pytest.approx(math.sqrt(200 * math.pi)) and t == pytest.approx(2 * peak / 100.0)
    peak, t = rig.flip_prediction(100.0, 20.0)
    assert peak == 20.0 and t == pytest.approx(0.4 + (2 * math.pi - 4.0) / 20.0)
    tt = np.arange(0.0, 0.5, 1e-5)
    y = rig.second_order_step(tt, 40.0, 0.9)
    assert rig.settling_time(40.0, 0.9) == pytest.approx(tt[np.flatnonzero(np.abs(y - 1) > 0.05)[-1]], abs=1e-4)


# sect. 2's similitude: the power of the scale factor each derived quantity must carry
FROUDE_POWERS = {"mass": 3, "prop_radius": 1, "tip_to_tip": 1, "arm_length": 1, "inertia": 5, "k_f": 4,
                 "rotor_speed_min": -0.5, "rotor_speed_max": -0.5}


def test_nano_froude_is_micro75_times_the_stated_powers_of_one_half():
    """GIVEN micro75.toml and nano_froude.toml (micro75 scaled by 0.5 under Froude similitude)
    WHEN every key of nano_froude is read with its note
    THEN a note "Froude scaling x 0.5: ... x 0.5^N" holds micro75's value times 0.5^N (to the
    4 significant figures written), and N is sect. 2's power for mass (3), lengths (1),
    inertia (5), k_F (4) and rotor speeds (-1/2); a note "as micro75" holds micro75's value
    exactly (this caught ceiling constants left behind when micro75's were refitted); every
    other note says it is an estimate, a scaling of another kind or derived; and the file
    loads as an airframe whose hover speed is micro75's times 0.5^-1/2."""
    micro = tomllib.loads((AIRFRAMES / "micro75.toml").read_text())
    nano = tomllib.loads((AIRFRAMES / "nano_froude.toml").read_text())
    assert set(nano) == set(micro)
    scaled_keys = set()
    for key, entry in nano.items():
        if key == "name":
            continue
        note, value, ref = entry["note"], np.asarray(entry["value"]), micro[key]["value"]
        m = re.match(r"Froude scaling x 0\.5: micro75's x 0\.5\^(-?[0-9.]+)", note)
        if m:
            power = float(m.group(1))
            assert value == pytest.approx(np.asarray(ref) * 0.5**power, rel=2e-3), key
            if key in FROUDE_POWERS:
                assert power == FROUDE_POWERS[key], key
            scaled_keys.add(key)
        elif note.startswith("as micro75"):
            assert entry["value"] == ref, key
        else:
            assert re.match(r"(estimate|scaling|derived)\b", note), f"{key}: {note}"
    assert set(FROUDE_POWERS) <= scaled_keys
    af, ref = load_airframe(AIRFRAMES / "nano_froude.toml"), load_airframe()
    assert af.hover_rotor_speed == pytest.approx(ref.hover_rotor_speed * 0.5**-0.5, rel=2e-3)


@pytest.mark.flight
def test_a_roll_step_on_the_rig_follows_the_second_order_response_of_eq6():
    """GIVEN micro75 on the attitude rig (its C firmware in the plant, room air, IMU noise,
    attitude setpoints at 100 Hz and mocap at 10 Hz over MAVLink), hovering at 1 m, and the
    second-order response of its eq. 6 gains (wn = sqrt(K_R / I) = 40 rad/s, zeta = K_w /
    (2 sqrt(K_R I)) = 0.91)
    WHEN a 20 deg roll step is commanded at 0.8 s and held 0.4 s
    THEN the true roll's change stays within 15 % of the step of that response at every tick
    (it is about 6 %: the motors' 8 ms lag and the 100 Hz setpoints delay it a little), its
    5 % settling time is within 30 % of the response's (0.10 s) and under the paper's 0.2 s,
    it overshoots less than 5 %, pitch moves less than 2 deg, and the vehicle is still
    flying.  Virtual time: the margins do not depend on the machine's load."""
    af = load_airframe()
    wn, zeta = rig.design(af, 0)
    assert wn == pytest.approx(40.0, rel=0.01) and zeta == pytest.approx(0.91, abs=0.01)
    r = rig.fly_step(af, 4, 0.8, 0, rig.STEP, window=0.4)
    t, y = np.array(r["trace"]["t"]), np.array(r["trace"]["angle"]) / rig.STEP
    model = np.where(t >= 0, rig.second_order_step(np.clip(t, 0, None), wn, zeta), 0.0)
    print(f"largest deviation from the 2nd order {np.abs(y - model).max():.3f} of the step, "
          f"settling {r['settle'] * 1e3:.0f} ms, overshoot {r['overshoot'] * 100:.1f} %")
    assert np.abs(y - model).max() < 0.15
    assert abs(r["settle"] / rig.settling_time(wn, zeta) - 1) < 0.30 and r["settle"] < 0.2
    assert r["overshoot"] < 0.05
    assert r["cross_axis"] < math.radians(2.0)
    assert r["state"] == "flying"
