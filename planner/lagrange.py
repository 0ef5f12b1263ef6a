"""A lower bound for the MIQP that keeps the constraints between clusters (fixed goals):
Lagrangian decomposition over overlapping clusters of agents.

The cover bound of :func:`.bnb.cover_bound` drops every constraint between a cluster and
the rest, so a chain of agents that push each other outward (the 12-vehicle benchmark:
the pillars push the middle vehicles into their neighbours, and those into theirs) is cut
at every cluster border and the push beyond the cut is lost.  Here the clusters overlap
and every pairwise disjunction lies inside at least one of them; each cluster C holds a
copy t^C_q of the reduced variables of each of its agents q, and the copies of one agent
must agree.  Relaxing only that agreement with multipliers mu (one per copied
coordinate, sum over the clusters of agent q of mu_qC = 0) gives

    L(mu) = sum_C  min { sum_{q in C} w_qC (||t_q||^2 + const_q) + mu_C . t_C :
                         t_C satisfies every disjunction of C }  <=  the joint optimum,

for every such mu and weights w_qC > 0 summing to 1 over the clusters of q: the joint
optimum's t, copied into every cluster, is feasible in every term and the mu terms sum to
zero.  No constraint is dropped (a pair inside two clusters is enforced in both), so as mu
approaches the maximiser the copies are pulled together and the chain is kept: the dual's
optimum is the joint problem with each cluster's disjunctions convexified separately but
the agents' trajectories shared (Geoffrion 1974, Guignard and Kim 1987).

- **Each term is the same MIQP with a shifted origin**: w ||t||^2 + mu . t = ||s||^2 -
  ||mu||^2 / (4 w) with s = sqrt(w) (t + mu / (2 w)), so a term is solved by the branch and
  bound of :mod:`.bnb` on the cluster's description with its positions rewritten in s
  (:func:`tilted`: columns scaled, offsets shifted); its proven bound (a search cut short
  still proves one) is what the lower bound adds up, and its plan a plane of the bundle.
- **Start**: mu = 0 (the cover of these clusters, every agent's cost shared equally), or
  from the node QPs' duals (``warm="duals"``): at the incumbent's faces, the joint QP's
  multipliers lambda split over the clusters that hold each row give mu_qC = -2 w_qC t*_q -
  2 sum_r rho_rC lambda_r M_rq, for which the incumbent is a KKT point of every cluster's QP
  at those faces: L(mu0) equals the incumbent's cost but for the faces each cluster can
  improve on alone (measured on the benchmark: the terms' proofs get far harder there,
  docs/planner.md).
- **Ascent**: a disaggregated proximal bundle method (:class:`_Bundle`): every plan found
  for a term is an affine over-estimator of that term in mu, the master QP maximises the
  sum of the terms' models near the current centre (OSQP), and the centre moves when the
  proven bound rises by a tenth of the predicted rise.  The projected subgradient
  g_qC = t^C_q - mean over C' of t^C'_q with Polyak's step sets the first step's scale.
- **Both cores**: the clusters of one evaluation are independent MIQPs, solved by a
  process pool of at most two workers (the machine has two cores).
- **Clusters**: the agents ordered along the chain of their proximity (spectral order:
  the Fiedler vector of the graph Laplacian of exp(-distance / h)), windows of ``size``
  agents overlapping by ``overlap``, and a pair cluster for every interacting pair (the
  separation multipliers W of :func:`.bnb.polish`) that no window holds.

The measured bound against the cover's on the benchmark, and why it stays below it
there: docs/planner.md.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from .miqp_model import Description, Faces, MIQPOptions
from .nodeqp import DualNodes, NodeStatus
from .workers import FORKED, pool as worker_pool


def _agent_cols(desc, q):
    """Indices of agent q's reduced variables t (all three axes)."""
    return [j for d in range(3) for j in range(desc.tslice[q][d].start, desc.tslice[q][d].stop)]


def _faces_of(faces, t):
    """The node (changes) that selects, for every disjunction, the face plan t satisfies
    with the most slack."""
    raw = np.maximum.reduceat(faces.F @ t - faces.fb, faces.face_start[:-1])
    ends = np.r_[faces.disj_start[1:], len(faces.disj_of)]
    return tuple(("face", int(a + np.argmin(raw[a:e])), None) for a, e in zip(faces.disj_start, ends))


def agent_of_columns(desc: Description) -> np.ndarray:
    """The agent of every column of t."""
    own = np.zeros(desc.n_t, int)
    for q in range(len(desc.agents)):
        own[_agent_cols(desc, q)] = q
    return own


def subdescription(desc: Description, C) -> tuple[Description, np.ndarray]:
    """Agents C of a fixed-goal description alone, with every disjunction and linear row
    among them (those involving another agent dropped): (description, its columns in the
    joint t)."""
    C = tuple(C)
    local = {q: i for i, q in enumerate(C)}
    cols = np.concatenate([_agent_cols(desc, q) for q in C]).astype(int)
    tslice, n = [], 0
    for q in C:
        sl = []
        for d in range(3):
            m = desc.tslice[q][d].stop - desc.tslice[q][d].start
            sl.append(slice(n, n + m))
            n += m
        tslice.append(sl)

    def remap(rows):
        return [([(local[q], k, d, cf) for q, k, d, cf in terms], rhs, M) for terms, rhs, M in rows]

    inside = lambda rows: all(q in local for terms, _, _ in rows for q, *_ in terms)  # noqa: E731
    disj = [[remap(face) for face in faces] for faces in desc.disjunctions if all(inside(f) for f in faces)]
    linear = remap([row for row in desc.linear if inside([row])])
    const = sum(b.const for q in C for b in desc.bases[q])
    sub = Description([desc.agents[q] for q in C], [desc.bases[q] for q in C], tslice, n, desc.times, desc.knots,
                      desc.R[list(C)][..., cols], desc.c[list(C)], const, disj, linear, desc.room, None, [], {}, {},
                      [desc.agent_room[q] for q in C])
    return sub, cols


def tilted(sub: Description, w: np.ndarray, mu: np.ndarray) -> Description:
    """The cluster description whose cost ||s||^2 + const' equals sum w (||t||^2 + const)
    + mu . t for t = s / sqrt(w) - mu / (2 w) (w, mu per column of t; the module
    docstring): positions, faces and rows rewritten in s."""
    scale, shift = 1.0 / np.sqrt(w), mu / (2.0 * w)
    R = sub.R * scale
    c = sub.c - sub.R @ shift
    f = sub.faces()
    faces = Faces(f.F * scale, f.fb + f.F @ shift, f.face_start, f.disj_of, f.disj_start)
    w_agent = np.array([w[sl[0].start] for sl in sub.tslice])
    const = float(sum(wq * sum(b.const for b in bq) for wq, bq in zip(w_agent, sub.bases))
                  - np.sum(mu * mu / (4.0 * w)))
    return dataclasses.replace(sub, R=R, c=c, const=const, _faces=faces)


@dataclasses.dataclass
class TermResult:
    """One cluster's term of L(mu): its proven lower bound, its best value and plan t (in
    the joint columns of its agents), how its search ended."""

    bound: float
    value: float
    t: np.ndarray
    status: str                 # the search's (.bnb.SearchStatus)


def solve_term(tree_type, sub: Description, w, mu, t_inc, opt: MIQPOptions, time_limit: float,
               abs_gap: float) -> TermResult:
    """min over cluster ``sub``'s plans of sum w (||t||^2 + const) + mu . t, searched by a
    ``tree_type`` (:class:`.bnb.Tree`) from the plan t_inc (feasible for the cluster: its
    cost is the first cutoff) to an absolute gap ``abs_gap`` or ``time_limit`` [s]."""
    d = tilted(sub, w, mu)
    tree = tree_type(d, opt, DualNodes(d))
    s_inc = np.sqrt(w) * (t_inc + mu / (2.0 * w))
    c_inc = tree.exact_cost(s_inc)
    r = tree.search(time_limit=time_limit, gap=min(abs_gap / max(abs(c_inc), 1e-9), 0.5),
                    incumbent=(c_inc, s_inc), t_start=time.perf_counter())
    return TermResult(r.bound, r.best, r.x[:d.n_t] / np.sqrt(w) - mu / (2.0 * w), r.status)


def _work(i, mu, t_inc, until, term_limit, abs_gap):
    """Term i in a worker forked by :func:`.workers.pool` with the tree, subs and weights,
    for at most term_limit [s] and not past ``until`` (time.perf_counter(), one clock for
    every process of the machine)."""
    tree = FORKED["tree"]
    return solve_term(type(tree), FORKED["subs"][i], FORKED["weights"][i], mu, t_inc, tree.opt,
                      max(min(until - time.perf_counter(), term_limit), 0.0), abs_gap)


def chain_clusters(W: np.ndarray, size: int, overlap: int, near: np.ndarray) -> list[tuple]:
    """Windows of ``size`` agents overlapping by ``overlap`` along the spectral order (the
    Fiedler vector of the graph Laplacian) of the agents' proximity (exp(-near / h), near
    their paths' mean distances, h the median distance to the nearest other agent; W, the
    interaction, alone can leave the graph disconnected where two neighbours happen not to
    touch at the incumbent), then a pair for every interacting pair (W > 0) no window
    holds; sorted tuples."""
    nq = len(near)
    if nq <= size:
        return [tuple(range(nq))]
    off = near + np.diag(np.full(nq, np.inf))
    A = np.exp(-near / max(float(np.median(off.min(axis=1))), 1e-9))
    np.fill_diagonal(A, 0.0)
    L = np.diag(A.sum(1)) - A
    order = [int(q) for q in np.argsort(np.linalg.eigh(L)[1][:, 1], kind="stable")]
    step = max(size - overlap, 1)
    out = []
    for i in range(0, max(nq - size, 0) + step, step):
        C = tuple(sorted(order[i:i + size] if i + size <= nq else order[-size:]))
        if C not in out:
            out.append(C)
        if i + size >= nq:
            break
    held = {(a, b) for C in out for a in C for b in C}
    for a in range(nq):
        for b in range(a + 1, nq):
            if W is not None and W[a, b] > 0 and (a, b) not in held:
                out.append((a, b))
    return out


@dataclasses.dataclass
class LagrangeResult:
    """The Lagrangian bound: the best proven bound, the trace [(t [s], bound, incumbent)],
    the clusters and the evaluations made."""

    bound: float
    trace: list
    clusters: list
    evaluations: int


def incumbent_multipliers(tree, x, clusters, weights, cols) -> list[np.ndarray]:
    """mu0 of the module docstring from the duals of the joint node QP at plan x's faces
    (every disjunction at the face x satisfies with the most slack), projected onto
    sum_C mu_qC = 0; zero where that QP does not solve."""
    nodes = tree.nodes if isinstance(tree.nodes, DualNodes) else DualNodes(tree.desc)
    r = nodes.solve(_faces_of(tree.faces, x[:tree.nt]))
    nt = tree.nt
    t = x[:nt]
    own = agent_of_columns(tree.desc)
    held = [set(C) for C in clusters]
    grad = [np.zeros(len(c)) for c in cols]           # per cluster: sum_r rho lambda_r M_r over its columns
    if r.status is NodeStatus.SOLVED:
        t = r.x[:nt]
        M = nodes.pool.M
        for row, lam in zip(*r.warm):
            m = M[int(row), :nt]
            A = set(own[np.abs(m) > 1e-12].tolist())
            holders = [i for i, H in enumerate(held) if A <= H]
            for i in holders:
                grad[i] += lam / len(holders) * m[cols[i]]
    mu = [-2.0 * w * t[c] - 2.0 * g for w, c, g in zip(weights, cols, grad)]
    return project(mu, cols, nt)


def project(vectors, cols, nt):
    """Per cluster vectors over its columns, less the mean over the clusters that copy
    each column (the subspace sum_C mu_qC = 0)."""
    total, count = np.zeros(nt), np.zeros(nt)
    for v, c in zip(vectors, cols):
        total[c] += v
        count[c] += 1
    mean = total / np.maximum(count, 1)
    return [v - mean[c] for v, c in zip(vectors, cols)]


class _Bundle:
    """The disaggregated cutting-plane model of L and its proximal master problem.

    Every plan t found for term C gives an affine function h(mu) = sum w (||t||^2 +
    const) + mu_C . t that is at least that term everywhere (the term is a minimum over
    plans); the model of term C is the least of its planes.  The master (OSQP) maximises
    sum_C theta_C - ||mu - centre||^2 / (2 tau) over theta_C below every plane of C and
    mu in the subspace sum_C mu_qC = 0."""

    def __init__(self, cols, nt):
        self.cols, self.nt = cols, nt
        self.off = np.r_[0, np.cumsum([len(c) for c in cols])].astype(int)
        self.n_mu = int(self.off[-1])
        self.planes = [[] for _ in cols]          # per term: (constant, t over its columns)

    def add(self, i, const, t):
        self.planes[i].append((float(const), np.asarray(t, float).copy()))

    def model(self, i, mu_i):
        """Term i's model at mu_i and its best plan."""
        vals = [c + t @ mu_i for c, t in self.planes[i]]
        j = int(np.argmin(vals))
        return vals[j], self.planes[i][j][1]

    def master(self, centre, tau):
        """The master's mu (per term) and its model value."""
        import osqp
        import scipy.sparse as sp

        m, n = len(self.cols), self.n_mu
        rows, lo, hi = [], [], []
        for i, planes in enumerate(self.planes):          # theta_i - t . mu_i <= const
            for c, t in planes:
                r = sp.lil_matrix((1, n + m))
                r[0, self.off[i]:self.off[i + 1]] = -t
                r[0, n + i] = 1.0
                rows.append(r), lo.append(-np.inf), hi.append(c)
        copies = {}
        for i, cc in enumerate(self.cols):
            for k, j in enumerate(cc):
                copies.setdefault(int(j), []).append(self.off[i] + k)
        for j, idx in copies.items():                      # sum over the copies of column j: 0
            r = sp.lil_matrix((1, n + m))
            r[0, idx] = 1.0
            rows.append(r), lo.append(0.0), hi.append(0.0)
        A = sp.vstack(rows, format="csc")
        P = sp.diags(np.r_[np.full(n, 1.0 / tau), np.zeros(m)], format="csc")
        qv = np.r_[-np.concatenate(centre) / tau, -np.ones(m)]
        solver = osqp.OSQP()
        solver.setup(P, qv, A, np.array(lo), np.array(hi), eps_abs=1e-9, eps_rel=1e-9, max_iter=50_000,
                     polishing=True, verbose=False)
        res = solver.solve(raise_error=False)
        y = res.x
        mu = [y[self.off[i]:self.off[i + 1]] for i in range(m)]
        mu = project(mu, self.cols, self.nt)              # exactly in the subspace
        return mu, sum(self.model(i, mu[i])[0] for i in range(m))


def lagrangian_bound(tree, inc, W, *, size=3, overlap=2, time_limit=60.0, gap=0.01, verbose=False,
                     t_start=None, workers=2, abs_gap=None, on_step=None, warm="zero", term_limit=10.0,
                     target=None, clusters=None) -> LagrangeResult:
    """Maximise L(mu) (module docstring) from the incumbent inc = (cost, x) of a fixed-goal
    tree by a proximal bundle method (:class:`_Bundle`: a serious step moves the centre
    when the proven bound rises by a tenth of the predicted rise), for at most
    ``time_limit`` [s] or until the bound is within ``gap`` of the incumbent (or of
    ``target``, a known upper bound if lower); W: the agents' interaction
    (:func:`.bnb.polish`), for the clusters; warm: "zero" (mu = 0, the cover of these
    clusters with every agent's cost shared equally) or "duals" (:func:`incumbent_multipliers`).
    ``workers``: processes (at most two, fewer on a machine with one core); term_limit
    [s]: each term's search.  on_step(t, bound), if given, is called after every
    evaluation.  clusters: the clusters (tuples of agents) instead of the chain's windows."""
    t0 = time.perf_counter() if t_start is None else t_start
    deadline = time.perf_counter() + time_limit
    desc = tree.desc
    nq, nt = len(desc.agents), tree.nt
    p = np.einsum("qkdn,n->qkd", desc.R[:, :, :2], inc[1][:nt]) + desc.c[:, :, :2]
    near = np.linalg.norm(p[:, None] - p[None], axis=-1).mean(axis=-1)
    clusters = chain_clusters(W, size, overlap, near) if clusters is None else [tuple(C) for C in clusters]
    covered = {q for C in clusters for q in C}
    clusters += [(q,) for q in range(nq) if q not in covered]
    copies = np.zeros(nq)
    own = agent_of_columns(desc)
    for C in clusters:
        copies[list(C)] += 1
    subs, cols, weights = [], [], []
    for C in clusters:
        sub, c = subdescription(desc, C)
        subs.append(sub), cols.append(c)
        weights.append(1.0 / copies[own[c]])
    consts = [np.array([sum(b.const for b in desc.bases[q]) for q in own[c]]) / np.array(
        [len(_agent_cols(desc, q)) for q in own[c]]) for c in cols]     # const_q spread over q's columns
    bundle = _Bundle(cols, nt)

    def plane(i, t):
        return float(np.sum(weights[i] * (t * t + consts[i]))), t

    ub = inc[0] if target is None else min(inc[0], target)
    for i, c in enumerate(cols):
        bundle.add(i, *plane(i, inc[1][c]))
    centre = incumbent_multipliers(tree, inc[1], clusters, weights, cols) if warm == "duals" else \
        [np.zeros(len(c)) for c in cols]
    abs_gap = gap * ub / (4 * len(clusters)) if abs_gap is None else abs_gap
    best, trace, evals, tau, centre_lb = -np.inf, [], 0, None, -np.inf
    mu = centre
    pool = worker_pool(workers, tree=tree, subs=subs, weights=weights)
    try:
        while time.perf_counter() < deadline:
            starts = [bundle.model(i, mu[i])[1] for i in range(len(clusters))]   # the cheapest plan known
            if pool is not None:
                futs = [pool.apply_async(_work, (i, mu[i], starts[i], deadline, term_limit, abs_gap))
                        for i in range(len(clusters))]
                terms = [f.get() for f in futs]
            else:
                terms = [_work(i, mu[i], starts[i], deadline, term_limit, abs_gap) for i in range(len(clusters))]
            evals += 1
            lb = sum(r.bound for r in terms)
            for i, r in enumerate(terms):
                bundle.add(i, *plane(i, r.t))
            best = max(best, lb)
            now = time.perf_counter() - t0
            trace.append((now, best, ub))
            if on_step is not None:
                on_step(now, best)
            if best >= ub * (1 - gap):
                break
            if tau is None:                                  # Polyak's step for the first one
                g = project([r.t for r in terms], cols, nt)
                tau = max(ub - lb, 1e-6 * abs(ub)) / max(sum(float(v @ v) for v in g), 1e-18)
                centre, centre_lb, predicted = mu, lb, None
            elif lb >= centre_lb + 0.1 * (predicted - centre_lb):   # serious step
                centre, centre_lb = mu, lb
                tau *= 2.0
            else:                                            # null step: the planes were too optimistic
                tau *= 0.7
            mu, predicted = bundle.master(centre, tau)
            if verbose:
                print(f"[lagrange] {now:7.2f} s  L {lb:.6g}  best {best:.6g}  model {predicted:.6g}  "
                      f"incumbent {ub:.6g}  tau {tau:.3g}", flush=True)
            if predicted <= best + len(clusters) * abs_gap + 1e-6 * abs(ub):
                break                                        # the model promises no more than the terms' slack
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    return LagrangeResult(best, trace, clusters, evals)
