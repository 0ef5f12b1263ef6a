"""Crazyswarm's polynomial trajectory CSV (uav_trajectories, Crazyswarm, cflib's Poly4D).

One file per vehicle; a header line, then one row per piece::

    Duration,x^0,x^1,...,x^7,y^0,...,y^7,z^0,...,z^7,yaw^0,...,yaw^7

each polynomial in powers of the time since the piece began, lowest power first (our
PiecewisePolynomial stores highest first), positions [m], yaw [rad], duration [s]. Such a
trajectory starts wherever its pieces put it (uav_trajectories' figure eight starts at the
origin) and Crazyswarm flies it relative to where the vehicle is; ``fly --plan`` does the
same (README "Planning").
"""
from __future__ import annotations

import dataclasses
import math
import os
import stat

import numpy as np

from microswarm.errors import ConfigError
from microswarm.trajectory import PiecewisePolynomial

DEGREE = 7
HEADER = "Duration," + ",".join(f"{axis}^{k}" for axis in ("x", "y", "z", "yaw") for k in range(DEGREE + 1))
COLUMNS = 1 + 4 * (DEGREE + 1)
MAX_BYTES = 4 << 20        # [bytes] the largest CSV read (thousands of pieces)


def read_csv(path) -> PiecewisePolynomial:
    """The trajectory of one Crazyswarm CSV, starting at time 0. ConfigError naming the file
    and the row for anything malformed (a row's column count, a non-finite number, a
    duration that is not positive)."""
    path = str(path)
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_BYTES:
            raise ConfigError(path, None, "not a regular file" if not stat.S_ISREG(st.st_mode)
                              else f"{st.st_size} bytes, more than {MAX_BYTES >> 20} MiB")
        with open(path, encoding="utf-8") as f:
            lines = f.read(MAX_BYTES + 1).splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(path, None, f"cannot read the trajectory: {exc}") from None
    rows = []
    for k, line in enumerate(lines, start=1):
        text = line.strip().rstrip(",")
        if not text or text.startswith("#") or text.lower().startswith("duration"):
            continue
        try:
            values = [float(x) for x in text.split(",")]
        except ValueError:
            raise ConfigError(path, f"row {k}", "expected numbers separated by commas") from None
        if len(values) != COLUMNS:
            raise ConfigError(path, f"row {k}", f"{len(values)} columns; a piece has {COLUMNS} "
                              f"({HEADER.split(',')[0]}, then 8 coefficients each of x, y, z, yaw)")
        if not all(math.isfinite(v) for v in values):
            raise ConfigError(path, f"row {k}", "a value is not finite")
        if not 0 < values[0] <= 1e4:
            raise ConfigError(path, f"row {k}", f"duration {values[0]:g} s: must be in (0, 10000]")
        rows.append(values)
    if not rows:
        raise ConfigError(path, None, "no pieces (a header and one row per piece, lowest power first)")
    data = np.asarray(rows)
    n = DEGREE + 1
    breaks = np.concatenate([[0.0], np.cumsum(data[:, 0])])
    by_axis = [data[:, 1 + a * n:1 + (a + 1) * n][:, ::-1] for a in range(4)]   # highest power first
    return PiecewisePolynomial(breaks, np.stack(by_axis[:3], axis=-1), by_axis[3])


@dataclasses.dataclass(frozen=True)
class Degree7:
    """How a trajectory was put in Crazyswarm's degree 7: ``fitted`` (False: its pieces were of
    degree 7 or less and are written exactly), pieces in and out, and the largest errors of
    the written polynomials against the trajectory, sampled [m], [rad]."""

    fitted: bool
    pieces_in: int
    pieces_out: int
    max_position_error_m: float
    max_yaw_error_rad: float


FIT_TOLERANCE = 5e-4     # [m] largest position error of a fitted piece (half the 1 mm a round trip flies within)
YAW_TOLERANCE = 1e-3     # [rad] the same for yaw
MAX_SPLITS = 8           # a piece is halved at most this many times (256 pieces) to meet the tolerance
_SAMPLES = 64            # per fitted piece, for the least squares and for its error
CRAZYFLIE_PIECES = 31    # pieces a Crazyflie's 4 KiB trajectory memory holds (132 bytes each, uncompressed)


def _constraint_rows(T: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows of d^j/ds^j (sum_k c_k s^k) at s = 0 and s = 1 for j = 0, 1, 2 (position,
    velocity, acceleration), and the factors T^j that turn d/dtau into d/ds."""
    k = np.arange(DEGREE + 1)
    rows, scale = [], []
    for j in range(3):
        falling = np.array([math.perm(int(i), j) for i in k], float)    # k (k-1) .. (k-j+1)
        rows.append(np.where(k == j, falling, 0.0))                      # s = 0
        rows.append(falling)                                             # s = 1
        scale += [T ** j, T ** j]
    return np.array(rows), np.array(scale)


def _fit(p: np.ndarray, u0: float, u1: float) -> tuple[np.ndarray, float]:
    """Degree-7 coefficients (highest first, in tau' = tau - u0) of the least-squares fit of
    the polynomial ``p`` (highest first, in tau) over [u0, u1], with its value, first and
    second derivatives equal to p's at both ends, so that the pieces meet with continuous
    position, velocity and acceleration (jerk may jump at a break); and the largest error."""
    T = u1 - u0
    s = np.linspace(0.0, 1.0, _SAMPLES)
    V = s[:, None] ** np.arange(DEGREE + 1)
    y = np.polyval(p, u0 + s * T)
    C, scale = _constraint_rows(T)
    d = np.array([np.polyval(np.polyder(p, j) if j else p, u) for j in range(3) for u in (u0, u1)]) * scale
    n, m = V.shape[1], C.shape[0]
    kkt = np.block([[2 * V.T @ V, C.T], [C, np.zeros((m, m))]])
    c = np.linalg.solve(kkt, np.concatenate([2 * V.T @ y, d]))[:n]
    err = float(np.abs(V @ c - y).max())
    return (c / T ** np.arange(n))[::-1], err


def to_degree7(trajectory: PiecewisePolynomial, tolerance: float = FIT_TOLERANCE,
               yaw_tolerance: float = YAW_TOLERANCE) -> tuple[PiecewisePolynomial, Degree7]:
    """The trajectory in polynomials of degree 7 at most, starting at time 0 (a trajectory that
    starts later holds its start until then, as the flight code holds it).  Pieces of degree 7
    or less are copied; higher ones are fitted by :func:`_fit` and halved until every axis is
    within ``tolerance`` [m] (yaw ``yaw_tolerance`` [rad]).  ValueError if a piece still is
    not after MAX_SPLITS halvings."""
    c = trajectory.coeffs                           # (S, D+1, 4), highest power first
    D = c.shape[1] - 1
    breaks = np.asarray(trajectory.breaks, float)
    if D > DEGREE and not np.any(c[:, : D - DEGREE] != 0.0):
        c, D = c[:, D - DEGREE:], DEGREE            # zero leading powers: already degree 7
    pieces, starts = [], []                         # (DEGREE+1, 4) coefficient blocks, their start times
    if breaks[0] > 0:
        hold = np.zeros((DEGREE + 1, 4))
        hold[-1] = c[0, -1]
        pieces.append(hold)
        starts.append(0.0)
    worst = np.zeros(4)
    for k in range(c.shape[0]):
        if not breaks[k + 1] > breaks[k]:
            continue                                # an empty piece: Crazyswarm's durations are positive
        if D <= DEGREE:
            block = np.zeros((DEGREE + 1, 4))
            block[DEGREE - D:] = c[k]
            pieces.append(block)
            starts.append(breaks[k])
            continue
        todo = [(0.0, breaks[k + 1] - breaks[k], 0)]
        while todo:
            u0, u1, depth = todo.pop(0)
            fits = [_fit(c[k, :, a], u0, u1) for a in range(4)]
            errs = np.array([e for _, e in fits])
            if (errs[:3].max() > tolerance or errs[3] > yaw_tolerance) and depth < MAX_SPLITS:
                mid = (u0 + u1) / 2
                todo[:0] = [(u0, mid, depth + 1), (mid, u1, depth + 1)]
                continue
            if errs[:3].max() > tolerance or errs[3] > yaw_tolerance:
                raise ValueError(f"piece {k} cannot be fitted to degree {DEGREE} within {1e3 * tolerance:g} mm")
            worst = np.maximum(worst, errs)
            pieces.append(np.stack([f for f, _ in fits], axis=-1))
            starts.append(breaks[k] + u0)
    out_breaks = np.concatenate([starts, [breaks[-1]]]) - min(breaks[0], 0.0)
    coeffs = np.stack(pieces)
    out = PiecewisePolynomial(out_breaks, coeffs[..., :3], coeffs[..., 3])
    return out, Degree7(D > DEGREE, c.shape[0], len(pieces), float(worst[:3].max()), float(worst[3]))


def write_csv(trajectory: PiecewisePolynomial, path, tolerance: float = FIT_TOLERANCE) -> Degree7:
    """One trajectory as a Crazyswarm CSV (time 0 is the trajectory's time 0); polynomials
    above degree 7 are fitted (:func:`to_degree7`); returns how."""
    tr, how = to_degree7(trajectory, tolerance)
    low_first = tr.coeffs[:, ::-1, :]               # x^0 .. x^7
    rows = np.column_stack([np.diff(tr.breaks)] + [low_first[:, :, a] for a in range(4)])
    np.savetxt(path, rows, delimiter=",", header=HEADER, comments="", fmt="%.10g")
    return how
