"""Supervision, stage 3: what the group node does for the new state, as masks over its vehicles.

:func:`~.rules.step` returns one :class:`Actions`; the group node
(``bridge/daemon/group_node.py``) applies it in the order of the fields below: the frames
(termination, geofence, arm or disarm, heartbeat), then the references (take-off, hold on the
floor, land inside the room, land here, a row's later reference replacing its earlier one),
the events, and to the setpoints the host failsafe attitude (``bridge/control/failsafe.py``)
where ``level``.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from microswarm.bridge.events import EventKind


@dataclasses.dataclass(frozen=True)
class Actions:
    """Row i of each mask: the node's vehicle i."""

    terminate: np.ndarray       # send a flight termination (repeated until acknowledged)
    fence: np.ndarray           # send the room as its geofence, then ask for every parameter (its tlog)
    arm: np.ndarray             # send an arm (arm_value True) or a disarm command
    arm_value: np.ndarray
    heartbeat: np.ndarray       # send the base station's HEARTBEAT
    take_off: np.ndarray        # fly the take-off kept while it was arming
    hold_floor: np.ndarray      # hold it where it is on its floor (stuck on the floor: idle)
    land_inside: np.ndarray     # land it at its reference pulled inside the room
    land_here: np.ndarray       # land it where its reference is
    setpoints: np.ndarray       # its setpoints go out this tick
    level: np.ndarray           # its setpoint is the host failsafe attitude (unseen, or armed on the floor)
    descend: np.ndarray         # ... with the failsafe's descending thrust (airborne), else idle
    busy: bool = True           # some row of the masks above ``setpoints`` is set (the common tick: none)
    events: list = dataclasses.field(default_factory=list)   # (row, EventKind, fields) in the order told

    @classmethod
    def of(cls, **fields) -> "Actions":
        """Actions of every field given (a step's, once a tick: without the frozen dataclass's
        setattr per field)."""
        new = object.__new__(cls)
        new.__dict__.update(fields)
        return new


Event = tuple[int, EventKind, dict]
