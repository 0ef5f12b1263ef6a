"""Flight phases of a vehicle, as the base station sees it, and the one transition table.

A group node keeps one :class:`Phase` per vehicle (``bridge/daemon/group_node.py``); the
command server asks the same table which targeted vehicles a command will not move, to
tell the operator at once (``bridge/operator/server.py``).  The phases are the paper's
flight sequence (section 6.1: armed, take-off, hover and trajectories, landing) plus the
base station's failsafes (section 6.2).  Their values are the names in status replies,
the dashboard and the flight summary (docs/commands.md).

:func:`transition` is pure: the phase a vehicle moves to on a :class:`Trigger` (a command
or an observation), or None when the trigger does not apply in that phase.  What the
node then *does* (the reference it sets, the frames it sends) is the node's.
"""
from __future__ import annotations

import enum


class Phase(enum.StrEnum):
    DISARMED = "disarmed"
    ARMING = "arming"            # arm sent, not yet acknowledged (or waiting for a first pose)
    ARMED = "armed"
    TAKING_OFF = "taking off"
    FLYING = "flying"            # holding, going to a point or following a trajectory
    LANDING = "landing"
    FAILSAFE = "failsafe"        # the host's mocap failsafe or the vehicle's own
    TERMINATED = "terminated"    # flight termination (emergency stop)
    FAILED = "failed"            # could not be armed: no pose, or no acknowledgement


class Trigger(enum.StrEnum):
    # operator commands (docs/commands.md)
    ARM = "arm"
    DISARM = "disarm"
    TAKEOFF = "takeoff"
    LAND = "land"
    GOTO = "goto"
    HOLD = "hold"
    TRAJECTORY = "trajectory"
    ESTOP = "estop"
    # observations
    ARM_SENT = "arm sent"
    ARM_ACCEPTED = "arm accepted"
    DISARM_ACCEPTED = "disarm accepted"
    ARM_FAILED = "arm failed"                # no pose or no acknowledgement: give up
    CLIMBED = "climbed"                      # the take-off reference has ended
    MOCAP_LOST = "mocap lost"                # host failsafe: level, descending
    MOCAP_BACK = "mocap back"                # poses again: back to the phase the host failsafe interrupted
    MOCAP_DISARM = "mocap disarm"            # unseen for 1 s: disarming
    VEHICLE_FAILSAFE = "vehicle failsafe"    # the firmware reports its failsafe
    VEHICLE_TERMINATED = "vehicle terminated"
    VEHICLE_DISARMED = "vehicle disarmed"    # the firmware reports disarmed, nothing pending
    LEFT_ROOM = "left room"                  # beyond the room's bounds: land
    BATTERY_LOW = "battery low"              # its SYS_STATUS charge at or below flight.battery_land_percent: land
    STUCK_ON_FLOOR = "stuck on floor"        # meant to be up, still on the floor: idle (level, no thrust), disarm
    TERMINATION_DONE = "termination done"    # acknowledged, or given up after ESTOP_REPEAT


FLYING = frozenset({Phase.TAKING_OFF, Phase.FLYING, Phase.LANDING, Phase.FAILSAFE})  # setpoints of its reference
# setpoints go out: an armed vehicle on the floor gets idle ones (level, no thrust) until it takes
# off or flight.disarm_delay passes (without them its firmware disarms it after FS_ARMED_TO, 1 s)
SETPOINTS = FLYING | {Phase.ARMED}
ARMED_OR_FLYING = FLYING | {Phase.ARMED}
_ANY = frozenset(Phase)
_GROUND = frozenset({Phase.DISARMED, Phase.ARMING, Phase.ARMED, Phase.FAILED, Phase.TERMINATED})
_STEERABLE = frozenset({Phase.FLYING, Phase.TAKING_OFF})

# (from which phases) -> to; None as target: the phase does not change
_TABLE: dict[Trigger, tuple[frozenset, Phase | None]] = {
    # arm and disarm only on the ground: an arm sent to a flying vehicle stopped its setpoints
    # while it waited for the acknowledgement (a 219 ms gap: the vehicle's own failsafe), and
    # a disarm in flight drops it; in the air, estop is the way to stop the motors
    Trigger.ARM: (_GROUND, None),
    Trigger.DISARM: (_GROUND, None),
    Trigger.ESTOP: (_ANY, None),
    Trigger.TAKEOFF: (frozenset({Phase.ARMED, Phase.ARMING}), Phase.TAKING_OFF),
    Trigger.LAND: (FLYING, Phase.LANDING),
    Trigger.GOTO: (_STEERABLE, Phase.FLYING),
    Trigger.HOLD: (_STEERABLE | {Phase.LANDING}, Phase.FLYING),
    Trigger.TRAJECTORY: (_STEERABLE, Phase.FLYING),
    Trigger.ARM_SENT: (_ANY, Phase.ARMING),
    Trigger.ARM_ACCEPTED: (_ANY, Phase.ARMED),
    Trigger.DISARM_ACCEPTED: (_ANY, Phase.DISARMED),
    Trigger.ARM_FAILED: (_ANY, Phase.FAILED),
    Trigger.CLIMBED: (frozenset({Phase.TAKING_OFF}), Phase.FLYING),
    Trigger.MOCAP_LOST: (FLYING - {Phase.FAILSAFE}, Phase.FAILSAFE),
    Trigger.MOCAP_DISARM: (FLYING, Phase.FAILSAFE),
    Trigger.MOCAP_BACK: (frozenset({Phase.FAILSAFE}), None),   # to the interrupted phase, which the rules keep
    Trigger.VEHICLE_FAILSAFE: (_ANY - {Phase.FAILSAFE, Phase.TERMINATED}, Phase.FAILSAFE),
    Trigger.VEHICLE_TERMINATED: (_ANY - {Phase.FAILSAFE, Phase.TERMINATED}, Phase.TERMINATED),
    Trigger.VEHICLE_DISARMED: (ARMED_OR_FLYING, Phase.DISARMED),
    Trigger.LEFT_ROOM: (FLYING, Phase.LANDING),
    Trigger.BATTERY_LOW: (frozenset({Phase.TAKING_OFF, Phase.FLYING}), Phase.LANDING),
    Trigger.STUCK_ON_FLOOR: (_STEERABLE, Phase.ARMED),
    Trigger.TERMINATION_DONE: (_ANY, Phase.TERMINATED),
}

# (trigger, phase) that applies there without changing the phase: a take-off while arming (a
# ground station's arm() then takeoff() at once) is kept by the node and flown once armed
_KEPT = frozenset({(Trigger.TAKEOFF, Phase.ARMING)})


def transition(phase: Phase, trigger: Trigger) -> Phase | None:
    """The phase after ``trigger`` in ``phase``: the same phase for a trigger that applies
    but does not change it (arm, disarm, estop; a take-off while arming), None when it does
    not apply there."""
    sources, target = _TABLE[trigger]
    if phase not in sources:
        return None
    return phase if target is None or (trigger, phase) in _KEPT else target


def applies(phase: Phase, trigger: Trigger) -> bool:
    """Whether ``trigger`` acts on a vehicle in ``phase`` (the command server's question)."""
    return transition(phase, trigger) is not None
