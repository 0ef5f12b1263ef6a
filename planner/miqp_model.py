"""The multi-vehicle MIQP (paper 5.4.2-5.4.4, eq. 12-17) as data, for every solver.

Agents, options, results, the reduced basis and the backend-independent description
(:func:`describe`); the solvers are :mod:`.miqp` (entry point, SCIP) and :mod:`.bnb`
(branch and bound).  This module imports no solver.

World ENU [m], times [s].  Agents are vehicles, or rigid groups planned as one body
(eq. 10; ``spread`` is the half-extent of the group's offsets).

Formulation choices (measured on the benchmark, tools/bench/planner_miqp.py):

- **Reduced basis.**  Each agent's x, y and z are min-snap splines on common knots
  (``segments`` uniform segments plus any waypoint times), degree D, continuity of
  orders 0..``continuity`` (default 2 k_r - 2: the C^6 septic spline, the smoothness the
  unconstrained optimum has anyway, which leaves one free position per interior knot and
  axis).  The equalities of eq. 12 (start, goal, waypoints, rest, continuity) are
  eliminated: x = x_p + E y, y the free coordinates (null-space directions, plus the goal
  coordinate when the goal is assigned).
- **Sum of squares.**  With Q = E^T P E = L L^T (Cholesky) the cost of one axis is
  ||t||^2 + const with t = L^T y + h, an affine change of variables; SCIP gets the
  variables t and one epigraph per term, s_i >= t_i^2, objective sum s_i.  Separable
  terms give SCIP's LP outer approximation far tighter cuts than one epigraph of the
  whole quadratic form.
- **Samples.**  Positions p(t_k) at ``n_k`` times per segment are explicit variables tied
  to t by one equality each, so every disjunctive row below has two or three nonzeros.
- **Chords.**  A binary selects a face for a pair of consecutive samples (the fixed start
  and end included), not for one sample: both ends of the chord lie in the face's
  half-space, so the chord does too, and the spline, within the margin of its chord
  (|p - chord| <= h^2 a_max / 8 over a sample spacing h), cannot cut an obstacle's corner
  or jump a thin wall between samples, which eq. 14 at single samples allows.  Default
  for obstacles only (``chords = "obstacles"``): on separation rows, "all", it doubles the
  rows of the goal-assignment tree (measured: the sub-region case went from a 1 % gap in
  20 s to 16 % at 30 s), and the sampled check's refinement catches what is left.  Faces
  that the fixed start or end already decide are settled when the model is built.
- **Obstacles, eq. 13-14.**  Boxes inflated by the agent's half prism plus its spread;
  faces whose half-space misses the room are dropped; one binary per remaining face with
  exactly one face selected (sum z = 1: the paper's sum b <= n_f - 1 with b = 1 - z,
  tightened to equality, which removes symmetric copies of every solution and cuts no
  trajectory off); a single remaining face is a plain linear constraint.
- **Separation, eq. 15.**  |dx| >= d_x or |dy| >= d_y for every pair at every sample time,
  d = safety distance plus both spreads (no vehicle under another), four binaries,
  exactly one selected.
- **Big-M per row, from the room.**  Sample positions are bounded by the room, so
  M = max over the room of the row's violation: M = room_max - (o_min - inflation) for a
  "below the face" row, M = d + room span for a separation row.
- **Goal assignment, eq. 16-17.**  With at least as many goals as agents, each agent takes
  exactly one goal and each goal at most one agent, and the goal is the convex
  combination g_q = sum_g a_qg goal_g (the convex hull of eq. 16: no big-M); with more
  agents than goals each goal takes exactly one agent and eq. 16's big-M rows (M from the
  room) tie the assigned ones, the others end anywhere in the room.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg as la

from .errors import PlanInfeasible
from .minsnap import Spline, assemble
from .poly import cost_hessian, deriv_row


@dataclasses.dataclass
class Agent:
    """One body planned by the MIQP: start, goal (None: from the goal set, eq. 16-17),
    interior waypoints [(t [s], p (3,) [m])], half prism (3,) [m] and spread (3,) [m] (half
    the extent of a group's offsets, zero for a vehicle)."""

    name: str
    start: np.ndarray
    goal: np.ndarray | None
    half: np.ndarray
    spread: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    waypoints: list = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class MIQPOptions:
    """segments over [0, duration]; n_k sample times per segment; degree D, k_r,
    continuity order (None: 2 k_r - 2); time limit [s] and relative gap; verbose prints
    progress and each new incumbent; backend "bnb" (:mod:`.bnb`) or "scip"; margin [m]
    added to obstacle inflation and separation at the sample times, so that the motion
    between samples stays clear of the nominal limits the sampled check applies; chords:
    "obstacles" (default) or "all" makes consecutive samples (start and end included)
    satisfy the same face of every obstacle (and separation) disjunction, so the chord
    between them is clear too; "none": each sample on its own, the paper's eq. 14-15, which
    lets a path cut a corner or jump a wall between samples;
    decompose: with fixed goals and more
    than four agents, improve the incumbent by re-planning neighbourhoods and bound it by
    the cluster cover of :func:`.bnb.cover_bound` before the joint tree; node_solver: the
    branch-and-bound node QPs (:mod:`.nodeqp`), "dual" (dense dual active set), "osqp",
    or "auto" (default): OSQP for goal assignment without obstacles, else dual; workers:
    processes for the decomposition's independent searches (at most 2, the machine's
    cores); bound: with decompose, "cover" (the cluster cover alone) or "lagrange" (the
    cover's first round, then the Lagrangian decomposition of :mod:`.lagrange`, which keeps
    the constraints between clusters)."""

    segments: int = 4
    n_k: int = 5
    degree: int = 7
    derivative: int = 4
    continuity: int | None = None
    time_limit: float = 60.0
    gap: float = 0.01
    verbose: bool = False
    backend: str = "bnb"
    margin: float = 0.02
    chords: str = "obstacles"
    decompose: bool = True
    node_solver: str = "auto"
    workers: int = 2
    bound: str = "cover"


@dataclasses.dataclass
class MIQPResult:
    """Splines per agent (knots, (S, D+1, 3)), assigned goal index per agent (None for fixed
    goals or unassigned), incumbent cost, dual bound, relative gap, status (the branch and
    bound's :class:`.bnb.SearchStatus`, a str, or SCIP's status string), time to the first
    feasible solution and total solve time [s], model sizes; detail: what an "incomplete"
    status left unsolved; nodes: node QPs solved by the branch and bound; trace: the
    branch and bound's progress [(t [s], proven bound, incumbent cost)]; lagrange_trace:
    the Lagrangian decomposition's own bound [(t [s], bound)] (bound "lagrange")."""

    splines: list[Spline]
    assignment: list[int | None]
    cost: float
    bound: float
    gap: float
    status: str
    t_first: float
    t_solve: float
    n_binaries: int
    sample_times: np.ndarray
    detail: str = ""
    nodes: int = 0
    trace: list = dataclasses.field(default_factory=list)
    lagrange_trace: list = dataclasses.field(default_factory=list)


class Basis:
    """x = c0 + K t for one agent axis (module docstring), cost = ||t||^2 + const."""

    def __init__(self, knots, start, goal, waypoints, opt: MIQPOptions):
        S = len(knots) - 1
        pos = np.full((S + 1, 1), np.nan)
        pos[0, 0] = start
        pos[-1, 0] = 0.0 if goal is None else goal
        for w, v in waypoints:
            pos[w, 0] = v
        cont = 2 * opt.derivative - 2 if opt.continuity is None else opt.continuity
        qp = assemble(knots, {0: pos}, derivative=opt.derivative, degree=opt.degree, continuity=cont)
        A = qp["A"][: qp["n_eq"]].toarray()
        b = qp["l"][: qp["n_eq"]]
        P = qp["P"].toarray()
        xp = np.linalg.lstsq(A, b, rcond=None)[0]
        E = la.null_space(A)
        if goal is None:
            e = np.zeros(len(b))
            e[qp["fixed_rows"][(0, S, 0)]] = 1.0
            E = np.hstack([E, np.linalg.lstsq(A, e, rcond=None)[0][:, None]])
        Q = E.T @ P @ E
        L = np.linalg.cholesky(Q + 1e-12 * np.trace(Q) / len(Q) * np.eye(len(Q)))
        h = la.solve_triangular(L, E.T @ P @ xp, lower=True)
        Lt_inv = la.solve_triangular(L.T, np.eye(len(Q)), lower=False)   # L^-T
        self.K = E @ Lt_inv
        self.c0 = xp - self.K @ h
        self.const = float(xp @ P @ xp - h @ h)
        self.goal_row = Lt_inv[-1] if goal is None else None   # goal = goal_row @ (t - h)
        self.h = h
        self.S, self.D = S, opt.degree
        self.knots = knots

    def row(self, tk: float) -> np.ndarray:
        s = min(int(np.searchsorted(self.knots, tk, side="right")) - 1, self.S - 1)
        T = self.knots[s + 1] - self.knots[s]
        r = np.zeros(self.S * (self.D + 1))
        r[s * (self.D + 1):(s + 1) * (self.D + 1)] = deriv_row(self.D, 0, (tk - self.knots[s]) / T, T)
        return r


def knots_for(duration: float, segments: int, agents) -> np.ndarray:
    """Common knot times [s]: uniform segments plus every agent's waypoint times."""
    t = np.linspace(0.0, duration, segments + 1)
    wp = [w[0] for a in agents for w in a.waypoints]
    return np.unique(np.round(np.concatenate([t, wp]), 9))


def sample_times(knots, n_k: int, extra=()) -> np.ndarray:
    """n_k evenly spaced times per segment (its end included, the plan's start and end
    excluded: they are fixed), plus extra times [s]."""
    ts = [k0 + (k1 - k0) * i / n_k for k0, k1 in zip(knots[:-1], knots[1:]) for i in range(1, n_k + 1)]
    ts = np.unique(np.round(np.concatenate([ts, list(extra)]), 9))
    return ts[(ts > knots[0]) & (ts < knots[-1])]


@dataclasses.dataclass
class Description:
    """The MIQP in the reduced variables t (module docstring), backend-independent.

    Positions p[q, k, d] = c[q, k, d] + R[(q, k, d)] @ t at time k (``times``: the start,
    the sample times, the end).  A row (terms [(q, k, d, coef)], rhs, big_M) means
    sum coef p <= rhs; a face is a list of rows that hold together (one binary); a
    disjunction is a list of faces of which at least one holds; ``linear`` rows always hold.
    """

    agents: list
    bases: list                    # [q][d] -> Basis
    tslice: list                   # [q][d] -> slice of t
    n_t: int
    times: np.ndarray
    knots: np.ndarray
    R: np.ndarray                  # (n_q, n_k, 3, n_t)
    c: np.ndarray                  # (n_q, n_k, 3)
    const: float
    disjunctions: list
    linear: list                   # faces that must hold (single-face disjunctions)
    room: tuple
    goals: np.ndarray | None
    free: list                     # agents whose goal is assigned
    goal_R: dict                   # q -> (3, n_t), goal = goal_R @ t + goal_c
    goal_c: dict
    agent_room: list = None        # [q] -> (lo, hi): the room shrunk by the agent's spread
    _faces: Faces | None = dataclasses.field(default=None, repr=False, compare=False)

    def row(self, terms, rhs):
        """A row in the reduced variables: (r (n_t,), b) with r @ t <= b."""
        r = sum(coef * self.R[q, k, d] for q, k, d, coef in terms)
        return r, rhs - sum(coef * self.c[q, k, d] for q, k, d, coef in terms)

    def faces(self) -> "Faces":
        """Every disjunct face's rows stacked (:class:`Faces`; built once, shared by the
        tree and its node solvers)."""
        if self._faces is not None:
            return self._faces
        F, fb, face_of, disj_of = [], [], [], []
        for j, faces in enumerate(self.disjunctions):
            for face in faces:
                for terms, rhs, _ in face:
                    r, b = self.row(terms, rhs)
                    F.append(r), fb.append(b), face_of.append(len(disj_of))
                disj_of.append(j)
        disj_of = np.array(disj_of, int)
        self._faces = Faces(np.array(F).reshape(-1, self.n_t), np.array(fb),
                            np.searchsorted(face_of, np.arange(len(disj_of) + 1)), disj_of,
                            np.searchsorted(disj_of, np.arange(len(self.disjunctions))))
        return self._faces

    def room_rows(self):
        """Every sample position inside its agent's room: lo <= Rm t <= hi, rows (q, k, d)."""
        nq, nk = self.R.shape[:2]
        cm = self.c.reshape(-1)
        lo = np.concatenate([np.tile(self.agent_room[q][0], nk) for q in range(nq)])
        hi = np.concatenate([np.tile(self.agent_room[q][1], nk) for q in range(nq)])
        return self.R.reshape(nq * nk * 3, self.n_t), lo - cm, hi - cm

    def assignment_rows(self, scale: float = 1.0):
        """Eq. 16-17 (at least as many goals as agents) over v = [t, a / scale]: aidx
        {(q, g): column of a_qg}; equalities E v = e (goal_q = sum_g a_qg goal_g and
        sum_g a_qg = 1 per free agent); per goal rows U v <= 1 (sum_q a_qg <= 1)."""
        G, nt = self.goals, self.n_t
        nv = nt + len(self.free) * len(G)
        aidx = {(q, g): nt + i * len(G) + g for i, q in enumerate(self.free) for g in range(len(G))}
        E, e = [], []
        for q in self.free:
            for d in range(3):
                r = np.zeros(nv)
                r[:nt] = self.goal_R[q][d]
                for g in range(len(G)):
                    r[aidx[q, g]] = -G[g, d] * scale
                E.append(r), e.append(-self.goal_c[q][d])
            r = np.zeros(nv)
            r[[aidx[q, g] for g in range(len(G))]] = scale
            E.append(r), e.append(1.0)
        U = np.zeros((len(G), nv))
        for (q, g), i in aidx.items():
            U[g, i] = scale
        return aidx, np.array(E), np.array(e), U


@dataclasses.dataclass
class Faces:
    """Disjunct faces as rows F t <= fb: face f is rows face_start[f]:face_start[f + 1] and
    belongs to disjunction disj_of[f]; disjunction j's faces start at disj_start[j]."""

    F: np.ndarray
    fb: np.ndarray
    face_start: np.ndarray
    disj_of: np.ndarray
    disj_start: np.ndarray

    def rows(self, f: int) -> np.ndarray:
        return np.arange(self.face_start[f], self.face_start[f + 1])

    def violations(self, t: np.ndarray):
        """(per disjunction the smallest violation among its faces, per face its largest
        row violation) [m] at t; 0: satisfied."""
        if not len(self.F):
            return np.zeros(len(self.disj_start)), np.zeros(0)
        viol = np.maximum.reduceat(np.maximum(self.F @ t - self.fb, 0.0), self.face_start[:-1])
        return np.minimum.reduceat(viol, self.disj_start), viol


def describe(agents, *, room, obstacles=(), goals=None, safety, duration,
             options: MIQPOptions, extra_times=()) -> Description:
    """Eliminate the equalities (reduced basis) and list the disjunctions of eq. 13-15."""
    opt = options
    lo, hi = (np.asarray(v, float) for v in room)
    knots = knots_for(duration, opt.segments, agents)
    times = np.r_[knots[0], sample_times(knots, opt.n_k, extra_times), knots[-1]]
    bases, tslice, n_t, const = [], [], 0, 0.0
    for ag in agents:
        wps = [(int(np.argmin(abs(knots - t))), p) for t, p in ag.waypoints]
        bq = [Basis(knots, ag.start[d], None if ag.goal is None else ag.goal[d],
                     [(w, p[d]) for w, p in wps], opt) for d in range(3)]
        bases.append(bq)
        sl = []
        for b in bq:
            sl.append(slice(n_t, n_t + b.K.shape[1]))
            n_t += b.K.shape[1]
            const += b.const
        tslice.append(sl)
    nq, nk = len(agents), len(times)
    R, c = np.zeros((nq, nk, 3, n_t)), np.zeros((nq, nk, 3))
    goal_R, goal_c = {}, {}
    for q in range(nq):
        for d, b in enumerate(bases[q]):
            for k, tk in enumerate(times):
                r = b.row(tk)
                R[q, k, d, tslice[q][d]] = r @ b.K
                c[q, k, d] = r @ b.c0
            if b.goal_row is not None:
                goal_R.setdefault(q, np.zeros((3, n_t)))[d, tslice[q][d]] = b.goal_row
                goal_c.setdefault(q, np.zeros(3))[d] = -b.goal_row @ b.h
    disj, linear = [], []
    span = hi - lo
    if opt.chords not in ("all", "obstacles", "none"):
        raise ValueError(f"MIQPOptions.chords: {opt.chords!r} is not all, obstacles or none")
    chords = [(k, k + 1) for k in range(nk - 1)]      # pairs over [start, samples..., end]
    samples = [(k,) for k in range(1, nk - 1)]        # the interior samples alone

    def add(faces, what):
        """faces: [[row, ...], ...], rows (terms, rhs, M); rows fixed by the start or end are
        decided now (against the nominal limit: the margin is for motion between samples)."""
        kept = []
        for face in faces:
            rows, possible = [], True
            for terms, rhs, M in face:
                if max(np.abs(R[q, k, d]).max() for q, k, d, _ in terms) > 1e-9:
                    rows.append((terms, rhs, M))
                elif sum(cf * c[q, k, d] for q, k, d, cf in terms) - rhs > opt.margin + 1e-9:
                    possible = False
            if possible and not rows:
                return                                   # always holds
            if possible:
                kept.append(rows)
        if not kept:
            raise PlanInfeasible(f"{what} at the start or end", "model")
        (linear.extend(kept[0]) if len(kept) == 1 else disj.append(kept))

    for q, ag in enumerate(agents):                          # eq. 13-14
        infl = ag.half + ag.spread + opt.margin
        for o, (olo, ohi) in enumerate(obstacles):
            olo, ohi = np.asarray(olo, float), np.asarray(ohi, float)
            faces = []
            for d in range(3):
                below, above = olo[d] - infl[d], ohi[d] + infl[d]
                if below > lo[d]:
                    faces.append((d, +1.0, below, hi[d] - below))
                if above < hi[d]:
                    faces.append((d, -1.0, -above, above - lo[d]))
            if not faces:
                raise PlanInfeasible(f"obstacle {olo}..{ohi} fills the room for {ag.name}", "model")
            for ks in (samples if opt.chords == "none" else chords):
                add([[([(q, k, d, sgn)], rhs, M) for k in ks] for d, sgn, rhs, M in faces],
                    f"{ag.name} inside obstacle {o} (inflated by {infl.round(3).tolist()} m)")
    for q in range(nq):                                      # eq. 15
        for r in range(q + 1, nq):
            dxy = safety + opt.margin + agents[q].spread[:2] + agents[r].spread[:2]
            for ks in (chords if opt.chords == "all" else samples):
                add([[([(q, k, d, -sgn), (r, k, d, sgn)], -dxy[d], dxy[d] + span[d]) for k in ks]
                     for d in (0, 1) for sgn in (+1.0, -1.0)],
                    f"{agents[q].name} and {agents[r].name} closer than {safety} m")
    free = [q for q, ag in enumerate(agents) if ag.goal is None]
    G = None if goals is None else np.asarray(goals, float)
    if free and (G is None or len(G) == 0):
        raise PlanInfeasible("agents without goal but no goal set", "model")
    agent_room = [(lo + ag.spread, hi - ag.spread) for ag in agents]   # every member stays in the room
    return Description(agents, bases, tslice, n_t, times, knots, R, c, const, disj, linear,
                        (lo, hi), G, free, goal_R, goal_c, agent_room)


def splines_from(desc: Description, t: np.ndarray, opt: MIQPOptions) -> list[Spline]:
    """Trajectories of every agent for the reduced variables t, with their eq. 12 costs."""
    out = []
    for q in range(len(desc.agents)):
        cols = [(b.c0 + b.K @ t[desc.tslice[q][d]]).reshape(b.S, b.D + 1) for d, b in enumerate(desc.bases[q])]
        a = np.stack(cols, axis=-1)
        cost = sum(a[s, :, d] @ cost_hessian(opt.degree, opt.derivative, T) @ a[s, :, d]
                   for s, T in enumerate(np.diff(desc.knots)) for d in range(3))
        out.append(Spline(desc.knots.copy(), a, float(cost)))
    return out
