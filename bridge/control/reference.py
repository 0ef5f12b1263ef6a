"""The references a flight needs beside a planner's trajectory (paper 4.1): hold, rest-to-rest
move, take-off, step, land; and :class:`ReferenceBatch`, which samples the trajectories of a
group of n vehicles at one time in one numpy pass.

World frame ENU, SI units, times on the flight clock [s].  The trajectory type and its
coefficient layout are :mod:`microswarm.trajectory`'s.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from microswarm.bridge.control.compiled import ReferenceKernel
from microswarm.trajectory import (N_DERIV, FlatState, PiecewisePolynomial, Trajectory, constant_coeffs,
                                   evaluate_table, local_time)




def reference_to_status(traj: PiecewisePolynomial, t_set: float) -> dict:
    """A reference as plain data for ``VehicleStatus.reference`` (JSON-able, picklable):
    {"t_set": flight time it was set [s], "breaks": [...], "coeffs": [S][D+1][4]}."""
    return {"t_set": float(t_set), "breaks": traj.breaks.tolist(), "coeffs": traj.coeffs.tolist()}


def reference_from_status(d: dict) -> PiecewisePolynomial:
    """The reference of ``VehicleStatus.reference`` (:func:`reference_to_status`'s dict)."""
    c = np.asarray(d["coeffs"], float)
    return PiecewisePolynomial(d["breaks"], c[..., :3], c[..., 3])


def hold(p: Sequence[float], yaw: float = 0.0, t0: float = 0.0) -> PiecewisePolynomial:
    """Hover at p [m, ENU] with yaw [rad], from t0 on (and before it)."""
    c = constant_coeffs(np.asarray(p, float), yaw)
    return PiecewisePolynomial([t0, t0], c[..., :3], c[..., 3])


# Rest-to-rest basis of degree 7: s(u) = 35u^4 - 84u^5 + 70u^6 - 20u^7, u = tau / T in [0, 1],
# s(0) = 0, s(1) = 1, s', s'', s''' zero at both ends (the minimum-snap rest-to-rest motion
# for one segment).  Peak of s' is 35/16 at u = 1/2.
_REST7 = np.array([-20.0, 70.0, -84.0, 35.0, 0.0, 0.0, 0.0, 0.0])  # highest power first
PEAK_SPEED_FACTOR = 35.0 / 16.0


def smooth_move(p0: Sequence[float], p1: Sequence[float], t0: float, duration: float,
                yaw0: float = 0.0, yaw1: float | None = None) -> PiecewisePolynomial:
    """Rest-to-rest move from p0 to p1 [m, ENU] over [t0, t0 + duration] [s], degree 7 with
    zero velocity, acceleration and jerk at both ends; yaw goes from yaw0 to yaw1 [rad] the
    same way (default: stays at yaw0).  Peak speed is 35/16 |p1 - p0| / duration."""
    if not duration > 0:
        raise ValueError("duration must be positive")
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    yaw1 = yaw0 if yaw1 is None else yaw1
    scale = duration ** -np.arange(7, -1, -1.0)                   # u^k = tau^k / T^k
    s = _REST7 * scale
    c = np.zeros((1, 8, 4))
    c[0, :, :3] = s[:, None] * (p1 - p0)
    c[0, :, 3] = s * (yaw1 - yaw0)
    c[0, -1, :3] += p0
    c[0, -1, 3] += yaw0
    return PiecewisePolynomial([t0, t0 + duration], c[..., :3], c[..., 3])


def _move_time(distance: float, max_speed: float, min_duration: float) -> float:
    return max(min_duration, PEAK_SPEED_FACTOR * distance / max_speed)


def take_off(p_floor: Sequence[float], height: float, t0: float, yaw: float = 0.0,
             max_speed: float = 0.5, duration: float | None = None) -> PiecewisePolynomial:
    """From the floor position p_floor [m] straight up to z = height [m]; the duration [s]
    defaults to the one that peaks at max_speed [m/s] (at least 1 s)."""
    p0 = np.asarray(p_floor, float)
    p1 = np.array([p0[0], p0[1], height])
    T = duration or _move_time(abs(height - p0[2]), max_speed, 1.0)
    return smooth_move(p0, p1, t0, T, yaw)


def step(p0: Sequence[float], p1: Sequence[float], t_step: float, yaw: float = 0.0) -> PiecewisePolynomial:
    """A position step (paper Fig. 6b): p0 before t_step [s], p1 from t_step on, derivatives
    zero.  Two zero-length segments at t_step."""
    c = np.concatenate([constant_coeffs(np.asarray(p0, float), yaw), constant_coeffs(np.asarray(p1, float), yaw)])
    return PiecewisePolynomial([t_step] * 3, c[..., :3], c[..., 3])


def land(p_hover: Sequence[float], t0: float, floor_z: float = 0.0, below: float = 0.05,
         yaw: float = 0.0, max_speed: float = 0.3, duration: float | None = None) -> PiecewisePolynomial:
    """Straight down from p_hover to `below` [m] under the floor height floor_z [m]: the
    target under the floor keeps the vehicle pressed onto it (the controller asks for less
    than its weight) so that it settles rather than hovers at the floor.  Duration [s] from
    max_speed [m/s] unless given (at least 1.5 s)."""
    p0 = np.asarray(p_hover, float)
    p1 = np.array([p0[0], p0[1], floor_z - below])
    T = duration or _move_time(abs(p0[2] - p1[2]), max_speed, 1.5)
    return smooth_move(p0, p1, t0, T, yaw)


class ReferenceBatch:
    """The trajectories of n vehicles, sampled together at one flight time.

    Vehicle i follows ``trajs[i]`` (any :class:`Trajectory`).  PiecewisePolynomials are
    stacked into one zero-padded table (n, S_max, N_DERIV, D_max+1, 4) and evaluated in one
    numpy pass; other Trajectory objects are sampled one by one.  ``set(i, traj)`` swaps a
    vehicle's trajectory; the table is re-stacked once, at the next ``sample`` (a command
    for a whole swarm changes hundreds of trajectories in one tick: one re-stack, not one each).
    ``compiled``: the table sampled in one C call (``bridge/control/compiled/reference.h``; raises
    ControlNotBuilt if the library is missing), else in numpy (its reference).
    """

    def __init__(self, trajs: Sequence[Trajectory], compiled: bool = True):
        self._trajs = list(trajs)
        self._compiled = compiled
        self._kernel = None
        self._stack()
        self._dirty = False
        self._kept = None                # sample_kept's two (table, FlatState) and the one used last
        self._flip = 0

    @property
    def n(self) -> int:
        return len(self._trajs)

    def __getitem__(self, i: int) -> Trajectory:
        return self._trajs[i]

    def set(self, i: int, traj: Trajectory) -> None:
        self._trajs[i] = traj
        self._dirty = True

    def _stack(self) -> None:
        polys = [i for i, tr in enumerate(self._trajs) if isinstance(tr, PiecewisePolynomial)]
        self._kernel = None
        self._poly = np.array(polys, dtype=int)
        self._other = [i for i, tr in enumerate(self._trajs) if not isinstance(tr, PiecewisePolynomial)]
        if not polys:
            return
        trs = [self._trajs[i] for i in polys]
        S = max(len(tr.breaks) - 1 for tr in trs)
        D1 = max(tr.coeffs.shape[1] for tr in trs)
        self._table = np.zeros((len(trs), S, N_DERIV, D1, 4))
        self._breaks = np.empty((len(trs), S + 1))
        self._nseg = np.empty(len(trs), dtype=int)
        for r, tr in enumerate(trs):
            s = len(tr.breaks) - 1
            self._table[r, :s, :, D1 - tr.coeffs.shape[1]:] = tr.table
            self._breaks[r, :s + 1] = tr.breaks
            self._breaks[r, s + 1:] = tr.breaks[-1]     # padded segments never selected
            self._nseg[r] = s
        self._rows = np.arange(len(trs))
        self._end = self._breaks[self._rows, self._nseg]
        if self._compiled and D1 <= ReferenceKernel.MAX_D1:     # (a plan of degree 64 or more: numpy)
            self._kernel = ReferenceKernel(self._table, self._breaks, self._nseg,
                                           None if len(trs) == self.n else self._poly)

    def sample(self, t: float) -> FlatState:
        """Reference of every vehicle at flight time t [s]: arrays (n, 3) and (n,)."""
        out = np.empty((self.n, N_DERIV, 4))
        self._fill(t, out)
        return FlatState._from_table(out)

    def sample_kept(self, t: float) -> FlatState:
        """:meth:`sample` into one of two tables the batch keeps, by turns (no allocation: a group
        node's tick): what it returns holds until the second call after this one."""
        if self._kept is None:
            tables = [np.empty((self.n, N_DERIV, 4)) for _ in range(2)]
            self._kept = [(table, FlatState._from_table(table)) for table in tables]
        self._flip ^= 1
        out, state = self._kept[self._flip]
        self._fill(t, out)
        return state

    def _fill(self, t: float, out: np.ndarray) -> None:
        """Every vehicle's reference at t into ``out`` (n, N_DERIV, 4)."""
        if self._dirty:
            self._stack()
            self._dirty = False
        if self._kernel is not None:
            self._kernel.sample(t, out)
        elif len(self._poly):
            interior = self._breaks[:, 1:-1]
            seg = np.minimum((interior <= t).sum(axis=1), self._nseg - 1)
            start = self._breaks[self._rows, seg]
            tt = np.full(len(self._rows), float(t))
            tau, moving = local_time(tt, start, self._breaks[self._rows, seg + 1], tt > self._end)
            out[self._poly] = evaluate_table(self._table[self._rows, seg], tau, moving)
        for i in self._other:
            s = self._trajs[i].sample(t)
            out[i, :, :3] = np.stack([s.pos, s.vel, s.acc, s.jerk, s.snap])
            out[i, :2, 3] = s.yaw, s.yaw_rate
            out[i, 2:, 3] = 0.0
