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


def write_csv(trajectory: PiecewisePolynomial, path) -> None:
    """One trajectory as a Crazyswarm CSV; ValueError if its polynomials are above degree 7."""
    c = trajectory.coeffs                      # (S, D+1, 4), highest power first
    if c.shape[1] > DEGREE + 1:
        lead = c[:, : c.shape[1] - (DEGREE + 1)]
        if np.any(lead != 0.0):
            raise ValueError(f"degree {c.shape[1] - 1} polynomials do not fit Crazyswarm's degree {DEGREE}")
        c = c[:, c.shape[1] - (DEGREE + 1):]
    padded = np.zeros((c.shape[0], DEGREE + 1, 4))
    padded[:, DEGREE + 1 - c.shape[1]:] = c
    low_first = padded[:, ::-1, :]             # x^0 .. x^7
    rows = np.column_stack([np.diff(trajectory.breaks)] + [low_first[:, :, a] for a in range(4)])
    np.savetxt(path, rows, delimiter=",", header=HEADER, comments="", fmt="%.10g")
