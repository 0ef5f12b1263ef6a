"""The supervision wired into a real group node (bridge/daemon/group_node.py): the actions reach
the air, and an ArduPilot vehicle's session is asked where the rules say, without SITL.

A node of two vehicles over the loopback air (no plant, no firmware): poses on the pose bus,
frames taken off the air and decoded by pymavlink's ardupilotmega dialect (independent of
the node's C codec), an ArduCopter HEARTBEAT packed by pymavlink as ArduCopter sends it.
"""
from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as apm

from microswarm.bridge.commands import Arm
from microswarm.bridge.events import EventKind as K
from microswarm.bridge.phases import Phase

from support.nodes import air_node


def _node(autopilots):
    return air_node(autopilots)


def _fly(node, clock, bus, medium, ticks, t0=0.0, commands=None, heard=None):
    """Tick with every vehicle seen; ``heard``: (channel, bytes) the vehicles send each tick.
    Returns {channel: [decoded frames]} put on the air."""
    n = len(node.vehicles)
    pos, quat = np.array([v.spec.start for v in node.vehicles], float), np.tile([1.0, 0, 0, 0], (n, 1))
    air = {}
    dec = apm.MAVLink(None)
    dec.robust_parsing = True
    for k in range(ticks):
        t = t0 + 0.01 * (k + 1)
        clock.sleep_until(t)
        bus.publish(np.arange(n), t - 0.005, pos, quat, pos, np.zeros((n, 3)))
        for ch, data in heard or ():
            medium.from_vehicle(ch, data, t - 0.005)
        node.tick(t, (commands or {}).get(k, ()))
        for ch, data in medium.take_for_vehicles(t + 1.0):
            air.setdefault(ch, []).extend(m for m in dec.parse_buffer(data) or [] if m is not None)
    return air


def test_an_arm_reaches_the_air_and_an_ardupilot_vehicle_is_made_ready_first():
    """GIVEN a node of two vehicles seen by mocap, vehicle 1 on microswarm's firmware and
    vehicle 2 an ArduPilot vehicle whose ArduCopter HEARTBEAT (STABILIZE, disarmed) is heard
    WHEN both are armed and the node ticks 10 times
    THEN vehicle 1's channel carries its geofence (GF_* PARAM_SETs) and an arm COMMAND_LONG;
    vehicle 2's session ran (it asks for its parameters, "ArduPilot vehicle heard") and, not
    yet configured, holds its arm back: no arm and no GF_* fence on its channel, arming."""
    node, clock, bus, medium, specs = _node(["microswarm", "ardupilot"])
    mav = apm.MAVLink(None, srcSystem=specs[1].sysid, srcComponent=1)
    hb = apm.MAVLink_heartbeat_message(apm.MAV_TYPE_QUADROTOR, apm.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                       apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, apm.MAV_STATE_STANDBY, 3).pack(mav)
    try:
        air = _fly(node, clock, bus, medium, 10, commands={0: [Arm("all")]}, heard=[(specs[1].channel, hb)])
    finally:
        bus.close()
    ms, ap = air.get(specs[0].channel, []), air.get(specs[1].channel, [])
    arms = [m for m in ms if m.get_type() == "COMMAND_LONG" and m.command == apm.MAV_CMD_COMPONENT_ARM_DISARM]
    assert arms and arms[0].param1 == 1 and arms[0].target_system == specs[0].sysid
    assert {m.param_id for m in ms if m.get_type() == "PARAM_SET"} >= {"GF_X_MIN", "GF_Z_MAX", "GF_ENABLE"}
    assert any(m.get_type() == "PARAM_REQUEST_READ" for m in ap)
    assert not [m for m in ap if m.get_type() == "COMMAND_LONG" and m.command == apm.MAV_CMD_COMPONENT_ARM_DISARM]
    assert not [m for m in ap if m.get_type() == "PARAM_SET" and m.param_id.startswith("GF_")]
    assert [v.state for v in node.vehicles] == [Phase.ARMING, Phase.ARMING]
    steps = [e.text for e in node.events if e.source == f"vehicle {specs[1].sysid}" and e.kind is K.AUTOPILOT_STEP]
    assert steps and steps[0].startswith("ArduPilot vehicle heard")


def test_a_hovering_node_takes_its_quiet_ticks_by_the_compiled_check_and_asks_the_rules_once_a_vehicle_is_lost(
        monkeypatch):
    """GIVEN a node of three vehicles taken over in flight (airborne, 1 m above their floor,
    inside the room, seen every tick), then one of them no longer seen
    WHEN it ticks 20 times hovering, then 30 times with vehicle 3 unseen
    THEN every hover tick is the compiled check's (rules.quiet_step) and the Python quiet path is
    never asked (no tick judged twice); once vehicle 3 has been unseen for longer than the
    host failsafe's limit the rules decide (measure runs, the quiet path still not asked) and
    vehicle 3 goes to its failsafe, the other two hovering on."""
    from microswarm.bridge.supervision import rules
    node, clock, bus, medium, specs = _node(["microswarm"] * 3)
    assert node._quiet is not None                 # the compiled telemetry: the compiled check
    calls = {"quiet_step": 0, "_quiet": 0}
    for name in calls:
        real = getattr(rules, name)

        def counted(*a, _real=real, _name=name, **k):
            calls[_name] += 1
            return _real(*a, **k)
        monkeypatch.setattr(rules, name, counted)
    n = len(specs)
    pos, quat = np.array([s.start for s in specs], float) + [0.0, 0.0, 1.0], np.tile([1.0, 0, 0, 0], (n, 1))
    try:
        def tick(t, rows):
            clock.sleep_until(t)
            bus.publish(rows, t - 0.005, pos[rows], quat[rows], pos[rows], np.zeros((len(rows), 3)))
            node.tick(t)
            medium.take_for_vehicles(t + 1.0)
        tick(0.01, np.arange(n))
        node.take_over(0.01, {s.sysid: Phase.FLYING for s in specs})
        calls.update(quiet_step=0, _quiet=0)
        for k in range(20):
            tick(0.02 + 0.01 * k, np.arange(n))
        hover = dict(calls)
        for k in range(30):
            tick(0.22 + 0.01 * k, np.arange(n - 1))
    finally:
        bus.close()
    assert hover == {"quiet_step": 20, "_quiet": 0}
    assert calls["_quiet"] == 0 and calls["quiet_step"] < 20 + 30
    assert [v.state for v in node.vehicles][:2] == [Phase.FLYING, Phase.FLYING]
    assert node.vehicles[2].state is not Phase.FLYING
