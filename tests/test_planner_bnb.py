"""The one branch-and-bound tree with either node QP solver (planner/bnb.py, planner/nodeqp.py)."""
import numpy as np
import pytest

from microswarm.planner.miqp import solve_miqp
from microswarm.planner.miqp_model import Agent, MIQPOptions, describe
from microswarm.planner.nodeqp import DualNodes, NodeStatus, OSQPNodes

ROOM = (np.array([-3, -3, 0.0]), np.array([3, 3, 2.5]))
HALF = np.array([0.125, 0.125, 0.15])

# Two vehicles whose goals are listed crosswise, a pillar across both straight lines.
# The optimum needs every part of a node solver: the face rows (without them the plan is
# the obstacle-free one, 28 % cheaper), the assignment rows and their branching (the
# labelled assignment crosses the vehicles over), the separation faces (both detours
# want the same side of the pillar) and the cost (any feasible detour is dearer).
STARTS = [np.array([-1.5, -0.4, 1.0]), np.array([-1.5, 0.4, 1.0])]
GOALS = np.array([[1.5, 0.4, 1.0], [1.5, -0.4, 1.0]])
PILLAR = [(np.array([-0.3, -0.5, 0]), np.array([0.3, 0.5, 2.5]))]
KW = dict(room=ROOM, goals=GOALS, safety=0.35, duration=6)


def _agents():
    return [Agent(str(i), s, None, HALF) for i, s in enumerate(STARTS)]


@pytest.mark.parametrize("node_solver", ["dual", "osqp"])
def test_both_node_solvers_reach_the_scip_optimum(node_solver):
    """GIVEN the pillar fixture above (obstacle faces eq. 13-14, separation eq. 15, goal
    assignment eq. 16-17 all needed by the optimum) and its optimum proven by SCIP (an
    independent branch and bound on the same model, gap 1e-4, status optimal)
    WHEN the one tree solves it with the dense dual active-set or the OSQP node QPs, with
    the pillar and without it
    THEN it proves the same optimum: status optimal within its 1e-4 gap, cost within rel
    1e-3 of SCIP's, its bound not above SCIP's cost (+1e-3), the same assignment [1, 0];
    and SCIP's plan costs over 1.2 times this solver's obstacle-free one (the faces
    matter)."""
    scip = solve_miqp(_agents(), obstacles=PILLAR, options=MIQPOptions(gap=1e-4, backend="scip"), **KW)
    free = solve_miqp(_agents(), options=MIQPOptions(gap=1e-4, node_solver=node_solver), **KW)
    res = solve_miqp(_agents(), obstacles=PILLAR, options=MIQPOptions(gap=1e-4, node_solver=node_solver), **KW)
    assert scip.status == "optimal" and scip.cost > 1.2 * free.cost
    assert res.status == "optimal" and res.gap <= 1e-4 * (1 + 1e-9)
    assert res.cost == pytest.approx(scip.cost, rel=1e-3)
    assert res.bound <= scip.cost * (1 + 1e-3)
    assert res.assignment == scip.assignment == [1, 0]


def test_node_solvers_agree_on_a_restricted_node():
    """GIVEN the pillar fixture with the goals fixed (each vehicle to the goal beside it),
    vehicle 1's coordinates fixed at 0 (its own unconstrained plan: the kind of restriction
    prioritised planning and the cover bound search in) and, of vehicle 0's most violated
    obstacle disjunction at the root, each face selected in turn
    WHEN both node solvers solve those nodes
    THEN that disjunction is violated at the root by more than 0.05 m; on every face both
    solvers agree on whether the node solves, and where it does they return the same cost
    (rel 1e-4) and point (1e-3) in the shared layout x = [t, a], the fixed coordinates at
    their values, the selected face's rows holding (1e-5), and a cost above the root's
    (the face was violated there, so a solver ignoring it cannot pass); at least two faces
    solve (the pillar can be passed on either side)."""
    agents = [Agent(str(i), s, GOALS[1 - i], HALF) for i, s in enumerate(STARTS)]
    desc = describe(agents, obstacles=PILLAR, options=MIQPOptions(), room=ROOM, safety=0.35, duration=6)
    fix_t = {j: 0.0 for d in range(3) for j in range(desc.tslice[1][d].start, desc.tslice[1][d].stop)}
    solvers = [cls(desc).restricted(fix_t, {}) for cls in (DualNodes, OSQPNodes)]
    faces = desc.faces()
    root = solvers[0].solve(())
    worst, _ = faces.violations(root.x[:desc.n_t])
    mine = [j for j, faces_j in enumerate(desc.disjunctions)
            if {q for face in faces_j for terms, _, _ in face for q, *_ in terms} == {0}]
    j = max(mine, key=lambda j: worst[j])
    assert worst[j] > 0.05
    solved = 0
    for f in np.flatnonzero(faces.disj_of == j):
        dual, osqp_ = (s.solve((("face", int(f), None),)) for s in solvers)
        assert (dual.status is NodeStatus.SOLVED) == (osqp_.status is NodeStatus.SOLVED)
        if dual.status is not NodeStatus.SOLVED:
            continue
        solved += 1
        assert dual.cost == pytest.approx(osqp_.cost, rel=1e-4) and dual.cost > root.cost
        assert np.allclose(dual.x, osqp_.x, atol=1e-3)
        for o in (dual, osqp_):
            assert np.allclose(o.x[sorted(fix_t)], 0.0, atol=1e-6)
            assert (faces.F[faces.rows(f)] @ o.x[:desc.n_t] - faces.fb[faces.rows(f)]).max() <= 1e-5
    assert solved >= 2          # the pillar can be passed on either side


def test_node_solvers_agree_on_an_assignment_fixed_against_the_relaxation():
    """GIVEN the pillar fixture's description with its goal set, whose root relaxation
    assigns each vehicle the goal beside it, and the node that fixes the crosswise
    (labelled) assignment instead, by branching changes
    WHEN both node solvers solve the root and that node
    THEN both solvers index the assignment columns alike and both roots pick the same
    integral assignment (each vehicle to the goal beside it); on the node both solve,
    return the fixed (crosswise) assignment and the same cost (rel 1e-4), over 1.05 times
    either root's (a solver ignoring the fixes returns the root's)."""
    desc = describe(_agents(), obstacles=PILLAR, options=MIQPOptions(), **KW)
    solvers = [DualNodes(desc), OSQPNodes(desc)]
    aidx = solvers[0].aidx
    assert aidx == solvers[1].aidx
    roots = [s.solve(()) for s in solvers]
    cols = [aidx[(0, 0)], aidx[(0, 1)], aidx[(1, 0)], aidx[(1, 1)]]
    for r in roots:
        assert np.allclose(r.x[cols], [0, 1, 1, 0], atol=1e-4)
    node = (("a", aidx[(0, 0)], 1.0), ("a", aidx[(1, 1)], 1.0))
    dual, osqp_ = (s.solve(node, r.warm) for s, r in zip(solvers, roots))
    assert dual.status is osqp_.status is NodeStatus.SOLVED
    for o in (dual, osqp_):
        assert np.allclose(o.x[cols], [1, 0, 0, 1], atol=1e-4)
    assert dual.cost == pytest.approx(osqp_.cost, rel=1e-4)
    assert dual.cost > 1.05 * max(r.cost for r in roots)      # 7 % dearer


def test_unknown_node_solver_is_refused():
    """GIVEN a node solver name that is neither auto, dual nor osqp
    WHEN the branch and bound is asked to use it
    THEN it raises ValueError naming the option (node_solver)."""
    with pytest.raises(ValueError, match="node_solver"):
        solve_miqp(_agents(), obstacles=PILLAR, options=MIQPOptions(node_solver="simplex"), **KW)


def test_cover_bound_and_glue_against_the_joint_optimum():
    """GIVEN four vehicles 0.4 m apart crossing between the benchmark's two pillars (fixed
    goals: each must detour and the detours crowd each other), the joint tree's proven
    optimum (decompose=False, gap 1e-4) and a prioritised plan
    WHEN the cover bound of clusters of three is computed from the prioritised plan, once
    in full and once told to stop as soon as its disjoint packing is solved, glue builds
    a plan from the full cover's cluster plans, and the prioritised plan is polished
    THEN both bounds are at most the joint optimum (a cluster's constant or cost counted
    wrongly lifts them above it) and the full one exceeds the sum of the vehicles' lone
    optima by over 5 % of the optimum (the clusters' interactions count: a cover of
    lone vehicles cannot pass); the stopped cover solved every vehicle alone and then
    only disjoint clusters; the glued plan satisfies every disjunction and costs at least
    the optimum and at most the prioritised plan; so does the prioritised plan polished
    (its faces kept, one QP), whose interaction W is symmetric, non-negative and not all
    zero (the detours crowd each other), and pairing the vehicles by it gives disjoint
    pairs that interact."""
    from microswarm.planner import bnb
    from microswarm.planner.nodeqp import node_solver

    pillars = [(np.array([-0.6, -0.9, 0]), np.array([-0.2, 0.1, 2.5])),
               (np.array([0.4, -0.1, 0]), np.array([0.8, 0.9, 2.5]))]
    agents = [Agent(str(i), np.array([-2.2, y, 1.0]), np.array([2.2, y, 1.0]), HALF)
              for i, y in enumerate([-0.6, -0.2, 0.2, 0.6])]
    kw = dict(room=ROOM, obstacles=pillars, safety=0.35, duration=8)
    joint = solve_miqp(agents, options=MIQPOptions(time_limit=120, gap=1e-4, decompose=False), **kw)
    assert joint.status == "optimal"
    opt = MIQPOptions()
    desc = describe(agents, options=opt, **kw)
    tree = bnb.Tree(desc, opt, node_solver("dual", desc))
    inc = bnb.prioritised(tree, time_limit=30)
    full = bnb.cover_bound(tree, inc[1], 3, time_limit=60, t_start=0.0)
    stopped = bnb.cover_bound(tree, inc[1], 3, time_limit=60, t_start=0.0, stop=lambda c: True)
    lone = sum(lb for C, lb in zip(full.clusters, full.bounds) if len(C) == 1)
    assert max(full.bound, stopped.bound) <= joint.cost * (1 + 1e-9)
    assert full.bound > lone + 0.05 * joint.cost
    larger = [C for C in stopped.clusters if len(C) > 1]
    assert sorted(C for C in stopped.clusters if len(C) == 1) == [(q,) for q in range(4)]
    assert larger and len({q for C in larger for q in C}) == sum(map(len, larger))
    cost, x = bnb.glue(tree, inc, full, time_limit=30, t_start=0.0)
    worst, _ = tree.violations(x)
    assert worst.max() <= bnb.FEAS_TOL
    assert joint.cost * (1 - 1e-4) <= cost <= inc[0] * (1 + 1e-12)
    (cost, x), W = bnb.polish(tree, inc)
    worst, _ = tree.violations(x)
    assert worst.max() <= bnb.FEAS_TOL
    assert joint.cost * (1 - 1e-4) <= cost <= inc[0] * (1 + 1e-12)
    assert np.allclose(W, W.T) and W.min() >= 0 and W.sum() > 0
    pairs = bnb._partition(W, 2)
    assert pairs and all(W[C] > 0 for C in pairs) and len({q for C in pairs for q in C}) == 2 * len(pairs)
