"""The parts of flying an ArduPilot vehicle that need no SITL (issue 25): its dialect's telemetry,
its mode names, the thrust it is sent, the gains for its attitude loop and the config keys.

Frames are made by pymavlink's ardupilotmega dialect, as ArduCopter sends them; references are
computed here independently (rotation matrices, polynomial roots), not taken from the code.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm

from microswarm.bridge.control.position import PositionGains
from microswarm.bridge.mavlink.ardupilot import autopilot_thrust, result_name
from microswarm.bridge.mavlink.telemetry import GroupTelemetry, copter_mode_name
from microswarm.config import load_config
from microswarm.errors import ConfigError
from microswarm.rotations import quat_from_matrix


def _arducopter_frames(sysid: int, n: int) -> list[bytes]:
    """n datagrams of what ArduCopter streams: HEARTBEAT (GUIDED_NOGPS, armed) and ardupilotmega
    messages the common dialect does not know (SIMSTATE, AHRS2, ESC_TELEMETRY_1_TO_4)."""
    mav = apm.MAVLink(None, srcSystem=sysid, srcComponent=1)
    out = []
    for k in range(n):
        kind = k % 4
        if kind == 0:
            msg = apm.MAVLink_heartbeat_message(apm.MAV_TYPE_QUADROTOR, apm.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                apm.MAV_MODE_FLAG_SAFETY_ARMED | apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                20, apm.MAV_STATE_ACTIVE, 3)
        elif kind == 1:
            msg = apm.MAVLink_simstate_message(0.01, 0.02, 1.5, 0, 0, -9.8, 0, 0, 0, -353632610, 1491652299)
        elif kind == 2:
            msg = apm.MAVLink_ahrs2_message(0.01, 0.02, 1.5, 584.1, -353632610, 1491652299)
        else:
            msg = apm.MAVLink_esc_telemetry_1_to_4_message([30] * 4, [1600] * 4, [1200] * 4, [50] * 4, [2] * 4, [7] * 4)
        out.append(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256        # as MAVLink.send does
    return out


def test_ardupilot_dialect_frames_are_telemetry_not_loss():
    """GIVEN 40 datagrams of an ArduCopter's stream, three quarters of them ardupilotmega messages
    (SIMSTATE, AHRS2, ESC telemetry), HEARTBEATs saying GUIDED_NOGPS (custom mode 20) and armed
    WHEN they are fed to one row declared "ardupilot" and, for comparison, one row of
    microswarm's firmware (the C parser, built from common.xml)
    THEN the ArduPilot row counts all 40 frames, no loss and nothing bad, names its mode
    GUIDED_NOGPS from ArduCopter's table and reads "GUIDED_NOGPS armed"; the other row keeps
    only the 10 HEARTBEATs and counts the gaps the others leave as loss (issue 25: 37 %)."""
    frames = _arducopter_frames(1, 40)
    ap = GroupTelemetry([1], autopilots=["ardupilot"])
    ms = GroupTelemetry([1])
    for k, f in enumerate(frames):
        ap.feed([(0, f)], 0.01 * k, datagrams=True)
        ms.feed([(0, f)], 0.01 * k, datagrams=True)
    a, m = ap.vehicles[0], ms.vehicles[0]
    assert (a.frames, a.lost, a.bad) == (40, 0, 0)
    assert a.ap.mode_name == "GUIDED_NOGPS" and a.armed and a.state_text == "GUIDED_NOGPS armed"
    assert a.ap.counts["SIMSTATE"] == 10 and a.ap.counts["ESC_TELEMETRY_1_TO_4"] == 10
    assert m.frames == 10 and m.lost > 0 and m.loss_ratio > 0.5


@pytest.mark.parametrize("mode, name", [(0, "STABILIZE"), (3, "AUTO"), (4, "GUIDED"), (9, "LAND"),
                                        (20, "GUIDED_NOGPS"), (99, "MODE_99")])
def test_copter_modes_are_named_by_arducopters_table(mode, name):
    """GIVEN HEARTBEAT custom modes of ArduCopter (AUTO 3 read as "failsafe", GUIDED 4 as
    "terminated" by the firmware's table before issue 25)
    WHEN they are named
    THEN they get ArduCopter's names (ardupilotmega.xml COPTER_MODE), an unknown one its number."""
    assert copter_mode_name(mode) == name


def test_thrust_is_the_vertical_part_in_the_vehicles_hover_terms():
    """GIVEN the controller's thrust for an airframe hovering at 0.46, a vehicle hovering at 0.39,
    and desired attitudes level, tilted 30 deg about x, and tilted 60 deg about an oblique axis
    WHEN the thrust ArduCopter is sent is computed
    THEN level hover thrust maps to 0.39 exactly; a tilted one to 0.39 times the commanded
    weights times cos(tilt) (R33 from the rotation matrix, computed here): ArduCopter adds
    1/cos(tilt) itself (angle boost), so u1 sent whole would count the tilt twice; never
    beyond [0, 1]."""
    def rot(axis, angle):
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    Rs = [np.eye(3), rot([1, 0, 0], math.radians(30)), rot([1, 1, 0.2], math.radians(60))]
    quats = np.array([quat_from_matrix(R[None])[0] for R in Rs])
    thrust = np.array([0.46, 0.46 * 1.2, 0.46 * 2.5])
    got = autopilot_thrust(thrust, quats, 0.46, [0.39, 0.39, 0.39])
    want = [0.39, 0.39 * 1.2 * Rs[1][2, 2], min(1.0, 0.39 * 2.5 * Rs[2][2, 2])]
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_gains_for_an_attitude_lag_put_every_pole_at_minus_one_over_four_tau():
    """GIVEN a 1.5 kg vehicle whose attitude lags its setpoint by tau = 0.25 s (0.1 s for thrust)
    WHEN its position gains are made for that lag
    THEN each axis' closed loop, tau s^4 + s^3 + (kv/m) s^2 + (kp/m) s + ki/m, has its four roots
    (numpy.roots) at -1/(4 tau): -1 rad/s horizontally, -2.5 rad/s vertically."""
    m = 1.5
    g = PositionGains.for_attitude_lag(m, 0.25, 0.1)
    for axis, tau in enumerate((0.25, 0.25, 0.1)):
        roots = np.roots([tau, 1.0, g.kv[axis] / m, g.kp[axis] / m, g.ki[axis] / m])
        np.testing.assert_allclose(roots.real, -1 / (4 * tau), atol=2e-3 / tau)
        assert np.abs(roots.imag).max() < 5e-3 / tau


def test_result_names():
    """GIVEN COMMAND_ACK results WHEN named THEN MAVLink's names (a refusal says which)."""
    assert result_name(4) == "MAV_RESULT_FAILED" and result_name(0) == "MAV_RESULT_ACCEPTED"


def test_autopilot_keys_in_the_config(tmp_path):
    """GIVEN configs with [layout] autopilot and a vehicle's own autopilot
    WHEN they are loaded
    THEN each vehicle has its own or the layout's; "px4" (not flown by this version) is a
    ConfigError naming the file and the key, listing the choices."""
    cfg = tmp_path / "a.toml"
    cfg.write_text('[layout]\nautopilot = "ardupilot"\n[[vehicles]]\nid = 1\nstart = [0, 0, 0]\n'
                   '[[vehicles]]\nid = 2\nstart = [1, 0, 0]\nautopilot = "microswarm"\n')
    assert [v.autopilot for v in load_config(cfg).vehicles] == ["ardupilot", "microswarm"]
    assert [v.autopilot for v in load_config(None, n_sim=2).vehicles] == ["microswarm", "microswarm"]
    for text, key in (('[layout]\nautopilot = "px4"\n', "layout.autopilot"),
                      ('[[vehicles]]\nid = 1\nstart = [0, 0, 0]\nautopilot = "px4"\n', "vehicles[0].autopilot")):
        cfg.write_text(text)
        with pytest.raises(ConfigError, match="microswarm, ardupilot") as err:
            load_config(cfg)
        assert err.value.key == key and str(cfg) in str(err.value)
