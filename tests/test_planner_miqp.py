"""MIQP constraint families (eq. 13-17): each changes the plan where it must, and holds."""
import numpy as np
import pytest

from microswarm.planner.check import check_plan
from microswarm.planner.errors import PlanInfeasible
from microswarm.planner.miqp import Agent, MIQPOptions, solve_miqp
from microswarm.planner.planning import hungarian, _vehicle_plans

ROOM = (np.array([-3, -3, 0.0]), np.array([3, 3, 2.5]))
HALF = np.array([0.125, 0.125, 0.15])
PRISM = 2 * HALF
OPT = MIQPOptions(segments=4, n_k=5, time_limit=30)


def _check(res, obstacles=(), safety=0.35):
    plans = _vehicle_plans(res.splines, [[(i + 1, np.zeros(3))] for i in range(len(res.splines))])
    return check_plan([p.sysid for p in plans], [p.to_reference() for p in plans], room=ROOM,
                      obstacles=obstacles, prism=PRISM, safety=safety)


def test_obstacle_forces_detour():
    """GIVEN one vehicle flying (-2, 0) -> (2, 0) at z = 1 and a full-height pillar across
    that straight line (y from -0.5 to 0.4, so one side is shorter)
    WHEN the MIQP is solved without the pillar and with it (eq. 13-14: the prism off at
    least one face at every sample time)
    THEN the obstacle-free plan fails the sampled check against the pillar (the fixture
    really blocks the line), and the plan with it costs over 5 % more, is proven within
    the 1 % gap and passes the sampled check."""
    a = [Agent("1", np.array([-2, 0, 1.0]), np.array([2, 0, 1.0]), HALF)]
    obs = [(np.array([-0.3, -0.5, 0]), np.array([0.3, 0.4, 2.5]))]
    free = solve_miqp(a, room=ROOM, safety=0.35, duration=6, options=OPT)
    assert not _check(free, obs).ok
    res = solve_miqp(a, room=ROOM, obstacles=obs, safety=0.35, duration=6, options=OPT)
    assert res.cost > 1.05 * free.cost and res.gap <= 0.01
    assert _check(res, obs).ok


def test_separation_forces_vehicles_apart():
    """GIVEN two vehicles swapping ends of a 3 m line, so that without eq. 15 their
    straight plans meet in the middle
    WHEN the MIQP is solved with safety distance 0 (and margin 0) and with 0.35 m
    THEN without separation the plans come within 0.05 m (the fixture needs eq. 15), and
    with it the plan costs more, passes the sampled check and keeps the horizontal
    (Chebyshev, eq. 15) separation at or above 0.35 m at every checked instant."""
    a = [Agent("1", np.array([-1.5, 0, 1.0]), np.array([1.5, 0, 1.0]), HALF),
         Agent("2", np.array([1.5, 0, 1.0]), np.array([-1.5, 0, 1.0]), HALF)]
    none = solve_miqp(a, room=ROOM, safety=0.0, duration=6, options=MIQPOptions(margin=0.0))
    assert _check(none).min_separation < 0.05
    res = solve_miqp(a, room=ROOM, safety=0.35, duration=6, options=OPT)
    assert res.cost > none.cost
    chk = _check(res)
    assert chk.ok and chk.min_separation >= 0.35


def test_goal_assignment_finds_known_optimum():
    """GIVEN two vehicles and two goals listed crosswise, so that the labelled assignment
    (vehicle i -> goal i) sends both diagonally across the room
    WHEN the MIQP assigns the goals (eq. 16-17) and, for comparison, plans the labelled
    assignment with fixed goals
    THEN it assigns each vehicle the goal beside it ([1, 0]), the labelled plan costs over
    1.5 times as much, and the assignment and cost (rel 1e-3) equal the independent
    optimum: Hungarian assignment on squared distances plus straight-line min-snap."""
    starts = [np.array([-1.5, -1.5, 1.0]), np.array([-1.5, 1.5, 1.0])]
    goals = np.array([[1.5, 1.5, 1.0], [1.5, -1.5, 1.0]])
    a = [Agent(str(i), s, None, HALF) for i, s in enumerate(starts)]
    res = solve_miqp(a, room=ROOM, goals=goals, safety=0.35, duration=6, options=OPT)
    labelled = solve_miqp([Agent(str(i), s, g, HALF) for i, (s, g) in enumerate(zip(starts, goals))],
                          room=ROOM, safety=0.35, duration=6, options=OPT)
    assert res.assignment == [1, 0]
    assert labelled.cost > 1.5 * res.cost
    _, asg, h_cost = hungarian(a, goals, 6.0)
    assert asg == [1, 0] and res.cost == pytest.approx(h_cost, rel=1e-3)


def test_more_vehicles_than_goals_with_scip():
    """GIVEN three vehicles in a column (y = -1, 0, 1) and a single goal level with the
    middle one (more vehicles than goals, which always goes to SCIP)
    WHEN the MIQP assigns the goal (eq. 16-17 with n_g < n_q)
    THEN exactly one vehicle is assigned, and it is the middle (nearest) one."""
    a = [Agent(str(i), np.array([-1.5, y, 1.0]), None, HALF) for i, y in enumerate((-1.0, 0.0, 1.0))]
    goals = np.array([[1.5, 0.0, 1.0]])
    res = solve_miqp(a, room=ROOM, goals=goals, safety=0.35, duration=6, options=OPT)
    assert sum(g is not None for g in res.assignment) == 1 and res.assignment[1] == 0


def test_bnb_and_scip_agree():
    """GIVEN two vehicles crossing diagonally around a central pillar, so the optimum needs
    both obstacle (eq. 13-14) and separation (eq. 15) disjunctions
    WHEN the project's branch and bound and SCIP (an independent MIQP solver on the same
    model) solve it, each to a 1e-4 gap
    THEN their costs agree within rel 1e-3."""
    a = [Agent("1", np.array([-2, -0.5, 1.0]), np.array([2, 0.5, 1.0]), HALF),
         Agent("2", np.array([-2, 0.5, 1.0]), np.array([2, -0.5, 1.0]), HALF)]
    obs = [(np.array([-0.3, -0.3, 0]), np.array([0.3, 0.3, 2.5]))]
    kw = dict(room=ROOM, obstacles=obs, safety=0.35, duration=6)
    b = solve_miqp(a, options=MIQPOptions(gap=1e-4), **kw)
    s = solve_miqp(a, options=MIQPOptions(gap=1e-4, backend="scip"), **kw)
    assert b.cost == pytest.approx(s.cost, rel=1e-3)


def test_wall_is_jumped_between_samples_unless_chords_hold():
    """GIVEN a closed wall (0.2 m thick) across the whole room between start and goal
    WHEN the MIQP is solved with chords="none" (eq. 14 at each sample on its own, as in
    the paper) and with the default chords (consecutive samples on one face)
    THEN with single samples it returns a plan that jumps the wall between two samples
    and the sampled check reports an obstacle violation, and with chords it raises
    PlanInfeasible, no feasible plan."""
    a = [Agent("1", np.array([-2, 0, 1.0]), np.array([2, 0, 1.0]), HALF)]
    wall = [(np.array([-0.1, -3, 0]), np.array([0.1, 3, 2.5]))]
    samples = MIQPOptions(segments=4, n_k=5, time_limit=30, chords="none")
    res = solve_miqp(a, room=ROOM, obstacles=wall, safety=0.35, duration=6, options=samples)
    chk = _check(res, wall)
    assert not chk.ok and chk.violations[0].kind == "obstacle"
    # with chords (consecutive samples on one face) the wall is impassable
    with pytest.raises(PlanInfeasible, match="no feasible plan"):
        solve_miqp(a, room=ROOM, obstacles=wall, safety=0.35, duration=6, options=OPT)


def test_chords_stop_corner_cutting():
    """GIVEN a pillar whose corner lies across the straight line (-2, -1) -> (2, 1), and
    samples far apart (2 segments, n_k = 2): single samples can put one point on each side
    of the corner and the path between them clips it
    WHEN the MIQP is solved with chords="none" and with the default chords
    THEN without chords the plan fails the sampled check, and with them the same coarse
    samples give a plan that passes it and costs more."""
    a = [Agent("1", np.array([-2, -1.0, 1.0]), np.array([2, 1.0, 1.0]), HALF)]
    pillar = [(np.array([-0.5, -0.2, 0]), np.array([1.5, 2.5, 2.5]))]
    coarse = dict(segments=2, n_k=2, time_limit=30)
    cut = solve_miqp(a, room=ROOM, obstacles=pillar, safety=0.35, duration=6,
                     options=MIQPOptions(chords="none", **coarse))
    assert not _check(cut, pillar).ok
    # with chords the same coarse samples give a clear path
    res = solve_miqp(a, room=ROOM, obstacles=pillar, safety=0.35, duration=6, options=MIQPOptions(**coarse))
    assert _check(res, pillar).ok and res.cost > cut.cost


def test_obstacle_filling_the_room_raises():
    """GIVEN an obstacle 1 m larger than the room on every side (start and goal inside it)
    WHEN the MIQP is solved
    THEN it raises PlanInfeasible instead of returning a plan."""
    a = [Agent("1", np.array([-2, 0, 1.0]), np.array([2, 0, 1.0]), HALF)]
    with pytest.raises(PlanInfeasible):
        solve_miqp(a, room=ROOM, obstacles=[(ROOM[0] - 1, ROOM[1] + 1)], safety=0.35, duration=6, options=OPT)


def test_cover_bound_agrees_with_the_joint_tree():
    """GIVEN five vehicles crossing the room between two pillars (fixed goals), spread so
    that the joint tree alone proves its optimum within its 60 s limit
    WHEN it is solved by the joint tree alone (decompose=False) and with the decomposition
    (neighbourhood search, cluster-cover bound), both to a 1e-3 gap
    THEN the joint tree proves its 1e-3 gap; neither result's bound exceeds the other's
    cost (a cover bound above the joint tree's plan would be invalid); the costs agree
    within rel 2e-3; and the decomposed plan has no obstacle violation in the sampled
    check."""
    obs = [(np.array([-0.6, -0.9, 0]), np.array([-0.2, 0.1, 2.5])),
           (np.array([0.4, -0.1, 0]), np.array([0.8, 0.9, 2.5]))]
    a = [Agent(str(i), np.array([-2.2, y, 1.0]), np.array([2.2, y, 1.0]), HALF)
         for i, y in enumerate(np.linspace(-1.4, 1.4, 5))]
    kw = dict(room=ROOM, obstacles=obs, safety=0.35, duration=8)
    joint = solve_miqp(a, options=MIQPOptions(time_limit=60, gap=1e-3, decompose=False), **kw)
    assert joint.gap <= 1e-3 * (1 + 1e-9)
    res = solve_miqp(a, options=MIQPOptions(time_limit=60, gap=1e-3), **kw)
    assert res.bound <= joint.cost * (1 + 1e-9) and joint.bound <= res.cost * (1 + 1e-9)
    assert res.cost == pytest.approx(joint.cost, rel=2e-3)
    # (obstacles hold on chords; separation between samples is the planner's refinement's job)
    assert not [v for v in _check(res, obs).violations if v.kind == "obstacle"]
