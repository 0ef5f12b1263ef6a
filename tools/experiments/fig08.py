"""Fig. 8 of Kushleyev et al. 2013 (sect. 4.3.2): the rotor speed needed to hover against
the distance to the floor (ground effect, eq. 9) and to a ceiling above.

The curves are the plant's models (bridge/loopback/plant.py ``ground_effect_factor``,
eq. 9, and ``ceiling_effect_factor``; docs/physics.md): a rotor whose thrust is f(d) times
its far-field thrust hovers at w_inf / sqrt(f(d)), w_inf = sqrt(m g / 4 k_F), over the
paper's 3 to 25 cm.

The points are flown as the paper flew them ("commanded to hover above the ground at
heights ranging from 3 to 25 cm ... recorded the steady state rotor speed required to
hover"): one loopback vehicle, micro75's C firmware in the numpy plant, flown at attitude
level with tools/experiments/attitude_rig.py (level SET_ATTITUDE_TARGET at 100 Hz, mocap
at 10 Hz), in still air with the ground and ceiling effects on and the rest of the plant's
air off (no room air, inflow, downwash or battery sag: the paper's bench conditions).  The
height is held by the rig's vertical hold on the plant's true height and climb rate: a PID
(triple pole at 4 rad/s, attitude_rig.HOLD_POLE; a simple stand-in for eq. 5's z row), so that the vehicle sits at the
commanded distance although the surface changes its lift; the daemon cannot fly these
points (it refuses hover heights under 0.2 m and near the room's top).  The rotor speed is
the plant's, the rms of the four rotors (thrust ~ w^2) averaged over the last part of each
hold, when the vehicle is still: the equilibrium of the firmware's mixer and the plant.
A ceiling is the plant's plane at world z = CEILING, the vehicle held ``d`` below it.

Judged: (1) each flown point within 0.1 % of the model's curve at the flown distance (the
ground effect lowers the hover speed by 5.7 % at 3 cm and 0.08 % at 25 cm for micro75's
4 cm rotors, the ceiling effect by 0.7 % at 3 cm: a 0.5 % tolerance would not tell the far
points from w_inf; what is left is the IMU's noise and the hold's residual motion), (2) the far-field hover
speed within 0.1 % of w_inf, (3) the paper's finding that the ceiling effect is much
smaller than the ground effect: at 5 cm, flown, the ceiling's reduction of the hover speed
less than half the floor's.

Usage: .venv/bin/python tools/experiments/fig08.py [--out DIR] [--quick] [--seed N]
"""
from __future__ import annotations

import math
import sys

import numpy as np

import attitude_rig as rig
import common
import virtual_flights as flights
from microswarm.airframe import load_airframe
from microswarm.bridge.loopback.plant import ceiling_effect_factor, ground_effect_factor

NAME = "fig08"
TITLE = "Fig. 8: rotor speed to hover against the distance to the floor and to a ceiling"
CEILING = 2.5                           # [m] world z of the ceiling plane
FAR = 1.25                              # [m] the far-field hover: 1.25 m from the floor and the ceiling
TOL = 0.001                             # flown against the model, relative
RPM = 60.0 / (2.0 * math.pi)


def model_factor(af, height: float, ceiling: float | None) -> float:
    """f = F / F_inf of the plant's models at ``height`` [m] above the floor, ``ceiling`` [m]
    world z of a ceiling (None: none)."""
    f = float(ground_effect_factor(np.array(height), af.prop_radius))
    if ceiling is not None:
        f *= float(ceiling_effect_factor(np.array(ceiling - height), af.prop_radius,
                                         af.ceiling_effect_k1, af.ceiling_effect_k2))
    return f


def hold(af, height: float, seed: int, settle: float, measure: float) -> dict:
    """Hold ``height`` [m] (ground effect and the CEILING on, still air) for settle + measure
    seconds; the rotor speed [rad/s] (rms of the four, mean over the last ``measure``
    seconds), the mean height [m] and its spread over that window, the mean commanded
    thrust, and the firmware's state."""
    r = rig.AttitudeRig(af, height, seed, disturbance=None, ground_effect=True, ceiling_height=CEILING,
                        hold_integral=True)
    thrust = []

    def sp(rg, t):
        u = rg.hold_thrust()
        rg.attitude([1.0, 0.0, 0.0, 0.0], u)
        if t >= settle - 1e-9:
            thrust.append(u)

    r.arm_and_hover(0.0)
    r.fly(settle + measure, sp)
    tr = r.truth()
    sel = tr["t"] > settle
    w = np.sqrt(np.mean(tr["rotor_speed"][sel] ** 2, axis=1))
    z = tr["pos"][sel, 2]
    return {"w": float(w.mean()), "w_std": float(w.std()), "z": float(z.mean()), "z_spread": float(np.ptp(z)),
            "thrust": float(np.mean(thrust)), "state": r.state()}


def run(out_dir, quick=False, seed=1) -> common.Result:
    af = load_airframe()
    R = af.prop_radius
    w_inf = af.hover_rotor_speed
    d = np.linspace(0.03, 0.25, 45)
    w_ground = w_inf / np.sqrt(ground_effect_factor(d, R))
    w_ceiling = w_inf / np.sqrt(ceiling_effect_factor(d, R, af.ceiling_effect_k1, af.ceiling_effect_k2))
    settle, measure = (4.0, 1.5) if quick else (6.0, 3.0)      # [s]: the hold settles slowly at 3 cm (the floor stiffens it)
    dists = (0.03, 0.05, 0.10, 0.25) if quick else (0.03, 0.04, 0.05, 0.07, 0.10, 0.15, 0.20, 0.25)
    far = hold(af, FAR, seed, settle, measure)
    ground = {dd: hold(af, dd, seed, settle, measure) for dd in dists}
    ceiling = {dd: hold(af, CEILING - dd, seed, settle, measure) for dd in dists}

    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.plot(d * 100, w_ground * RPM, "b", label="ground effect, eq. 9 (model)")
    ax.plot(d * 100, w_ceiling * RPM, "r", label="ceiling effect (model)")
    ax.plot([h["z"] * 100 for h in ground.values()], [h["w"] * RPM for h in ground.values()], "bo",
            label="flown, above the floor")
    ax.plot([(CEILING - h["z"]) * 100 for h in ceiling.values()], [h["w"] * RPM for h in ceiling.values()], "rs",
            label="flown, under the ceiling")
    ax.axhline(w_inf * RPM, color="k", ls=":", label="far from surfaces (model)")
    ax.plot([25.5], [far["w"] * RPM], "k^", label=f"flown, {FAR} m from both")
    ax.set(xlabel="distance from the rotor plane to the surface [cm]", ylabel="rotor speed to hover [rpm]",
           title="Fig. 8: flight near surfaces (micro75, loopback)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    figure = flights.save_figure(fig, out_dir, NAME)

    def verdict(h):
        model = w_inf / math.sqrt(model_factor(af, h["z"], CEILING))
        return model, abs(h["w"] / model - 1.0) <= TOL and h["state"] == "flying"

    m_far, ok_far = verdict(far)
    rows = [common.Row(f"far field ({FAR} m from floor and ceiling): rotor speed", "-", far["w"] * RPM, "rpm",
                       f"model {m_far * RPM:.0f} +- {TOL:.1%} (w_inf {w_inf * RPM:.0f})", ok_far)]
    for kind, table in (("floor", ground), ("ceiling", ceiling)):
        for dd, h in table.items():
            model, ok = verdict(h)
            dist = h["z"] if kind == "floor" else CEILING - h["z"]
            rows.append(common.Row(f"{kind}, {dist * 100:.1f} cm: rotor speed to hover",
                                   "falls near the floor" if kind == "floor" else "falls less under a ceiling",
                                   h["w"] * RPM, "rpm",
                                   f"model {model * RPM:.0f} ({(model / w_inf - 1) * 100:+.2f} %) +- {TOL:.1%}", ok))
    worst = max(abs(h["w"] / (w_inf / math.sqrt(model_factor(af, h["z"], CEILING))) - 1.0)
                for h in [far, *ground.values(), *ceiling.values()])
    rows.append(common.Row("every point: largest abs(flown / model - 1)", "-", worst * 100, "%", f"< {TOL:.1%}",
                           bool(worst <= TOL)))
    g5 = 1.0 - ground[0.05]["w"] / far["w"]
    c5 = 1.0 - ceiling[0.05]["w"] / far["w"]
    g3 = 1.0 - ground[0.03]["w"] / far["w"]
    rows += [common.Row("floor, 3 cm: hover speed reduction, flown", "visible (Fig. 8)", g3 * 100, "%", "> 0", g3 > 0),
             common.Row("ceiling / floor reduction at 5 cm, flown", "ceiling effect much smaller than ground effect",
                        c5 / g5, "", "< 0.5", bool(0.0 <= c5 / g5 < 0.5))]
    worst_z = max(abs(h["z"] - (dd if k == "floor" else CEILING - dd))
                  for k, tab in (("floor", ground), ("ceiling", ceiling)) for dd, h in tab.items())
    notes = ["curves: the plant's models (eq. 9; the ceiling effect's Sanchez-Cuevas form with micro75's K1, K2); "
             "points: loopback hovers of one vehicle in still air, ground and ceiling effect on; the rotor speed is "
             "the plant's (rms of the four rotors), steady, judged against the model at the flown height",
             f"the vertical hold (the rig's, on the plant's true height: PID, triple pole at {rig.HOLD_POLE:g} rad/s) "
             f"put every point within {worst_z * 1000:.2f} mm of its distance; each hold {settle + measure:g} s, "
             f"measured over the last {measure:g} s",
             f"the ceiling is a plane at z = {CEILING} m; the distance is the rotor plane's (the vehicle's centre) "
             "to the surface, as in the plant",
             f"micro75's rotors: R = {R * 100:g} cm; over the paper's 3-25 cm eq. 9 lowers the hover speed by "
             f"{(1 - w_ground[0] / w_inf) * 100:.2f} % to {(1 - w_ground[-1] / w_inf) * 100:.2f} %"]
    data = {"d_m": d, "w_ground_rad_s": w_ground, "w_ceiling_rad_s": w_ceiling, "w_inf_rad_s": w_inf,
            "far": far, "flown_ground": {str(k): v for k, v in ground.items()},
            "flown_ceiling": {str(k): v for k, v in ceiling.items()}}
    return common.Result(NAME, TITLE, rows, figure, notes, data)


if __name__ == "__main__":
    sys.exit(common.experiment_main(sys.modules[__name__]))
