"""The commands a group node takes, as typed values: parsed once, at the edge.

The operator's JSON requests (``bridge/operator/schema.py``, docs/commands.md) and the
built-in scenarios (``bridge/daemon/scenario.py``) both produce these; the group nodes
(``bridge/daemon/group_node.py``) and the command server read their fields, never a
dict.  A command names its vehicles with a target: ``"all"``, ``{"group": NAME}`` or
``{"vehicles": [SYSID, ...]}`` (already checked against the flight).  Positions are
world ENU [m], durations [s]; ``None`` means the flight's configured default.  Values
are frozen and picklable (they cross to the worker processes).
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar, Union

from microswarm.bridge.phases import Trigger
from microswarm.trajectory import PiecewisePolynomial

Target = Union[str, dict]   # "all" | {"group": name} | {"vehicles": [sysid, ...]}

# [m] above the floor: the lowest point a goto or a trajectory may go to (below it, land).
# The room is a box with a floor: a goto 5 m down flew a vehicle into the floor, where it
# stayed "flying".
MIN_FLIGHT_HEIGHT = 0.15


@dataclasses.dataclass(frozen=True)
class Arm:
    target: Target = "all"
    kind: ClassVar[Trigger] = Trigger.ARM


@dataclasses.dataclass(frozen=True)
class Disarm:
    target: Target = "all"
    kind: ClassVar[Trigger] = Trigger.DISARM


@dataclasses.dataclass(frozen=True)
class TakeOff:
    """Climb from the floor to ``height`` [m] over ``duration`` [s] (armed vehicles)."""
    target: Target = "all"
    height: float | None = None
    duration: float | None = None
    kind: ClassVar[Trigger] = Trigger.TAKEOFF


@dataclasses.dataclass(frozen=True)
class Land:
    target: Target = "all"
    duration: float | None = None
    kind: ClassVar[Trigger] = Trigger.LAND


@dataclasses.dataclass(frozen=True)
class GoTo:
    """To ``position`` [m], or by ``offset`` [m] from the reference now; a step when
    ``duration`` is 0, else a rest-to-rest move over ``duration`` [s]."""
    target: Target = "all"
    position: tuple[float, float, float] | None = None
    offset: tuple[float, float, float] | None = None
    duration: float = 0.0
    kind: ClassVar[Trigger] = Trigger.GOTO


@dataclasses.dataclass(frozen=True)
class Hold:
    target: Target = "all"
    kind: ClassVar[Trigger] = Trigger.HOLD


@dataclasses.dataclass(frozen=True)
class FollowTrajectory:
    """One ``trajectory`` for every target, or ``trajectories`` by system id (a team plan,
    shifted as one so that its time separation holds); ``relative``: shifted to start now."""
    target: Target = "all"
    trajectory: PiecewisePolynomial | None = None
    trajectories: dict[int, PiecewisePolynomial] | None = None
    relative: bool = True
    kind: ClassVar[Trigger] = Trigger.TRAJECTORY

    def for_vehicle(self, sysid: int) -> PiecewisePolynomial | None:
        if self.trajectories is not None:
            return self.trajectories.get(sysid)
        return self.trajectory

    @property
    def t_start(self) -> float:
        """The earliest start of its trajectories [s]."""
        if self.trajectories is not None:
            return min(tr.t_start for tr in self.trajectories.values())
        return self.trajectory.t_start


@dataclasses.dataclass(frozen=True)
class EStop:
    target: Target = "all"
    kind: ClassVar[Trigger] = Trigger.ESTOP


Command = Union[Arm, Disarm, TakeOff, Land, GoTo, Hold, FollowTrajectory, EStop]
BY_NAME: dict[str, type] = {c.kind.value: c for c in (Arm, Disarm, TakeOff, Land, GoTo, Hold, FollowTrajectory, EStop)}
