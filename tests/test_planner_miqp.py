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
    # GIVEN a pillar across the straight line; the straight plan hits it, the MIQP's does not
    a = [Agent("1", np.array([-2, 0, 1.0]), np.array([2, 0, 1.0]), HALF)]
    obs = [(np.array([-0.3, -0.5, 0]), np.array([0.3, 0.4, 2.5]))]
    free = solve_miqp(a, room=ROOM, safety=0.35, duration=6, options=OPT)
    assert not _check(free, obs).ok
    res = solve_miqp(a, room=ROOM, obstacles=obs, safety=0.35, duration=6, options=OPT)
    assert res.cost > 1.05 * free.cost and res.gap <= 0.01
    assert _check(res, obs).ok


def test_separation_forces_vehicles_apart():
    # GIVEN two vehicles swapping ends of a line: without eq. 15 they meet in the middle
    a = [Agent("1", np.array([-1.5, 0, 1.0]), np.array([1.5, 0, 1.0]), HALF),
         Agent("2", np.array([1.5, 0, 1.0]), np.array([-1.5, 0, 1.0]), HALF)]
    none = solve_miqp(a, room=ROOM, safety=0.0, duration=6, options=MIQPOptions(margin=0.0))
    assert _check(none).min_separation < 0.05
    res = solve_miqp(a, room=ROOM, safety=0.35, duration=6, options=OPT)
    assert res.cost > none.cost
    chk = _check(res)
    assert chk.ok and chk.min_separation >= 0.35


def test_goal_assignment_finds_known_optimum():
    # GIVEN goals listed crosswise, the labelled assignment (i -> goal i) crosses the room;
    # THEN the MIQP assigns each vehicle the goal beside it, at the Hungarian cost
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
    a = [Agent(str(i), np.array([-1.5, y, 1.0]), None, HALF) for i, y in enumerate((-1.0, 0.0, 1.0))]
    goals = np.array([[1.5, 0.0, 1.0]])
    res = solve_miqp(a, room=ROOM, goals=goals, safety=0.35, duration=6, options=OPT)
    assert sum(g is not None for g in res.assignment) == 1 and res.assignment[1] == 0


def test_bnb_and_scip_agree():
    a = [Agent("1", np.array([-2, -0.5, 1.0]), np.array([2, 0.5, 1.0]), HALF),
         Agent("2", np.array([-2, 0.5, 1.0]), np.array([2, -0.5, 1.0]), HALF)]
    obs = [(np.array([-0.3, -0.3, 0]), np.array([0.3, 0.3, 2.5]))]
    kw = dict(room=ROOM, obstacles=obs, safety=0.35, duration=6)
    b = solve_miqp(a, options=MIQPOptions(gap=1e-4), **kw)
    s = solve_miqp(a, options=MIQPOptions(gap=1e-4, backend="scip"), **kw)
    assert b.cost == pytest.approx(s.cost, rel=1e-3)


def test_wall_is_jumped_between_samples_unless_chords_hold():
    # GIVEN a closed wall across the room: eq. 14 at single samples lets the path "pass" it
    # between two samples, and the sampled check is what catches that
    a = [Agent("1", np.array([-2, 0, 1.0]), np.array([2, 0, 1.0]), HALF)]
    wall = [(np.array([-0.1, -3, 0]), np.array([0.1, 3, 2.5]))]
    samples = MIQPOptions(segments=4, n_k=5, time_limit=30, chords="none")
    res = solve_miqp(a, room=ROOM, obstacles=wall, safety=0.35, duration=6, options=samples)
    chk = _check(res, wall)
    assert not chk.ok and chk.violations[0].kind == "obstacle"
    # THEN with chords (consecutive samples on one face) the wall is proven impassable
    with pytest.raises(PlanInfeasible, match="no feasible plan"):
        solve_miqp(a, room=ROOM, obstacles=wall, safety=0.35, duration=6, options=OPT)


def test_chords_stop_corner_cutting():
    # GIVEN a pillar whose corner lies across the straight line, samples far apart: single
    # samples put one point on each side and the path between them clips the corner
    a = [Agent("1", np.array([-2, -1.0, 1.0]), np.array([2, 1.0, 1.0]), HALF)]
    pillar = [(np.array([-0.5, -0.2, 0]), np.array([1.5, 2.5, 2.5]))]
    coarse = dict(segments=2, n_k=2, time_limit=30)
    cut = solve_miqp(a, room=ROOM, obstacles=pillar, safety=0.35, duration=6,
                     options=MIQPOptions(chords="none", **coarse))
    assert not _check(cut, pillar).ok
    # THEN with chords the same coarse samples give a clear path
    res = solve_miqp(a, room=ROOM, obstacles=pillar, safety=0.35, duration=6, options=MIQPOptions(**coarse))
    assert _check(res, pillar).ok and res.cost > cut.cost


def test_obstacle_filling_the_room_raises():
    a = [Agent("1", np.array([-2, 0, 1.0]), np.array([2, 0, 1.0]), HALF)]
    with pytest.raises(PlanInfeasible):
        solve_miqp(a, room=ROOM, obstacles=[(ROOM[0] - 1, ROOM[1] + 1)], safety=0.35, duration=6, options=OPT)


def test_cover_bound_agrees_with_the_joint_tree():
    # GIVEN five vehicles crossing between two pillars, spread so that the joint tree alone
    # proves its optimum: the decomposition (neighbourhood search, cluster-cover bound)
    # must reach the same optimum and never bound above the joint tree's plan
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
