"""Armed on the floor (issue 23, item 5): after an arm, from a ground station or `ctl arm`,
the vehicle idles armed with setpoints flowing (level, no thrust) until it takes off or
``flight.disarm_delay`` passes; then a clean disarm and an event, not a failure.  A take-off
given right after the arm (MAVSDK's arm() then takeoff()) is flown once the arm is
acknowledged.  Without idle setpoints the firmware disarms itself after FS_ARMED_TO (1 s).

In-process loopback flights in virtual time; the commands are the operator's (the "idle"
scenario sends nothing itself)."""
import numpy as np
import pytest

from microswarm.bridge.commands import Arm, TakeOff
from microswarm.bridge.daemon.flight import failsafe_landings
from microswarm.bridge.daemon.scenario import Scenario
from microswarm.config import load_config

from flights import Scripted, build_flight, fly

ARM_AT = 1.0          # [s] flight time of the operator's arm
DELAY = 3.0           # [s] flight.disarm_delay of these flights (3 x the firmware's FS_ARMED_TO)


def _flight(tmp_path, actions, duration):
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text(f"[flight]\ndisarm_delay = {DELAY}\n")
    cfg = load_config(cfg_file, n_sim=2)
    scenario = Scripted(Scenario("idle", duration, cfg["flight"], cfg["layout"]["hover_height"]), actions)
    return fly(build_flight(tmp_path / "log", cfg=cfg, scenario=scenario))


@pytest.mark.flight
def test_an_armed_vehicle_idles_on_the_floor_then_is_disarmed_cleanly(tmp_path):
    """GIVEN 2 loopback vehicles on the floor, flight.disarm_delay = 3 s
    WHEN the operator arms vehicle 1 at 1 s and never takes off
    THEN vehicle 1 stays armed (no "disarmed itself": its firmware got setpoints) with
    setpoints at 100 Hz from the arm's acknowledgement, every one level with zero rates and
    no thrust; at DELAY after the acknowledgement (within 2 ticks) the event "disarmed: not
    taken off within 3 s of arming" and a disarm it acknowledges; the flight's exit decision
    names no failure; vehicle 2 got no setpoint at all."""
    f = _flight(tmp_path, [(ARM_AT, lambda t: [Arm({"vehicles": [1]})])], duration=ARM_AT + DELAY + 2.0)
    ev = f.events(1, "disarmed: not taken off within 3 s of arming")
    assert len(ev) == 1, f.events(1)
    assert not f.events(1, "disarmed itself") and failsafe_landings(f.summary["events"]) == {}
    frames = f.tlog(1, ("COMMAND_ACK", "SET_ATTITUDE_TARGET"))
    acks = [f.t_of(m._timestamp) for m in frames if m.get_type() == "COMMAND_ACK" and m.command == 400]
    armed_at, disarmed_at = acks[0], acks[1]
    assert abs(ev[0]["t"] - (armed_at + DELAY)) <= 0.02 and disarmed_at > ev[0]["t"]
    sp = [m for m in frames if m.get_type() == "SET_ATTITUDE_TARGET" and armed_at < f.t_of(m._timestamp) < ev[0]["t"]]
    assert len(sp) >= 0.95 * 100 * DELAY, len(sp)
    q = np.array([m.q for m in sp])
    assert np.abs(q[:, 1:3]).max() < 1e-6 and max(m.thrust for m in sp) == 0.0
    assert max(abs(r) for m in sp for r in (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate)) == 0.0
    assert f.summary["vehicles"]["1"]["state"] == "disarmed"
    assert f.summary["vehicles"]["2"]["setpoints"] == 0


@pytest.mark.flight
@pytest.mark.parametrize("takeoff_after", [0.0, 0.05])
def test_a_takeoff_right_after_the_arm_is_flown(tmp_path, takeoff_after):
    """GIVEN 2 loopback vehicles on the floor
    WHEN the operator arms vehicle 1 and takes it off to 0.8 m in the same tick (0 s), or 50 ms
    later, before the vehicle's acknowledgement (a ground station's arm() then takeoff())
    THEN the take-off is not lost: vehicle 1 is flying at 0.8 m (within 5 cm) 3 s later and
    not disarmed by the disarm delay; vehicle 2 stays on the floor."""
    actions = [(ARM_AT, lambda t: [Arm({"vehicles": [1]})]),
               (ARM_AT + takeoff_after, lambda t: [TakeOff({"vehicles": [1]}, height=0.8, duration=1.5)])]
    f = _flight(tmp_path, actions, duration=ARM_AT + DELAY + 1.5)
    assert not f.events(1, "not taken off") and not f.events(1, "disarmed itself"), f.events(1)
    mocap = [m for m in f.tlog(1, ("ATT_POS_MOCAP",)) if abs(f.t_of(m._timestamp) - (ARM_AT + 3.0)) < 0.05]
    assert mocap and abs(-mocap[-1].z - 0.8) < 0.05, [-m.z for m in mocap]
    assert f.summary["vehicles"]["2"]["setpoints"] == 0
