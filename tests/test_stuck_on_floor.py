"""A vehicle that cannot leave the floor (issue 23: after a landing and a later `ctl takeoff
--arm`, two vehicles sat on the floor for over 30 s in state "flying" with thrust 1.0 commanded
and the mixer clipping).  Tipped on the floor, a vehicle's full thrust points sideways and its
attitude demand takes the mixer's range (roll and pitch go before collective thrust): it
presses itself onto the floor, which holds its attitude, and the take-off reference ends with
the vehicle still down.  The host idles it (level, no thrust) and disarms it, with an event.

In-process loopback flights in virtual time; vehicle 1 is put on the floor tipped before the
flight (the plant's floor keeps a resting vehicle's attitude)."""
import numpy as np
import pytest

from microswarm.bridge.commands import Arm, TakeOff
from microswarm.bridge.supervision.limits import ON_GROUND_Z, STUCK_ON_FLOOR, STUCK_REF_HEIGHT
from microswarm.bridge.daemon.scenario import Scenario
from microswarm.bridge.mavlink.boundary import ned_to_enu
from microswarm.config import load_config

from flights import TICK, Scripted, build_flight, fly

ARM_AT = 1.0          # [s] flight time of the operator's arm and take-off
TIP = np.radians(30)  # [rad] vehicle 1's tilt on the floor (about its x axis)


def _tipped_flight(tmp_path):
    cfg = load_config(None, n_sim=2)
    both = {"vehicles": [1, 2]}
    scenario = Scripted(Scenario("idle", 7.0, cfg["flight"], cfg["layout"]["hover_height"]),
                        [(ARM_AT, lambda t: [Arm(both), TakeOff(both)])])
    f = build_flight(tmp_path / "log", cfg=cfg, scenario=scenario)
    c, s = np.cos(TIP), np.sin(TIP)
    plant = f.fleet.plant
    first = np.array([True, False])
    plant.set_pose(first, plant.pos[first].copy(), np.array([[[1, 0, 0], [0, c, -s], [0, s, c]]]))
    return fly(f)


@pytest.mark.flight
def test_a_tipped_vehicle_that_cannot_leave_the_floor_is_idled_and_disarmed(tmp_path):
    """GIVEN 2 loopback vehicles on the floor, vehicle 1 tipped 30 deg
    WHEN the operator arms both and takes them off to 1 m at once (a `ctl takeoff --arm`)
    THEN vehicle 2 hovers at 1 m with no event about the floor; vehicle 1 never leaves the floor
    (every mocap sample within 3 cm of it) while its setpoints reach thrust 1.0, and
    STUCK_ON_FLOOR s (within 2 ticks) after its logged reference passed 0.1 m the event
    "stuck on the floor ... tilted 30 deg ..."; from then on its setpoints are level with no
    thrust, a disarm is acknowledged, and it ends the flight disarmed, not "flying"."""
    f = _tipped_flight(tmp_path)
    assert not f.events(2, "stuck on the floor"), f.events(2)
    hover = [m for m in f.tlog(2, ("ATT_POS_MOCAP",)) if 5.0 <= f.t_of(m._timestamp) <= 6.0]
    assert hover and max(abs(-m.z - 1.0) for m in hover) < 0.05

    frames = f.tlog(1, ("ATT_POS_MOCAP", "POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET", "COMMAND_ACK"))
    z = ned_to_enu(np.array([[m.x, m.y, m.z] for m in frames if m.get_type() == "ATT_POS_MOCAP"]))[:, 2]
    assert z.max() < ON_GROUND_Z, z.max()
    ev = f.events(1, "stuck on the floor")
    assert len(ev) == 1 and "tilted 30 deg" in ev[0]["text"], f.events(1)
    t_ev = ev[0]["t"]
    up = [f.t_of(m._timestamp) for m in frames
          if m.get_type() == "POSITION_TARGET_LOCAL_NED" and -m.z >= STUCK_REF_HEIGHT]
    assert abs(t_ev - (up[0] + STUCK_ON_FLOOR)) <= 2 * TICK + 1e-6, (t_ev, up[0])
    sp = [(f.t_of(m._timestamp), m) for m in frames if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert max(m.thrust for t, m in sp if t < t_ev) >= 0.99
    after = [m for t, m in sp if t > t_ev + TICK]
    assert after and max(m.thrust for m in after) == 0.0
    assert np.abs(np.array([m.q for m in after])[:, 1:3]).max() < 1e-6
    acks = [f.t_of(m._timestamp) for m in frames if m.get_type() == "COMMAND_ACK" and m.command == 400
            and m.result == 0]
    assert len(acks) == 2 and acks[1] > t_ev, acks            # the arm, then the host's disarm
    assert f.summary["vehicles"]["1"]["state"] == "disarmed"
