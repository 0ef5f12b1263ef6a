"""Branch and bound for the MIQP of :mod:`.miqp_model`: one tree, pluggable node QPs.

Why not only SCIP: on this problem SCIP's LP outer approximation of the snap cost keeps
its dual bound at the root value (measured: 4 vehicles, two obstacles, 82 % gap after
40 s).  Here every node is the exact convex QP, so bounds are tight from the start:

- **Node QPs** behind :class:`.nodeqp.NodeSolver` (variable layout x = [t, a] and rows in
  :mod:`.nodeqp`): the dense dual active set (:class:`.nodeqp.DualNodes`, default) or
  OSQP set up once and only ``update``d (:class:`.nodeqp.OSQPNodes`, chosen by
  ``MIQPOptions.node_solver = "auto"`` for goal assignment without obstacles).  A node is
  its tuple of changes from the root; a child is warm-started from its parent.
- Disjunctions are enforced lazily: a node's QP ignores every disjunction it has not
  branched on; if its solution satisfies them all (and a is integral) it is feasible and
  its QP cost is exact.  Otherwise branch on a fractional a_qg (first) or on the most
  violated disjunction, one child per face.
- **Children are solved when they are created** (eager evaluation, the dual nodes), so
  every open node is keyed by its own QP cost, not its parent's: the reported bound (the
  smallest open key) rises as the tree is explored, and a child whose own cost already
  reaches the cutoff is never queued; the dual solver abandons such a child as soon as
  its rising bound reaches the cutoff, so this is cheap.  OSQP cannot stop early, so with
  its nodes (``NodeSolver.eager`` false) a dive solves only the child it enters (the
  least violated face, the nearer assignment value), the siblings wait keyed by their
  parent's cost, depth first until the first plan (measured on helix.toml: eager
  evaluation with OSQP nodes found no plan in 20 s, lazy in about 1 s).  A node whose
  solver failed (OSQP stopped without an answer) is dropped, its parent's cost kept in
  the bound, so the bound stays proven.
- **Best-bound search with plunging**: the cheapest open node is taken from the heap and
  the search dives from it to a leaf, always into its cheapest child (the siblings are
  queued with their costs).  Every dive is a primal heuristic that can improve the
  incumbent; the heap order proves the bound.
- **Prioritised incumbent** (:func:`prioritised`): the agents are planned one at a time,
  each against the obstacles and against the already planned agents' fixed trajectories
  (a small MIQP per agent, in this same tree with the others' t fixed by a restriction of
  the node solver, :meth:`.nodeqp.NodeSolver.restricted`, and the assignment fixed to the
  Hungarian one).  The result satisfies every disjunction and is the starting incumbent
  of the joint search; for the window scenario (Fig. 14) it is what makes a first plan
  appear at all.
- **Neighbourhood search** (:func:`improve`): each agent and its nearest neighbours are
  re-planned together, the others fixed (measured on the 8-vehicle benchmark: 20.35 ->
  16.37 in 11 s from the prioritised plan, where the joint tree had reached 17.9 in
  30 s); with fixed goals it runs after each cover round below, with goal assignment
  from the prioritised incumbent.
- **Cluster-cover bound** (:func:`cover_bound`): the joint tree's bound rises slowly
  (every node relaxes all but a few disjunctions; 13.9 after 30 s on that benchmark,
  against an optimum near 16.2), while dropping the constraints between a cluster of
  agents and the rest gives small MIQPs whose optima, weighted by an LP so that no agent
  counts more than once, bound the joint optimum: 16.18 from clusters of four.  A
  partition is solved first, and the cover stops as soon as the gap is proven: the
  agents grouped by their interaction, the multipliers of the separation rows between
  them at the incumbent (:func:`polish`, which also re-optimises the incumbent with its
  faces fixed), so that the groups cut where the agents hardly constrain each other (on
  that benchmark {0-3} and {4-7}, the two that give the bound).  **Gluing** (:func:`glue`)
  the packing's cluster plans, repaired where they break a disjunction between
  clusters, gives the incumbent (there: the optimum, 16.21).  Clusters grow (4, 5, ...)
  with the neighbourhood search between them until the gap is proven.
- Pruning at incumbent (1 - gap): stopping with an empty queue proves the relative gap.
"""
from __future__ import annotations

import dataclasses
import enum
import heapq
import itertools
import time

import numpy as np
from scipy.optimize import linear_sum_assignment, linprog

from .errors import PlanInfeasible
from .miqp_model import Description, MIQPOptions, MIQPResult, splines_from
from .lagrange import lagrangian_bound
from .nodeqp import DualNodes, NodeSolver, NodeStatus, node_solver
from .workers import FORKED, one_blas_thread, pool as worker_pool

FEAS_TOL = 1e-5     # [m] a face "holds" when violated by at most this much


class SearchStatus(enum.StrEnum):
    """How a search ended; a str, so that a plan's info records the value ("optimal")."""

    OPTIMAL = "optimal"         # the queue emptied: the gap is proven
    TIMELIMIT = "timelimit"     # stopped at the time limit: the bound is proven, the gap may be open
    INCOMPLETE = "incomplete"   # the queue emptied but some node QPs failed (their parents' bounds kept)


@dataclasses.dataclass
class SearchResult:
    """One search (:meth:`Tree.search`): the best plan x (None: none found) and its cost
    (inf), the proven lower bound, the status, the time to the first plan [s] (nan: none,
    0: given), and how many node solves failed with the last one's solver status."""

    best: float
    x: np.ndarray | None
    bound: float
    status: SearchStatus
    t_first: float
    failed: int = 0
    why: str = ""


def disjunction_agents(desc: Description) -> list[frozenset]:
    """Per disjunction, the agents its rows involve (one: an obstacle, two: a separation)."""
    return [frozenset(q for face in faces for terms, _, _ in face for q, *_ in terms)
            for faces in desc.disjunctions]


class _ActiveFaces:
    """The rows of the faces of the active disjunctions (all when active is None), so that
    a search over a few agents checks only their disjunctions at every node.  face[f]: the
    global index of local face f; local disjunction j's faces are disj_start[j]:disj_start[j + 1]."""

    def __init__(self, faces, active=None):
        n_dis = len(faces.disj_start)
        js = np.arange(n_dis) if active is None else np.flatnonzero(active)
        f_end = np.r_[faces.disj_start[1:], len(faces.disj_of)].astype(int)
        self.face = np.concatenate([np.arange(faces.disj_start[j], f_end[j]) for j in js]).astype(int) \
            if len(js) else np.zeros(0, int)
        self.disj_start = np.r_[0, np.cumsum(f_end[js] - faces.disj_start[js])].astype(int)
        n_rows = faces.face_start[self.face + 1] - faces.face_start[self.face]
        self.face_start = np.r_[0, np.cumsum(n_rows)].astype(int)
        if active is None:
            self.F, self.fb = faces.F, faces.fb
        else:
            rows = np.concatenate([np.arange(faces.face_start[f], faces.face_start[f + 1]) for f in self.face]) \
                if len(self.face) else np.zeros(0, int)
            self.F, self.fb = faces.F[rows], faces.fb[rows]

    def violations(self, t):
        """(per disjunction its smallest face violation, per face its largest row violation) [m]."""
        viol = np.maximum.reduceat(np.maximum(self.F @ t - self.fb, 0.0), self.face_start[:-1])
        return np.minimum.reduceat(viol, self.disj_start[:-1]), viol


class Tree:
    """The search over a description's disjunctions, its node QPs solved by ``nodes``
    (:class:`.nodeqp.NodeSolver` of the full problem; a search over a restriction of it
    takes ``nodes=`` in :meth:`search`)."""

    def __init__(self, desc: Description, opt: MIQPOptions, nodes: NodeSolver):
        self.desc, self.opt, self.nodes = desc, opt, nodes
        self.nt = desc.n_t
        self.aidx = nodes.aidx
        self.faces = desc.faces()
        self.dis_agents = disjunction_agents(desc)
        self.n_nodes = 0

    def exact_cost(self, x):
        return float(x[:self.nt] @ x[:self.nt]) + self.desc.const

    def violations(self, x, active=None):
        """Per disjunction: the smallest violation among its faces [m] (0: satisfied), and
        per face its largest row violation."""
        worst, viol = self.faces.violations(x[:self.nt])
        if active is not None:
            worst = np.where(active, worst, 0.0)
        return worst, viol

    def _branch(self, x, sub: _ActiveFaces):
        """Children of the node at x ([change, ...]), or None when x satisfies every
        disjunction of ``sub``: a fractional assignment entry fixed to its nearer value
        first, then the other, else one child per face of the most violated disjunction,
        the least violated face first (the order a lazy dive follows)."""
        frac = {i: x[i] for i in self.aidx.values() if 1e-4 < x[i] < 1 - 1e-4}
        if frac:
            i = max(frac, key=lambda j: min(frac[j], 1 - frac[j]))
            return [("a", i, 1.0), ("a", i, 0.0)] if frac[i] >= 0.5 else [("a", i, 0.0), ("a", i, 1.0)]
        if not len(sub.fb):
            return None
        worst, viol = sub.violations(x[:self.nt])
        j = int(np.argmax(worst))
        if worst[j] <= FEAS_TOL:
            return None
        idx = np.arange(sub.disj_start[j], sub.disj_start[j + 1])
        return [("face", int(sub.face[f]), None) for f in idx[np.argsort(viol[idx], kind="stable")]]

    def search(self, *, nodes: NodeSolver | None = None, active=None, time_limit: float, gap: float,
               incumbent=None, t_start=None, verbose=False, tag="bnb"):
        """Best-bound search with plunging (module docstring) over ``nodes`` (default: the
        full problem) and the disjunctions ``active`` (default: all).  incumbent: (cost, x)
        or None.  Children are solved when created if ``nodes.eager``; else (lazy) a dive
        solves only the child it enters, the siblings wait keyed by their parent's cost, on
        a stack (depth first) until the first incumbent, then in the heap.  Returns a
        :class:`SearchResult`: OPTIMAL (the queue emptied: the gap is proven, unless nodes
        failed) or TIMELIMIT."""
        nodes = self.nodes if nodes is None else nodes
        eager = nodes.eager
        sub = _ActiveFaces(self.faces, active)
        t0 = time.perf_counter() if t_start is None else t_start
        deadline = time.perf_counter() + time_limit
        best, best_x = (np.inf, None) if incumbent is None else incumbent
        t_first = float("nan") if incumbent is None else 0.0
        heap, stack, tie, pruned = [], [], itertools.count(), np.inf
        failed, why = 0, ""
        cutoff = lambda: best - gap * abs(best)  # noqa: E731

        def solve(changes, warm, parent):
            """The node's result if solved; else None, its bound folded into ``pruned``."""
            nonlocal pruned, failed, why
            self.n_nodes += 1
            out = nodes.solve(changes, warm, cutoff())
            if out.status is NodeStatus.SOLVED:
                return out
            if out.status is NodeStatus.CUTOFF:      # its bound reached the cutoff, or infeasible
                pruned = min(pruned, out.cost)
            elif out.status is NodeStatus.FAILED:    # unknown: only the parent's bound is proven
                pruned, failed, why = min(pruned, parent), failed + 1, out.detail
            return None

        # open nodes: (key: a lower bound, tie, changes, its solution x or None (lazy), warm start)
        root = solve((), None, -np.inf)
        if root is not None:
            heapq.heappush(heap, (root.cost, next(tie), (), root.x, root.warm))
        status, current, last_print = SearchStatus.OPTIMAL, None, time.perf_counter()
        while heap or stack:
            if stack and np.isnan(t_first):                  # lazy: depth first to a first plan
                key, _, changes, x, y = stack.pop()
            else:
                for n in stack:
                    heapq.heappush(heap, n)
                stack.clear()
                if heap[0][0] >= cutoff():
                    pruned = min(pruned, heap[0][0])
                    heap.clear()
                    break
                key, _, changes, x, y = heapq.heappop(heap)
            cost = current = key
            if x is None:                                    # lazy: solved when taken
                out = solve(changes, y, key)
                if out is None:
                    current = None
                    continue
                cost = current = out.cost
                x, y = out.x, out.warm
            while True:                                      # plunge to a leaf
                if time.perf_counter() > deadline:
                    status = SearchStatus.TIMELIMIT
                    break
                if cost >= cutoff():
                    pruned = min(pruned, cost)
                    break
                kids = self._branch(x, sub)
                if kids is None:                             # all disjunctions hold
                    best, best_x = self.exact_cost(x), x
                    if np.isnan(t_first):
                        t_first = time.perf_counter() - t0
                    if verbose:
                        print(f"[{tag}] {time.perf_counter() - t0:7.2f} s  incumbent {best:.6g}  "
                              f"nodes {self.n_nodes}", flush=True)
                    break
                if eager:
                    done = []
                    for ch in kids:
                        out = solve(changes + (ch,), y, cost)
                        if out is not None:
                            done.append((out.cost, next(tie), changes + (ch,), out.x, out.warm))
                    if not done:
                        break
                    done.sort(key=lambda n: n[0])
                    for n in done[1:]:
                        heapq.heappush(heap, n)
                    cost, _, changes, x, y = done[0]
                else:
                    for ch in kids[:0:-1]:
                        n = (cost, next(tie), changes + (ch,), None, y)
                        stack.append(n) if np.isnan(t_first) else heapq.heappush(heap, n)
                    changes = changes + (kids[0],)
                    out = solve(changes, y, cost)
                    if out is None:
                        break
                    cost, x, y = out.cost, out.x, out.warm
                current = cost
            if status is SearchStatus.TIMELIMIT:
                break
            current = None
            if verbose and time.perf_counter() - last_print > 1.0:
                last_print = time.perf_counter()
                lb = min([best] + [h[0] for h in heap[:1]] + [s[0] for s in stack])
                print(f"[{tag}] {last_print - t0:7.2f} s  nodes {self.n_nodes}  open {len(heap) + len(stack)}  "
                      f"incumbent {best:.6g}  bound {lb:.6g}", flush=True)
        bound = min([best, pruned] + [h[0] for h in heap] + [s[0] for s in stack]
                    + ([current] if current is not None else []))
        if status is SearchStatus.TIMELIMIT and not heap and not stack and current is None:
            status = SearchStatus.OPTIMAL
        return SearchResult(best, best_x, bound, status, t_first, failed, why)


def _hungarian_fix(tree):
    """Assignment entries fixed to the Hungarian assignment on squared start-goal distances."""
    desc = tree.desc
    if not tree.aidx:
        return {}
    S = np.array([desc.agents[q].start for q in desc.free])
    rows, cols = linear_sum_assignment(((S[:, None] - desc.goals[None]) ** 2).sum(-1))
    chosen = {(desc.free[r], c) for r, c in zip(rows, cols)}
    return {i: float(k in chosen) for k, i in tree.aidx.items()}


def prioritised(tree, order=None, time_limit: float = 10.0, verbose=False, t_start=None):
    """Plan the agents one at a time in ``order`` (module docstring).  Returns (cost, x) of
    a plan satisfying every disjunction, or None if a stage found nothing in its share of
    ``time_limit`` [s]."""
    desc = tree.desc
    nq = len(desc.agents)
    order = list(range(nq)) if order is None else list(order)
    fix_a = _hungarian_fix(tree)
    fix_t, x, cost = {}, None, None
    deadline = time.perf_counter() + time_limit
    for i, q in enumerate(order):
        planned = set(order[:i + 1])
        active = np.array([q in A and A <= planned for A in tree.dis_agents], bool)
        left = deadline - time.perf_counter()
        r = tree.search(nodes=tree.nodes.restricted(fix_t, fix_a), active=active, gap=0.05, t_start=t_start,
                        time_limit=max(left / (nq - i), 0.05), verbose=verbose, tag=f"prio {desc.agents[q].name}")
        if r.x is None:
            return None
        x, cost = r.x, r.best
        for d in range(3):
            sl = desc.tslice[q][d]
            fix_t.update({j: float(x[j]) for j in range(sl.start, sl.stop)})
    return cost, x


def _agent_cols(desc, q):
    """Indices of agent q's reduced variables t (all three axes)."""
    return [j for d in range(3) for j in range(desc.tslice[q][d].start, desc.tslice[q][d].stop)]


def _neighbours(tree, x, size):
    """For each agent, itself and its size - 1 closest agents (mean horizontal distance
    between their paths x at the sample times), as sorted tuples."""
    desc = tree.desc
    p = np.einsum("qkdn,n->qkd", desc.R[:, :, :2], x[:tree.nt]) + desc.c[:, :, :2]
    near = np.linalg.norm(p[:, None] - p[None], axis=-1).mean(axis=-1)
    return [tuple(sorted(np.argsort(near[q], kind="stable")[:size].tolist())) for q in range(len(near))]


def improve(tree, inc, size=3, time_limit=10.0, verbose=False, t_start=None, floor=-np.inf, gap=0.0):
    """Large-neighbourhood search from the incumbent inc = (cost, x): re-plan each agent
    together with its size - 1 closest neighbours (mean horizontal distance between
    their incumbent paths at the sample times), the others fixed at the incumbent and the
    assignment kept, optimally in this same tree; keep every improvement; repeat rounds
    until one improves nothing, ``time_limit`` [s] is spent or the incumbent is within
    ``gap`` of the proven lower bound ``floor`` (nothing left to gain).  Returns (cost, x)."""
    desc = tree.desc
    nq = len(desc.agents)
    if nq <= size:
        return inc
    deadline = time.perf_counter() + time_limit
    cost, x = inc
    fix_a = {i: float(round(x[i])) for i in tree.aidx.values()}
    improved = True
    done = lambda: cost * (1 - gap) <= floor or time.perf_counter() >= deadline  # noqa: E731
    while improved and not done():
        improved = False
        for cluster in dict.fromkeys(_neighbours(tree, x, size)):
            if done():
                break
            left = deadline - time.perf_counter()
            fix_t = {j: float(x[j]) for r in range(nq) if r not in cluster for j in _agent_cols(desc, r)}
            r = tree.search(nodes=tree.nodes.restricted(fix_t, fix_a), gap=1e-4, incumbent=(cost, x), t_start=t_start,
                            time_limit=min(left, time_limit / nq), verbose=False)
            if r.best < cost * (1 - 1e-4):          # a round that gains less ends the search
                cost, x, improved = r.best, r.x, True
                if verbose:
                    print(f"[lns] {time.perf_counter() - t_start:7.2f} s  incumbent {cost:.6g} "
                          f"(agents {sorted(cluster)} re-planned)", flush=True)
    return cost, x


def _agent_costs(tree, x):
    """Each agent's share of the cost ||t||^2 + const of plan x."""
    desc = tree.desc
    return np.array([float(x[c] @ x[c]) + sum(b.const for b in desc.bases[q])
                     for q, c in enumerate(_agent_cols(desc, q) for q in range(len(desc.agents)))])


def _faces_of(tree, x):
    """The node (changes) that selects, for every disjunction, the face plan x satisfies
    with the most slack."""
    faces = tree.faces
    raw = np.maximum.reduceat(faces.F @ x[:tree.nt] - faces.fb, faces.face_start[:-1])
    ends = np.r_[faces.disj_start[1:], len(faces.disj_of)]
    return tuple(("face", int(a + np.argmin(raw[a:e])), None) for a, e in zip(faces.disj_start, ends))


def polish(tree, inc):
    """The incumbent inc = (cost, x) re-optimised with its faces fixed (one node QP: every
    disjunction keeps the face x satisfies with the most slack, so the result is feasible
    and no dearer), and the pairwise interaction of its agents: (inc, W), W (nq, nq) the
    multipliers of the separation rows between each pair at that QP's optimum (the cost
    per metre the pair imposes on each other), or None for a node solver that does not
    report them (OSQP).  Measured on the 8-vehicle benchmark's prioritised plan: 20.35 ->
    19.44, and W zero between the two middle vehicles (the weak link of the cover)."""
    if not len(tree.faces.fb):
        return inc, None
    fix_a = {i: float(round(inc[1][i])) for i in tree.aidx.values()}     # the assignment kept
    nodes = tree.nodes.restricted({}, fix_a) if fix_a else tree.nodes
    r = nodes.solve(_faces_of(tree, inc[1]))
    if r.status is NodeStatus.SOLVED and r.cost < inc[0]:
        worst, _ = tree.violations(r.x)
        if worst.max() <= FEAS_TOL:
            inc = (tree.exact_cost(r.x), r.x)
    if r.status is not NodeStatus.SOLVED or not isinstance(nodes, DualNodes):
        return inc, None
    pool = nodes.pool
    nq = len(tree.desc.agents)
    W = np.zeros((nq, nq))
    faces = tree.faces
    for row, lam in zip(*r.warm):
        loc = int(row) - pool.face0
        if 0 <= loc < len(faces.fb):
            A = sorted(tree.dis_agents[faces.disj_of[np.searchsorted(faces.face_start, loc, "right") - 1]])
            if len(A) == 2:
                W[A[0], A[1]] += lam
                W[A[1], A[0]] += lam
    return inc, W


def _partition(W, size):
    """Agents grouped (agglomeratively, the pair of groups with the largest interaction
    W between them merged first, no group over ``size``) so that the interaction left
    between groups is small; the groups of more than one agent, as sorted tuples."""
    groups = [[q] for q in range(len(W))]
    while True:
        best, pair = 0.0, None
        for a in range(len(groups)):
            for b in range(a + 1, len(groups)):
                if len(groups[a]) + len(groups[b]) <= size:
                    w = W[np.ix_(groups[a], groups[b])].sum()
                    if w > best:
                        best, pair = w, (a, b)
        if pair is None:
            return [tuple(sorted(g)) for g in groups if len(g) > 1]
        a, b = pair
        groups[a] += groups.pop(b)


def _cover_order(clusters, excess, partition=None):
    """Clusters in the order the cover solves them: every agent alone first (cheap, and
    the reference of ``excess``), then a disjoint packing of the larger ones (the
    ``partition`` if given, else greedily by ``excess``: C -> the incumbent's cost over C
    above its agents' lone optima, what solving C together can gain at most), then the
    rest by excess."""
    ones = [C for C in clusters if len(C) == 1]
    rest = sorted((C for C in clusters if len(C) > 1), key=lambda C: -excess[C])
    if partition is not None:
        packed = list(partition)
    else:
        packed, used = [], set()
        for C in rest:
            if not used & set(C):
                packed.append(C)
                used |= set(C)
    return ones, packed, [C for C in rest if C not in packed]


def _solve_cluster(tree, x, C, deadline, t_start, gap=1e-3):
    """Cluster C of the cover alone (:func:`cover_bound`), searched to the relative
    ``gap`` until ``deadline``: (bound, plan x, best cost, status), costs over C's agents
    only."""
    desc = tree.desc
    nq = len(desc.agents)
    const = np.array([sum(b.const for b in desc.bases[q]) for q in range(nq)])
    fix_t = {j: 0.0 for r in range(nq) if r not in C for j in _agent_cols(desc, r)}
    active = np.array([A <= set(C) for A in tree.dis_agents], bool)
    xc = x.copy()                      # the incumbent's cluster part: feasible here, a cutoff
    xc[list(fix_t)] = 0.0
    r = tree.search(nodes=tree.nodes.restricted(fix_t, {}), active=active, gap=gap, t_start=t_start,
                    time_limit=deadline - time.perf_counter(), verbose=False, incumbent=(tree.exact_cost(xc), xc))
    off = const[list(C)].sum() - const.sum()
    return r.bound + off, r.x, r.best + off, r.status


@dataclasses.dataclass
class Cover:
    """A cover bound (:func:`cover_bound`): the bound, the clusters solved (tuples of
    agents), their bounds, their LP weights and their best plans x (the others at t = 0)."""

    bound: float
    clusters: list
    bounds: list
    weights: np.ndarray
    plans: list


def _cluster_in_worker(x, C, time_left, gap):
    return _solve_cluster(FORKED["tree"], x, C, time.perf_counter() + time_left, time.perf_counter(), gap)


def cover_bound(tree, x, size=4, time_limit=10.0, verbose=False, t_start=None, cache=None, stop=None,
                interaction=None, gap=1e-3, workers=1) -> Cover:
    """Decomposition lower bound on the joint optimum (fixed goals only).

    Dropping every constraint between a cluster C of agents and the rest leaves a smaller
    MIQP whose optimum LB(C) is at most the joint optimum's cost over C.  So for weights
    w_C >= 0 with sum_{C containing q} w_C <= 1 for every agent q, sum_C w_C LB(C) is a
    lower bound (costs are non-negative).  Clusters: every agent with its size - 1 closest
    neighbours on the incumbent x, and every agent alone; each solved in this same tree
    (the others' coordinates fixed at their own unconstrained optimum, t = 0, and their
    disjunctions off; the incumbent's part over C, feasible there, as the cutoff) to its
    proven bound (one cut short by the time limit still gives a bound), in the order of
    :func:`_cover_order` (a disjoint packing first, the groups of :func:`_partition` by
    ``interaction`` (W of :func:`polish`) if given: one partition of the agents is often
    enough); the weights by an LP (scipy's HiGHS) over the clusters bounded in
    ``time_limit`` [s], recomputed after every cluster.  ``cache`` (a dict, shared across
    calls on one tree) keeps the clusters already solved to their ``gap``; the clusters of
    more than one agent are solved by ``workers`` processes (:func:`.workers.pool`) in the
    same order; ``stop(cover)``, if
    given, is asked after every cluster once the packing is solved (the :class:`Cover` so
    far) and ends the cover when it returns true.  Returns the :class:`Cover` (its plans
    for :func:`glue`)."""
    desc = tree.desc
    nq = len(desc.agents)
    cache = {} if cache is None else cache
    share = _agent_costs(tree, x)
    partition = None if interaction is None else _partition(interaction, size)
    clusters = set(_neighbours(tree, x, size)) | {(q,) for q in range(nq)} | set(partition or ())
    deadline = time.perf_counter() + time_limit
    done, lbs, plans, bound, weights = [], [], [], -np.inf, np.zeros(0)

    def lp():
        A = np.zeros((nq, len(done)))
        for i, C in enumerate(done):
            A[list(C), i] = 1.0
        sol = linprog(-np.array(lbs), A_ub=A, b_ub=np.ones(nq), bounds=(0, None), method="highs")
        return (-sol.fun, sol.x) if sol.status == 0 else (-np.inf, np.zeros(len(done)))

    def take(C, res):
        """Record cluster C's result; True when the cover should stop."""
        nonlocal bound, weights
        lb, xc, best, status = res
        if status is SearchStatus.OPTIMAL:
            cache[C] = res
        done.append(C), lbs.append(lb), plans.append(xc)
        if verbose:
            print(f"[cover] {time.perf_counter() - t_start:7.2f} s  cluster {list(C)}  bound {lb:.6g}  "
                  f"incumbent {best:.6g}  {status}", flush=True)
        bound, weights = lp()
        return stop is not None and len(done) >= n_partition and stop(Cover(bound, done, lbs, weights, plans))

    ones = sorted(C for C in clusters if len(C) == 1)
    n_partition = np.inf
    for C in ones:
        if time.perf_counter() >= deadline:
            break
        take(C, cache.get(C) or _solve_cluster(tree, x, C, deadline, t_start, gap))
    if len(done) == len(ones):
        solo = dict(zip(done, lbs))
        excess = {C: share[list(C)].sum() - sum(solo[(q,)] for q in C) for C in clusters}
        _, packed, rest = _cover_order(clusters, excess, partition)
        n_partition = len(ones) + len(packed)
        queue = [C for C in packed + rest if C in cache or time.perf_counter() < deadline]
        pool = worker_pool(workers, tree=tree)
        try:
            futs = {}                       # cluster -> its search in a worker, at most two ahead
            for k, C in enumerate(queue):
                if pool is not None:
                    for D in queue[k:k + 2]:
                        if D not in cache and D not in futs:
                            futs[D] = pool.apply_async(_cluster_in_worker, (x, D, deadline - time.perf_counter(), gap))
                    res = cache.get(C) or futs.pop(C).get()
                else:
                    if C not in cache and time.perf_counter() >= deadline:
                        break
                    res = cache.get(C) or _solve_cluster(tree, x, C, deadline, t_start, gap)
                if take(C, res):
                    break
        finally:
            if pool is not None:
                pool.terminate()
                pool.join()
    if verbose:
        print(f"[cover] {time.perf_counter() - t_start:7.2f} s  bound {bound:.6g} from {len(done)} clusters "
              f"of up to {max(map(len, done), default=0)} agents", flush=True)
    return Cover(bound, done, lbs, weights, plans)


def glue(tree, inc, cover: Cover, time_limit=10.0, verbose=False, t_start=None, gap=1e-3):
    """A plan from the cover's cluster plans (:func:`cover_bound`): every
    cluster of LP weight above 1/2 (they are disjoint) contributes its agents' plans, the
    others their single-agent plans; where the glued plan breaks a disjunction between
    clusters, the agents involved and their two closest neighbours are re-planned
    together, the rest fixed at the glued plan (the cover's plans are optimal for their
    clusters alone, so this often lands where the neighbourhood search from the
    prioritised plan does not; the repair is a search to the relative ``gap`` for at most
    ``time_limit`` [s]).  Returns the better of that plan and the incumbent inc = (cost, x)."""
    desc = tree.desc
    nq = len(desc.agents)
    x = np.zeros_like(inc[1])
    owner = {}
    for C, w, xc in sorted(zip(cover.clusters, cover.weights, cover.plans), key=lambda c: -len(c[0])):
        if xc is None or not (w > 0.5 or len(C) == 1):
            continue
        for q in C:
            if q not in owner:
                owner[q] = C
                cols = _agent_cols(desc, q)
                x[cols] = xc[cols]
    if len(owner) < nq:
        return inc
    x[tree.nt:] = inc[1][tree.nt:]
    worst, _ = tree.violations(x)
    broken = {q for j in np.flatnonzero(worst > FEAS_TOL) for q in tree.dis_agents[j]}
    if not broken:
        cost = tree.exact_cost(x)
        return (cost, x) if cost < inc[0] else inc
    near = _neighbours(tree, x, 3)
    free = set().union(*(near[q] for q in broken))
    fix_t = {j: float(x[j]) for r in range(nq) if r not in free for j in _agent_cols(desc, r)}
    fix_a = {i: float(round(x[i])) for i in tree.aidx.values()}
    active = np.array([bool(A & free) for A in tree.dis_agents], bool)
    r = tree.search(nodes=tree.nodes.restricted(fix_t, fix_a), active=active, gap=gap, incumbent=inc,
                    t_start=t_start, time_limit=time_limit, verbose=False)
    if verbose:
        print(f"[glue] {time.perf_counter() - t_start:7.2f} s  agents {sorted(free)} re-planned: "
              f"{r.best:.6g} (incumbent {inc[0]:.6g})", flush=True)
    return (r.best, r.x) if r.best < inc[0] else inc


def _decompose(tree, inc, opt: MIQPOptions, t0: float, trace: list, lagrange_trace: list):
    """Improve the incumbent inc and bound the optimum before the joint tree, until the
    gap is proven or the time limit is spent (what is left goes to the joint tree).
    Returns (inc, bound).

    Fixed goals: cover bounds (:func:`cover_bound`) of clusters of 4, 5, ... agents.  In
    each round the incumbent is first polished (:func:`polish`, which also gives the
    interaction that picks the cover's partition); as soon as the cover's partition is
    solved, the incumbent is replaced by the glued cluster plans (:func:`glue`) if they
    are cheaper; then a neighbourhood search of that size (:func:`improve`) runs if the
    gap is still open.
    No neighbourhood search precedes the first cover: measured on the 8-vehicle
    benchmark, the glued plans of the first cover reach the optimum (16.21, from the
    prioritised 20.35), which the search from the prioritised plan approaches only after
    its whole share of the time (16.37 in 11 s).  With ``opt.bound = "lagrange"``, a
    gap still open after the first round goes to the Lagrangian decomposition of
    :mod:`.lagrange` (overlapping clusters, the constraints between them kept) for the
    time left.  Goal assignment (no cover bound): the neighbourhood search alone, for a
    quarter of the time limit.  ``trace`` receives (t [s], bound, incumbent) as they
    change, ``lagrange_trace`` (t [s], the Lagrangian bound alone) after each of its
    evaluations."""
    deadline = t0 + opt.time_limit
    floor = -np.inf
    if tree.desc.free:
        return improve(tree, inc, time_limit=opt.time_limit / 4, verbose=opt.verbose, t_start=t0), floor
    cache = {}
    for size in range(4, len(tree.desc.agents)):
        left = deadline - time.perf_counter()
        if left <= 0 or floor >= inc[0] * (1 - opt.gap):
            break
        glued = False
        inc, W = polish(tree, inc)

        def stop(cover):
            nonlocal inc, glued
            trace.append((time.perf_counter() - t0, max(floor, cover.bound), inc[0]))
            if not glued and cover.bound < inc[0] * (1 - opt.gap):
                inc = glue(tree, inc, cover, time_limit=(deadline - time.perf_counter()) / 4, verbose=opt.verbose,
                           t_start=t0, gap=opt.gap)
                glued = True
            return cover.bound >= inc[0] * (1 - opt.gap)

        cover = cover_bound(tree, inc[1], size, time_limit=left / 2, verbose=opt.verbose, t_start=t0,
                            cache=cache, stop=stop, interaction=W, gap=opt.gap / 4, workers=opt.workers)
        floor = max(floor, cover.bound)
        if not glued and floor < inc[0] * (1 - opt.gap) and cover.clusters:
            inc = glue(tree, inc, cover, time_limit=(deadline - time.perf_counter()) / 4, verbose=opt.verbose,
                       t_start=t0, gap=opt.gap)
        trace.append((time.perf_counter() - t0, floor, inc[0]))
        if floor < inc[0] * (1 - opt.gap):
            inc = improve(tree, inc, size, time_limit=(deadline - time.perf_counter()) / 3,
                          verbose=opt.verbose, t_start=t0, floor=floor, gap=opt.gap)
            trace.append((time.perf_counter() - t0, floor, inc[0]))
        if opt.bound == "lagrange" and floor < inc[0] * (1 - opt.gap) and deadline > time.perf_counter():
            def step(t, bound):
                trace.append((t, max(floor, bound), inc[0]))
                lagrange_trace.append((t, bound))

            inc, W = polish(tree, inc)
            lag = lagrangian_bound(tree, inc, W, time_limit=deadline - time.perf_counter(), gap=opt.gap,
                                   verbose=opt.verbose, t_start=t0, workers=opt.workers, on_step=step)
            floor = max(floor, lag.bound)
            break
    return inc, floor


def solve_bnb(desc: Description, opt: MIQPOptions) -> MIQPResult:
    """Solve the description ``desc`` (:func:`.miqp_model.describe`); blocks up to
    opt.time_limit.  Raises PlanInfeasible when no feasible plan was found.  BLAS runs
    on one thread meanwhile (:mod:`.workers`)."""
    with one_blas_thread():
        return _solve_bnb(desc, opt)


def _solve_bnb(desc: Description, opt: MIQPOptions) -> MIQPResult:
    t0 = time.perf_counter()
    if opt.bound not in ("cover", "lagrange"):
        raise ValueError(f"MIQPOptions.bound: {opt.bound!r} is not cover or lagrange")
    n_obst = sum(len(A) == 1 for A in disjunction_agents(desc))
    name = opt.node_solver
    if name == "auto":                              # goal assignment alone: OSQP nodes
        name = "osqp" if desc.free and not n_obst else "dual"
    tree = Tree(desc, opt, node_solver(name, desc))
    inc, t_inc = None, float("nan")
    if len(desc.agents) > 1 and n_obst:             # obstacles: the joint dive alone struggles
        starts = np.array([a.start for a in desc.agents])
        nq = len(starts)
        # middle out first (the agents with the most neighbours claim their paths first:
        # in the window scenario the given order leaves no slot for the last group), given, reversed
        orders = [list(np.argsort(np.linalg.norm(starts - starts.mean(0), axis=1), kind="stable")),
                  list(range(nq)), list(range(nq))[::-1]]
        orders = [o for i, o in enumerate(orders) if o not in orders[:i]]
        # with a cover to follow, the first plan found is enough: the cover's glued plans
        # replace it (measured on the 8-vehicle benchmark: the other two orders give 29.3
        # and 32.9 against middle out's 20.35, for 0.6 s more); else the best of the three
        covered = opt.decompose and not desc.free and len(desc.agents) > 4
        for o in orders:
            r = prioritised(tree, o, time_limit=opt.time_limit / (2 * len(orders)), verbose=opt.verbose, t_start=t0)
            if r is not None and (inc is None or r[0] < inc[0]):
                inc = r
                t_inc = time.perf_counter() - t0 if np.isnan(t_inc) else t_inc
            if inc is not None and covered:
                break
        if inc is not None and opt.verbose:
            print(f"[bnb] {time.perf_counter() - t0:7.2f} s  prioritised incumbent {inc[0]:.6g}", flush=True)
    floor, trace, lagrange_trace = -np.inf, [], []
    if inc is not None:
        trace.append((time.perf_counter() - t0, -np.inf, inc[0]))
    if inc is not None and opt.decompose:
        inc, floor = _decompose(tree, inc, opt, t0, trace, lagrange_trace)
    if inc is not None and floor >= inc[0] * (1 - opt.gap):     # proven without the joint tree
        r = SearchResult(inc[0], inc[1], floor, SearchStatus.OPTIMAL, t_inc)
    else:
        r = tree.search(time_limit=max(opt.time_limit - (time.perf_counter() - t0), 0.0), gap=opt.gap,
                        incumbent=inc, t_start=t0, verbose=opt.verbose)
        r.bound = max(r.bound, floor)
    t_solve = time.perf_counter() - t0
    detail = ""
    if r.failed and r.status is SearchStatus.OPTIMAL:   # the queue emptied, but not every node was solved
        r.status, detail = SearchStatus.INCOMPLETE, f"{r.failed} node QPs failed, last: {r.why}"
    if r.x is None:
        raise PlanInfeasible("MIQP (branch and bound): no feasible plan found",
                             "infeasible" if r.status is SearchStatus.OPTIMAL else str(r.status))
    best, best_x = r.best, r.x
    gap = (best - r.bound) / max(abs(best), 1e-12)
    assignment = [next((g for (qq, g), i in tree.aidx.items() if qq == q and best_x[i] > 0.5), None)
                  for q in range(len(desc.agents))]
    t_first = t_inc if inc is not None else r.t_first
    trace.append((t_solve, r.bound, best))
    return MIQPResult(splines_from(desc, best_x[:desc.n_t], opt), assignment, best, r.bound, gap,
                      r.status, t_first, t_solve, len(tree.faces.disj_of), desc.times, detail=detail,
                      nodes=tree.n_nodes, trace=trace, lagrange_trace=lagrange_trace)
