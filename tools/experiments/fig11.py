"""Fig. 11 of Kushleyev et al. 2013 (sect. 6.2, eq. 10): four vehicles following one
trajectory as a formation; the formation error e_f (the group's mean error) against the
local errors e_lq (each vehicle's error less e_f).

A group of four, a 0.4 m square, planned by ``microswarm plan`` as one rigid body (eq. 10)
from one side of the room to the other and back through a waypoint, flown in the plant's real air (virtual_flights.REAL_AIR).
The paper: local x and y errors always under 3 cm while the formation x error reaches
11 cm, "because all vehicles are nominally the same and run the same controller with the
same gains".  Ours is judged on the local bound (max |e_l,x|, |e_l,y| < 3 cm) and on the
finding (the formation error's max exceeds the local errors').

Usage: .venv/bin/python tools/experiments/fig11.py [--out DIR] [--quick] [--seed N]
"""
from __future__ import annotations

import sys

import numpy as np

import common
import virtual_flights as flights

NAME = "fig11"
TITLE = "Fig. 11: formation and local errors of a 4-vehicle formation trajectory"
DURATION = 3.0              # [s] start to goal: 4.1 m, about 2.6 m/s at its fastest
OFFSETS = [[-0.2, -0.2, 0.0], [0.2, -0.2, 0.0], [-0.2, 0.2, 0.0], [0.2, 0.2, 0.0]]


def scenario(duration: float) -> dict:
    return {"duration": duration,
            "room": {"min": [-3.0, -3.0, 0.0], "max": [3.0, 3.0, 2.5]},
            "vehicle": {"prism": [0.25, 0.25, 0.30], "safety_distance": 0.35},
            "groups": [{"name": "a", "vehicles": [1, 2, 3, 4], "offsets": OFFSETS,
                        "start": [-1.8, -1.0, 1.0], "goal": [1.8, 1.0, 1.4]}],
            "options": {"segments": 4}}


def run(out_dir, quick=False, seed=1) -> common.Result:
    work = out_dir / "work" / NAME
    plan_file = flights.plan(work, "formation", scenario(DURATION))
    cfg = {"layout": {"group_size": 4}}
    _, an, series = flights.fly(work, "formation", 4, cfg, plan_file=plan_file, seed=seed)
    g = next(iter(series["groups"].values()))
    t, e_f, e_l = g["t"], g["e_f"], g["e_l"]
    # the trajectory part only (eq. 10 is about following; hover frames are in STEADY too)
    tracks = series["tracks"]
    moving = np.isin(t, tracks[1].t[tracks[1].phase == 3])       # report.PHASES.index("trajectory")
    t, e_f, e_l = t[moving], e_f[moving], e_l[moving]
    ef_max = np.abs(e_f).max(axis=0)
    el_max = np.abs(e_l).max(axis=(0, 1))

    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for k, lab in enumerate("xyz"):
        for q in range(e_l.shape[1]):
            axes[k].plot(t - t[0], e_l[:, q, k] * 100, lw=0.8, label=f"e_l{q + 1}")
        axes[k].plot(t - t[0], e_f[:, k] * 100, "k", lw=1.6, label="e_f")
        axes[k].set_ylabel(f"{lab} error [cm]")
    axes[0].legend(ncol=5, fontsize=8)
    axes[0].set_title("Fig. 11b: formation error (black) and local errors, 4 vehicles")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    figure = flights.save_figure(fig, out_dir, NAME)

    rows = [common.Row("max local error x", "< 3 cm", el_max[0] * 100, "cm", "< 3 cm", bool(el_max[0] < 0.03)),
            common.Row("max local error y", "< 3 cm", el_max[1] * 100, "cm", "< 3 cm", bool(el_max[1] < 0.03)),
            common.Row("max local error z", "-", el_max[2] * 100, "cm", "-", None),
            common.Row("max formation error x", "up to 11 cm", ef_max[0] * 100, "cm", "> max local x",
                       bool(ef_max[0] > el_max[0])),
            common.Row("max formation error y", "-", ef_max[1] * 100, "cm", "-", None),
            common.Row("formation / local error RMS", "formation >> local",
                       np.sqrt((e_f ** 2).sum(1).mean()) / np.sqrt((e_l ** 2).sum(2).mean()), "",
                       "> 1", bool(np.sqrt((e_f ** 2).sum(1).mean()) > np.sqrt((e_l ** 2).sum(2).mean())))]
    notes = [f"a 2 x 2 group, 0.4 m square, planned as one rigid body (eq. 10) over {DURATION:.0f} s, 3.6 m in x and 2 m in y, "
             "flown in the plant's real air (virtual_flights.REAL_AIR)", f"{len(t)} mocap frames of the trajectory phase"]
    return common.Result(NAME, TITLE, rows, figure, notes,
                         {"formation_max_m": ef_max.tolist(), "local_max_m": el_max.tolist()})


if __name__ == "__main__":
    sys.exit(common.experiment_main(sys.modules[__name__]))
