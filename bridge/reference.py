"""Reference trajectories r_T(t), psi_T(t) of the position controller (paper 4.1).

World frame ENU, SI units, times on the flight clock [s].  The planner fills a
:class:`PiecewisePolynomial`; the helpers below build the simple ones a flight
needs (hold, rest-to-rest move, take-off, step, land).  :class:`ReferenceBatch`
samples the trajectories of a group of n vehicles at one time in one numpy pass.

Coefficient layout, used everywhere here: ``coeffs`` has shape (S, D+1, 4), S
segments, degree D, columns (x, y, z, yaw), highest power first (numpy.polyval's
order), in the local time ``tau = t - breaks[s]`` of segment s.

Outside [breaks[0], breaks[-1]] a trajectory *holds*: the state at the nearer end
with every derivative zero (a planner's trajectory ends at rest, DESIGN.md).
"""
from __future__ import annotations

import dataclasses
from typing import Protocol, Sequence, runtime_checkable

import numpy as np

N_DERIV = 5  # position .. snap


@dataclasses.dataclass
class FlatState:
    """Flat outputs and derivatives: arrays (..., 3) world ENU, yaw (...) [rad].

    pos [m], vel [m/s], acc [m/s^2], jerk [m/s^3], snap [m/s^4], yaw psi_T [rad]
    (about a3, from a1), yaw_rate [rad/s].
    """

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    jerk: np.ndarray
    snap: np.ndarray
    yaw: np.ndarray
    yaw_rate: np.ndarray

    @staticmethod
    def _from_table(out: np.ndarray) -> "FlatState":
        # out (..., N_DERIV, 4): derivative k of (x, y, z, yaw)
        return FlatState(out[..., 0, :3], out[..., 1, :3], out[..., 2, :3], out[..., 3, :3],
                         out[..., 4, :3], out[..., 0, 3], out[..., 1, 3])


@runtime_checkable
class Trajectory(Protocol):
    """What the controller needs of a reference: its span and samples at flight time t."""

    duration: float

    def sample(self, t: float | np.ndarray) -> FlatState: ...


def _derivative_table(coeffs: np.ndarray) -> np.ndarray:
    """(S, D+1, 4) highest-first coefficients -> (S, N_DERIV, D+1, 4), derivative k in row k,
    each left-padded with zeros so that every row is evaluated with the same powers."""
    S, D1, C = coeffs.shape
    table = np.zeros((S, N_DERIV, D1, C))
    cur = coeffs.copy()
    powers = np.arange(D1 - 1, -1, -1, dtype=float)  # exponent of each column
    for k in range(N_DERIV):
        table[:, k] = cur
        # d/dtau of sum c_j tau^e_j: shift right by one column, scaled by the old exponent
        nxt = np.zeros_like(cur)
        nxt[:, 1:] = cur[:, :-1] * powers[:-1, None]
        cur = nxt
    return table


def _evaluate(table: np.ndarray, tau: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """table (m, N_DERIV, D+1, 4) gathered per query, tau (m,) local time, moving (m,) bool
    (False: hold, derivatives zeroed).  Returns (m, N_DERIV, 4)."""
    D1 = table.shape[-2]
    pw = tau[:, None] ** np.arange(D1 - 1, -1, -1)              # (m, D+1)
    out = np.einsum("mkdc,md->mkc", table, pw)
    out[:, 1:] *= moving[:, None, None]
    return out


class PiecewisePolynomial:
    """A general piecewise-polynomial trajectory (x, y, z, yaw), see the module docstring.

    breaks: (S+1,) increasing flight times [s] (zero-length segments allowed, e.g. a step);
    coeffs: (S, D+1, 3) position polynomials [m] per segment, highest power first;
    yaw_coeffs: (S, D'+1) yaw polynomials [rad], or None for yaw 0.
    """

    def __init__(self, breaks: Sequence[float], coeffs: np.ndarray, yaw_coeffs: np.ndarray | None = None):
        breaks = np.asarray(breaks, dtype=float)
        coeffs = np.asarray(coeffs, dtype=float)
        if coeffs.ndim != 3 or coeffs.shape[2] != 3 or breaks.shape != (coeffs.shape[0] + 1,):
            raise ValueError("need breaks (S+1,) and coeffs (S, D+1, 3)")
        if np.any(np.diff(breaks) < 0) or not np.all(np.isfinite(breaks)):
            raise ValueError("breaks must be finite and non-decreasing")
        yaw = np.zeros((coeffs.shape[0], 1)) if yaw_coeffs is None else np.atleast_2d(np.asarray(yaw_coeffs, float))
        if yaw.shape[0] != coeffs.shape[0]:
            raise ValueError("yaw_coeffs needs one polynomial per segment")
        d1 = max(coeffs.shape[1], yaw.shape[1])
        c = np.zeros((coeffs.shape[0], d1, 4))
        c[:, d1 - coeffs.shape[1]:, :3] = coeffs
        c[:, d1 - yaw.shape[1]:, 3] = yaw
        self.breaks = breaks
        self.coeffs = c                       # (S, D+1, 4), see module docstring
        self.table = _derivative_table(c)     # (S, N_DERIV, D+1, 4)

    @property
    def duration(self) -> float:
        return float(self.breaks[-1] - self.breaks[0])

    @property
    def t_start(self) -> float:
        return float(self.breaks[0])

    @property
    def t_end(self) -> float:
        return float(self.breaks[-1])

    @property
    def degree(self) -> int:
        return self.coeffs.shape[1] - 1

    def shifted(self, dt: float) -> "PiecewisePolynomial":
        """The same trajectory dt [s] later (local-time coefficients do not change)."""
        return PiecewisePolynomial(self.breaks + dt, self.coeffs[..., :3], self.coeffs[..., 3])

    def sample(self, t: float | np.ndarray) -> FlatState:
        """State at flight time(s) t [s]: scalar t gives (3,) arrays, t of shape (m,) gives (m, 3)."""
        ts = np.atleast_1d(np.asarray(t, dtype=float))
        S = len(self.breaks) - 1
        seg = np.clip(np.searchsorted(self.breaks, ts, side="right") - 1, 0, S - 1)
        tau, moving = _local_time(ts, self.breaks[seg], self.breaks[seg + 1], ts > self.breaks[-1])
        out = _evaluate(self.table[seg], tau, moving)
        return FlatState._from_table(out[0] if np.ndim(t) == 0 else out)


def _local_time(t, seg_start, seg_end, past_end):
    """Local time in the segment, clamped to it, and whether the reference is moving."""
    before = t < seg_start
    tau = np.where(past_end, seg_end - seg_start, np.maximum(t - seg_start, 0.0))
    return tau, ~(before | past_end)


def sequence(*trajs: PiecewisePolynomial) -> PiecewisePolynomial:
    """Join trajectories in time order into one; a gap between two is filled with a hold
    of the earlier one's end state (derivatives zero), an overlap is an error."""
    breaks, coeffs = [trajs[0].breaks[:1]], []
    for k, tr in enumerate(trajs):
        if k:
            gap = tr.t_start - breaks[-1][-1]
            if gap < -1e-12:
                raise ValueError("trajectories overlap in time")
            if gap > 0:
                end = trajs[k - 1].sample(trajs[k - 1].t_end)
                breaks.append(np.array([tr.t_start]))
                coeffs.append(_constant(end.pos, end.yaw))
        breaks.append(tr.breaks[1:])
        coeffs.append(tr.coeffs)
    d1 = max(c.shape[1] for c in coeffs)
    padded = np.concatenate([np.pad(c, ((0, 0), (d1 - c.shape[1], 0), (0, 0))) for c in coeffs])
    return PiecewisePolynomial(np.concatenate(breaks), padded[..., :3], padded[..., 3])


def _constant(p, yaw) -> np.ndarray:
    c = np.zeros((1, 1, 4))
    c[0, 0, :3], c[0, 0, 3] = p, yaw
    return c


def hold(p: Sequence[float], yaw: float = 0.0, t0: float = 0.0) -> PiecewisePolynomial:
    """Hover at p [m, ENU] with yaw [rad], from t0 on (and before it)."""
    c = _constant(np.asarray(p, float), yaw)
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
    c = np.concatenate([_constant(np.asarray(p0, float), yaw), _constant(np.asarray(p1, float), yaw)])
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
    """

    def __init__(self, trajs: Sequence[Trajectory]):
        self._trajs = list(trajs)
        self._stack()
        self._dirty = False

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

    def sample(self, t: float) -> FlatState:
        """Reference of every vehicle at flight time t [s]: arrays (n, 3) and (n,)."""
        if self._dirty:
            self._stack()
            self._dirty = False
        out = np.empty((self.n, N_DERIV, 4))
        if len(self._poly):
            interior = self._breaks[:, 1:-1]
            seg = np.minimum((interior <= t).sum(axis=1), self._nseg - 1)
            start = self._breaks[self._rows, seg]
            tt = np.full(len(self._rows), float(t))
            tau, moving = _local_time(tt, start, self._breaks[self._rows, seg + 1], tt > self._end)
            out[self._poly] = _evaluate(self._table[self._rows, seg], tau, moving)
        for i in self._other:
            s = self._trajs[i].sample(t)
            out[i, :, :3] = np.stack([s.pos, s.vel, s.acc, s.jerk, s.snap])
            out[i, :2, 3] = s.yaw, s.yaw_rate
            out[i, 2:, 3] = 0.0
        return FlatState._from_table(out)
