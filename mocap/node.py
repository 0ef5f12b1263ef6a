"""The mocap node: samples from a source, the velocity filter, the pose bus (paper 6.1).

A *source* yields frames: objects with ``t_sample`` [s], ``pos (n, 3)``,
``quat (n, 4)`` and ``vehicle`` (the indices present; the other rows are ignored).
The loopback fleet's :class:`~microswarm.bridge.loopback.sensors.MocapModel` is one;
real systems come through ``mocap/`` sources with the same shape.

Each call of :meth:`MocapNode.tick` takes what has arrived, updates the velocity
Kalman filter by the samples' timestamps and publishes every vehicle seen to the bus
(raw sample, filtered position and velocity at the sample time).  A vehicle unseen
for ``tracking_timeout`` is published as tracking lost, so that the group nodes'
failsafes act on it.  The group nodes predict each pose from its sample time to their
control time with the filtered velocity (``bridge/daemon/group_node.py``), which compensates the
system's latency; :meth:`MocapNode.state_at` does the same here.

Nothing a source hands over crashes the node.  Each of these is counted in
:attr:`MocapNode.stats` and recorded in :attr:`MocapNode.events` as ``(t, kind, text)``
(the first of a kind at once, then at most one per ``EVENT_PERIOD`` with the count since):

- ``malformed``: a frame without a finite ``t_sample``, or whose arrays do not have the
  shape of n vehicles (the whole frame is dropped);
- ``nonfinite``: a row marked present with a NaN/inf position or a non-unit-able quaternion
  (that row is dropped, the rest of the frame used);
- ``unknown``: a row index outside 0..n-1 (a rigid body no vehicle is mapped to);
- ``source_error``: the source's ``ready`` raised (the tick goes on without its frames);
- ``stalled`` / ``resumed``: no frame for ``stall_timeout`` [s], then frames again;
- ``tracking_lost`` / ``tracking_regained``: per vehicle (also published on the bus).

Texts name vehicles by system id (``sysids``, row i is ``sysids[i]``), a set of them
summarised by :func:`~microswarm.sightings.vehicle_set` ("vehicles 1-37, 40-250").

Body rates from successive attitudes are in :attr:`MocapNode.rates`
(:class:`~microswarm.mocap.velocity.AttitudeRateFilter`, ``rates.omega`` body FLU [rad/s]).

Cost: a frame of every vehicle is the usual one; its rows are checked and taken in by both
filters, the node's rows and its sightings, and its pose-bus slots built, in one C call
(``mocap/compiled``, ``ms_frame_every``); other frames go through ``_check``'s C check and
the filters' own calls, and the bus takes them as a slice when they hold every vehicle.
``compiled=False`` runs the numpy reference throughout; both publish the same
(tests/test_mocap_compiled.py).
"""
from __future__ import annotations

import collections
import math

import numpy as np

from microswarm.mocap import compiled as _compiled
from microswarm.mocap.pose_bus import PoseBus
from microswarm.mocap.velocity import AttitudeRateFilter, VelocityFilter
from microswarm.repeats import RepeatFilter
from microswarm.sightings import Sightings, vehicle_set

TRACKING_TIMEOUT = 0.1   # [s] unseen this long: tracking lost (issue: host failsafe at 100 ms)
STALL_TIMEOUT = 0.5      # [s] without any frame from the source: an event (the per-vehicle
                         # failsafe has acted by then; this names the cause)
EVENT_PERIOD = 1.0       # [s] between two events of one kind (the stats count every one)


class MocapNode:
    def __init__(self, source, n: int, bus: PoseBus, pos_noise_m: float = 3e-4,
                 tracking_timeout: float = TRACKING_TIMEOUT, stall_timeout: float = STALL_TIMEOUT, sysids=None,
                 compiled: bool = True):
        """``sysids``: the system id of each row, for event texts (default 1..n); ``compiled``:
        the per-frame arithmetic in C (module docstring; MocapNotBuilt here if it is missing)."""
        self.source, self.n, self.bus = source, n, bus
        self.sysids = np.arange(1, n + 1) if sysids is None else np.asarray(sysids, int).reshape(n)
        self.filter = VelocityFilter(n, pos_noise_m=max(pos_noise_m, 1e-4), accel_noise=3.0, compiled=compiled)
        self.rates = AttitudeRateFilter(n, compiled=compiled)
        self._compiled = compiled
        self._every = np.arange(n)                  # the rows of a frame of every vehicle, shared
        self._every.flags.writeable = False
        self.stall_timeout = stall_timeout
        self.stats = dict(malformed=0, nonfinite=0, unknown=0, source_error=0, stalls=0)
        self.events: collections.deque = collections.deque(maxlen=1000)
        self._repeats = RepeatFilter(EVENT_PERIOD)             # kind: once a period, counted between
        self._last_frame = None                                 # flight time of the last frame [s]
        self.stalled = False
        # a tick more than two periods after the one before means this process was not run
        # (a loaded or paused host); that time is not counted as the vehicles' tracking loss
        self.sightings = Sightings(n, period=0.01)   # the caller's tick period (the supervisor's 100 Hz)
        self.last_seen = self.sightings.last
        self.tracking_timeout = tracking_timeout
        self.frames = 0
        self.samples = 0
        self._lost = np.zeros(n, bool)
        self._any_lost = False                      # self._lost.any()
        self._seen_all = -math.inf                  # [s] every vehicle's latest sample is this (a usual frame's)
        self._raw = np.zeros((n, 3))
        self._quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        self._frame = _compiled.FrameKernel(self) if compiled else None   # the usual frame in one call
        # a bus of these n slots takes the usual frame's slots as built (a bus between hosts: publish)
        self._whole_bus = callable(getattr(bus, "publish_rows", None)) and getattr(bus, "n", None) == n

    @property
    def period(self) -> float:
        """[s] the caller's tick period, by which a late tick is told from a lost vehicle."""
        return self.sightings.period

    @period.setter
    def period(self, value: float) -> None:
        self.sightings.period = value

    def tick(self, t: float) -> None:
        """Ingest the frames that have arrived by flight time t [s] and publish.  Never raises
        for what the source hands over (module docstring); does not block."""
        self.sightings.tick(t)
        try:
            frames = self.source.ready(t)
        except Exception as exc:   # noqa: BLE001 - a source's failure must not stop the flight
            frames = []
            self._count(t, "source_error", f"mocap source failed: {type(exc).__name__}: {exc}")
        for frame in frames:
            got = self._check(t, frame)
            if got is None:
                continue
            idx, ts, pos, quat, taken = got
            self._last_frame = t
            if len(idx) == 0:
                continue
            rows = slice(None) if idx is self._every else idx   # every vehicle in order: views
            if taken is None:                                   # (else all this in the check's C call)
                self.filter.update(idx, ts, pos)
                self.rates.update_quat(idx, ts, quat)
                self.sightings.saw(rows, ts)
                self._seen_all = -math.inf
                self._raw[rows] = pos
                self._quat[rows] = quat
            else:                                               # the C call saw every vehicle at ts
                self._seen_all = ts
            if self._any_lost:
                back = idx[self._lost[idx]]
                if len(back):
                    self._event(t, "tracking_regained", f"{self._named(back)}: tracked again")
                self._lost[rows] = False
                self._any_lost = bool(self._lost.any())
            if taken is not None and self._whole_bus:          # the slots built in that call too
                if not self._frame.on_bus:                      # (else written onto the bus there)
                    self.bus.publish_rows(taken)
            else:
                self.bus.publish(rows, ts, pos, quat, self.filter.p[rows], self.filter.v[rows])
            self.frames += 1
            self.samples += len(idx)
        if self._last_frame is None:
            self._last_frame = t
        if not self.stalled and t - self._last_frame > self.stall_timeout:
            self.stalled = True
            self.stats["stalls"] += 1
            self._event(t, "stalled", f"no mocap frame for {t - self._last_frame:.3f} s "
                                      f"(timeout {self.stall_timeout:g} s)")
        elif self.stalled and self._last_frame == t:
            self.stalled = False
            self._event(t, "resumed", "mocap frames arrive again")
        if t - self._seen_all > self.tracking_timeout:    # (else every vehicle was seen since: none lost)
            self._lose(t)

    def _lose(self, t: float) -> None:
        """Vehicles unseen for more than the tracking timeout at t [s], not lost before: lost
        (an event, and published as tracking lost)."""
        over = self.sightings.unseen(t) > self.tracking_timeout
        newly_lost = over & ~self._lost & np.isfinite(self.last_seen) if over.any() else None
        if newly_lost is not None and newly_lost.any():
            idx = np.flatnonzero(newly_lost)
            self._lost[idx] = True
            self._any_lost = True
            self._event(t, "tracking_lost", f"{self._named(idx)}: unseen for more than {self.tracking_timeout:g} s")
            self.bus.publish(idx, self.last_seen[idx], self._raw[idx], self._quat[idx],
                             self.filter.p[idx], self.filter.v[idx],
                             valid=False, tracking_lost=True)

    def _check(self, t: float, frame):
        """(idx (k,), t_sample (k,) [s], pos (k, 3), quat (k, 4) unit, taken) of a frame's usable
        rows, or None for a malformed frame; counts and reports what it drops.  taken (else
        None): the usual frame (every vehicle, every row good) checked and also taken in by the
        filters, the node's rows and its sightings in one C call, and its pose-bus slots
        (n, 16) built there (its t_sample then a float)."""
        try:
            t_sample = float(frame.t_sample)
            valid = np.asarray(frame.valid, bool).reshape(-1)
            pos = np.asarray(frame.pos, float)
            quat = np.asarray(frame.quat, float)
            if not math.isfinite(t_sample):
                raise ValueError(f"t_sample {t_sample}")
            rows = len(valid)
            if pos.shape != (rows, 3) or quat.shape != (rows, 4):
                raise ValueError(f"valid {valid.shape}, pos {pos.shape}, quat {quat.shape}: not (rows, 3), (rows, 4)")
        except (AttributeError, TypeError, ValueError) as exc:
            self._count(t, "malformed", f"malformed mocap frame dropped ({type(exc).__name__}: {exc})")
            return None
        if rows == self.n and np.count_nonzero(valid) == rows:   # every vehicle (the usual frame): no search
            idx = self._every
            if self._frame is not None:
                done = self._frame.every(t_sample, pos, quat)
                if done is not None and done[0] == 0:
                    return idx, t_sample, pos, done[2], done[3]
        else:
            idx = np.flatnonzero(valid)
            unknown = idx[idx >= self.n]
            if len(unknown):
                self._count(t, "unknown", f"mocap rows {unknown.tolist()} are no vehicle (0..{self.n - 1}): ignored",
                            len(unknown))
                idx = idx[idx < self.n]
        if len(idx) == rows:                      # every row present: no copy to select them
            p, q = pos, quat
        else:
            p, q = pos[idx], quat[idx]
        if self._compiled:                         # the rule below in one C call
            good, q, bad = _compiled.pose_check(p, q)
            if bad:
                self._count(t, "nonfinite", f"non-finite pose of {self._named(idx[~good])} dropped", bad)
                idx, p, q = idx[good], p[good], q[good]
            return idx, np.full(len(idx), t_sample), p, q, None
        with np.errstate(over="ignore", invalid="ignore"):
            qn = np.sqrt(np.einsum("ij,ij->i", q, q))
        good = np.isfinite(p).all(axis=1) & np.isfinite(q).all(axis=1) & (qn > 1e-6)
        if not good.all():
            self._count(t, "nonfinite", f"non-finite pose of {self._named(idx[~good])} dropped",
                        int((~good).sum()))
            idx, p, q, qn = idx[good], p[good], q[good], qn[good]
        return idx, np.full(len(idx), t_sample), p, q / qn[:, None], None

    def _count(self, t: float, kind: str, text: str, k: int = 1) -> None:
        self.stats[kind] += k
        told = self._repeats.admit(t, kind, k)
        if told is not None:
            self._event(t, kind, f"{text} ({told.repeats + k} since the last report)" if told.repeats else text)

    def _named(self, idx) -> str:
        """Rows ``idx`` as a person reads them: their system ids, summarised."""
        return vehicle_set(self.sysids[idx].tolist(), self.n)

    def _event(self, t: float, kind: str, text: str) -> None:
        self.events.append((t, kind, text))

    def state_at(self, t: float):
        """Filtered position (n, 3) [m] and velocity (n, 3) [m/s], world ENU, predicted to
        flight time t [s] (latency compensation), and valid (n,): see VelocityFilter.state_at."""
        return self.filter.state_at(t)
