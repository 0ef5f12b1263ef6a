"""Fig. 15 of Kushleyev et al. 2013 (sect. 6.5): 16 vehicles from a planar grid to a
three-dimensional helix, and from the grid to a pyramid.

``microswarm plan planner/scenarios/helix.toml`` and ``pyramid.toml`` (goal assignment
and collision avoidance as one MIQP per sub-region of the room, the paper's relaxation
for 16 vehicles) flown by 16 loopback vehicles with downwash on.  The paper shows
snapshots; ours is judged on every vehicle flying its plan to the end without a
failsafe, tracking, and the smallest horizontal separation.  The plans put no vehicle
under another (the downwash rule of eq. 15); a helix or a pyramid does stack vehicles
in their final shapes at 0.6 m and more, which downwash makes visible in the hover that
follows (its std is shown).

--quick flies the pyramid only and judges its rows; the helix's rows are shown, not judged
(QUICK_SKIPS): its MIQP alone spends two solves of a wall-clock limit (15 s at 8 s per
solve, 43 s at the scenario's 20 s; at 4 s it found no plan here), most of what a 3 min
smoke run has for Fig. 14 and 15.  The full run is the one to quote.

Usage: .venv/bin/python tools/experiments/fig15.py [--out DIR] [--quick] [--seed N]
"""
from __future__ import annotations

import sys

import numpy as np

import common
import virtual_flights as flights
import scenes

NAME = "fig15"
TITLE = "Fig. 15: 16 vehicles from a grid to a helix and to a pyramid"
QUICK_SKIPS = ("helix",)                # not flown in --quick (see the docstring)


def run(out_dir, quick=False, seed=1) -> common.Result:
    work = out_dir / "work" / NAME
    import matplotlib.pyplot as plt
    fig = plt.figure(figsize=(13, 5))
    rows, data = [], {}
    for k, shape in enumerate(("helix", "pyramid")):
        if quick and shape in QUICK_SKIPS:
            rows += [common.Row(f"{shape}: {q}", paper, float("nan"), "", "not judged in --quick (see note)", None)
                     for q, paper in (("vehicles that flew the plan, no failsafe", "all"),
                                      ("tracking RMS, worst vehicle", "snapshots only"),
                                      ("smallest horizontal separation", "no collision"))]
            fig.add_subplot(1, 2, k + 1).text(0.5, 0.5, f"{shape}: not flown in --quick", ha="center")
            continue
        r, series, an, sc = scenes.fly_scene(out_dir, work, shape, scenes.SCENARIOS / f"{shape}.toml", seed)
        rows += r
        hover = np.array([v["hover_std_m"] for v in an["vehicles"].values() if v["hover_std_m"]])
        if len(hover):
            rows.append(common.Row(f"{shape}: mean hover std x,y in the shape", "-", float(hover[:, :2].mean()) * 100,
                                   "cm", "-", None))
        data[shape] = {"tracking_rms_m": [v["tracking_rms_m"] for v in an["vehicles"].values()],
                       "min_separation_m": an["min_horizontal_separation_m"]}
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        for tr in series["tracks"].values():
            sel = tr.phase >= 0
            ax.plot(tr.pos[sel, 0], tr.pos[sel, 1], tr.pos[sel, 2], lw=0.6)
        ax.set(title=f"grid to {shape}", xlabel="x [m]", ylabel="y [m]", zlabel="z [m]")
    fig.tight_layout()
    figure = flights.save_figure(fig, out_dir, NAME)
    notes = ["planner/scenarios/helix.toml and pyramid.toml planned by `microswarm plan`, flown with `fly --plan` "
             "and downwash on"]
    if quick:
        notes.append("quick run: the pyramid only; the helix is not flown (its MIQP alone is two solves of a "
                     "wall-clock limit, most of a smoke run's 3 min): quote the full run")
    return common.Result(NAME, TITLE, rows, figure, notes, data)


if __name__ == "__main__":
    sys.exit(common.experiment_main(sys.modules[__name__]))
