"""Minimum-snap (minimum k_r-th derivative) piecewise polynomials through waypoints, eq. 12.

World ENU [m], times [s].  One sparse QP, solved by OSQP at high accuracy.

Formulation (per output dimension d = x, y, z or yaw; they share nothing but the QP):

- S segments between n_w + 1 waypoint times t_0 < ... < t_S, degree D (>= 7, and
  >= 2 k_r - 1), segment s is p(tau) = sum_j a_j u^j, u = tau / T_s (:mod:`.poly`).
- Variable layout: ``x[(d * S + s) * (D + 1) + j] = a_j`` of dimension d, segment s.
- Cost: sum_d sum_s integral (d^k_r p / dtau^k_r)^2 dtau  (eq. 12), P block-diagonal.
- Equalities: every non-NaN entry of ``fixed[k][w, d]`` (derivative k at waypoint w,
  k = 0 for positions); continuity of orders 0..``continuity`` at interior waypoints
  (default k_r, the paper's "first k_r derivatives": for D >= 2 k_r - 1 the optimum is
  then C^(2 k_r - 2) by itself, the natural boundary conditions of eq. 12, which the
  tests check on sampled derivatives); with ``periodic`` the end state equals the start
  state up to the same order.
- Boundaries: ``start``/``end`` = "rest" fixes derivatives 1..``boundary_order`` to zero
  (default min(k_r, (D+1)//2 - 1): 3 for D = 7, since position plus four fixed
  derivatives at both ends of one degree-7 segment would over-determine it), "free" leaves
  them to the optimiser.  Entries of ``fixed`` override this.
- Optional corridor: boxes (lo, hi) per segment on the position at ``n_k`` evenly spaced
  interior sample times of the segment (the only inequalities).

Solvers.  Without a corridor the problem has only equalities, and its optimum is the
solution of the KKT system [2P A^T; A 0] [x; nu] = [0; b], which is banded once the
unknowns are ordered along the path: knot w's constraint rows, then segment w's
coefficients, and so on (with ``periodic``, the segments are folded 0, S-1, 1, S-2, ...
so that the row tying the end to the start is inside the band too).  That system is
solved directly (:func:`_solve_kkt`): built vectorised, scaled symmetrically (Ruiz
equilibration, so that long and short segments mix), one banded LU with partial pivoting
(LAPACK gbtrf) for all the dimensions that share a fixed pattern (x, y, z, yaw usually
do), one step of iterative refinement.  A KKT matrix that is singular or too badly
conditioned for that (redundant constraints, a free polynomial the cost does not see)
falls back to OSQP, as does any problem with a corridor.  Both paths solve the same
problem from the same fixed pattern (:func:`_pattern`).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.linalg import lapack

from .errors import PlanInfeasible
from .poly import cost_hessian, deriv_row, falling, to_tau_highest_first

OSQP_SETTINGS = dict(eps_abs=1e-9, eps_rel=1e-9, polishing=True, max_iter=200_000,
                     verbose=False, polish_refine_iter=10)


@dataclasses.dataclass
class Spline:
    """A piecewise polynomial in normalised segment time (see :mod:`.poly`).

    breaks (S+1,) [s]; a (S, D+1, n) lowest power first in u = tau / T_s; cost: the value
    of eq. 12 for it [unit^2 / s^(2 k_r - 1)].
    """

    breaks: np.ndarray
    a: np.ndarray
    cost: float = float("nan")

    @property
    def degree(self) -> int:
        return self.a.shape[1] - 1

    def eval(self, t, k: int = 0) -> np.ndarray:
        """Derivative k at times t (m,) [s], clamped to the span: (m, n)."""
        t = np.atleast_1d(np.asarray(t, float))
        S = len(self.breaks) - 1
        s = np.clip(np.searchsorted(self.breaks, t, side="right") - 1, 0, S - 1)
        T = np.diff(self.breaks)[s]
        u = np.clip((t - self.breaks[s]) / T, 0.0, 1.0)
        rows = np.stack([deriv_row(self.degree, k, ui, Ti) for ui, Ti in zip(u, T)])
        return np.einsum("mj,mjn->mn", rows, self.a[s])

    def tau_coeffs(self) -> np.ndarray:
        """(S, D+1, n) coefficients in powers of tau = t - breaks[s], highest first."""
        return np.stack([to_tau_highest_first(a, T) for a, T in zip(self.a, np.diff(self.breaks))])


def _pattern(times, fixed, derivative, degree, continuity, start, end, boundary_order, periodic):
    """Checked inputs and the fixed values after the boundary rules of the module docstring:
    (times (S+1,), S, D, n, cont, F) with F (D+1, S+1, n) [unit / s^k], NaN = free.  The
    one source of the problem for both solvers."""
    times = np.asarray(times, float)
    if not 1 <= derivative <= 4:
        raise ValueError("derivative k_r must be 1..4")
    if degree < max(7, 2 * derivative - 1):
        raise ValueError("degree must be >= 7 and >= 2 k_r - 1")
    if np.any(np.diff(times) <= 0):
        raise ValueError("waypoint times must increase")
    S, D = len(times) - 1, degree
    pos = np.atleast_2d(np.asarray(fixed[0], float))
    n = pos.shape[1]
    cont = derivative if continuity is None else continuity
    bo = min(derivative, (D + 1) // 2 - 1) if boundary_order is None else boundary_order
    F = np.full((D + 1, S + 1, n), np.nan)
    for k, v in fixed.items():
        if not 0 <= k <= D:
            raise ValueError(f"fixed derivative order {k} is outside 0..degree")
        F[k] = np.asarray(v, float).reshape(S + 1, n)
    if not periodic:
        for w, mode in ((0, start), (S, end)):
            if mode == "rest":
                blk = F[1:bo + 1, w]
                blk[np.isnan(blk)] = 0.0
    return times, S, D, n, cont, F


def assemble(times, fixed: dict[int, np.ndarray], *, derivative: int = 4, degree: int = 7,
             continuity: int | None = None, start: str = "rest", end: str = "rest",
             boundary_order: int | None = None, periodic: bool = False,
             corridor=None, n_k: int = 5) -> dict:
    """The matrices of eq. 12 in the layout of the module docstring: a dict with P (nv, nv)
    (cost x^T P x), A, l, u (equalities first, ``n_eq`` of them, then the corridor rows),
    ``fixed_rows`` {(k, w, d): row} and the sizes S, D, n, nv.  Arguments: MinSnapQP."""
    times, S, D, n, cont, F = _pattern(times, fixed, derivative, degree, continuity, start, end,
                                       boundary_order, periodic)
    fx = {k: F[k] for k in range(D + 1)}
    T = np.diff(times)
    nv = n * S * (D + 1)
    idx = lambda d, s: (d * S + s) * (D + 1) + np.arange(D + 1)  # noqa: E731

    rows, lo, hi = [], [], []
    fixed_rows = {}

    def add(entries, l, u):
        rows.append(entries)
        lo.append(l)
        hi.append(u)

    for d in range(n):
        for k, val in fx.items():
            for w in range(S + 1):
                if not np.isnan(val[w, d]):
                    s, u = (w, 0.0) if w < S else (S - 1, 1.0)
                    fixed_rows[(k, w, d)] = len(rows)
                    add([(idx(d, s), deriv_row(D, k, u, T[s]))], val[w, d], val[w, d])
        for w in range(1, S):
            for k in range(cont + 1):
                add([(idx(d, w - 1), deriv_row(D, k, 1.0, T[w - 1])),
                     (idx(d, w), -deriv_row(D, k, 0.0, T[w]))], 0.0, 0.0)
        if periodic:
            for k in range(cont + 1):
                if np.isnan(fx[k][0, d]) or np.isnan(fx[k][S, d]):
                    add([(idx(d, S - 1), deriv_row(D, k, 1.0, T[S - 1])),
                         (idx(d, 0), -deriv_row(D, k, 0.0, T[0]))], 0.0, 0.0)
    n_eq = len(rows)
    if corridor is not None:
        for s, (blo, bhi) in enumerate(corridor):
            for i in range(n_k):
                r = deriv_row(D, 0, (i + 1) / (n_k + 1), T[s])
                for d in range(n):
                    add([(idx(d, s), r)], blo[d], bhi[d])
    data, ri, ci = [], [], []
    for r, entries in enumerate(rows):
        for cols, vals in entries:
            nz = vals != 0
            data.append(vals[nz]), ci.append(cols[nz]), ri.append(np.full(nz.sum(), r))
    A = sp.csc_matrix((np.concatenate(data), (np.concatenate(ri), np.concatenate(ci))), shape=(len(rows), nv))
    l, u = np.array(lo), np.array(hi)
    blocks = [cost_hessian(D, derivative, T[s]) for d in range(n) for s in range(S)]
    P = sp.block_diag(blocks, format="csc")
    return dict(times=times, S=S, D=D, n=n, k_r=derivative, nv=nv, n_eq=n_eq, A=A, l=l, u=u, P=P,
                fixed_rows=fixed_rows)


# A pivot of the banded LU below this fraction of the (equilibrated) KKT matrix's 1-norm
# means the matrix is singular to working precision (redundant constraints, a polynomial
# the cost does not see): OSQP solves instead.  Well-posed problems stay far above it
# (their smallest pivots are about 1e-4 of the norm, tests/test_planner_minsnap.py).
_PIVOT_MIN = 1e-14
# After the one refinement step the correction must be this small relative to the
# solution, or the direct solve is not trusted either.
_REFINE_MAX = 1e-6
_RUIZ_ITERATIONS = 4


@functools.lru_cache(maxsize=32)
def _tables(D: int, k_r: int):
    """Rows of d^k/du^k at u = 1 and u = 0 (k, j), the cost block's nonzeros (rows, columns,
    2 H) and H itself, at T = 1 (scale by T^-k and T^(1-2 k_r))."""
    j = np.arange(D + 1)
    at1 = np.array([falling(j, k) for k in range(D + 1)])
    at0 = np.diag([float(math.factorial(k)) for k in range(D + 1)])
    H = cost_hessian(D, k_r, 1.0)
    hi, hj = np.nonzero(H)
    return at1, at0, hi, hj, 2.0 * H[hi, hj], H


class _Singular(Exception):
    """The KKT matrix is singular or too badly conditioned for the direct solve."""


class _Structure:
    """What the banded KKT matrix [2P A^T; A 0] of one dimension's equality-constrained QP
    is made of, without its values: the sparsity, the order of the unknowns along the path
    and the index arrays that the numeric factorisation (:class:`_BandedKKT`) fills.  It
    depends on the sizes and on the fixed pattern M (D+1, S+1) alone, not on the segment
    times or the values, so it is cached (:func:`_structure`): repeated solves of one shape
    (``refine_times``, a team's vehicles) build it once.

    Unknowns: nv = S (D+1) coefficients in the layout of the module docstring (one
    dimension), then the m constraint rows (multipliers): the fixed values (k, w) of M,
    continuity of orders 0..cont at each interior knot, and with ``periodic`` end = start
    for the orders not fixed at both ends (the rows of :func:`assemble`, in another order).
    Ordered along the path: segment s at slot fold[s] (0, 1, 2, ... or, periodic, folded
    0, S-1, 1, S-2, ...), each row just before the later of the segments it touches, so
    every nonzero lies within ``bw`` of the diagonal.
    """

    def __init__(self, S: int, D: int, k_r: int, cont: int, periodic: bool, M):
        if cont > D:
            raise _Singular("continuity above the degree: rows of zeros")
        nc = D + 1
        nv = S * nc
        j = np.arange(nc)
        # Constraint rows as entries (row, segment, at the end u = 1?, order, sign).
        kf, wf = np.nonzero(M)
        nf = len(kf)
        wc = np.repeat(np.arange(1, S), cont + 1)
        kc = np.tile(np.arange(cont + 1), S - 1)
        kp = np.array([k for k in range(cont + 1) if not (M[k, 0] and M[k, S])] if periodic else [], int)
        nc_, np_ = len(wc), len(kp)
        r_c = nf + np.arange(nc_)
        r_p = nf + nc_ + np.arange(np_)
        m = nf + nc_ + np_
        e_row = np.concatenate([np.arange(nf), r_c, r_c, r_p, r_p])
        e_seg = np.concatenate([np.minimum(wf, S - 1), wc - 1, wc, np.full(np_, S - 1), np.zeros(np_, int)])
        e_end = np.concatenate([wf == S, np.ones(nc_, bool), np.zeros(nc_, bool), np.ones(np_, bool),
                                np.zeros(np_, bool)])
        e_k = np.concatenate([kf, kc, kc, kp, kp])
        e_sign = np.concatenate([np.ones(nf + nc_), -np.ones(nc_), np.ones(np_), -np.ones(np_)])
        # deriv_row(D, k, u, T) for u in {0, 1} is (table row k) T^-k; its nonzeros are
        # j >= k at the end, j == k at the start.
        at1, at0, hi, hj, hv, _ = _tables(D, k_r)
        keep = np.where(e_end[:, None], j >= e_k[:, None], j == e_k[:, None])
        a_base = (np.where(e_end[:, None], at1[e_k], at0[e_k]) * e_sign[:, None])[keep]
        a_row = np.broadcast_to(nv + e_row[:, None], keep.shape)[keep]
        a_col = (e_seg[:, None] * nc + j)[keep]
        a_seg = np.broadcast_to(e_seg[:, None], keep.shape)[keep]
        a_pw = np.broadcast_to(e_k[:, None], keep.shape)[keep]          # power index k: T^-k
        # Cost blocks 2 T^(1-2 k_r) H(1), segment by segment (power index nc: T^(1-2 k_r)).
        seg = np.repeat(np.arange(S), len(hi))
        p_row, p_col = seg * nc + np.tile(hi, S), seg * nc + np.tile(hj, S)
        I = np.concatenate([p_row, a_row, a_col])
        J = np.concatenate([p_col, a_col, a_row])
        base = np.concatenate([np.tile(hv, S), a_base, a_base])
        vseg = np.concatenate([seg, a_seg, a_seg])
        vpw = np.concatenate([np.full(len(seg), nc), a_pw, a_pw])
        fold = np.arange(S)
        if periodic:
            fold = np.where(fold < (S + 1) // 2, 2 * fold, 2 * (S - 1 - fold) + 1)
        row_key = np.zeros(m, int)
        np.maximum.at(row_key, e_row, 2 * fold[e_seg])
        key = np.concatenate([np.repeat(2 * fold + 1, nc), row_key])
        N = nv + m
        pos = np.empty(N, int)
        pos[np.argsort(key, kind="stable")] = np.arange(N)
        pi, pj = pos[I], pos[J]
        by_col = np.argsort(pj, kind="stable")            # for the column maxima (reduceat)
        self.pi, self.pj = pi[by_col], pj[by_col]
        self.base, self.vseg, self.vpw = base[by_col], vseg[by_col], vpw[by_col]
        self.starts = np.flatnonzero(np.r_[True, self.pj[1:] != self.pj[:-1]])
        if len(self.starts) != N:
            raise _Singular("an unknown appears in no equation")
        bw = int(np.abs(pi - pj).max())
        # LAPACK band storage (kl = ku = bw, 3 bw + 1 rows, Fortran order):
        # ab[2 bw + i - j, j] = K[i, j], built as its C-order transpose.
        self.band_index = self.pj * (3 * bw + 1) + (2 * bw + self.pi - self.pj)
        self.powers = np.r_[-np.arange(nc, dtype=float), 1.0 - 2 * k_r]
        self.S, self.nc, self.nv, self.N, self.bw = S, nc, nv, N, bw
        self.kf, self.wf = kf, wf
        self.fixed_pos = pos[nv + np.arange(nf)]
        self.var_pos = pos[:nv]


@functools.lru_cache(maxsize=16)
def _structure(S: int, D: int, k_r: int, cont: int, periodic: bool, mask: bytes) -> _Structure:
    return _Structure(S, D, k_r, cont, periodic, np.frombuffer(mask, bool).reshape(D + 1, S + 1))


class _BandedKKT:
    """The KKT matrix of a :class:`_Structure` for segment times T (S,) [s]: values,
    symmetric Ruiz equilibration (every row's and column's largest entry about 1, so that
    long and short segments mix), one banded LU with partial pivoting (LAPACK gbtrf);
    :meth:`solve` takes the fixed values of several dimensions at once."""

    def __init__(self, T, st: _Structure):
        Tp = T[:, None] ** st.powers[None, :]
        V = st.base * Tp[st.vseg, st.vpw]
        d = np.ones(st.N)
        for _ in range(_RUIZ_ITERATIONS):
            s = 1.0 / np.sqrt(np.maximum.reduceat(np.abs(V), st.starts))
            V *= s[st.pi] * s[st.pj]
            d *= s
        L = 3 * st.bw + 1
        ab = np.bincount(st.band_index, V, minlength=st.N * L).reshape(st.N, L).T
        anorm = float(np.abs(ab).sum(axis=0).max())
        lu, piv, info = lapack.dgbtrf(ab, st.bw, st.bw, overwrite_ab=1)
        if info != 0:
            raise _Singular(f"zero pivot at {info}")
        u_diag = np.abs(lu[2 * st.bw])
        if not u_diag.min() >= _PIVOT_MIN * anorm:
            raise _Singular(f"pivot {u_diag.min():.1e} against |K| {anorm:.1e}")
        self.pivot_ratio = float(u_diag.min() / anorm)
        self.st, self.lu, self.piv, self.V, self.d = st, lu, piv, V, d

    def _lu_solve(self, rhs):
        y, info = lapack.dgbtrs(self.lu, self.st.bw, self.st.bw, rhs, self.piv)
        if info != 0:
            raise _Singular(f"gbtrs info {info}")
        return y

    def solve(self, F) -> np.ndarray:
        """Coefficients (S, D+1, m) for the fixed values F (D+1, S+1, m) of m dimensions
        with this pattern; one step of iterative refinement on the equilibrated system."""
        st, d = self.st, self.d
        m = F.shape[2]
        rhs = np.zeros((st.N, m))
        rhs[st.fixed_pos] = F[st.kf, st.wf] * d[st.fixed_pos, None]
        y = self._lu_solve(rhs)
        Ky = np.bincount((st.pi[:, None] * m + np.arange(m)).ravel(), (self.V[:, None] * y[st.pj]).ravel(),
                         minlength=st.N * m).reshape(st.N, m)
        dy = self._lu_solve(rhs - Ky)
        y += dy
        size = np.abs(y).max()
        if not np.abs(dy).max() <= _REFINE_MAX * size:      # also catches NaN and inf
            raise _Singular(f"refinement changed the solution by {np.abs(dy).max() / size:.1e}")
        x = y[st.var_pos] * d[st.var_pos, None]
        return x.reshape(st.S, st.nc, m)


def _solve_kkt(times, D: int, k_r: int, cont: int, F, periodic: bool) -> tuple[np.ndarray, float]:
    """The equality-constrained QP of eq. 12 by banded direct solves of its KKT system, one
    factorisation per distinct fixed pattern among the n dimensions (usually one for all):
    (a (S, D+1, n), cost).  Raises _Singular where that is not reliable."""
    T = np.diff(times)
    S, n = len(T), F.shape[2]
    known = ~np.isnan(F)
    groups: list[list[int]] = []
    for dim in range(n):
        for g in groups:
            if np.array_equal(known[:, :, g[0]], known[:, :, dim]):
                g.append(dim)
                break
        else:
            groups.append([dim])
    a = np.empty((S, D + 1, n))
    for g in groups:
        st = _structure(S, D, k_r, cont, bool(periodic), np.ascontiguousarray(known[:, :, g[0]]).tobytes())
        a[:, :, g] = _BandedKKT(T, st).solve(F[:, :, g])
    H = _tables(D, k_r)[5]
    cost = float(np.sum(np.einsum("sjd,jk->skd", a, H) * a * (T ** (1.0 - 2 * k_r))[:, None, None]))
    return a, cost


_QP_KEYS = ("nv", "n_eq", "A", "l", "u", "P", "fixed_rows")


class MinSnapQP:
    """Builds the QP of eq. 12 once (see the module docstring for the layout); ``solve()``.

    times (S+1,) waypoint times [s]; fixed {k: (S+1, n) array, NaN = free} with k = 0 the
    waypoint positions [m] (or [rad] for yaw); corridor: None or a list of S (lo, hi) boxes
    (n,) each, for the positions at n_k interior samples per segment.

    solver: "auto" (the default) solves a problem without a corridor directly (the banded
    KKT system of the module docstring, falling back to OSQP if that matrix is singular)
    and one with a corridor by OSQP; "osqp" always uses OSQP; "kkt" insists on the direct
    solve (ValueError with a corridor, PlanInfeasible if the KKT matrix is singular).
    After ``solve()``, ``method`` says which ran ("kkt" or "osqp").  The matrices of
    :func:`assemble` (``A``, ``l``, ``u``, ``P``, ``nv``, ``n_eq``, ``fixed_rows``) are
    attributes, built on first use.
    """

    def __init__(self, times, fixed: dict[int, np.ndarray], *, derivative: int = 4, degree: int = 7,
                 continuity: int | None = None, start: str = "rest", end: str = "rest",
                 boundary_order: int | None = None, periodic: bool = False,
                 corridor=None, n_k: int = 5, solver: str = "auto"):
        if solver not in ("auto", "osqp", "kkt"):
            raise ValueError('solver must be "auto", "osqp" or "kkt"')
        if solver == "kkt" and corridor is not None:
            raise ValueError("a corridor has inequalities: the direct KKT solve cannot take it")
        self._options = dict(derivative=derivative, degree=degree, continuity=continuity, start=start,
                             end=end, boundary_order=boundary_order, periodic=periodic,
                             corridor=corridor, n_k=n_k)
        self.times, self.S, self.D, self.n, self._cont, self._F = _pattern(
            times, fixed, derivative, degree, continuity, start, end, boundary_order, periodic)
        self.k_r = derivative
        self._fixed = fixed
        self.solver = "osqp" if corridor is not None else solver
        self.method: str | None = None
        self._solver = None
        if self.solver == "osqp":
            self._setup_osqp()

    def __getattr__(self, name):
        if name in _QP_KEYS and "_options" in self.__dict__:
            qp = assemble(self.times, self._fixed, **self._options)
            for key in _QP_KEYS:
                self.__dict__[key] = qp[key]
            return qp[name]
        raise AttributeError(f"{type(self).__name__!s} has no attribute {name!r}")

    def _setup_osqp(self):
        self._solver = osqp.OSQP()
        self._solver.setup(sp.triu(2 * self.P, format="csc"), np.zeros(self.nv), self.A, self.l, self.u,
                           **OSQP_SETTINGS)

    def solve(self) -> Spline:
        """Solve (blocks: well under a millisecond for 20 waypoints directly, milliseconds
        with OSQP); raises PlanInfeasible with the solver's status."""
        if self.solver != "osqp":
            try:
                a, cost = _solve_kkt(self.times, self.D, self.k_r, self._cont, self._F,
                                     self._options["periodic"])
                self.method = "kkt"
                return Spline(self.times.copy(), a, cost)
            except _Singular as e:
                if self.solver == "kkt":
                    raise PlanInfeasible("minimum-snap KKT system singular", f"kkt: {e}") from None
            if self._solver is None:
                self._setup_osqp()
        res = self._solver.solve(raise_error=False)
        self.method = "osqp"
        if res.info.status not in ("solved",):
            raise PlanInfeasible("minimum-snap QP not solved", res.info.status)
        x = res.x
        a = x.reshape(self.n, self.S, self.D + 1).transpose(1, 2, 0)
        return Spline(self.times.copy(), a, float(x @ self.P @ x))


def min_snap(times, waypoints, **options) -> Spline:
    """Minimum-snap spline through waypoints (S+1, n) [m or rad] at times (S+1,) [s].

    NaN entries of ``waypoints`` are free; ``fixed={k: (S+1, n)}`` adds derivative
    constraints (e.g. a velocity at a crossing).  Other options: see :class:`MinSnapQP`.
    Blocks while OSQP solves; raises :class:`PlanInfeasible` if it fails.
    """
    fixed = dict(options.pop("fixed", {}))
    fixed[0] = np.asarray(waypoints, float)
    return MinSnapQP(times, fixed, **options).solve()


# Rest-to-rest degree-7 motion over distance L in time T peaks at 35/16 L/T in speed and
# at 84 / (5 sqrt 5) L/T^2 ~ 7.51 L/T^2 in acceleration (bridge.reference.smooth_move).
_PEAK_V, _PEAK_A = 35.0 / 16.0, 84.0 / (5.0 * np.sqrt(5.0))


def allocate_times(waypoints, v_max: float, a_max: float, t0: float = 0.0,
                   min_segment: float = 0.2) -> np.ndarray:
    """Waypoint times [s] from segment lengths [m] and limits v_max [m/s], a_max [m/s^2]:
    each segment gets the time a rest-to-rest move needs to stay within both, a
    conservative choice for a path through several waypoints."""
    p = np.asarray(waypoints, float)
    L = np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1)
    T = np.maximum.reduce([_PEAK_V * L / v_max, np.sqrt(_PEAK_A * L / a_max),
                           np.full_like(L, min_segment)])
    return t0 + np.concatenate([[0.0], np.cumsum(T)])


def refine_times(times, waypoints, time_weight: float, **options) -> tuple[np.ndarray, Spline]:
    """Segment times minimising cost(T) + time_weight * sum T (eq. 12 plus a time penalty
    [cost unit / s]) from the given times, by bounded quasi-Newton on log T with
    finite-difference gradients (each evaluation one QP).  Returns (times, spline)."""
    from scipy.optimize import minimize

    t = np.asarray(times, float)
    T0 = np.diff(t)

    def f(logT):
        T = np.exp(logT)
        return min_snap(t[0] + np.concatenate([[0], np.cumsum(T)]), waypoints, **options).cost \
            + time_weight * T.sum()

    r = minimize(f, np.log(T0), method="L-BFGS-B", bounds=[(np.log(0.2 * x), np.log(5 * x)) for x in T0],
                 options=dict(maxiter=50))
    tt = t[0] + np.concatenate([[0], np.cumsum(np.exp(r.x))])
    return tt, min_snap(tt, waypoints, **options)
