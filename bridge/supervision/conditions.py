"""Supervision, stage 1: every condition of every vehicle, measured once a tick.

:func:`measure` reads the poses, the telemetry, the references and the settings into one
frozen :class:`Conditions` of per-vehicle arrays (row i: the node's vehicle i); the rules
(:mod:`.rules`) read nothing else.  What is relative to a vehicle's own floor (airborne,
on its floor, its reference up) is the rules', which keep the floor height.
"""
from __future__ import annotations

import dataclasses
from operator import attrgetter

import numpy as np

from microswarm.onboard import FwState
from microswarm.bridge.supervision import limits

NONE = -1          # an acknowledgement array's row without one
try:               # how many rows of a mask are set: numpy's count_nonzero without its Python
    from numpy._core.multiarray import count_nonzero as count      # dispatch (a fifth of the cost)
except ImportError:            # pragma: no cover - another numpy's layout
    count = np.count_nonzero
_FW = {s: k for k, s in enumerate(FwState)}
_FAILSAFE, _TERMINATED, _DISARMED = _FW[FwState.FAILSAFE], _FW[FwState.TERMINATED], _FW[FwState.DISARMED]
FW_ALARM = np.isin(np.arange(len(_FW)), [_FAILSAFE, _TERMINATED, _DISARMED])   # by code: a rule reads it
_fw_state, _armed = attrgetter("fw_state"), attrgetter("armed")
_last_frame, _battery = attrgetter("last_frame"), attrgetter("battery_remaining")


@dataclasses.dataclass(frozen=True)
class Conditions:
    """What holds for each vehicle at flight time ``t`` (arrays of n rows)."""

    t: float
    unseen: np.ndarray          # [s] unseen by mocap (never seen: inf)
    never_seen: np.ndarray      # no valid mocap pose ever
    blind: np.ndarray           # unseen > MOCAP_FAILSAFE: the host failsafe applies
    lost: np.ndarray            # unseen > MOCAP_DISARM: disarm
    pose_fresh: np.ndarray      # unseen <= ARM_POSE_AGE: may be armed
    z: np.ndarray               # [m] its height (mocap, predicted to now)
    ref_z: np.ndarray           # [m] its reference's height (its pose before it has a reference)
    on_ground: np.ndarray       # z < ON_GROUND_Z: at the end of a landing
    cos_tilt: np.ndarray        # R33 of its attitude: cos of its tilt from level
    outside: np.ndarray         # beyond the room's walls or ceiling by ROOM_MARGIN
    battery: np.ndarray         # [%] its SYS_STATUS charge (-1: not reported)
    battery_low: np.ndarray     # at or below flight.battery_land_percent (never when that is 0)
    battery_limit: int          # [%] flight.battery_land_percent
    armed: np.ndarray           # its telemetry says armed
    fw_failsafe: np.ndarray     # its firmware reports its failsafe
    fw_terminated: np.ndarray   # ... flight termination
    fw_disarmed: np.ndarray     # ... disarmed
    link_silent: np.ndarray     # no telemetry for LINK_LOST s (or never)
    link_grace: bool            # the flight is older than LINK_LOST + GCS_HEARTBEAT: silence counts
    ref_ended: np.ndarray       # t past the end of its reference
    arm_accepted: np.ndarray    # its arm or disarm acknowledged as accepted this tick
    arm_result: np.ndarray      # MAV_RESULT of that acknowledgement (NONE: none)
    termination_accepted: np.ndarray   # its flight termination acknowledged as accepted
    ardupilot: np.ndarray       # an ArduPilot vehicle (its session's hooks apply)


def walls(room_min, room_max) -> tuple[np.ndarray, np.ndarray]:
    """The bounds (low, high) (3,) [m] beyond which a vehicle is out of the room: its walls and
    ceiling and ROOM_MARGIN (no floor: the floor is not a wall)."""
    lo, hi, m = np.asarray(room_min, float), np.asarray(room_max, float), limits.ROOM_MARGIN
    return np.array([lo[0] - m, lo[1] - m, -np.inf]), hi + m


def outside_room(p, bounds) -> np.ndarray:
    """(n,) True where a position (n, 3) is beyond the room's ``walls``."""
    lo, hi = bounds
    below, above = p < lo, p > hi
    if not count(below) and not count(above):          # everyone inside: the usual tick
        return np.zeros(len(p), bool)
    return (below | above).max(axis=1)


def link_grace(t: float) -> bool:
    """Whether the flight at time t [s] is past its links' grace: older than LINK_LOST and a
    base-station heartbeat, so that a silent link counts."""
    return t > limits.LINK_LOST + limits.GCS_HEARTBEAT


def _acks(take, rows, n: int) -> np.ndarray:
    """The oldest unread acknowledgement of each of ``rows`` (``take(row)``), NONE elsewhere."""
    out = np.full(n, NONE, np.int16)
    for i in rows:
        r = take(i)
        if r is not None:
            out[i] = r
    return out


def measure(t: float, *, unseen, seen, pos, R, ref_pos, ref_end, telemetry, waiting_arm, waiting_termination,
            room, battery_limit: int, ardupilot, accepted: int, columns=None) -> Conditions:
    """The conditions at flight time t.  ``telemetry``: each row's VehicleTelemetry; the
    acknowledgements are taken (read once) of the rows ``waiting_arm`` (an arm or disarm sent)
    and ``waiting_termination`` (a flight termination sent); ``room``: its :func:`walls`;
    ``accepted``: MAV_RESULT_ACCEPTED.  The telemetry is read now (but ``armed``, which only
    the rules of a take-off's or landing's end and of a vehicle disarmed by itself read: in the
    step of this tick, before any telemetry is fed); a field derived from it or from the arrays
    given is computed when a rule first reads it (:class:`_Measured`).  ``columns``: the same
    telemetry's columns (a compiled GroupTelemetry: ``last_frame``, ``battery``, ``armed``,
    ``fw_code``), read as arrays instead of a vehicle at a time."""
    n = len(telemetry)
    if columns is not None:
        fw, last = columns.fw_code.copy(), columns.last_frame.copy()
        battery = columns.battery.copy() if battery_limit > 0 else np.full(n, -1)
    else:
        fw, last = np.fromiter(map(_FW.__getitem__, map(_fw_state, telemetry)), np.intp, n), _last_frames(telemetry, n)
        # the charge is read only where it may land a vehicle (flight.battery_land_percent 0: never)
        battery = np.fromiter(map(_battery, telemetry), np.int64, n) if battery_limit > 0 else np.full(n, -1)
    arm_rows = np.flatnonzero(waiting_arm).tolist() if count(waiting_arm) else ()
    term_rows = np.flatnonzero(waiting_termination).tolist() if count(waiting_termination) else ()
    return _Measured(
        t=t, unseen=unseen, ardupilot=ardupilot, battery_limit=battery_limit,
        link_grace=link_grace(t),
        _n=n, _seen=seen, _pos=pos, _R=R, _ref_pos=ref_pos, _ref_end=ref_end, _room=room, _accepted=accepted,
        _fw=fw, _tel=telemetry, _columns=columns, _last=last, battery=battery,
        _arm=_acks(lambda i: telemetry[i].take_arm_ack(), arm_rows, n) if arm_rows else None,
        _term=_acks(lambda i: telemetry[i].take_termination_ack(), term_rows, n) if term_rows else None)


def _last_frames(telemetry, n: int) -> np.ndarray:
    """Each row's last_frame; None (never heard): NaN."""
    try:
        return np.fromiter(map(_last_frame, telemetry), float, n)
    except TypeError:          # a vehicle not heard yet (a flight's first second)
        return np.array(list(map(_last_frame, telemetry)), float)


class _lazy:
    """A field computed on its first read, then the instance's own (functools.cached_property
    without its lock: a tenth of the cost)."""

    __slots__ = ("f", "name")

    def __init__(self, f):
        self.f, self.name = f, f.__name__

    def __get__(self, obj, cls=None):
        if obj is None:
            return self
        v = obj.__dict__[self.name] = self.f(obj)
        return v


class _Measured(Conditions):
    """:func:`measure`'s Conditions: the telemetry and the acknowledgements read when measured,
    every other field computed from them and the arrays given on its first read (a tick in which
    nothing fires reads about half of them)."""

    def __init__(self, **fields):
        self.__dict__.update(fields)

    @_lazy
    def armed(self):
        if self._columns is not None:
            return self._columns.armed.astype(bool)
        return np.fromiter(map(_armed, self._tel), bool, self._n)

    @_lazy
    def never_seen(self):
        return ~np.isfinite(self._seen)

    @_lazy
    def blind(self):
        return self.unseen > limits.MOCAP_FAILSAFE

    @_lazy
    def lost(self):
        return self.unseen > limits.MOCAP_DISARM

    @_lazy
    def pose_fresh(self):
        return self.unseen <= limits.ARM_POSE_AGE

    @_lazy
    def z(self):
        return self._pos[:, 2]

    @_lazy
    def ref_z(self):
        return self._ref_pos[:, 2]

    @_lazy
    def on_ground(self):
        return self.z < limits.ON_GROUND_Z

    @_lazy
    def cos_tilt(self):
        return self._R[:, 2, 2]

    @_lazy
    def outside(self):
        return outside_room(self._pos, self._room)

    @_lazy
    def battery_low(self):
        if self.battery_limit <= 0:
            return np.zeros(self._n, bool)
        return self.battery.view(np.uint64) <= self.battery_limit      # -1 (not reported): never

    @_lazy
    def _fw_quiet(self) -> bool:        # no firmware reports its failsafe, termination or disarm
        return not count(FW_ALARM[self._fw])

    @_lazy
    def fw_failsafe(self):
        return np.zeros(self._n, bool) if self._fw_quiet else self._fw == _FAILSAFE

    @_lazy
    def fw_terminated(self):
        return np.zeros(self._n, bool) if self._fw_quiet else self._fw == _TERMINATED

    @_lazy
    def fw_disarmed(self):
        return np.zeros(self._n, bool) if self._fw_quiet else self._fw == _DISARMED

    @_lazy
    def link_silent(self):
        return ~(self.t - self._last <= limits.LINK_LOST)

    @_lazy
    def ref_ended(self):
        return self.t >= self._ref_end

    @_lazy
    def arm_result(self):
        return self._arm if self._arm is not None else np.full(self._n, NONE, np.int16)

    @_lazy
    def arm_accepted(self):
        return self.arm_result == self._accepted

    @_lazy
    def termination_accepted(self):
        return self._term == self._accepted if self._term is not None else np.zeros(self._n, bool)
