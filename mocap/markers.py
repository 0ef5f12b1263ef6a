"""Simulated raw-marker mocap: marker clouds from the plant's truth, and a source that fits them.

:class:`MarkerCloudModel` stands where a Vicon/OptiTrack system's unlabelled point cloud
would: every 1/100 s it places each vehicle's markers (pattern, body FLU [m]) at the true
pose, adds noise, hides occluded markers, adds ghosts, shuffles the points, and delivers the
frame ``latency`` [s] later.  Each point keeps the label a labelling system would have given
it, ``(vehicle, marker)`` or ``(-1, -1)`` for a ghost; an occasional *swap* exchanges two
labels, as a real labeller does when two markers pass close.  Labels are for tests only: the
pose fit (``mocap/pose_fit.py``) never reads them, so a swap cannot mislead it.

:class:`MarkerMocapSource` is a mocap source for the :class:`~microswarm.mocap.node.MocapNode`
(the same ``capture(t, plant)`` / ``ready(t)`` shape as the loopback ``MocapModel``, so it can
replace ``fleet.mocap``): ``ready(t)`` fits the clouds that have arrived and hands over
:class:`~microswarm.bridge.loopback.sensors.MocapBatch` frames holding the accepted fits only.
"""
from __future__ import annotations

import collections
import dataclasses

import numpy as np

from microswarm.mocap.frame import MocapBatch
from microswarm.mocap.pose_fit import DEFAULT_PATTERN, FLIP, JUMP, STATUS_NAMES, PoseFitter
from microswarm.sightings import vehicle_set


@dataclasses.dataclass(frozen=True)
class MarkerNoise:
    """Errors of a raw-marker system.

    marker_std: per axis, per marker [m]; Vicon/OptiTrack quote 0.1-0.5 mm marker residuals
    in a calibrated room, 0.4 mm taken (a 4-marker fit then has ~0.2 mm position error, the
    MocapNoise pose figure's order).  occlusion_prob: per marker and frame (a 75 g vehicle's
    markers are hidden by its own arms and neighbours at some angles: 5 %).  ghost_rate: mean
    ghost points per frame (Poisson); ghost_near: the fraction placed within ghost_radius [m]
    of a vehicle (reflections off the airframe, the case that competes with real markers),
    the rest uniform in the room box room_min..room_max [m].  swap_prob: per frame, two
    labels exchanged.  latency [s], frame_dropout: a whole frame lost.
    """

    marker_std: float = 0.4e-3
    occlusion_prob: float = 0.05
    ghost_rate: float = 0.5
    ghost_near: float = 0.5
    ghost_radius: float = 0.04
    swap_prob: float = 0.02
    latency: float = 0.008
    frame_dropout: float = 0.0
    room_min: tuple = (-3.0, -3.0, 0.0)
    room_max: tuple = (3.0, 3.0, 2.5)


@dataclasses.dataclass(frozen=True)
class MarkerFrame:
    """One cloud: points (k, 3) world ENU [m] in no particular order, labels (k, 2) int
    (vehicle, marker) as a labeller would give them, (-1, -1) for ghosts; times [s]."""

    t_sample: float
    t_arrival: float
    points: np.ndarray
    labels: np.ndarray


class MarkerCloudModel:
    """Clouds of n vehicles' markers from poses (module docstring).  ``patterns`` (m, 3) or
    (n, m, 3) body FLU [m]; ``rng`` makes runs deterministic under a seed."""

    def __init__(self, n: int, rng: np.random.Generator, patterns=DEFAULT_PATTERN,
                 noise: MarkerNoise = MarkerNoise()):
        pat = np.asarray(patterns, float)
        self.n, self.rng, self.noise = int(n), rng, noise
        self.body = np.broadcast_to(pat, (self.n,) + pat.shape[-2:]) if pat.ndim == 2 else pat
        self.m = self.body.shape[1]
        self.swaps = 0
        self._queue: collections.deque[MarkerFrame] = collections.deque()

    def cloud(self, t: float, pos, R) -> MarkerFrame:
        """The frame of poses pos (n, 3) world ENU [m], R (n, 3, 3) body-to-world, taken at t [s]."""
        nz, rng, n, m = self.noise, self.rng, self.n, self.m
        pts = np.einsum("nij,nmj->nmi", R, self.body) + np.asarray(pos)[:, None]
        pts = pts + nz.marker_std * rng.standard_normal(pts.shape)
        labels = np.stack(np.meshgrid(np.arange(n), np.arange(m), indexing="ij"), axis=-1)
        seen = rng.random((n, m)) >= nz.occlusion_prob
        pts, labels = pts[seen], labels[seen]
        g = rng.poisson(nz.ghost_rate)
        if g:
            near = rng.random(g) < nz.ghost_near
            lo, hi = np.array(nz.room_min), np.array(nz.room_max)
            gp = lo + (hi - lo) * rng.random((g, 3))
            around = np.asarray(pos)[rng.integers(0, n, g)]
            off = rng.standard_normal((g, 3))
            off *= nz.ghost_radius * rng.random((g, 1)) ** (1 / 3) / np.linalg.norm(off, axis=1, keepdims=True)
            gp[near] = (around + off)[near]
            pts = np.concatenate([pts, gp])
            labels = np.concatenate([labels, np.full((g, 2), -1)])
        if len(labels) >= 2 and rng.random() < nz.swap_prob:
            a, b = rng.choice(len(labels), 2, replace=False)
            labels[[a, b]] = labels[[b, a]]
            self.swaps += 1
        order = rng.permutation(len(pts))
        return MarkerFrame(t, t + nz.latency, pts[order], labels[order])

    def capture(self, t: float, plant) -> None:
        """Take a frame at t [s] of the plant's truth (``plant.pos``, ``plant.R``) and queue it."""
        if self.noise.frame_dropout and self.rng.random() < self.noise.frame_dropout:
            return
        self._queue.append(self.cloud(t, plant.pos, plant.R))

    def ready(self, t: float) -> list[MarkerFrame]:
        """Clouds arrived by t [s] (1e-9 s tolerance), oldest first, each once."""
        out = []
        while self._queue and self._queue[0].t_arrival <= t + 1e-9:
            out.append(self._queue.popleft())
        return out


class MarkerMocapSource:
    """Raw-marker mocap through the pose fit, as a MocapNode source.

    ``starts`` (n, 3) world ENU [m]: the vehicles' known start positions (the fitter starts
    there, level, yaw 0; ``start_R`` (n, 3, 3) to say otherwise).  ``clouds``: where the
    clouds come from (default a :class:`MarkerCloudModel` with ``noise``); ``fitter``: a
    configured :class:`PoseFitter` (default one for ``patterns``).  ``capture(t, plant)``
    forwards to the cloud model (the loopback fleet calls it at 100 Hz).  ``ready(t)`` fits
    each arrived cloud, oldest first, and returns one MocapBatch per cloud whose ``valid``
    rows are the accepted fits.  :attr:`quality` holds the last FitResult (RMS residual,
    markers used, status per vehicle); :attr:`events` ``(t, kind, text)`` records rejected
    jumps and flips, one event per kind and cloud naming its vehicles by system id
    (``sysids``, row i is ``sysids[i]``; default 1..n).
    """

    def __init__(self, n: int, rng: np.random.Generator, starts, *, patterns=DEFAULT_PATTERN,
                 noise: MarkerNoise = MarkerNoise(), start_R=None, clouds=None, fitter: PoseFitter | None = None,
                 sysids=None):
        self.n = int(n)
        self.sysids = np.arange(1, self.n + 1) if sysids is None else np.asarray(sysids, int).reshape(self.n)
        self.clouds = clouds if clouds is not None else MarkerCloudModel(n, rng, patterns, noise)
        self.fitter = fitter if fitter is not None else PoseFitter(n, patterns)
        self.fitter.init_known(np.arange(self.n), np.asarray(starts, float).reshape(self.n, 3), start_R)
        self.quality = None
        self.events: collections.deque = collections.deque(maxlen=1000)
        self.frames = 0

    def capture(self, t: float, plant) -> None:
        self.clouds.capture(t, plant)

    def ready(self, t: float) -> list[MocapBatch]:
        """Fit the clouds arrived by flight time t [s]; the accepted poses, one batch per cloud."""
        out = []
        for c in self.clouds.ready(t):
            q = self.quality = self.fitter.fit(c.t_sample, c.points)
            self.frames += 1
            for status in (JUMP, FLIP):
                rejected = np.flatnonzero(q.status == status)
                if len(rejected):
                    self.events.append((c.t_sample, STATUS_NAMES[status],
                                        f"{vehicle_set(self.sysids[rejected].tolist(), self.n)}: physically "
                                        f"impossible {STATUS_NAMES[status]}, fit rejected"))
            out.append(MocapBatch(c.t_sample, c.t_arrival, q.pos, q.quat, q.valid.copy()))
        return out

    def close(self) -> None:
        pass
