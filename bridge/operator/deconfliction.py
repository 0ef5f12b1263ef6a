"""The host never sends what it would not fly: an operator's command is checked against the
other vehicles' references for the safety distance before it goes to the nodes.

Where the references come from: every group node puts each vehicle's current reference
(the piecewise polynomial it flies, and the flight time it was set) in the vehicle's status
(``VehicleStatus.reference``), which reaches the supervisor whichever process or host the
node runs in.  A status is up to one status period old in worker mode, so the commands this
check let through since are kept here too (:class:`Deconfliction`): the reference a command
gives a vehicle is predicted the way the node builds it (``bridge/control/reference.py``),
and stands for that vehicle until a status shows a reference set at or after it.

The check (eq. 15 of the paper, the horizontal box of ``safety_distance``): over the
command's duration, sampled at SAMPLE_RATE, each moved vehicle's new reference against every
other vehicle's in the air (taking off, flying, landing, failsafe; one parked on the floor may
be flown over), and the moved ones among themselves.  Two vehicles conflict where |dx| < d and |dy| < d at once; a pair already that
close is only refused if the command brings it closer (a vehicle taking off is refused).  A conflict is a CommandError naming
both vehicles and the time, unless the request says ``"force": true``: then the command goes
and the conflict is returned, for an event.
"""
from __future__ import annotations

import math

import numpy as np

from microswarm.bridge.commands import MIN_FLIGHT_HEIGHT, FollowTrajectory, GoTo, Land, TakeOff
from microswarm.bridge.control import reference as ref_mod
from microswarm.bridge.control.reference import reference_from_status
from microswarm.bridge.phases import FLYING, applies
from microswarm.trajectory import PiecewisePolynomial

SAMPLE_RATE = 50.0           # [Hz] references sampled this often over a command's duration
MAX_SAMPLES = 20000          # per vehicle: a longer command is sampled more coarsely
MIN_SPAN = 0.5               # [s] even a step is checked this long (the controller's settling)
DEFAULT_TAKEOFF, DEFAULT_LAND = 2.5, 2.5   # [s] when the flight's configuration is not known


class Conflict(ValueError):
    """Two vehicles closer than the safety distance under a command (the reply's text)."""


class Deconfliction:
    """The check of one command server; keeps the references of the commands it let through."""

    def __init__(self, safety_distance: float, room_min=None, room_max=None, defaults: dict | None = None,
                 hover_height: float | None = None):
        """``defaults``: the flight's takeoff_time and land_time [s], ``hover_height`` [m], for a
        command that leaves them out (:meth:`check_command`)."""
        self.d = float(safety_distance)
        self.defaults, self.hover_height = dict(defaults or {}), hover_height
        self.room = (None if room_min is None or room_max is None
                     else (np.asarray(room_min, float), np.asarray(room_max, float)))
        self._sent: dict[int, tuple[float, PiecewisePolynomial]] = {}   # sysid -> (t, predicted reference)

    def check(self, cmd, t: float, vehicles: list, states: dict, targeted: list[int], flight: dict | None = None,
              hover_height: float | None = None, force: bool = False) -> str | None:
        """Check ``cmd`` at flight time t [s] against ``vehicles`` (VehicleStatus of the
        flight), their phases ``states`` and the ``targeted`` system ids.  Raises CommandError
        (a goal the node would refuse; a conflict unless ``force``); returns the conflict's text
        when forced, else None."""
        from microswarm.bridge.operator.schema import CommandError
        if not isinstance(cmd, (GoTo, TakeOff, Land, FollowTrajectory)):
            return None
        by_id = {v.sysid: v for v in vehicles}
        refs = {s: self._reference(v, t, states.get(s)) for s, v in by_id.items()}
        moved: dict[int, PiecewisePolynomial] = {}
        for s in targeted:
            v = by_id.get(s)
            if v is None or s not in states or not applies(states[s], cmd.kind):
                continue
            new = self._predict(cmd, s, v, refs.get(s), t, flight or {}, hover_height)
            if new is not None:
                moved[s] = new
        if not moved:
            return None
        span = max(MIN_SPAN, max(tr.t_end for tr in moved.values()) - t)
        n = min(MAX_SAMPLES, max(2, int(math.ceil(span * SAMPLE_RATE)) + 1))
        ts = np.linspace(t, t + span, n)
        # the others in the air (or leaving the floor): one parked on the floor may be flown over
        others = {s: r for s, r in refs.items() if s not in moved and r is not None and states.get(s) in FLYING}
        airborne = {s for s in moved if states[s] in FLYING}
        before = {s: refs[s] if refs.get(s) is not None else moved[s] for s in moved}   # where they are meant to be now
        text = self._conflict(cmd.kind.value, moved, others, ts, t, airborne, before)
        for s, tr in moved.items():
            self._sent[s] = (t, tr)
        if text is not None and not force:
            for s in moved:                 # refused: nothing was sent
                self._sent.pop(s, None)
            raise CommandError(text)
        return text

    def _reference(self, v, t: float, state) -> PiecewisePolynomial | None:
        """The reference vehicle v flies (or sits at) as the supervisor knows it now."""
        sent = self._sent.get(v.sysid)
        ref = v.reference                   # None: not known, its pose is taken
        status_t = ref["t_set"] if ref else -math.inf
        if sent is not None and sent[0] > status_t:
            return sent[1]
        self._sent.pop(v.sysid, None)
        if state not in FLYING:             # on the floor (or falling): where the mocap sees it
            return ref_mod.hold(v.pos, t0=t) if v.pos is not None else None
        if ref:
            return reference_from_status(ref)
        return ref_mod.hold(v.pos, t0=t) if v.pos is not None else None

    def _predict(self, cmd, s: int, v, ref, t: float, flight: dict, hover_height) -> PiecewisePolynomial | None:
        """The reference the node gives vehicle s for ``cmd`` (``GroupNode.command``)."""
        from microswarm.bridge.operator.schema import CommandError, fmt_vec
        here = np.asarray(ref.sample(t).pos, float) if ref is not None else (
            np.asarray(v.pos, float) if v.pos is not None else None)
        if isinstance(cmd, TakeOff):
            if v.pos is None:
                return None
            h = cmd.height if cmd.height is not None else (hover_height if hover_height is not None else 1.0)
            dur = cmd.duration if cmd.duration is not None else flight.get("takeoff_time", DEFAULT_TAKEOFF)
            floor = np.array([v.pos[0], v.pos[1], min(v.pos[2], 0.0)])
            return ref_mod.take_off(floor, h, t, duration=dur)
        if here is None:
            return None
        if isinstance(cmd, Land):
            dur = cmd.duration if cmd.duration is not None else flight.get("land_time", DEFAULT_LAND)
            return ref_mod.land(here, t, duration=dur)
        if isinstance(cmd, GoTo):
            goal = here + np.asarray(cmd.offset, float) if cmd.offset is not None else np.asarray(cmd.position, float)
            if self.room is not None and not self._in_flight_box(goal):
                raise CommandError(f"goto: vehicle {s}'s goal {fmt_vec(goal)} is outside the room or below "
                                   f"{MIN_FLIGHT_HEIGHT:g} m above its floor (land to go down)")
            return (ref_mod.step(here, goal, t) if cmd.duration <= 0
                    else ref_mod.smooth_move(here, goal, t, cmd.duration))
        traj = cmd.for_vehicle(s)
        if traj is None:
            return None
        return traj.shifted(t - cmd.t_start) if cmd.relative else traj

    def _in_flight_box(self, p) -> bool:
        lo, hi = self.room
        return bool(np.all(np.isfinite(p)) and np.all(p[:2] >= lo[:2]) and np.all(p[:2] <= hi[:2])
                    and lo[2] + MIN_FLIGHT_HEIGHT <= p[2] <= hi[2])

    def _conflict(self, what: str, moved: dict, others: dict, ts: np.ndarray, t: float, airborne: set,
                  before: dict) -> str | None:
        """The earliest conflict of a moved vehicle with another (eq. 15's box), or None.  A
        vehicle in the air already too close to another may part from it, or land; one leaving
        the floor may not rise into another's column."""
        ids = list(moved) + list(others)
        trajs = {**others, **moved}
        xy = np.stack([np.asarray(trajs[s].sample(ts).pos)[:, :2] for s in ids])     # (n, m, 2)
        now = np.stack([np.asarray(before.get(s, trajs[s]).sample(t).pos)[:2] for s in ids])   # (n, 2) before it
        worst = None                         # (first time too close, a, b, closest [m], its time)
        d = self.d - 1e-9
        for i, a in enumerate(moved):
            gap = np.abs(xy[i + 1:] - xy[i]).max(axis=2)                             # (n - i - 1, m): eq. 15's box
            gap0 = np.abs(now[i + 1:] - now[i]).max(axis=1)[:, None]                 # the pair before the command
            # a pair in the air already closer than d is refused only if the command brings it closer
            bad = (gap < d) & ((gap0 >= d) | (gap < gap0 - 1e-3)) if a in airborne else gap < d
            for j in np.flatnonzero(bad.any(axis=1)).tolist():
                first = int(np.flatnonzero(bad[j])[0])
                k = int(np.argmin(np.where(bad[j], gap[j], np.inf)))
                if worst is None or ts[first] < worst[0]:
                    worst = (ts[first], a, ids[i + 1 + j], float(gap[j, k]), ts[k])
        if worst is None:
            return None
        _, a, b, closest, tk = worst
        return (f"{what}: vehicle {a} would come within {closest:.2f} m of vehicle {b} at t + {tk - t:.1f} s "
                f"(safety distance {self.d:g} m)")

    def check_command(self, req, cmd, flight, states: dict, targeted: list[int]) -> str | None:
        """:meth:`check` for the command server: the flight's time and vehicles read from
        ``flight`` (a bridge/operator/seam.py Flight); a forced conflict goes into its events."""
        from microswarm.bridge.events import EventKind
        from microswarm.bridge.status import Event
        if not isinstance(cmd, (GoTo, TakeOff, Land, FollowTrajectory)):
            return None
        t = flight.time()
        text = self.check(cmd, t, flight.status().vehicles, states, targeted, self.defaults, self.hover_height,
                          force=bool(req.args.get("force", False)))
        if text is not None:
            flight.record(Event.of(t, "operator", EventKind.FORCED_MOVE, conflict=text))
        return text
