"""A late tick (the next poses already on the bus when it reaches its tail) leaves the telemetry
that arrived to the next tick, never twice in a row (GroupNode.tick's pose_waiting; the worker
puts off its status the same way: bridge/daemon/workers.py).  A node of two vehicles over the
loopback air, HEARTBEATs packed by pymavlink as the vehicles' telemetry."""
from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.daemon.workers import Wakeup

from support.nodes import air_node


def _tick(node, clock, bus, medium, specs, k, mavs, pose_waiting):
    t = 0.01 * (k + 1)
    clock.sleep_until(t)
    n = len(specs)
    pos = np.array([s.start for s in specs], float)
    bus.publish(np.arange(n), t - 0.005, pos, np.tile([1.0, 0, 0, 0], (n, 1)), pos, np.zeros((n, 3)))
    for s, mav in zip(specs, mavs):
        medium.from_vehicle(s.channel, mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, mavlink.MAV_STATE_STANDBY, 3).pack(mav),
            t - 0.009)
    node.tick(t, (), pose_waiting)
    medium.take_for_vehicles(t + 1.0)


def test_a_late_tick_leaves_its_telemetry_to_the_next_one_but_never_two_in_a_row():
    """GIVEN a node of two vehicles, each sending one HEARTBEAT a tick
    WHEN it ticks on time (no poses waiting), then four ticks in a row with the next poses
    already waiting at their tail, then on time again
    THEN the on-time ticks take each tick's frames; of the late ticks, the first and third
    leave theirs (no frame counted) and the second and fourth take two ticks' worth; every
    frame is counted in the end, none lost."""
    node, clock, bus, medium, specs = air_node(["microswarm"] * 2)
    mavs = [mavlink.MAVLink(None, srcSystem=s.sysid, srcComponent=1) for s in specs]
    frames = []
    try:
        for k, waiting in enumerate([None, lambda: True, lambda: True, lambda: True, lambda: True, lambda: False]):
            _tick(node, clock, bus, medium, specs, k, mavs, waiting)
            frames.append([v.tm.frames for v in node.vehicles])
    finally:
        bus.close()
    assert [f[0] for f in frames] == [1, 1, 3, 3, 5, 6]
    assert [v.tm.frames for v in node.vehicles] == [6, 6] and [v.tm.lost for v in node.vehicles] == [0, 0]


def test_a_wakeup_says_it_is_set_without_taking_it():
    """GIVEN a Wakeup (the supervisor's "poses are on the bus" to a worker)
    WHEN it is set, asked is_set twice, then waited on
    THEN is_set says True both times (it takes nothing), the wait returns at once with it, and
    is_set then says False."""
    w = Wakeup()
    try:
        assert not w.is_set()
        w.set()
        assert w.is_set() and w.is_set()
        assert w.wait(0.0)
        assert not w.is_set()
    finally:
        w.close()


def test_the_late_poses_of_a_tick_made_on_the_clock_wait_for_the_next_wake_up():
    """GIVEN a worker's tick gate at 100 Hz
    WHEN wake-ups come on time, then none for 1.5 periods (a clock tick), then the late poses
    2 ms after it, then the next poses 8 ms later; and again a clock tick whose late poses come
    with a command waiting, and a clock tick whose poses come 6 ms late
    THEN every on-time wake-up and every clock tick ticks; the late poses 2 ms after a clock tick
    are passed over (one tick in that radio frame), unless a command waits; poses 6 ms after
    one (more than half a period) tick."""
    from microswarm.bridge.daemon.workers import TickGate
    gate = TickGate(0.01)
    asked = []
    none_waiting = lambda timeout: asked.append(timeout) or False   # noqa: E731
    assert gate.admit(True, 0.000, none_waiting) and gate.admit(True, 0.010, none_waiting)
    assert gate.admit(False, 0.025, none_waiting)                    # 1.5 periods without poses
    assert not gate.admit(True, 0.027, none_waiting)                 # the late poses: passed over
    assert gate.admit(True, 0.035, none_waiting)                     # the next ones tick
    assert gate.admit(False, 0.050, none_waiting)
    assert gate.admit(True, 0.052, lambda timeout: True)             # a command waits: tick
    assert gate.admit(False, 0.067, none_waiting)
    assert gate.admit(True, 0.073, none_waiting)                     # 6 ms late: its own tick
    assert asked == [0.0]                                            # asked only when it would pass over
