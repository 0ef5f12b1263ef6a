"""Dense dual active-set solver for the branch-and-bound node QPs (:class:`.nodeqp.DualNodes`).

Every node QP is a projection: minimise ||w||^2 subject to B_E w = e (equalities) and
B_I w <= d (inequalities), w the reduced MIQP variables (cost ||t||^2, identity Hessian;
assignment variables scaled, see :mod:`.nodeqp`).  Its dual is

    min over lambda (lambda_I >= 0):  1/2 ||B^T lambda||^2 + rhs^T lambda,   w = -B^T lambda,

solved by the Lawson-Hanson active-set method: the dual gradient of inequality j is
B_j w - d_j, its violation, so each outer step adds the most violated inequality, then
the inner loop solves the small system (B_P B_P^T) lambda_P = -rhs_P on the passive set
P and steps back to lambda_P >= 0, dropping rows that leave it.  After every inner
solve w is the projection onto the constraints in P alone, a relaxation of the node, so
||w||^2 rises monotonically to the node's optimum and is a valid lower bound at every
step: a node is abandoned as soon as it reaches the B&B cutoff (it could only get worse).
Warm start: a child starts from its parent's passive set and multipliers, so adding the
branched face is usually one or two outer steps (Goldfarb and Idnani's observation).
Infeasible nodes show as an unbounded dual: ||w|| grows past the cutoff, or the step
count limit is reached; both are reported as pruned.
"""
from __future__ import annotations

import numpy as np

TOL = 1e-9
REDUNDANT_TOL = 1e-5    # a dependent row violated by at most this (relative) holds: rounding (the
                        # regularisation of B B^T leaves ~1e-6 on the scaled assignment rows)


def solve(M, d, rows, E, e, warm=None, cutoff=np.inf, const=0.0, cost_of=None, max_outer=400, fixed=None):
    """Project the origin onto {E w = e, M[rows] w <= d[rows]}.

    M (m, n), d (m,): the pool of inequalities; rows: indices into it that hold at this
    node; fixed: None or (rows_f, M[rows_f], d[rows_f]), rows that hold at every node of a
    search, sliced once by the caller (so that a node copies only its own rows), added to
    ``rows``; E (ne, n), e (ne,); warm: (passive row indices, their multipliers) or None;
    cost_of(w): the node cost (default ||w||^2 + const), compared with ``cutoff``.
    Returns (status, w, cost, (P, lam)): status "solved" or "cutoff" (lower bound reached
    the cutoff, or infeasible, or out of steps; w then is the last relaxation)."""
    cost_of = cost_of or (lambda w: float(w @ w) + const)
    ne = len(e)
    rows = np.asarray(rows, dtype=int)
    if fixed is not None:
        rows_f, Mf, df = fixed
        Mn, dn = M[rows], d[rows]
        rows = np.concatenate([rows_f, rows])
    else:
        Mn, dn = M[rows], d[rows]
        Mf = None
    if warm is not None:
        allowed = np.zeros(len(d), bool)
        allowed[rows] = True
        P = [int(j) for j, l in zip(*warm) if allowed[j]]
        lam_I = np.array([l for j, l in zip(*warm) if allowed[j]], float)
    else:
        P, lam_I = [], np.zeros(0)

    def violation(w):
        if Mf is None:
            return Mn @ w - dn
        return np.concatenate([Mf @ w - df, Mn @ w - dn])

    def inner(P, lam_I):
        for _ in range(4 * len(P) + 20):
            B = np.vstack([E, M[P]]) if P else E
            rhs = np.concatenate([e, d[P]]) if P else e
            if len(B) == 0:
                return P, lam_I, np.zeros(M.shape[1])
            G = B @ B.T
            G.flat[::len(G) + 1] += 1e-12 * (1.0 + G.trace() / len(G))
            try:
                s = np.linalg.solve(G, -rhs)
            except np.linalg.LinAlgError:
                s = np.linalg.lstsq(G, -rhs, rcond=None)[0]
            sI = s[ne:]
            if not len(sI) or sI.min() > 0:
                return P, sI, -B.T @ s
            neg = sI <= 0
            ratio = np.where(neg, lam_I / np.where(neg, lam_I - sI, 1.0), np.inf)
            b = int(np.argmin(ratio))
            lam_I = lam_I + ratio[b] * (sI - lam_I)
            keep = lam_I > 1e-14
            keep[b] = False                                          # the blocking row leaves
            P = [j for j, k in zip(P, keep) if k]
            lam_I = lam_I[keep]
        return P, lam_I, None

    w = None
    for _ in range(max_outer):
        P, lam_I, w = inner(P, lam_I)
        if w is None:
            return "cutoff", None, np.inf, None
        cost = cost_of(w)
        if cost >= cutoff:
            return "cutoff", w, cost, (P, lam_I)
        viol = violation(w) if len(rows) else np.zeros(0)
        if not len(viol):
            return "solved", w, cost, (P, lam_I)
        j = int(np.argmax(viol))
        if viol[j] <= TOL:
            return "solved", w, cost, (P, lam_I)
        jj = int(rows[j])
        if jj in P:                  # numerically stuck on a row already in the set
            return "solved", w, cost, (P, lam_I)
        B = np.vstack([E, M[P]]) if P else E
        if len(B) and _dependent(B, M[jj]):   # the new row a combination of the passive ones?
            c, *_ = np.linalg.lstsq(B.T, M[jj], rcond=None)
            if np.linalg.norm(B.T @ c - M[jj]) <= 1e-9 * (1.0 + np.linalg.norm(M[jj])):
                cI = c[ne:]          # move weight onto row jj along the null direction
                pos = cI > 1e-12
                if not pos.any():
                    # on the affine set of the passive rows row jj takes one value, so its
                    # violation at w is all there is: rounding (a bound that an equality
                    # already fixes, e.g. a_qg <= 1 with a_qg = 1) means the row holds and
                    # the node is solved (every other row is violated less); more: infeasible
                    if viol[j] <= REDUNDANT_TOL * (1.0 + abs(d[jj])):
                        return "solved", w, cost, (P, lam_I)
                    return "cutoff", w, np.inf, None         # dual unbounded: infeasible
                ratio = np.where(pos, lam_I / np.where(pos, cI, 1.0), np.inf)
                b = int(np.argmin(ratio))
                tstep = ratio[b]
                lam_I = lam_I - tstep * cI
                keep = np.ones(len(P), bool)
                keep[b] = False
                P = [q for q, k in zip(P, keep) if k]
                lam_I = np.append(lam_I[keep], tstep)
                P = P + [jj]
                continue
        P = P + [jj]
        lam_I = np.append(lam_I, 0.0)
    return "cutoff", w, np.inf, None


def _dependent(B, r) -> bool:
    """Whether r may lie in the row space of B: its residual after projection onto the
    row space (a QR of B^T, cheaper than the least-squares solve; with at least as many
    rows as columns, always maybe) is within a looser tolerance than the exact test that
    follows it."""
    if len(B) >= B.shape[1]:
        return True
    Q = np.linalg.qr(B.T)[0]
    return bool(np.linalg.norm(r - Q @ (Q.T @ r)) <= 1e-7 * (1.0 + np.linalg.norm(r)))
