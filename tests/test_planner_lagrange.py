"""The Lagrangian decomposition bound of the MIQP (planner/lagrange.py) and the typed
results of the branch and bound (planner/bnb.py, planner/nodeqp.py)."""
import dataclasses
import json

import numpy as np
import pytest

from microswarm.planner import bnb, lagrange
from microswarm.planner.miqp import solve_miqp
from microswarm.planner.miqp_model import Agent, MIQPOptions, describe
from microswarm.planner.nodeqp import NodeStatus, node_solver

ROOM = (np.array([-3, -3, 0.0]), np.array([3, 3, 2.5]))
HALF = np.array([0.125, 0.125, 0.15])
PILLAR = [(np.array([-0.25, -0.3, 0]), np.array([0.25, 0.3, 2.5]))]
KW = dict(room=ROOM, obstacles=PILLAR, safety=0.35, duration=6)
PAIRS = [(0, 1), (1, 2)]


def _chain(ys):
    """Vehicles crossing the pillar side by side at y = ys: the middle one's detour pushes
    its neighbours, and theirs the next (a chain of pairwise separations)."""
    return [Agent(str(i), np.array([-2.0, y, 1.0]), np.array([2.0, y, 1.0]), HALF) for i, y in enumerate(ys)]


def _tree(agents, opt):
    desc = describe(agents, options=opt, **KW)
    return bnb.Tree(desc, opt, node_solver("dual", desc))


def test_a_tilted_cluster_is_the_shifted_cost():
    """GIVEN the three-vehicle chain's description, cluster (0, 1) cut out of it, random
    positive cost shares w and multipliers mu per column, and a plan t of the cluster
    (its part of a prioritised plan)
    WHEN the cluster is rewritten for the shifted origin s = sqrt(w) (t + mu / (2 w))
    THEN its cost ||s||^2 + const equals sum w (||t||^2 + const_q) + mu . t evaluated
    directly (rel 1e-9), its sample positions equal the joint description's at t, and
    every face's row values (F s - fb) equal the untilted ones (F t - fb) (1e-9): the
    cluster's MIQP is the same problem with a linear term, not a different one."""
    opt = MIQPOptions()
    tree = _tree(_chain([-0.35, 0.05, 0.45]), opt)
    desc = tree.desc
    cost, x = bnb.prioritised(tree, time_limit=30)
    sub, cols = lagrange.subdescription(desc, (0, 1))
    rng = np.random.default_rng(3)
    w = rng.uniform(0.2, 1.0, len(cols))
    own = lagrange.agent_of_columns(desc)[cols]
    for q in (0, 1):                                   # one share per agent
        w[own == q] = w[own == q][0]
    mu = rng.normal(0.0, 0.5, len(cols))
    t = x[cols]
    tl = lagrange.tilted(sub, w, mu)
    s = np.sqrt(w) * (t + mu / (2 * w))
    const = {q: sum(b.const for b in desc.bases[q]) for q in (0, 1)}
    direct = float(np.sum(w * t * t) + mu @ t + sum(w[own == q][0] * const[q] for q in (0, 1)))
    assert float(s @ s) + tl.const == pytest.approx(direct, rel=1e-9)
    joint_pos = np.einsum("qkdn,n->qkd", desc.R[:2], x[:desc.n_t]) + desc.c[:2]
    assert np.allclose(np.einsum("qkdn,n->qkd", tl.R, s) + tl.c, joint_pos, atol=1e-9)
    f, ft = sub.faces(), tl.faces()
    assert len(f.fb) > 100
    assert np.allclose(ft.F @ s - ft.fb, f.F @ t - f.fb, atol=1e-9)


@pytest.mark.parametrize("workers", [1, 2])
def test_lagrangian_bound_keeps_the_chain(workers):
    """GIVEN three vehicles side by side crossing one pillar (a chain: the middle one's
    detour crowds both neighbours), their joint optimum proven by the joint tree (gap
    1e-4, no decomposition; that tree is checked against SCIP in test_planner_bnb.py and
    in the next test) and a prioritised plan
    WHEN the Lagrangian bound is maximised over the overlapping pairs (0, 1), (1, 2) (the
    copies of vehicle 1 tied by multipliers; in this process or in two worker processes),
    and the cover bound of clusters of two is computed from the same plan (it drops the
    constraints between its clusters)
    THEN the Lagrangian bound is at most the optimum (rel 1e-6: a cost share, constant or
    shift counted wrongly lifts it above) and within 0.1 % of it, it rose from its first
    evaluation by over 2 % of the optimum (the multipliers do the work), and it closes
    over 90 % of the gap that the pair cover leaves (over 2 % of the optimum): the
    constraints between the pairs are kept."""
    agents = _chain([-0.35, 0.05, 0.45])
    joint = solve_miqp(agents, options=MIQPOptions(time_limit=120, gap=1e-4, decompose=False), **KW)
    assert joint.status == bnb.SearchStatus.OPTIMAL
    opt = MIQPOptions()
    tree = _tree(agents, opt)
    inc = bnb.prioritised(tree, time_limit=30)
    r = lagrange.lagrangian_bound(tree, inc, None, clusters=PAIRS, time_limit=15, gap=1e-4, workers=workers)
    cover = bnb.cover_bound(tree, inc[1], 2, time_limit=30, t_start=0.0)
    assert r.bound <= joint.cost * (1 + 1e-6)
    assert r.bound >= joint.cost * (1 - 1e-3)
    assert r.bound > r.trace[0][1] + 0.02 * joint.cost
    assert joint.cost - cover.bound > 0.02 * joint.cost
    assert joint.cost - r.bound < 0.1 * (joint.cost - cover.bound)


def test_lagrangian_bound_below_the_scip_optimum():
    """GIVEN the three-vehicle chain on a coarser model (2 segments, 3 samples each: 112
    disjunct faces, small enough for SCIP), its optimum proven by SCIP (an independent
    MIQP solver, gap 1e-4) and agreeing with the joint tree's (rel 1e-4)
    WHEN the Lagrangian bound is maximised over the pairs (0, 1), (1, 2) from a
    prioritised plan
    THEN it is at most SCIP's optimum (rel 1e-6) and above 0.9 of it (a bound of zero or
    of the lone vehicles cannot pass: their optima sum to under 0.9 of it)."""
    agents = _chain([-0.35, 0.05, 0.45])
    opt = MIQPOptions(segments=2, n_k=3)
    scip = solve_miqp(agents, options=dataclasses.replace(opt, backend="scip", gap=1e-4, time_limit=120), **KW)
    joint = solve_miqp(agents, options=dataclasses.replace(opt, gap=1e-4, decompose=False), **KW)
    assert scip.status in ("optimal", "gaplimit")
    assert joint.cost == pytest.approx(scip.cost, rel=1e-4)
    tree = _tree(agents, opt)
    inc = bnb.prioritised(tree, time_limit=30)
    r = lagrange.lagrangian_bound(tree, inc, None, clusters=PAIRS, time_limit=10, gap=1e-4, workers=1)
    lone = bnb.cover_bound(tree, inc[1], 1, time_limit=10, t_start=0.0)
    assert r.bound <= scip.cost * (1 + 1e-6)
    assert lone.bound < 0.9 * scip.cost < r.bound


def test_typed_results_of_the_branch_and_bound():
    """GIVEN the three-vehicle chain (fixed goals, one pillar)
    WHEN the branch and bound solves it to 1e-4, its
    joint tree searches it directly, its root node QP is solved, and an unknown bound is
    asked for
    THEN the result's status is SearchStatus.OPTIMAL, a str that a plan's JSON records as
    "optimal" (the plan file unchanged), its trace is (time, bound, incumbent) rising in
    time and ending at the result's own bound and cost, and it counts its node QPs; the
    search returns a SearchResult whose best equals its plan's exact cost; the node
    returns NodeStatus.SOLVED with a cost at most the optimum; the unknown bound is a
    ValueError naming MIQPOptions.bound."""
    agents = _chain([-0.35, 0.05, 0.45])
    res = solve_miqp(agents, options=MIQPOptions(gap=1e-4, time_limit=60), **KW)
    assert res.status is bnb.SearchStatus.OPTIMAL and isinstance(res.status, str)
    assert json.loads(json.dumps({"status": res.status})) == {"status": "optimal"}
    ts = [t for t, _, _ in res.trace]
    assert ts == sorted(ts) and res.trace[-1][1:] == (res.bound, res.cost)
    assert res.nodes > 0 and res.detail == ""
    opt = MIQPOptions()
    tree = _tree(agents, opt)
    sr = tree.search(time_limit=30, gap=1e-4)
    assert isinstance(sr, bnb.SearchResult) and sr.status is bnb.SearchStatus.OPTIMAL
    assert sr.best == pytest.approx(tree.exact_cost(sr.x), rel=1e-12)
    root = tree.nodes.solve(())
    assert root.status is NodeStatus.SOLVED and root.cost <= res.cost
    with pytest.raises(ValueError, match="MIQPOptions.bound"):
        solve_miqp(agents, options=MIQPOptions(bound="simplex"), **KW)
