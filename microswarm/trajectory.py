"""Trajectories r_T(t), psi_T(t): the type the planner writes and the controller follows (paper 4.1).

World frame ENU, SI units, times on the flight clock [s].  A
:class:`PiecewisePolynomial` is what a plan file holds (DESIGN.md) and what
``bridge/control/reference.py`` builds its simple references from.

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
    # (..., N_DERIV, 4) derivative k of (x, y, z, yaw), the fields' base when they are views of
    # one table (_from_table), else None; compiled code reads it as it is
    table: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)

    @staticmethod
    def _from_table(out: np.ndarray) -> "FlatState":
        # out (..., N_DERIV, 4): derivative k of (x, y, z, yaw)
        return FlatState(out[..., 0, :3], out[..., 1, :3], out[..., 2, :3], out[..., 3, :3],
                         out[..., 4, :3], out[..., 0, 3], out[..., 1, 3], out)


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


def evaluate_table(table: np.ndarray, tau: np.ndarray, moving: np.ndarray) -> np.ndarray:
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

    def moved(self, offset) -> "PiecewisePolynomial":
        """The same trajectory translated by ``offset`` [m] (each piece's constant term)."""
        c = self.coeffs.copy()
        c[:, -1, :3] += np.asarray(offset, dtype=float)
        return PiecewisePolynomial(self.breaks, c[..., :3], c[..., 3])

    def sample(self, t: float | np.ndarray) -> FlatState:
        """State at flight time(s) t [s]: scalar t gives (3,) arrays, t of shape (m,) gives (m, 3)."""
        ts = np.atleast_1d(np.asarray(t, dtype=float))
        S = len(self.breaks) - 1
        seg = np.clip(np.searchsorted(self.breaks, ts, side="right") - 1, 0, S - 1)
        tau, moving = local_time(ts, self.breaks[seg], self.breaks[seg + 1], ts > self.breaks[-1])
        out = evaluate_table(self.table[seg], tau, moving)
        return FlatState._from_table(out[0] if np.ndim(t) == 0 else out)


def local_time(t, seg_start, seg_end, past_end):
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
                coeffs.append(constant_coeffs(end.pos, end.yaw))
        breaks.append(tr.breaks[1:])
        coeffs.append(tr.coeffs)
    d1 = max(c.shape[1] for c in coeffs)
    padded = np.concatenate([np.pad(c, ((0, 0), (d1 - c.shape[1], 0), (0, 0))) for c in coeffs])
    return PiecewisePolynomial(np.concatenate(breaks), padded[..., :3], padded[..., 3])


def constant_coeffs(p, yaw) -> np.ndarray:
    c = np.zeros((1, 1, 4))
    c[0, 0, :3], c[0, 0, 3] = p, yaw
    return c
