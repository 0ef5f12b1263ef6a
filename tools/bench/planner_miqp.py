"""MIQP time to first feasible and to a proven 1 % gap (branch and bound or SCIP).

Cases: 2, 4 and 8 vehicles crossing the room between two pillars (fixed goals, spread
over y in [-1.4, 1.4], 0.4 m to 2.8 m apart), 12 at the same 0.4 m spacing (y in
[-2.2, 2.2]: the eight of the 8-vehicle case and two more on each side), and the
sub-region case of planner/scenarios/helix.toml (8 vehicles per region with goal
assignment).  Each run has a time limit (default 60 s); prints a table and one JSON line
of medians over ``--repeats`` runs (the 1 % gap time is nan for a run that did not prove
it within the limit).  ``--node-solver`` picks the branch and bound's node QPs (default
auto: OSQP for the sub-region case, the dual active set for the others); ``--bound`` the
decomposition's lower bound (cover, the default, or lagrange: MIQPOptions.bound);
``--workers`` its processes (at most 2).  ``--curve PNG`` runs each case once with each
bound, prints their gaps at 10, 30 and the time limit, adds them to the JSON line and
plots the gap against time of both (the branch and bound's trace) into PNG.
Usage: .venv/bin/python tools/bench/planner_miqp.py [--time-limit S] [--repeats N] [--backend bnb|scip]
       [--node-solver auto|dual|osqp] [--bound cover|lagrange] [--workers N] [--curve PNG]
       [--cases 2_vehicles,4_vehicles,8_vehicles,12_vehicles,subregion_8]
"""
import argparse
import json
import statistics
import time

import numpy as np

from microswarm.planner import formations
from microswarm.planner.miqp import Agent, MIQPOptions, solve_miqp

ROOM = (np.array([-3, -3, 0.0]), np.array([3, 3, 2.5]))
HALF = np.array([0.125, 0.125, 0.15])
PILLARS = [(np.array([-0.6, -0.9, 0]), np.array([-0.2, 0.1, 2.5])),
           (np.array([0.4, -0.1, 0]), np.array([0.8, 0.9, 2.5]))]


def crossing(n, y_max=1.4):
    ys = np.linspace(-y_max, y_max, n)
    return [Agent(str(i), np.array([-2.2, y, 1.0]), np.array([2.2, y, 1.0]), HALF) for i, y in enumerate(ys)], PILLARS, None


def subregion():
    s, g = formations.grid(16), formations.helix(16)
    return [Agent(str(i), p, None, HALF) for i, p in enumerate(s[s[:, 0] < 0])], [], g[g[:, 0] < 0]


def _median(xs):
    """The median with a nan (not proven) counted as the slowest run."""
    m = statistics.median([np.inf if np.isnan(x) else x for x in xs])
    return float("nan") if np.isinf(m) else m


def _solve(make, a, bound):
    agents, obs, goals = make()
    t0 = time.perf_counter()
    r = solve_miqp(agents, room=ROOM if goals is None else (ROOM[0], np.array([0, 3, 2.5])),
                   obstacles=obs, goals=goals, safety=0.35, duration=8.0,
                   options=MIQPOptions(segments=4, n_k=5, time_limit=a.time_limit, backend=a.backend,
                                       node_solver=a.node_solver, bound=bound, workers=a.workers))
    return r, time.perf_counter() - t0 - r.t_solve


def _gap_at(trace, build, t):
    """The relative gap proven by time t [s] (from the model's build on) of a trace."""
    gaps = [(inc - b) / inc for tt, b, inc in trace if tt + build <= t and np.isfinite(b)]
    return min(gaps) if gaps else float("nan")


def _curves(cases, a):
    """Each case with each bound: their gaps at 10 s, 30 s, the time limit, and the plot
    (left: the proven gap; right: the bounds and incumbents)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.4))
    out = {}
    for name, make in cases.items():
        for bound, style in (("cover", "--"), ("lagrange", "-")):
            r, build = _solve(make, a, bound)
            label = f"{name}, {'Lagrangian decomposition' if bound == 'lagrange' else 'cluster cover'}"
            pts = [(t + build, 100 * (inc - b) / inc, b, inc) for t, b, inc in r.trace if np.isfinite(b)]
            at = {f"gap_at_{int(t)}s": _gap_at(r.trace, build, t) for t in (10, 30, a.time_limit)}
            lag = [(t + build, b) for t, b in r.lagrange_trace]
            out[f"{name}/{bound}"] = {**at, "final_gap": r.gap, "cost": r.cost, "bound": r.bound,
                                      "lagrange_evaluations": len(lag),
                                      "lagrange_best": max((b for _, b in lag), default=None)}
            print(f"{name:12s} {bound:8s} gap at 10 s {100 * at['gap_at_10s']:6.2f} %   30 s "
                  f"{100 * at['gap_at_30s']:6.2f} %   {a.time_limit:.0f} s {100 * r.gap:6.2f} %   "
                  f"(plan {r.cost:.4g}, bound {r.bound:.4g}"
                  + (f"; Lagrangian alone {max(b for _, b in lag):.4g} after {len(lag)} evaluations" if lag else "")
                  + ")", flush=True)
            if pts:
                ts, gs, bs, incs = zip(*pts)
                end = r.t_solve + build
                line, = ax.step(list(ts) + [end], list(gs) + [100 * r.gap], where="post", ls=style, label=label)
                bx.step(list(ts) + [end], list(bs) + [r.bound], where="post", ls=style, color=line.get_color(),
                        label=f"{label}: bound")
                bx.step(list(ts) + [end], list(incs) + [r.cost], where="post", ls=":", color=line.get_color(),
                        label=f"{label}: incumbent")
                if lag:
                    bx.plot(*zip(*lag), "x", color=line.get_color(), label=f"{label}: L(mu) evaluations")
    ax.axhline(1.0, color="grey", lw=0.8)
    ax.set(xlabel="time [s] from the model's build", ylabel="proven gap [%]", yscale="log",
           xlim=(0, a.time_limit * 1.05), title="proven gap against time")
    bx.set(xlabel="time [s] from the model's build", ylabel="cost (eq. 12)", xlim=(0, a.time_limit * 1.05),
           title="bounds and incumbents")
    for axis in (ax, bx):
        axis.legend(fontsize=7)
        axis.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(a.curve, dpi=100)
    print(f"curve: {a.curve}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--time-limit", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--backend", default="bnb")
    ap.add_argument("--node-solver", default="auto", choices=("auto", "dual", "osqp"))
    ap.add_argument("--bound", default="cover", choices=("lagrange", "cover"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--curve", default=None, help="PNG: gap against time of both bounds")
    ap.add_argument("--cases", default="2_vehicles,4_vehicles,8_vehicles,12_vehicles,subregion_8",
                    help="comma-separated subset of the cases")
    a = ap.parse_args()
    cases = {"2_vehicles": lambda: crossing(2), "4_vehicles": lambda: crossing(4),
             "8_vehicles": lambda: crossing(8),
             "12_vehicles": lambda: crossing(12, 2.2), "subregion_8": subregion}
    cases = {k: v for k, v in cases.items() if k in a.cases.split(",")}
    if a.curve:
        print(json.dumps({"bench": "planner_miqp", "curve": a.curve, "time_limit_s": a.time_limit,
                          "workers": a.workers, **_curves(cases, a)}))
        return
    out = {}
    for name, make in cases.items():
        first, total, gaps = [], [], []
        for _ in range(a.repeats):
            r, build = _solve(make, a, a.bound)
            first.append(r.t_first + build)
            total.append(r.t_solve + build if r.gap <= 0.01 * (1 + 1e-9) else float("nan"))
            gaps.append(r.gap)
        out[name] = {"first_feasible_s": statistics.median(first), "gap_1pct_s": _median(total),
                     "final_gap": statistics.median(gaps), "binaries": r.n_binaries}
        print(f"{name:12s} first feasible {out[name]['first_feasible_s']:7.2f} s   1 % gap "
              f"{out[name]['gap_1pct_s']:7.2f} s   final gap {100 * out[name]['final_gap']:6.2f} %   "
              f"({r.n_binaries} disjunct faces, {len(r.sample_times)} sample times)", flush=True)
    print(json.dumps({"bench": "planner_miqp", "backend": a.backend, "node_solver": a.node_solver,
                      "bound": a.bound, "workers": a.workers,
                      "time_limit_s": a.time_limit, **out}))


if __name__ == "__main__":
    main()
