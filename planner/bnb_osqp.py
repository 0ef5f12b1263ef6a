"""Branch and bound with OSQP node QPs (the previous implementation), kept for MIQPs with goal
assignment: the dense dual active-set nodes of :mod:`.bnb` do not yet handle the assignment
variables well (measured: helix.toml found no plan in 20 s).  The formulation (variable
layout, lazy disjunctions, eager child evaluation) is the one described in :mod:`.bnb`;
only the node QP solver differs: OSQP, set up once, ``update``d and warm-started per node.
"""
from __future__ import annotations

import heapq
import itertools
import time

import numpy as np
import osqp
import scipy.sparse as sp

from .miqp import MIQPOptions, MIQPResult, splines_from

_SETTINGS = dict(eps_abs=1e-7, eps_rel=1e-7, polishing=False, max_iter=20_000, verbose=False,
                 warm_starting=True)
FEAS_TOL = 1e-5     # [m] a face "holds" when violated by at most this much


def solve_bnb(desc, opt: MIQPOptions) -> MIQPResult:
    """Solve the description ``desc`` (:func:`.miqp.describe`); blocks up to opt.time_limit."""
    t0 = time.perf_counter()
    nt = desc.n_t
    free, G = desc.free, desc.goals
    na = len(free) * (0 if G is None else len(G))
    nv = nt + na
    Rm, rlo, rhi = desc.room_rows()
    blocks, lower, upper = [Rm], [rlo], [rhi]
    for terms, rhs, _ in desc.linear:
        r, b = desc.row(terms, rhs)
        blocks.append(r[None]), lower.append([-np.inf]), upper.append([b])
    faces = desc.faces()
    F, fb = faces.F, faces.fb
    face0 = sum(len(b) for b in blocks)
    A = [sp.hstack([sp.csr_matrix(np.vstack(blocks)), sp.csr_matrix((face0, na))])]
    A.append(sp.hstack([sp.csr_matrix(F), sp.csr_matrix((len(F), na))]))
    lower.append(np.full(len(F), -np.inf)), upper.append(np.full(len(F), np.inf))
    aidx = {}
    if na:
        aidx, E, e, U = desc.assignment_rows()
        A.append(sp.csr_matrix(E))
        lower.append(e), upper.append(e)
        A.append(sp.csr_matrix(U)), lower.append(np.full(len(G), -np.inf)), upper.append(np.ones(len(G)))
        a0 = sum(m.shape[0] for m in A)
        A.append(sp.hstack([sp.csr_matrix((na, nt)), sp.identity(na)]))
        lower.append(np.zeros(na)), upper.append(np.ones(na))
    A = sp.vstack(A, format="csc")
    l0, u0 = np.concatenate([np.ravel(x) for x in lower]), np.concatenate([np.ravel(x) for x in upper])
    Pm = sp.diags(np.r_[np.full(nt, 2.0), np.zeros(na)], format="csc")
    solver = osqp.OSQP()
    solver.setup(Pm, np.zeros(nv), A, l0, u0, **_SETTINGS)

    def bounds(changes):
        l, u = l0.copy(), u0.copy()
        for kind, i, val in changes:
            if kind == "face":
                rows = faces.rows(i)
                u[face0 + rows] = fb[rows]
            else:                                # assignment a_i fixed to val
                l[a0 + i - nt] = u[a0 + i - nt] = val
        return l, u

    def evaluate(changes, warm):
        l, u = bounds(changes)
        solver.update(l=l, u=u)
        if warm is not None:
            solver.warm_start(x=warm[0], y=warm[1])
        res = solver.solve(raise_error=False)
        if res.info.status not in ("solved", "solved inaccurate"):
            return None
        return float(res.x[:nt] @ res.x[:nt]) + desc.const, res.x.copy(), res.y.copy()

    best, best_x, t_first, n_nodes, pruned = np.inf, None, float("nan"), 0, np.inf
    heap, stack, tie = [], [], itertools.count()
    node = ((), None)                               # (changes, warm start)
    last_print = t0
    stop = "optimal"
    while True:
        if time.perf_counter() - t0 > opt.time_limit:
            stop = "timelimit"
            break
        if node is None:
            if stack and np.isnan(t_first):            # depth first until the first incumbent
                _, changes, warm = stack.pop()
                node = (changes, warm)
                continue
            for cost_, changes_, warm_ in stack:
                heapq.heappush(heap, (cost_, next(tie), changes_, warm_))
            stack.clear()
            if not heap or heap[0][0] >= best - opt.gap * abs(best):
                pruned = min([pruned] + [h[0] for h in heap])
                break
            _, _, changes, warm = heapq.heappop(heap)
            node = (changes, warm)
        changes, warm = node[0], node[1]
        node = None
        out = evaluate(changes, warm)
        n_nodes += 1
        if out is None:
            continue
        cost, x, y = out
        if cost >= best - opt.gap * abs(best):
            pruned = min(pruned, cost)
            continue
        t = x[:nt]
        frac = {i: x[i] for i in aidx.values() if 1e-4 < x[i] < 1 - 1e-4}
        if frac:
            i = max(frac, key=lambda j: min(frac[j], 1 - frac[j]))
            kids = [("a", i, 1.0), ("a", i, 0.0)] if frac[i] >= 0.5 else [("a", i, 0.0), ("a", i, 1.0)]
        else:
            worst, viol = faces.violations(t)
            if not len(worst) or worst.max() <= FEAS_TOL:
                best, best_x = cost, x
                if np.isnan(t_first):
                    t_first = time.perf_counter() - t0
                if opt.verbose:
                    print(f"[bnb] {time.perf_counter() - t0:7.2f} s  incumbent {best:.6g}  nodes {n_nodes}",
                          flush=True)
                continue
            j = int(np.argmax(worst))
            idx = np.flatnonzero(faces.disj_of == j)
            kids = [("face", int(i), None) for i in idx[np.argsort(viol[idx])]]
        node = (changes + (kids[0],), (x, y))
        for kid in kids[:0:-1]:
            if np.isnan(t_first):
                stack.append((cost, changes + (kid,), (x, y)))
            else:
                heapq.heappush(heap, (cost, next(tie), changes + (kid,), (x, y)))
        if opt.verbose and time.perf_counter() - last_print > 1.0:
            last_print = time.perf_counter()
            lb = min([cost] + [h[0] for h in heap[:1]])
            print(f"[bnb] {last_print - t0:7.2f} s  nodes {n_nodes}  open {len(heap)}  "
                  f"incumbent {best:.6g}  bound {lb:.6g}", flush=True)
    t_solve = time.perf_counter() - t0
    if best_x is None:
        from .errors import PlanInfeasible
        raise PlanInfeasible("MIQP (branch and bound): no feasible plan found",
                             "infeasible" if stop == "optimal" else stop)
    # proven bound: the best of what was pruned, is still open, or was found
    bound = min([best, pruned] + [h[0] for h in heap] + [s[0] for s in stack]
                + ([cost] if node is not None else []))
    gap = (best - bound) / max(abs(best), 1e-12)
    assignment = [next((g for (qq, g), i in aidx.items() if qq == q and best_x[i] > 0.5), None)
                  for q in range(len(desc.agents))]
    return MIQPResult(splines_from(desc, best_x[:nt], opt), assignment, best, bound, gap,
                      stop, t_first, t_solve, len(faces.disj_of), desc.times)
