"""From a scenario to a checked plan: fast path, MIQP, groups, sub-regions, team paths.

World ENU [m], times [s].  ``plan_scenario`` blocks while it solves (up to the scenario's
time limit per MIQP and refinement) and always returns a Plan: one that fails its sampled
check carries ``check.ok = false`` and its violations, which ``fly`` refuses.  ``progress``
(a :class:`.summary.Progress`, or None) is told each stage as it begins and ends.
"""
from __future__ import annotations

import time

import numpy as np
from scipy.optimize import linear_sum_assignment

from .check import check_plan
from .errors import PlanInfeasible
from .minsnap import Spline, min_snap
from .miqp import solve_miqp
from .miqp_model import Agent, MIQPOptions
from .plan import Plan, VehiclePlan
from .scenario import Scenario
from .team import figure_eight


def hungarian(agents, goals, duration: float, degree: int = 7, derivative: int = 4):
    """Goal assignment without obstacles (fast path): linear_sum_assignment on squared
    distances [m^2], then a rest-to-rest straight-line min-snap per agent.  Returns
    (splines, assignment, total eq. 12 cost)."""
    S = np.array([a.start for a in agents])
    G = np.asarray(goals, float)
    rows, cols = linear_sum_assignment(((S[:, None] - G[None]) ** 2).sum(-1))
    goal_of = dict(zip(rows, cols))
    splines, assignment = [], []
    for q, a in enumerate(agents):
        g = G[goal_of[q]] if q in goal_of else a.start
        splines.append(min_snap([0.0, duration], np.array([a.start, g]), degree=degree, derivative=derivative))
        assignment.append(int(goal_of[q]) if q in goal_of else None)
    return splines, assignment, float(sum(s.cost for s in splines))


def _agents(scn: Scenario):
    half = scn.prism / 2
    out, members = [], []
    for v in scn.vehicles:
        out.append(Agent(f"vehicle {v.id}", v.start, v.goal, half, waypoints=v.waypoints))
        members.append([(v.id, np.zeros(3))])
    for g in scn.groups:                                   # eq. 10: one rigid body
        out.append(Agent(f"group {g.name}", g.start, g.goal, half, np.abs(g.offsets).max(axis=0)))
        members.append(list(zip(g.vehicles, g.offsets)))
    return out, members


def _vehicle_plans(splines, members):
    plans = []
    for sp, mem in zip(splines, members):
        c = sp.tau_coeffs()
        for vid, off in mem:
            cv = c.copy()
            cv[:, -1, :] += off                            # r_q = r_group + offset (eq. 10)
            plans.append(VehiclePlan(int(vid), sp.breaks.copy(), cv, np.zeros((len(cv), 1))))
    return sorted(plans, key=lambda p: p.sysid)


def _options(scn):
    o = scn.options
    return MIQPOptions(o["segments"], o["n_k"], o["degree"], o["derivative"], None, o["time_limit"], o["gap"],
                       o["verbose"], o["backend"], o["margin"], o["chords"])


def _check(scn, plans, t0=None, t1=None):
    return check_plan([p.sysid for p in plans], [p.to_reference() for p in plans], room=scn.room,
                      obstacles=scn.obstacles, prism=scn.prism, safety=scn.safety, rate=scn.options["check_rate"],
                      tolerance=scn.options["tolerance"], t0=t0, t1=t1)


class _Quiet:
    """A progress that says nothing (plan_scenario without one)."""

    def stage(self, text: str) -> None:
        pass

    def done(self, text: str) -> None:
        pass


def _field(res, name, default=None):
    """A field of the MIQP's result, whether it comes as a typed result or as a dict."""
    return res.get(name, default) if isinstance(res, dict) else getattr(res, name, default)


def _solve(scn, agents, members, room, goals, info, progress=None, where=""):
    """Fast path or MIQP, then the sampled check with refinement (extra constraint times
    at the worst instant of every violation, up to max_refinements re-solves)."""
    progress = progress or _Quiet()
    progress.stage(f"{where}min-snap QPs of {len(agents)} agents")
    free = [a for a in agents if a.goal is None]
    if not free and len(agents) == 1 and not scn.obstacles:       # plain eq. 12 through waypoints
        a = agents[0]
        times = np.array([0.0] + [t for t, _ in a.waypoints] + [scn.duration])
        pts = np.array([a.start] + [p for _, p in a.waypoints] + [a.goal])
        sp = min_snap(times, pts, degree=scn.options["degree"], derivative=scn.options["derivative"])
        info.update(solver="minsnap", cost=sp.cost)
        return [sp], _check(scn, _vehicle_plans([sp], members))
    if free and len(free) == len(agents):
        sp, asg, cost = hungarian(agents, goals, scn.duration, scn.options["degree"], scn.options["derivative"])
        info["hungarian_cost"] = cost
        simple = not scn.obstacles and not any(a.waypoints or a.spread.any() for a in agents)
        if scn.options["solver"] == "hungarian" or (scn.options["solver"] == "auto" and simple):
            plans = _vehicle_plans(sp, members)
            chk = _check(scn, plans)
            if chk.ok or scn.options["solver"] == "hungarian":
                info.update(solver="hungarian", cost=cost, assignment=asg)
                return sp, chk
    extra = []
    most = scn.options["max_refinements"] + 1
    for it in range(most):
        progress.stage(f"{where}MIQP of {len(agents)} agents, solve {it + 1} of at most {most} "
                       f"(stops at a {100 * scn.options['gap']:g} % gap or {scn.options['time_limit']:g} s)")
        res = solve_miqp(agents, room=room, obstacles=scn.obstacles, goals=goals, safety=scn.safety,
                         duration=scn.duration, options=_options(scn), extra_times=extra)
        splines = _field(res, "splines")
        chk = _check(scn, _vehicle_plans(splines, members))
        info.update(solver=f"miqp/{scn.options['backend']}", cost=_field(res, "cost"), bound=_field(res, "bound"),
                    gap=_field(res, "gap"), status=_field(res, "status"), t_first_s=_field(res, "t_first"),
                    t_solve_s=_field(res, "t_solve"), binaries=_field(res, "n_binaries"),
                    sample_times=len(_field(res, "sample_times", ())), refinements=it,
                    assignment=_field(res, "assignment"))
        gap = info["gap"]
        said = (f"{where}MIQP solve {it + 1}: cost {info['cost']:.4g}, "
                + (f"gap {100 * gap:.1f} %" if gap is not None and np.isfinite(gap) else "gap unknown")
                + f", {info['t_solve_s']:.2f} s; ")
        if chk.ok:
            progress.done(said + "sampled check ok")
            break
        more = [t for v in chk.violations for t in (v.t_from, v.t_worst, v.t_to)]
        progress.done(said + f"sampled check: {len(chk.violations)} violations"
                      + (f", re-solving with {len(more)} more sample times" if it + 1 < most else ""))
        extra += more
    return splines, chk


def _transform_candidates(r0, r1):
    """Isometries taking region r0 onto r1: mirror across their shared plane and the half
    turn about the vertical axis through the centre of their union.  (A, b): p' = A p + b."""
    (lo0, hi0), (lo1, hi1) = r0, r1
    c = (np.minimum(lo0, lo1) + np.maximum(hi0, hi1)) / 2
    out = []
    for d in (0, 1):
        A = np.eye(3)
        A[d, d] = -1
        out.append((A, 2 * c * (np.arange(3) == d)))
    A = np.diag([-1.0, -1.0, 1.0])
    out.append((A, 2 * c * np.array([1, 1, 0])))
    return [(A, b) for A, b in out if np.allclose(np.sort(A @ lo0 + b), np.sort(A @ lo0 + b))
            and np.allclose(np.minimum(A @ lo0 + b, A @ hi0 + b), lo1) and np.allclose(np.maximum(A @ lo0 + b, A @ hi0 + b), hi1)]


def _same_set(P, Q, tol=1e-6):
    if len(P) != len(Q):
        return None
    if not len(P):
        return []
    d = np.linalg.norm(P[:, None] - Q[None], axis=-1)
    r, c = linear_sum_assignment(d)
    return list(c) if d[r, c].max() < tol else None


def _inside(p, box):
    return bool(np.all(p >= box[0] - 1e-9) and np.all(p <= box[1] + 1e-9))


def plan_scenario(scn: Scenario, progress=None) -> Plan:
    """Plan the scenario (blocks) and return the checked plan; ``progress`` hears each stage."""
    progress = progress or _Quiet()
    t0 = time.perf_counter()
    info = {}
    if scn.team is not None:
        params = {k: v for k, v in scn.team.items() if k != "type"}
        if scn.team.get("type") != "figure_eight":
            from microswarm.errors import ConfigError
            raise ConfigError(scn.file, "team.type", "only \"figure_eight\" is implemented")
        progress.stage("team figure eight: time-separated paths")
        plans, tinfo = figure_eight(**params)
        progress.stage("sampled check")
        info.update(solver="team/figure_eight", **tinfo)
        chk = _check(scn, plans)
        info["plan_time_s"] = time.perf_counter() - t0
        ok = chk.ok and tinfo["crossing_min_gap_s"] > 0
        return Plan(plans, dict(chk.to_json(), ok=ok), info)
    agents, members = _agents(scn)
    goals = scn.goals
    if not scn.regions:
        splines, chk = _solve(scn, agents, members, scn.room, goals, info, progress)
    else:
        splines = [None] * len(agents)
        solved = []                                        # (region, agent idx, goals, splines)
        info.update(solver="regions", regions=[])          # each region's solver in its entry
        for r, box in enumerate(scn.regions):
            idx = [q for q, a in enumerate(agents) if _inside(a.start, box)]
            G = np.array([g for g in (goals if goals is not None else []) if _inside(g, box)]).reshape(-1, 3)
            starts = np.array([agents[q].start for q in idx]).reshape(-1, 3)
            mirrored = False
            for rr, (box0, idx0, G0, sp0) in enumerate(solved):
                for A, b in _transform_candidates(box0, box):
                    m_start = _same_set(np.array([agents[q].start for q in idx0]) @ A.T + b, starts)
                    if m_start is None or _same_set(G0 @ A.T + b, G) is None:
                        continue
                    obst_in = lambda bx: [o for o in scn.obstacles if np.all(o[0] < bx[1]) and np.all(o[1] > bx[0])]  # noqa: E731
                    if obst_in(box0) or obst_in(box):
                        continue
                    for i, q0 in enumerate(idx0):          # solved once, mirrored (paper 6.5.2)
                        a = sp0[i].a @ A.T
                        a[:, 0, :] += b
                        splines[idx[m_start[i]]] = Spline(sp0[i].breaks, a, sp0[i].cost)
                    info["regions"].append({"region": r, "mirrored_from": rr})
                    mirrored = True
                    break
                if mirrored:
                    break
            if mirrored:
                continue
            sub = {}
            sp, _ = _solve(scn, [agents[q] for q in idx], [members[q] for q in idx], box, G, sub, progress,
                           f"region {r + 1} of {len(scn.regions)}: ")
            info["regions"].append(dict(region=r, **sub))
            for i, q in enumerate(idx):
                splines[q] = sp[i]
            solved.append((box, idx, G, sp))
        if any(s is None for s in splines):
            raise PlanInfeasible("some vehicles start outside every region", "model")
        chk = None
    progress.stage("sampled check of the whole plan")
    plans = _vehicle_plans(splines, members)
    chk = _check(scn, plans)
    info["total_cost"] = float(sum(s.cost for s in splines))
    info["plan_time_s"] = time.perf_counter() - t0
    return Plan(plans, chk.to_json(), _jsonable(info))


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x
