"""Host failsafes (bridge/daemon/group_node.py), each at its documented time, read back from the tlogs.

Flights run in one process (Supervisor), in virtual time: deterministic, and the times
read from the log are flight times.  Every fault is injected at the boundary where it
happens in a real room: a vehicle's mocap samples stop (a wrapper around the fleet's
mocap model), its telemetry stops reaching the radio module (the uplink of its channel
is cut on the loopback air), it is sent out of the room (a trajectory through the wall), and the
operator presses emergency stop (a command).

The documented times (issue 4, group_node.py): unseen by mocap 100 ms -> level, slowly
descending attitude; 1 s -> disarm; telemetry silent 0.5 s -> link lost; out of the
room -> land; emergency stop -> flight termination, repeated until acknowledged.
"""
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.commands import EStop, FollowTrajectory, GoTo
from microswarm.trajectory import PiecewisePolynomial

from flights import FAULT_AT, TICK, build_flight, fly, mocap_samples, statustexts



# --- mocap, link and room failsafes in one flight ---------------------------------------

BLIND, SILENT, ESCAPE, CONTROL = 2, 4, 5, 1    # system ids of the 5-vehicle flight
UPLINK_BACK = FAULT_AT + 1.0                   # [s] the silent vehicle's telemetry returns


@pytest.fixture(scope="module")
def faults(tmp_path_factory):
    """5 vehicles hover; at FAULT_AT vehicle 2 goes unseen by mocap, vehicle 4's telemetry is
    cut for 1 s, vehicle 5 is sent 4 m towards the +x wall (3 m away); 1 and 3 just hover."""
    log_dir = tmp_path_factory.mktemp("faults") / "log"
    holder = {}

    def cut_uplink(t):
        medium = holder["f"].medium
        ch = next(v.channel for v in holder["f"].cfg.vehicles if v.sysid == SILENT)
        send = medium.from_vehicle

        def from_vehicle(channel, data, now):      # the vehicle's radio goes quiet, its receiver not
            if channel == ch and now < UPLINK_BACK:
                return
            send(channel, data, now)
        medium.from_vehicle = from_vehicle

    def escape(t):
        # a trajectory through the wall (a goto there is refused by the node: the room is
        # checked where a goto ends; a trajectory past the schema is what can still leave it)
        from microswarm.bridge.control.reference import smooth_move
        spec = next(v for v in holder["f"].cfg.vehicles if v.sysid == ESCAPE)
        here = np.array([spec.start[0], spec.start[1], holder["f"].cfg["layout"]["hover_height"]])
        return [FollowTrajectory({"vehicles": [ESCAPE]}, trajectory=smooth_move(here, here + (4.0, 0.0, 0.0), t, 3.0),
                                 relative=False)]

    f = build_flight(log_dir, 5, duration=6.0, blind={BLIND - 1: FAULT_AT},
                     actions=[(FAULT_AT, cut_uplink), (FAULT_AT, escape)])
    holder["f"] = f
    return fly(f)


@pytest.mark.flight
def test_unseen_by_mocap_for_100_ms_sends_a_level_slow_descent(faults):
    """GIVEN the 5-vehicle flight, vehicle 2 unseen by mocap from 4.5 s (no sample of it
    logged after), hovering before with a controller whose attitude is not level
    WHEN the host's mocap failsafe fires
    THEN once, 100 ms after its last sample (on the first 10 ms tick past it), in the events
    and as a STATUSTEXT in its tlog at the same time (1 ms); every setpoint from then to the
    disarm (>= 85, about 0.9 s at 100 Hz) is level (quaternion x, y < 1e-6), with zero body
    rates and 0.97 of hover thrust."""
    f = faults
    af = f.airframe
    samples = mocap_samples(f, BLIND)
    last = samples[samples[:, 0] < FAULT_AT, 0].max()       # its last sample before it was blinded
    assert not (samples[:, 0] >= FAULT_AT).any()
    ev = f.events(BLIND, "unseen by mocap for 100 ms")
    logged = statustexts(f, BLIND, "unseen by mocap for 100 ms")
    assert len(ev) == 1 and len(logged) == 1
    gap = ev[0]["t"] - last
    print(f"mocap failsafe {1e3 * gap:.1f} ms after the last sample (documented: 100 ms)")
    assert 0.100 < gap <= 0.100 + TICK + 1e-6
    assert logged[0] == pytest.approx(ev[0]["t"], abs=1e-3)
    # level: no roll or pitch, the NED/FRD quaternion's x and y are 0
    t_disarm = f.events(BLIND, "disarming")[0]["t"]
    sps = [(f.t_of(m._timestamp), m) for m in f.tlog(BLIND, ("SET_ATTITUDE_TARGET",))]
    during = [m for t, m in sps if ev[0]["t"] - 1e-6 <= t <= t_disarm]
    before = [m for t, m in sps if FAULT_AT - 1.0 <= t < FAULT_AT]
    assert len(during) >= 85                       # about 0.9 s of setpoints at 100 Hz
    hover = af.hover_thrust_normalised
    for m in during:
        assert abs(m.q[1]) < 1e-6 and abs(m.q[2]) < 1e-6 and abs(np.linalg.norm(m.q) - 1) < 1e-5
        assert m.body_roll_rate == m.body_pitch_rate == m.body_yaw_rate == 0.0
        assert m.thrust == pytest.approx(0.97 * hover, rel=1e-5) and m.thrust < hover
    # the fixture is not vacuous: in the hover before, the controller's attitude was not level
    assert max(max(abs(m.q[1]), abs(m.q[2])) for m in before) > 1e-4
    print(f"failsafe setpoints: {len(during)}, thrust {during[0].thrust:.4f} (hover {hover:.4f})")


@pytest.mark.flight
def test_unseen_by_mocap_for_1_s_disarms(faults):
    """GIVEN the 5-vehicle flight, vehicle 2 unseen by mocap from 4.5 s
    WHEN it stays unseen for 1 s
    THEN "disarming" fires once (not once per tick until the vehicle answers), 1 s after its
    last sample (within a 10 ms tick), in the events and its tlog; the disarm COMMAND_LONG
    goes out within 2 ticks; its heartbeats from 0.1 s later say disarmed (firmware state 0),
    no setpoint is sent 0.1 s after the disarm, and it ends the flight disarmed."""
    f = faults
    samples = mocap_samples(f, BLIND)
    last = samples[samples[:, 0] < FAULT_AT, 0].max()
    ev = f.events(BLIND, "disarming")
    assert len(ev) == 1, [e["t"] for e in ev]
    gap = ev[0]["t"] - last
    print(f"mocap disarm {1e3 * gap:.1f} ms after the last sample (documented: 1000 ms)")
    assert 1.000 < gap <= 1.000 + TICK + 1e-6
    assert statustexts(f, BLIND, "disarming") == [pytest.approx(ev[0]["t"], abs=1e-3)]
    msgs = f.tlog(BLIND, ("COMMAND_LONG", "HEARTBEAT", "SET_ATTITUDE_TARGET"))
    disarm = [f.t_of(m._timestamp) for m in msgs if m.get_type() == "COMMAND_LONG"
              and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 0.0]
    assert disarm and ev[0]["t"] <= disarm[0] <= ev[0]["t"] + 2 * TICK
    hb = [(f.t_of(m._timestamp), m.custom_mode) for m in msgs
          if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == BLIND]
    after = [mode for t, mode in hb if t > disarm[0] + 0.1]
    assert after and set(after) == {0}               # firmware state 0: disarmed
    last_sp = max(f.t_of(m._timestamp) for m in msgs if m.get_type() == "SET_ATTITUDE_TARGET")
    assert last_sp < disarm[0] + 0.1                   # no more setpoints once disarmed
    assert f.summary["vehicles"][str(BLIND)]["state"] == "disarmed"


@pytest.mark.flight
def test_telemetry_silent_for_half_a_second_marks_the_link_lost(faults):
    """GIVEN the 5-vehicle flight, vehicle 4's telemetry cut on the air from 4.5 s to 5.5 s
    (its setpoints still arrive)
    WHEN the bridge hears nothing from it for 0.5 s, and then hears it again
    THEN "link lost" fires once, 0.5 s after the last frame received (within a 10 ms tick),
    also in its tlog; "link back" once, a tick after the first frame back; the loss alone
    raises no other failsafe (it flew on and landed, disarmed), and vehicle 1, never cut,
    has no link event."""
    f = faults
    rx = [f.t_of(m._timestamp) for m in f.tlog(SILENT) if m.get_srcSystem() == SILENT]
    last_rx = max(t for t in rx if t < FAULT_AT + 0.01)
    first_back = min(t for t in rx if t > FAULT_AT + 0.1)
    assert first_back > UPLINK_BACK
    lost = f.events(SILENT, "link lost")
    back = f.events(SILENT, "link back")
    assert len(lost) == 1 and len(back) == 1
    gap = lost[0]["t"] - last_rx
    print(f"link lost {1e3 * gap:.1f} ms after the last telemetry frame (documented: 500 ms); "
          f"back {1e3 * (back[0]['t'] - first_back):.1f} ms after the first new frame")
    assert 0.500 < gap <= 0.500 + TICK + 1e-6
    # (telemetry is parsed at the end of a tick, after the setpoints went out: the state it
    # brings is the next tick's, so "link back" comes one tick after the frame's record)
    assert back[0]["t"] == pytest.approx(first_back + TICK, abs=1e-6)
    assert statustexts(f, SILENT, "link lost") == [pytest.approx(lost[0]["t"], abs=1e-3)]
    # the link loss alone does not stop the flight: it kept flying and landed normally
    assert not f.events(SILENT, "unseen") and not f.events(SILENT, "landing")
    assert f.summary["vehicles"][str(SILENT)]["state"] == "disarmed"
    # a vehicle whose telemetry never stopped never lost its link
    assert not f.events(CONTROL, "link")


@pytest.mark.flight
def test_leaving_the_room_lands_the_vehicle(faults):
    """GIVEN the 5-vehicle flight, vehicle 5 sent 4 m towards the +x wall 3 m away at 4.5 s
    WHEN its pose passes the wall by 5 cm
    THEN it is landed once ("left the room", also in its tlog) within a tick before and a
    tick plus the 8 ms mocap latency after its first mocap sample beyond (the node acts on
    the pose predicted to now); the references after it stay inside the wall's 5 cm margin
    and descend monotonically to the floor; it ends disarmed on the floor (< 5 cm); vehicles
    1 and 3, which only hovered, had no event and ended disarmed."""
    f = faults
    x_max = f.cfg["room"]["max"][0]
    s = mocap_samples(f, ESCAPE)
    outside = s[s[:, 1] > x_max + 0.05]
    assert len(outside), "the vehicle never left the room"
    t_out = outside[0, 0]                                        # its first sample beyond the margin
    ev = f.events(ESCAPE, "left the room")
    assert len(ev) == 1
    d = ev[0]["t"] - t_out
    print(f"out of room: landing {1e3 * d:+.1f} ms from the first sample beyond the wall + 5 cm")
    assert -TICK - 1e-6 <= d <= TICK + 0.008 + 1e-6
    assert statustexts(f, ESCAPE, "left the room") == [pytest.approx(ev[0]["t"], abs=1e-3)]
    # the references after it: a landing from a point inside the room, down to the floor
    refs = [(f.t_of(m._timestamp), m.y, -m.z) for m in f.tlog(ESCAPE, ("POSITION_TARGET_LOCAL_NED",))]
    after = np.array([r for r in refs if r[0] > ev[0]["t"] + 1e-6])
    assert after[:, 1].max() <= x_max - 0.05 + 1e-6          # x (ENU) = y (NED, float32), clipped inside
    assert np.all(np.diff(after[:, 2]) <= 1e-9) and after[-1, 2] <= 0.0
    assert f.summary["vehicles"][str(ESCAPE)]["state"] == "disarmed"
    assert s[-1, 3] < 0.05                                     # on the floor at the end
    # the others had no failsafe at all
    for sysid in (CONTROL, 3):
        assert not f.events(sysid), f.events(sysid)
        assert f.summary["vehicles"][str(sysid)]["state"] == "disarmed"


# --- emergency stop -----------------------------------------------------------------------

@pytest.mark.flight
def test_emergency_stop_reaches_all_20_vehicles_within_100_ms(loopback_flight):
    """GIVEN 20 vehicles (4 groups, 4 radio modules) hovering, flown to 5.1 s
    WHEN the operator sends emergency stop to all at 4.5 s
    THEN every vehicle acknowledges flight termination (COMMAND_ACK in its tlog) or reports
    itself terminated (heartbeat state 4) within 100 ms of virtual time; each acknowledgement
    is an event, no termination is sent to a vehicle after its acknowledgement, and all end
    terminated."""
    estop = EStop()
    f = fly(loopback_flight(n=20, duration=10.0, actions=[(FAULT_AT, lambda t: [estop])]),
            max_time=FAULT_AT + 0.6)
    reach = {}
    for v in f.cfg.vehicles:
        msgs = f.tlog(v.sysid, ("COMMAND_ACK", "HEARTBEAT"))
        acked = [f.t_of(m._timestamp) for m in msgs if m.get_type() == "COMMAND_ACK"
                 and m.command == mavlink.MAV_CMD_DO_FLIGHTTERMINATION and m.result == 0]
        term = [f.t_of(m._timestamp) for m in msgs if m.get_type() == "HEARTBEAT"
                and m.get_srcSystem() == v.sysid and m.custom_mode == 4]
        first = min(acked + term) if acked + term else np.inf
        reach[v.sysid] = first - FAULT_AT
    worst = max(reach.values())
    print(f"emergency stop reached 20 vehicles in {1e3 * min(reach.values()):.1f} .. {1e3 * worst:.1f} ms "
          f"of virtual time (median {1e3 * np.median(list(reach.values())):.1f} ms)")
    assert len(reach) == 20 and worst < 0.100, reach
    # the termination was repeated only until acknowledged: each vehicle acknowledged,
    # and none was still sent terminations after its acknowledgement
    acked = f.events(contains="flight termination acknowledged")
    assert sorted(int(e["source"].split()[1]) for e in acked) == list(range(1, 21))
    for v in f.cfg.vehicles:
        sent = [f.t_of(m._timestamp) for m in f.tlog(v.sysid, ("COMMAND_LONG",))
                if m.command == mavlink.MAV_CMD_DO_FLIGHTTERMINATION]
        t_ack = next(e["t"] for e in acked if e["source"] == f"vehicle {v.sysid}")
        assert sent and all(t <= t_ack + 1e-6 for t in sent)
        assert f.summary["vehicles"][str(v.sysid)]["state"] == "terminated"


# --- commands that would fly a NaN ----------------------------------------------------------

class _Unshiftable:
    """A trajectory whose every use raises: what a node must survive, whatever the schema missed."""

    t_start = t_end = 0.0

    def shifted(self, dt):
        raise OverflowError("a trajectory the node cannot place in time")


@pytest.mark.flight
def test_a_command_that_raises_in_the_node_is_refused_and_the_flight_goes_on(loopback_flight):
    """GIVEN 2 vehicles hovering, and at 4.5 s a trajectory command (past the schema, as a
    bug would let one through) whose trajectory raises when the node uses it
    WHEN the node applies it inside its tick
    THEN the command is refused with an event naming the error on each targeted vehicle,
    the node goes on ticking (both vehicles keep their setpoints to the end) and both land
    disarmed; a node that let it raise would stop the control of every vehicle it hosts."""
    bad = FollowTrajectory(trajectory=_Unshiftable())
    f = fly(loopback_flight(n=2, duration=8.0, actions=[(FAULT_AT, lambda t: [bad])]))
    for sysid in (1, 2):
        ev = f.events(sysid, "trajectory refused by the node: OverflowError")
        assert len(ev) == 1 and ev[0]["t"] == pytest.approx(FAULT_AT, abs=TICK + 1e-6), f.events(sysid)
        assert f.summary["vehicles"][str(sysid)]["state"] == "disarmed"
        sp = [f.t_of(m._timestamp) for m in f.tlog(sysid, ("SET_ATTITUDE_TARGET",))]
        assert max(sp) > FAULT_AT + 3.0                   # setpoints went on long after the command


@pytest.mark.flight
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
def test_a_reference_that_overflows_never_sends_a_nan_setpoint(loopback_flight):
    """GIVEN 2 vehicles hovering, and at 4.5 s a trajectory for vehicle 1 (past the schema)
    with a 1e308 coefficient: its reference overflows to inf and the controller's output to NaN
    WHEN it is flown
    THEN no SET_ATTITUDE_TARGET in vehicle 1's tlog (pymavlink decodes every one) carries a
    non-finite number: from the command on it gets the host failsafe's setpoint (level,
    thrust below hover) with one event "setpoint not finite"; vehicle 2 is untouched; the
    firmware would reject a NaN frame, so without the guard the vehicle would get no
    setpoint at all and fall."""
    c = np.zeros((1, 8, 3))
    c[0, 0, 0] = 1e308                                      # x = 1e308 tau^7
    c[0, -1] = (0.0, 0.0, 1.0)
    huge = PiecewisePolynomial([0.0, 2.0], c)
    cmd = FollowTrajectory(target={"vehicles": [1]}, trajectory=huge)
    f = fly(loopback_flight(n=2, duration=8.0, actions=[(FAULT_AT, lambda t: [cmd])]), max_time=FAULT_AT + 1.5)
    sps = f.tlog(1, ("SET_ATTITUDE_TARGET",))
    assert sps and all(np.isfinite([*m.q, *[m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate], m.thrust]).all()
                       for m in sps)
    after = [m for m in sps if f.t_of(m._timestamp) > FAULT_AT + 0.05]
    assert after and all(abs(m.q[1]) < 1e-6 and abs(m.q[2]) < 1e-6 and m.thrust < 0.7 for m in after)
    assert len(f.events(1, "setpoint not finite")) == 1
    assert not f.events(2)


@pytest.mark.flight
def test_a_flight_whose_vehicles_all_fail_to_arm_ends_at_once_as_a_failure(loopback_flight):
    """GIVEN 3 vehicles hovering, every channel losing every frame both ways (the radio
    modules unplugged)
    WHEN the hover is flown
    THEN each vehicle is reported (its link lost, "no acknowledgement after 5 arm commands"), none gets a
    setpoint, and the flight ends soon after the last retry with the reason as the summary's
    ``ended_by`` (``fly`` prints it and exits 1), not as a quiet flight of nobody."""
    def lose_everything(cfg, clock, medium, links):
        for v in cfg.vehicles:
            medium.set_channel(v.channel, loss=1.0)
        return ()

    f = fly(loopback_flight(n=3, duration=10.0, links=lose_everything), max_time=30.0)
    assert f.summary["ended_by"] == "no vehicle armed: every vehicle failed to arm (the events say why)"
    assert f.summary["flight_time_s"] < 3.0
    for sysid in (1, 2, 3):
        assert [e["text"] for e in f.events(sysid)] == ["link lost: no telemetry for 0.5 s",
                                                         "no acknowledgement after 5 arm commands"]
        assert f.summary["vehicles"][str(sysid)]["setpoints"] == 0


@pytest.mark.flight
def test_a_vehicle_that_never_answers_is_left_on_the_ground_and_the_rest_fly(loopback_flight):
    """GIVEN 4 vehicles hovering, vehicle 2's channel losing every frame both ways from the
    start (a vehicle switched off, or out of range)
    WHEN the hover is flown
    THEN vehicle 2 is reported ("no acknowledgement after 5 arm commands"), never gets a
    setpoint and ends failed, while the other three take off, hover and land disarmed with
    no event of their own: one silent vehicle does not hold the swarm on the ground."""
    deaf = {}

    def lose_vehicle_2(cfg, clock, medium, links):
        deaf["channel"] = next(v.channel for v in cfg.vehicles if v.sysid == 2)
        medium.set_channel(deaf["channel"], loss=1.0)
        return ()

    f = fly(loopback_flight(n=4, duration=3.0, links=lose_vehicle_2), max_time=30.0)
    v = f.summary["vehicles"]
    assert [e["text"] for e in f.events(2) if "acknowledgement" in e["text"]] == [
        "no acknowledgement after 5 arm commands"]
    assert v["2"]["state"] == "failed" and v["2"]["setpoints"] == 0
    for sysid in (1, 3, 4):
        assert v[str(sysid)]["state"] == "disarmed" and v[str(sysid)]["setpoints"] > 300, v[str(sysid)]
        assert not f.events(sysid), f.events(sysid)


@pytest.mark.flight
def test_each_vehicle_gets_the_room_as_its_own_geofence_before_it_arms(loopback_flight):
    """GIVEN 2 vehicles in the default room (x, y in [-3, 3] m, ceiling 2.5 m)
    WHEN the hover is flown
    THEN before its first arm command each vehicle is sent PARAM_SET of GF_X_MIN, GF_X_MAX,
    GF_Y_MIN, GF_Y_MAX, GF_Z_MAX (the room 0.3 m beyond the host's own landing margin) and
    GF_ENABLE = 1, and echoes every one (PARAM_VALUE from the vehicle, the values as set):
    its geofence holds even when the base station cannot act."""
    f = fly(loopback_flight(n=2, duration=2.0))
    want = {"GF_X_MIN": -3.3, "GF_X_MAX": 3.3, "GF_Y_MIN": -3.3, "GF_Y_MAX": 3.3, "GF_Z_MAX": 2.8, "GF_ENABLE": 1.0}
    for sysid in (1, 2):
        msgs = f.tlog(sysid, ("PARAM_SET", "PARAM_VALUE", "COMMAND_LONG"))
        first_arm = next(k for k, m in enumerate(msgs) if m.get_type() == "COMMAND_LONG"
                         and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
        sent = {m.param_id: m.param_value for m in msgs[:first_arm] if m.get_type() == "PARAM_SET"}
        echoed = {m.param_id: m.param_value for m in msgs if m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == sysid}
        assert sent.keys() == want.keys() and echoed.keys() >= want.keys()
        for name, value in want.items():
            assert sent[name] == pytest.approx(value, abs=1e-6) and echoed[name] == pytest.approx(value, abs=1e-6)


@pytest.mark.flight
def test_a_burst_of_total_radio_loss_is_ridden_out_by_the_onboard_failsafe(loopback_flight):
    """GIVEN 3 vehicles hovering, and at 4.5 s every channel losing every frame, both ways,
    for 0.6 s (a radio burst: longer than the firmware's 0.2 s setpoint timeout, shorter than
    its 1 s disarm)
    WHEN the flight goes on
    THEN 0.5 s into the burst every vehicle's firmware is in its own failsafe (read from the
    firmware itself: level, descending; the radio cannot report it), 1 s after the burst
    every one flies again on the bridge's setpoints, none was disarmed by a failsafe, and
    all land and end disarmed: the documented safe state, and a recovery without the
    operator."""
    air, seen = {}, {}

    def keep_medium(cfg, clock, medium, links):
        air["medium"], air["channels"] = medium, [v.channel for v in cfg.vehicles]
        return ()

    def burst(loss):
        def act(t):
            for ch in air["channels"]:
                air["medium"].set_channel(ch, loss=loss)
        return act

    def look(when):
        def act(t):
            fw = air["flight"].fleet.firmware
            seen[when] = [fw.status(i)["state_name"] for i in range(fw.n)]
        return act

    f = loopback_flight(n=3, duration=6.0, links=keep_medium,
                        actions=[(FAULT_AT, burst(1.0)), (FAULT_AT + 0.5, look("during")),
                                 (FAULT_AT + 0.6, burst(0.0)), (FAULT_AT + 1.6, look("after"))])
    air["flight"] = f
    fly(f)
    assert seen == {"during": ["failsafe"] * 3, "after": ["flying"] * 3}, seen
    for sysid in (1, 2, 3):
        assert not f.events(sysid, "disarming"), f.events(sysid)
        assert f.summary["vehicles"][str(sysid)]["state"] == "disarmed"


# --- the disk fills up in flight ------------------------------------------------------------

@pytest.mark.flight
@pytest.mark.parametrize("nodes", ["inline", "process"])
def test_a_full_disk_stops_the_logging_with_an_event_not_the_flight(tmp_path, nodes):
    """GIVEN `microswarm fly --sim 2 --fast` (4 s of hover) whose files may not grow past
    24 kB (RLIMIT_FSIZE: the kernel refuses the write with EFBIG, as a full disk refuses it
    with ENOSPC; root cannot be kept out of a directory by its mode), nodes inline and in a
    worker process
    WHEN the tlogs reach that size in flight
    THEN the flight goes on and every vehicle lands disarmed; the event "flight log: write
    failed ... logging stopped, the flight goes on" is in the summary once per log; the
    manifest is written whole with `ended_at` and `log_incomplete`; each tlog ends at the
    limit and pymavlink reads it; the exit status is 1 with one line saying the log is
    incomplete, no traceback."""
    import json
    import os
    import resource
    import subprocess
    import sys
    from tlogs import read_tlog
    limit = 24_000

    def cap_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    exe = os.path.join(os.path.dirname(sys.executable), "microswarm")
    log = tmp_path / "log"
    res = subprocess.run([exe, "fly", "--sim", "2", "--scenario", "hover", "--duration", "4", "--fast",
                          "--headless", "--nodes", nodes, "--log", str(log)],
                         capture_output=True, text=True, timeout=300, preexec_fn=cap_files)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    assert "flight log in" in res.stderr and "is incomplete" in res.stderr
    manifest = json.loads((log / "manifest.json").read_text())
    assert "ended_at" in manifest and manifest["log_incomplete"]
    summary = manifest["summary"]
    assert all(v["state"] == "disarmed" for v in summary["vehicles"].values())
    told = [e for e in summary["events"] if "logging stopped, the flight goes on" in e["text"]]
    assert 1 <= len(told) <= 2, summary["events"]
    for sysid in (1, 2):
        path = log / f"vehicle-{sysid}.tlog"
        assert 0 < path.stat().st_size <= limit
        assert read_tlog(path)            # what was written before the limit reads back


@pytest.mark.flight
@pytest.mark.parametrize("offset, where", [((0.0, 0.0, -5.0), "into the floor"), ((0.0, 0.0, -0.9), "below 0.15 m"),
                                           ((9.0, 0.0, 0.0), "through a wall")])
def test_a_goto_out_of_the_flight_box_is_refused_and_the_vehicle_hovers_on(loopback_flight, offset, where):
    """GIVEN 2 vehicles hovering at 1 m, and at 4.5 s a goto for vehicle 1 by an offset that
    ends into the floor, 10 cm above it, or through a wall (an offset passes the schema: it
    is bounded, but its end depends on where the vehicle is)
    WHEN the node applies it
    THEN it is refused with an event naming the point and the floor, vehicle 1 hovers on at
    1 m (its mocap height 1 s later within 5 cm of where it was) and both land disarmed;
    before, a goto 5 m down drove a vehicle into the floor where it stayed "flying"."""
    cmd = GoTo({"vehicles": [1]}, offset=offset, duration=1.0)
    f = fly(loopback_flight(n=2, duration=7.0, actions=[(FAULT_AT, lambda t: [cmd])]))
    ev = f.events(1, "goto refused")
    assert len(ev) == 1 and "below 0.15 m" in ev[0]["text"], f.events(1)
    m = mocap_samples(f, 1)
    t, z = m[:, 0], m[:, 3]
    before = np.median(z[(t >= FAULT_AT - 0.5) & (t < FAULT_AT)])
    after = np.median(z[(t >= FAULT_AT + 1.0) & (t < FAULT_AT + 1.5)])
    assert abs(after - before) < 0.05 and before > 0.9, (before, after)
    assert all(v["state"] == "disarmed" for v in f.summary["vehicles"].values())


@pytest.mark.flight
def test_repeated_events_are_counted_not_repeated(tmp_path):
    """GIVEN 1 vehicle hovering whose mocap and link are both lost at 4.5 s for the rest of a
    40 s flight (unseen, and its telemetry never arrives: the disarm is never acknowledged)
    WHEN the node keeps trying to disarm it
    THEN each distinct event is told at most once per 10 s (REPEAT_WINDOW), a repeat saying
    how many it stood for: a handful of events in all, where "no acknowledgement after 5
    disarm commands" came every 1.5 s for as long as the flight lasted."""
    from microswarm.bridge.daemon.group_node import REPEAT_WINDOW
    holder = {}

    def cut_uplink(t):
        medium = holder["f"].medium
        send = medium.from_vehicle
        medium.from_vehicle = lambda channel, data, now: None if now >= FAULT_AT else send(channel, data, now)

    f = build_flight(tmp_path / "log", 1, duration=40.0, blind={0: FAULT_AT}, actions=[(FAULT_AT, cut_uplink)])
    holder["f"] = f
    f = fly(f, max_time=45.0)
    texts = [e["text"] for e in f.events(1)]
    base = [t.split(" (and ")[0] for t in texts]
    for text in set(base):
        assert base.count(text) <= 1 + 40.0 / REPEAT_WINDOW, (text, base.count(text))
    assert any(" more since t = " in t for t in texts), texts
    assert len(texts) < 25, texts


def test_a_flight_ended_by_a_failsafe_names_its_vehicles_for_the_exit_status():
    """GIVEN a flight's events as the summary holds them (kind by value): an operator's goto
    refused, a vehicle that left the room and landed, one unseen by mocap for 100 ms then 1 s
    (disarmed), a worker that died, and an event with no kind (an older log)
    WHEN fly decides its exit status from them (bridge/daemon/flight.py)
    THEN the room exit, the 1 s mocap loss and the worker's death are failsafe endings, each
    source named once with its first such event; the refused goto, the 100 ms mocap dropout
    (the vehicle flew on) and the kindless note are not, whatever their texts say: fly exited
    0 after room-failsafe landings."""
    from microswarm.bridge.daemon.flight import failsafe_landings
    events = [{"t": 1.0, "source": "vehicle 1", "kind": "goto_refused",
               "text": "goto refused: (9.00, 0.00, 1.00) m is outside the room"},
              {"t": 2.0, "source": "vehicle 5", "kind": "left_room", "text": "left the room's bounds: landing"},
              {"t": 3.0, "source": "vehicle 2", "kind": "mocap_lost",
               "text": "unseen by mocap for 100 ms: level, descending"},
              {"t": 3.9, "source": "vehicle 2", "kind": "mocap_disarm", "text": "unseen by mocap for 1.0 s: disarming"},
              {"t": 4.0, "source": "vehicle 5", "kind": "left_room",
               "text": "left the room's bounds: landing (and 2 more since t = 2.0 s)"},
              {"t": 4.5, "source": "vehicle 7", "text": "left the room's bounds: landing"},
              {"t": 5.0, "source": "worker w2", "kind": "worker_died",
               "text": "worker process died: landing the vehicles of group g2"}]
    assert failsafe_landings(events) == {"vehicle 5": "left the room's bounds: landing",
                                         "vehicle 2": "unseen by mocap for 1.0 s: disarming",
                                         "worker w2": "worker process died: landing the vehicles of group g2"}


@pytest.mark.flight
def test_a_vehicle_whose_mocap_pose_is_stale_is_not_armed(tmp_path):
    """GIVEN 2 vehicles on the floor in the idle scenario, vehicle 2 unseen by mocap from
    1.0 s on (its last pose grows old)
    WHEN the operator arms both at 3.0 s
    THEN vehicle 1 arms; vehicle 2 is not armed, with the event "not armed: its mocap pose is
    ... s old", and ends failed: `ctl takeoff --arm` reported "armed and took off" for a
    vehicle whose mocap was stale (it would then have been disarmed by its host failsafe)."""
    from microswarm.bridge.commands import Arm
    from microswarm.bridge.daemon.scenario import Scenario
    from microswarm.config import load_config
    from flights import Scripted
    cfg = load_config(None, n_sim=2)
    sc = Scripted(Scenario("idle", 6.0, cfg["flight"], cfg["layout"]["hover_height"]), [(3.0, lambda t: [Arm()])])
    f = fly(build_flight(tmp_path / "log", 2, scenario=sc, blind={1: 1.0}), max_time=5.5)
    states = f.sup.states()
    acks = [m for m in f.tlog(1, ("COMMAND_ACK",)) if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
    assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED          # vehicle 1 armed at 3.0 s
    ev = f.events(2, "not armed: its mocap pose is")
    assert len(ev) == 1 and states[2] == "failed", (f.events(2), states)
    assert f.events(1, "not armed") == []


@pytest.mark.flight
def test_a_vehicle_that_disarms_itself_in_flight_is_an_event(loopback_flight):
    """GIVEN 2 vehicles hovering, and at 4.5 s vehicle 2's channel losing every frame, both
    ways, for 2 s (longer than its firmware's 1 s setpoint timeout: it levels, descends, then
    stops its motors)
    WHEN its telemetry returns
    THEN the daemon reads it disarmed and says so once: "the vehicle disarmed itself while
    ..." (a vehicle that disarmed during a daemon stall showed "disarmed" with no event), and
    the flight's exit status names it; vehicle 1 has no such event."""
    from microswarm.bridge.daemon.flight import failsafe_landings
    air = {}

    def keep_medium(cfg, clock, medium, links):
        air["medium"], air["ch"] = medium, next(v.channel for v in cfg.vehicles if v.sysid == 2)
        return ()

    def loss(x):
        return lambda t: air["medium"].set_channel(air["ch"], loss=x)
    f = fly(loopback_flight(n=2, duration=8.0, links=keep_medium,
                            actions=[(FAULT_AT, loss(1.0)), (FAULT_AT + 2.0, loss(0.0))]))
    ev = f.events(2, "the vehicle disarmed itself while")
    assert len(ev) == 1 and ev[0]["t"] > FAULT_AT + 2.0, f.events(2)
    assert not f.events(1, "disarmed itself")
    assert "vehicle 2" in failsafe_landings(f.summary["events"])


@pytest.mark.flight
def test_a_vehicle_whose_battery_runs_low_is_landed(loopback_flight, tmp_path):
    """GIVEN 2 vehicles hovering for 30 s on packs at 11.5 % (the plant's battery model: about
    6.6 s of hover per percent) and flight.battery_land_percent = 10
    WHEN the hover is flown
    THEN each vehicle's SYS_STATUS (decoded by pymavlink from its tlog) reports its charge
    falling from 11-12 % to 10 %, and at the first report of 10 % the vehicle is landed, with
    the event "battery low: 10 % left (at or below 10 %), landing", and ends disarmed long
    before the hover would have ended; the pack's voltage is in the same records."""
    from microswarm.config import load_config
    cfg_file = tmp_path / "battery.toml"
    cfg_file.write_text("[layout]\nvehicles = 2\n[flight]\nbattery_land_percent = 10\n"
                        "[sim]\nbattery = true\nbattery_charge = 0.115\n")
    f = fly(loopback_flight(cfg=load_config(cfg_file), duration=30.0), max_time=60.0)
    for sysid in (1, 2):
        ev = f.events(sysid, "battery low")
        assert [e["text"] for e in ev] == ["battery low: 10 % left (at or below 10 %), landing"]
        status = [m for m in f.tlog(sysid, ("SYS_STATUS",))]
        charge = [m.battery_remaining for m in status]
        assert charge[0] in (11, 12) and min(charge) == 10 and sorted(charge, reverse=True) == charge
        first_10 = f.t_of(next(m._timestamp for m in status if m.battery_remaining == 10))
        assert 0 <= ev[0]["t"] - first_10 < 0.1
        assert all(6000 < m.voltage_battery < 8400 for m in status)
        assert f.summary["vehicles"][str(sysid)]["state"] == "disarmed"
    assert f.summary["flight_time_s"] < 25.0
