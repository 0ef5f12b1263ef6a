"""Node QP solvers of the branch and bound (:mod:`.bnb`), behind one protocol.

A node is the MIQP's convex relaxation with some disjunct faces selected and some
assignment entries fixed.  Both solvers use the same variable layout, the one the tree
reads:

    x = [t (n_t), a (n_free * G)]

t the reduced variables of :mod:`.miqp_model` (cost ||t||^2 + const), a the goal
assignment of eq. 16-17, a_qg at column ``aidx[(q, g)]`` = n_t + i G + g for the i-th
free agent q.  Rows: the room at every sample, the single-face (``linear``) rows, one
row per face of every disjunction (eq. 14, 15; inactive until the node selects it), and
eq. 16-17 as the convex combination goal_q = sum_g a_qg goal_g, sum_g a_qg = 1,
sum_q a_qg <= 1, 0 <= a <= 1.

A node is given as its changes from the root, a tuple of ("face", f, None): face f's rows
hold, and ("a", column, 0.0 or 1.0): that assignment entry fixed.  A restriction
(:meth:`NodeSolver.restricted`) fixes further columns for a whole search: the others'
coordinates in prioritised planning, neighbourhood search and the cover bound.

- :class:`DualNodes`: the dense dual active set of :mod:`.qpdual` (a projection: the
  assignment columns scaled so that the cost is ||t||^2 + EPS_A ||a||^2, fixed columns
  substituted into the right-hand sides); stops a node as soon as its rising lower bound
  reaches the cutoff.  The default.
- :class:`OSQPNodes`: OSQP, ``setup`` once with every row of every node (faces inactive;
  the restrictions share a second problem with one identity row per t); a node only
  ``update``s the bounds l, u,
  is warm-started from its parent's primal and dual solution, and every solve's status is
  checked.  Measured better than the dual nodes on goal assignment without obstacles
  (tools/bench/planner_miqp.py, sub-region case: OSQP nodes a first plan in 1.1 s and a
  1 % gap in 19 s; dual nodes a first plan in 10.6 s and 92 % gap at 60 s).
"""
from __future__ import annotations

import dataclasses
import enum
from typing import Protocol

import numpy as np
import osqp
import scipy.sparse as sp

from . import qpdual

EPS_A = 1e-6        # weight of ||a||^2 added to the dual node cost (assignment variables scaled)


class NodeStatus(enum.Enum):
    """How a node solve ended (:class:`NodeResult`)."""

    SOLVED = "solved"           # x optimal, cost its QP optimum
    CUTOFF = "cutoff"           # its lower bound reached the cutoff, or it is infeasible: prune it
    INFEASIBLE = "infeasible"   # proven infeasible: prune it
    FAILED = "failed"           # no answer: the tree drops the node but keeps its parent's bound


@dataclasses.dataclass
class NodeResult:
    """One node solve (status :class:`NodeStatus`).  cost is a lower bound on every plan
    in the node: the QP optimum (SOLVED), the bound reached, at least the cutoff (CUTOFF),
    inf (INFEASIBLE, FAILED); warm: the children's warm start (for the dual nodes: the
    passive rows and their multipliers)."""

    status: NodeStatus
    x: np.ndarray | None
    cost: float
    warm: object = None
    detail: str = ""        # the solver's own status, for FAILED


class NodeSolver(Protocol):
    """Node QPs of one description in the layout of the module docstring."""

    aidx: dict          # (q, g) -> column of a_qg in x
    eager: bool         # children worth solving when created (cheap once past the cutoff)

    def solve(self, changes: tuple, warm=None, cutoff: float = np.inf) -> NodeResult:
        """Solve the node ``changes`` (module docstring), warm-started from its parent's
        ``NodeResult.warm``; a solver may stop early once the node's bound reaches cutoff."""

    def restricted(self, fix_t: dict, fix_a: dict) -> NodeSolver:
        """The same node QPs with t entries {column: value} and assignment entries
        {column: 0/1} fixed (columns of x), sharing this solver's set-up."""


def _assignment_size(desc) -> int:
    return len(desc.free) * (0 if desc.goals is None else len(desc.goals))


class _DualPool:
    """The dual solver's inequality pool M w <= d and equalities E0 w = e0 over
    w = [t, a / sa], sa = 1 / sqrt(EPS_A): the cost ||t||^2 gains EPS_A ||a||^2 <= EPS_A
    n_free, subtracted again from every node bound."""

    def __init__(self, desc):
        nt = self.nt = desc.n_t
        free, G = desc.free, desc.goals
        na = _assignment_size(desc)
        nv = self.nv = nt + na
        sa = self.sa = 1.0 / np.sqrt(EPS_A)            # a = sa * w_a
        Rm, rlo, rhi = desc.room_rows()
        rows, rhs = [Rm, -Rm], [rhi, -rlo]
        for terms, b, _ in desc.linear:
            r, bb = desc.row(terms, b)
            rows.append(r[None]), rhs.append([bb])
        self.faces = desc.faces()
        self.face0 = sum(len(r) for r in rows)
        rows.append(self.faces.F), rhs.append(self.faces.fb)
        M = [np.hstack([np.vstack(rows), np.zeros((self.face0 + len(self.faces.F), na))])]
        d = [np.concatenate([np.ravel(x) for x in rhs])]
        E, e = np.zeros((0, nv)), np.zeros(0)
        self.aidx = {}
        if na:
            self.aidx, E, e, U = desc.assignment_rows(sa)
            I = np.hstack([np.zeros((na, nt)), sa * np.eye(na)])
            M += [U, -I, I]
            d += [np.ones(len(G)), np.zeros(na), np.ones(na)]
        self.M, self.d = np.vstack(M), np.concatenate(d)
        self.E0, self.e0 = E, e
        self.base_rows = np.r_[np.arange(self.face0), np.arange(self.face0 + len(self.faces.F), len(self.d))]
        self.shift = desc.const - EPS_A * len(free)

    def base(self, fix_t=None, fix_a=None):
        """The node problem with columns fixed: substituted into the right-hand sides."""
        fix = {i: v for i, v in (fix_t or {}).items()}
        fix.update({i: v / self.sa for i, v in (fix_a or {}).items()})
        free = np.array([i for i in range(self.nv) if i not in fix], int)
        fixed = np.array(sorted(fix), int)
        wf = np.array([fix[i] for i in fixed])
        M, E = self.M[:, free], self.E0[:, free]
        d = self.d - (self.M[:, fixed] @ wf if len(fixed) else 0.0)
        e = self.e0 - (self.E0[:, fixed] @ wf if len(fixed) else 0.0)
        live = np.abs(M).max(axis=1) > 1e-12 if M.shape[1] else np.zeros(len(d), bool)
        keep = np.abs(E).max(axis=1) > 1e-12 if E.shape[1] else np.zeros(len(e), bool)
        rows_b = self.base_rows[live[self.base_rows]]
        face_rows = _LiveRows(self.face0, self.faces, live)
        return dict(free=free, fixed=fixed, wf=wf, M=M, d=d, E=E[keep], e=e[keep], live=live,
                    always=(rows_b, M[rows_b], d[rows_b]), face_rows=face_rows,
                    col={c: i for i, c in enumerate(free)},
                    shift=self.shift + float(wf[fixed < self.nt] @ wf[fixed < self.nt]) if len(fixed) else self.shift)


class _LiveRows(dict):
    """face -> its rows in the pool that involve a free column (computed when first asked)."""

    def __init__(self, face0, faces, live):
        super().__init__()
        self.face0, self.faces, self.live = face0, faces, live

    def __missing__(self, f):
        rows = [self.face0 + int(r) for r in self.faces.rows(f) if self.live[self.face0 + r]]
        self[f] = rows
        return rows


class DualNodes:
    """Node QPs by the dense dual active set (:mod:`.qpdual`); warm: (passive rows, multipliers)."""

    eager = True

    def __init__(self, desc, fix_t=None, fix_a=None, *, _pool=None):
        self.desc = desc
        self.pool = _DualPool(desc) if _pool is None else _pool
        self.aidx = self.pool.aidx
        self._base = self.pool.base(fix_t, fix_a)

    def restricted(self, fix_t, fix_a) -> DualNodes:
        return DualNodes(self.desc, fix_t, fix_a, _pool=self.pool)

    def solve(self, changes, warm=None, cutoff=np.inf) -> NodeResult:
        pool, base = self.pool, self._base
        E, e, free = base["E"], base["e"], base["free"]
        col, face_rows = base["col"], base["face_rows"]
        faces = [r for kind, f, _ in changes if kind == "face" for r in face_rows[f]]
        fa = [(col[i], v) for kind, i, v in changes if kind == "a" and i in col]
        if fa:
            U = np.zeros((len(fa), len(free)))           # sa w_a = a = v, scaled like eq. 16's rows
            U[np.arange(len(fa)), [i for i, _ in fa]] = pool.sa
            E, e = np.vstack([E, U]), np.concatenate([e, [v for _, v in fa]])
        status, w, cost, state = qpdual.solve(base["M"], base["d"], np.array(faces, int), E, e, warm=warm,
                                              cutoff=cutoff, const=base["shift"], fixed=base["always"])
        if status != "solved":      # the bound it reached, or (infeasible, out of steps) the cutoff
            return NodeResult(NodeStatus.CUTOFF, None, cost if np.isfinite(cost) else cutoff)
        x = np.zeros(pool.nv)
        x[free] = w
        x[base["fixed"]] = base["wf"]
        x[pool.nt:] *= pool.sa
        return NodeResult(NodeStatus.SOLVED, x, cost, state)


_OSQP_SETTINGS = dict(eps_abs=1e-7, eps_rel=1e-7, polishing=False, max_iter=20_000, verbose=False,
                      warm_starting=True)
_OSQP_SOLVED = ("solved", "solved inaccurate")
_OSQP_INFEASIBLE = ("primal infeasible", "primal infeasible inaccurate")


class _OSQPPool:
    """One OSQP problem l <= A x <= u, P = diag(2 (t), 0 (a)), set up once.  Row blocks,
    in order: room, linear, faces (u = +inf until selected), eq. 16 equalities, per goal
    sum_q a_qg <= 1, a identity (0..1), and with ``t_rows`` a t identity (free, or fixed
    by a restriction; left out of the problem that needs none, measured: every row costs
    each ADMM iteration)."""

    def __init__(self, desc, t_rows: bool):
        nt = self.nt = desc.n_t
        G = desc.goals
        na = _assignment_size(desc)
        nv = self.nv = nt + na
        Rm, rlo, rhi = desc.room_rows()
        blocks, lower, upper = [Rm], [rlo], [rhi]
        for terms, rhs, _ in desc.linear:
            r, b = desc.row(terms, rhs)
            blocks.append(r[None]), lower.append([-np.inf]), upper.append([b])
        self.faces = faces = desc.faces()
        self.face0 = sum(len(b) for b in blocks)
        A = [sp.hstack([sp.csr_matrix(np.vstack(blocks)), sp.csr_matrix((self.face0, na))])]
        A.append(sp.hstack([sp.csr_matrix(faces.F), sp.csr_matrix((len(faces.F), na))]))
        lower.append(np.full(len(faces.F), -np.inf)), upper.append(np.full(len(faces.F), np.inf))
        self.aidx, self.a0, self.t0 = {}, None, None
        if na:
            self.aidx, E, e, U = desc.assignment_rows()
            A.append(sp.csr_matrix(E)), lower.append(e), upper.append(e)
            A.append(sp.csr_matrix(U)), lower.append(np.full(len(G), -np.inf)), upper.append(np.ones(len(G)))
            self.a0 = sum(m.shape[0] for m in A)
            A.append(sp.hstack([sp.csr_matrix((na, nt)), sp.identity(na)]))
            lower.append(np.zeros(na)), upper.append(np.ones(na))
        if t_rows:
            self.t0 = sum(m.shape[0] for m in A)
            A.append(sp.hstack([sp.identity(nt), sp.csr_matrix((nt, na))]))
            lower.append(np.full(nt, -np.inf)), upper.append(np.full(nt, np.inf))
        A = sp.vstack(A, format="csc")
        self.l0 = np.concatenate([np.ravel(x) for x in lower])
        self.u0 = np.concatenate([np.ravel(x) for x in upper])
        P = sp.diags(np.r_[np.full(nt, 2.0), np.zeros(na)], format="csc")
        self.solver = osqp.OSQP()
        self.solver.setup(P, np.zeros(nv), A, self.l0, self.u0, **_OSQP_SETTINGS)
        self.const = desc.const

    def fixed_row(self, i: int) -> int:
        """The identity row of column i of x."""
        return self.t0 + i if i < self.nt else self.a0 + i - self.nt


class OSQPNodes:
    """Node QPs by OSQP (set up once, bounds updated per node); warm: (x, y) of the parent.
    The first restriction sets up a second problem, with the t identity rows, shared by
    every later restriction."""

    eager = False

    def __init__(self, desc, fix_t=None, fix_a=None, *, _pool=None):
        self.desc = desc
        self.pool = _OSQPPool(desc, t_rows=False) if _pool is None else _pool
        self._restricted_pool = None
        self.aidx = self.pool.aidx
        self._l, self._u = self.pool.l0.copy(), self.pool.u0.copy()
        for i, v in {**(fix_t or {}), **(fix_a or {})}.items():
            r = self.pool.fixed_row(i)
            self._l[r] = self._u[r] = v

    def restricted(self, fix_t, fix_a) -> OSQPNodes:
        if self.pool.t0 is not None:
            return OSQPNodes(self.desc, fix_t, fix_a, _pool=self.pool)
        if self._restricted_pool is None:
            self._restricted_pool = _OSQPPool(self.desc, t_rows=True)
        return OSQPNodes(self.desc, fix_t, fix_a, _pool=self._restricted_pool)

    def solve(self, changes, warm=None, cutoff=np.inf) -> NodeResult:
        pool = self.pool
        l, u = self._l.copy(), self._u.copy()
        for kind, i, val in changes:
            if kind == "face":
                rows = pool.faces.rows(i)
                u[pool.face0 + rows] = pool.faces.fb[rows]
            else:
                r = pool.fixed_row(i)
                l[r] = u[r] = val
        pool.solver.update(l=l, u=u)
        if warm is not None:
            pool.solver.warm_start(x=warm[0], y=warm[1])
        res = pool.solver.solve(raise_error=False)
        status = res.info.status
        if status == "maximum iterations reached":
            # measured: on a nearly infeasible child (its optimum hundreds of times its
            # parent's) OSQP can run out of iterations; it converges when continued from
            # where it stopped (OSQP warm-starts from its last iterate)
            res = pool.solver.solve(raise_error=False)
            status = res.info.status
        if status in _OSQP_INFEASIBLE:
            return NodeResult(NodeStatus.INFEASIBLE, None, np.inf)
        if status not in _OSQP_SOLVED:
            return NodeResult(NodeStatus.FAILED, None, np.inf, detail=status)
        x = res.x.copy()
        return NodeResult(NodeStatus.SOLVED, x, float(x[:pool.nt] @ x[:pool.nt]) + pool.const, (x, res.y.copy()))


NODE_SOLVERS = {"dual": DualNodes, "osqp": OSQPNodes}


def node_solver(name: str, desc) -> NodeSolver:
    """The node solver ``name`` ("dual" or "osqp") for the description."""
    if name not in NODE_SOLVERS:
        raise ValueError(f"MIQPOptions.node_solver: {name!r} is not auto, dual or osqp")
    return NODE_SOLVERS[name](desc)
