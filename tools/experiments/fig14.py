"""Fig. 14 of Kushleyev et al. 2013 (sect. 6.5): four groups of four fly through a window.

``microswarm plan planner/scenarios/window.toml`` (groups as rigid bodies, eq. 10; the
MIQP of eq. 12-15 with goal assignment at the group level) flown by 16 loopback vehicles
with downwash on.  The paper shows snapshots; ours is judged on what they show: every
vehicle flies the plan to its end without a failsafe, no vehicle's prism (the planner's
0.25 x 0.25 x 0.30 m box) meets the wall, and the smallest horizontal separation stays
near the planner's 0.35 m safety distance (less 5 cm of tracking error).

--quick flies the same scenario and judges the same rows, with the MIQP given 8 s per solve
instead of the scenario's 60 s (QUICK_TIME_LIMIT): a feasible, less proven plan (the
incumbent comes within seconds; the rest of the full limit narrows the gap).  The full run
is the one to quote.

Usage: .venv/bin/python tools/experiments/fig14.py [--out DIR] [--quick] [--seed N]
"""
from __future__ import annotations

import sys

import common
import virtual_flights as flights
import scenes

NAME = "fig14"
TITLE = "Fig. 14: four groups of four through a window"
QUICK_TIME_LIMIT = 8.0          # [s] MIQP per solve in --quick (window.toml: 60 s)


def run(out_dir, quick=False, seed=1) -> common.Result:
    work = out_dir / "work" / NAME
    rows, series, an, sc = scenes.fly_scene(out_dir, work, "window", scenes.SCENARIOS / "window.toml", seed,
                                         QUICK_TIME_LIMIT if quick else None)
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    scenes.plot_paths(axes[0], series, sc, "top view (x, y)", (0, 1))
    scenes.plot_paths(axes[1], series, sc, "through the window (y, z)", (1, 2))
    fig.suptitle("Fig. 14: 16 vehicles in four groups through a 2.0 m x 1.4 m window (mocap paths)")
    fig.tight_layout()
    figure = flights.save_figure(fig, out_dir, NAME)
    notes = ["planner/scenarios/window.toml planned by `microswarm plan`, flown with `fly --plan` in the plant's real air (virtual_flights.REAL_AIR)"]
    if quick:
        notes.append(f"quick run: the MIQP given {QUICK_TIME_LIMIT:.0f} s per solve (`plan --time-limit`), not the "
                     "scenario's 60 s: the same rows on a less proven plan; quote the full run")
    return common.Result(NAME, TITLE, rows, figure, notes, {"report": an["groups"]})


if __name__ == "__main__":
    sys.exit(common.experiment_main(sys.modules[__name__]))
