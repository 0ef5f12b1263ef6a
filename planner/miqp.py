"""Multi-vehicle trajectories as one MIQP (paper 5.4.2-5.4.4, eq. 12-17): the entry point.

World ENU [m], times [s].  :func:`solve_miqp` builds the description of
:mod:`.miqp_model` (the formulation and its choices are documented there) and solves it
by the branch and bound of :mod:`.bnb` (``MIQPOptions.backend = "bnb"``, the default,
with fixed goals or at least as many goals as agents) or by SCIP (``"scip"``, and for more
agents than goals): the variables t, one epigraph s_i >= t_i^2 per term (separable terms
give SCIP's LP outer approximation far tighter cuts than one epigraph of the whole
quadratic form), explicit sample positions, one binary per face with big-M rows.

The model types are re-exported here (``from microswarm.planner.miqp import Agent,
MIQPOptions, solve_miqp``).
"""
from __future__ import annotations

import time

import numpy as np
from pyscipopt import SCIP_EVENTTYPE, Eventhdlr, Model, quicksum

from .bnb import solve_bnb
from .errors import PlanInfeasible
from .miqp_model import Agent, Description, MIQPOptions, MIQPResult, describe, splines_from

__all__ = ["Agent", "MIQPOptions", "MIQPResult", "solve_miqp"]


class _Progress(Eventhdlr):
    def __init__(self, t0: float, verbose: bool):
        self.t0, self.verbose, self.t_first = t0, verbose, float("nan")

    def eventinit(self):
        self.model.catchEvent(SCIP_EVENTTYPE.BESTSOLFOUND, self)

    def eventexec(self, event):
        t = time.perf_counter() - self.t0
        if np.isnan(self.t_first):
            self.t_first = t
        if self.verbose:
            m = self.model
            print(f"[miqp] {t:7.2f} s  incumbent {m.getSolObjVal(m.getBestSol()):.6g}  "
                  f"bound {m.getDualbound():.6g}", flush=True)


def solve_miqp(agents: list[Agent], *, room, obstacles=(), goals=None, safety: float,
               duration: float, options: MIQPOptions | None = None, extra_times=()) -> MIQPResult:
    """Plan all agents together (blocks up to ``options.time_limit``).

    room (lo (3,), hi (3,)) [m]; obstacles [(lo, hi)] boxes [m]; goals (G, 3) [m] for the
    agents whose goal is None; safety: horizontal distance d of eq. 15 [m]; duration [s].
    ``options.backend`` "bnb" (default: :mod:`.bnb`; node QPs by ``options.node_solver``)
    or "scip"; more agents than goals always go to SCIP.
    Raises PlanInfeasible (with the solver's status) when no feasible plan was found.
    """
    opt = options or MIQPOptions()
    desc = describe(agents, room=room, obstacles=obstacles, goals=goals, safety=safety,
                    duration=duration, options=opt, extra_times=extra_times)
    if opt.backend == "bnb" and len(desc.free) <= (0 if desc.goals is None else len(desc.goals)):
        return solve_bnb(desc, opt)
    return _solve_scip(desc, opt)


def _solve_scip(desc: Description, opt: MIQPOptions) -> MIQPResult:
    """SCIP's branch and bound on the description (sum-of-squares objective, per-row big-M)."""
    lo, hi = desc.room
    m = Model("microswarm-miqp")
    m.hideOutput(not opt.verbose)
    m.setParam("limits/time", opt.time_limit)
    m.setParam("limits/gap", opt.gap)
    m.setParam("display/freq", 1000)
    t = [m.addVar(f"t{i}", lb=None) for i in range(desc.n_t)]
    s = [m.addVar(f"s{i}", lb=0.0) for i in range(desc.n_t)]
    for ti, si in zip(t, s):
        m.addCons(ti * ti <= si)
    m.setObjective(quicksum(s) + desc.const, "minimize")
    nq, nk = desc.R.shape[:2]
    P = np.empty((nq, nk, 3), dtype=object)
    for q in range(nq):
        for k in range(nk):
            for d in range(3):
                P[q, k, d] = m.addVar(f"p{q}_{k}_{d}", lb=desc.agent_room[q][0][d], ub=desc.agent_room[q][1][d])
                nz = np.flatnonzero(np.abs(desc.R[q, k, d]) > 1e-12)
                m.addCons(P[q, k, d] == float(desc.c[q, k, d]) + quicksum(float(desc.R[q, k, d, i]) * t[i] for i in nz))
    lhs = lambda terms: quicksum(coef * P[q, k, d] for q, k, d, coef in terms)  # noqa: E731
    for terms, rhs, _ in desc.linear:
        m.addCons(lhs(terms) <= rhs)
    n_bin = 0
    for faces in desc.disjunctions:                          # exactly one face selected
        z = [m.addVar(vtype="B") for _ in faces]
        n_bin += len(z)
        for face, zi in zip(faces, z):
            for terms, rhs, M in face:
                m.addCons(lhs(terms) - rhs <= M * (1 - zi))
        m.addCons(quicksum(z) == 1)
    a = {}
    if desc.free:                                            # eq. 16-17
        G = desc.goals
        a = {(q, g): m.addVar(vtype="B") for q in desc.free for g in range(len(G))}
        n_bin += len(a)
        gx = {q: [desc.goal_c[q][d] + quicksum(float(desc.goal_R[q][d, i]) * t[i]
                                               for i in np.flatnonzero(desc.goal_R[q][d])) for d in range(3)]
              for q in desc.free}
        if len(desc.free) <= len(G):
            for q in desc.free:
                m.addCons(quicksum(a[q, g] for g in range(len(G))) == 1)
                for d in range(3):
                    m.addCons(gx[q][d] == quicksum(float(G[g, d]) * a[q, g] for g in range(len(G))))
            for g in range(len(G)):
                m.addCons(quicksum(a[q, g] for q in desc.free) <= 1)
        else:
            for q in desc.free:
                m.addCons(quicksum(a[q, g] for g in range(len(G))) <= 1)
                for d in range(3):
                    m.addCons(gx[q][d] >= lo[d])
                    m.addCons(gx[q][d] <= hi[d])
                    for g in range(len(G)):
                        M = max(G[g, d] - lo[d], hi[d] - G[g, d])
                        m.addCons(gx[q][d] - G[g, d] <= M * (1 - a[q, g]))
                        m.addCons(G[g, d] - gx[q][d] <= M * (1 - a[q, g]))
            for g in range(len(G)):
                m.addCons(quicksum(a[q, g] for q in desc.free) == 1)
    t0 = time.perf_counter()
    progress = _Progress(t0, opt.verbose)
    m.includeEventhdlr(progress, "progress", "prints and times new incumbents")
    m.optimize()
    t_solve = time.perf_counter() - t0
    status = m.getStatus()
    if m.getNSols() == 0:
        raise PlanInfeasible("MIQP: no feasible plan found", status)
    sol = m.getBestSol()
    tval = np.array([m.getSolVal(sol, v) for v in t])
    assignment = [next((g for (qq, g), v in a.items() if qq == q and m.getSolVal(sol, v) > 0.5), None)
                  for q in range(nq)]
    cost, bound = m.getSolObjVal(sol), m.getDualbound()
    return MIQPResult(splines_from(desc, tval, opt), assignment, cost, bound,
                      (cost - bound) / max(abs(cost), 1e-12), status, progress.t_first, t_solve,
                      n_bin, desc.times)
