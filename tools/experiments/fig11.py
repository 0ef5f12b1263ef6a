"""Fig. 11 of Kushleyev et al. 2013 (sect. 6.2, eq. 10): four vehicles following one
trajectory as a formation; the formation error e_f (the group's mean error) against the
local errors e_lq (each vehicle's error less e_f).

A group of four, a 0.4 m square, planned by ``microswarm plan`` as one rigid body (eq. 10)
from one side of the room to the other and back through a waypoint, flown in the plant's real air (virtual_flights.REAL_AIR).
The paper: local x and y errors always under 3 cm while the formation x error reaches
11 cm, "because all vehicles are nominally the same and run the same controller with the
same gains".  Ours is judged on the local bound (max |e_l,x|, |e_l,y| < 3 cm) and on the
finding (the formation error's max exceeds the local errors'), medians over RUNS flights.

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


RUNS = 5                    # flights, each with new air and sensor noise; the table gives their medians


def one_run(work, plan_file, seed):
    """(t, e_f (k, 3), e_l (k, 4, 3)) over the trajectory phase of one flight."""
    cfg = {"layout": {"group_size": 4}}
    _, an, series = flights.fly(work, f"formation-{seed}", 4, cfg, plan_file=plan_file, seed=seed)
    g = next(iter(series["groups"].values()))
    t, e_f, e_l = g["t"], g["e_f"], g["e_l"]
    # the trajectory part only (eq. 10 is about following; hover frames are in STEADY too)
    tracks = series["tracks"]
    moving = np.isin(t, tracks[1].t[tracks[1].phase == 3])       # report.PHASES.index("trajectory")
    return t[moving], e_f[moving], e_l[moving]


def run(out_dir, quick=False, seed=1) -> common.Result:
    work = out_dir / "work" / NAME
    plan_file = flights.plan(work, "formation", scenario(DURATION))
    runs = [one_run(work, plan_file, seed + k) for k in range(1 if quick else RUNS)]
    ef_all = np.array([np.abs(e_f).max(axis=0) for _, e_f, _ in runs])              # (runs, 3)
    el_all = np.array([np.abs(e_l).max(axis=(0, 1)) for _, _, e_l in runs])
    ratio_all = np.array([np.sqrt((e_f ** 2).sum(1).mean()) / np.sqrt((e_l ** 2).sum(2).mean()) for _, e_f, e_l in runs])
    ef_max, el_max, ratio = np.median(ef_all, axis=0), np.median(el_all, axis=0), float(np.median(ratio_all))
    above = int((ef_all[:, 0] > el_all[:, 0]).sum())
    t, e_f, e_l = runs[0]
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

    n = len(runs)
    rows = [common.Row("max local error x", "< 3 cm", el_max[0] * 100, "cm", "< 3 cm", bool(el_max[0] < 0.03)),
            common.Row("max local error y", "< 3 cm", el_max[1] * 100, "cm", "< 3 cm", bool(el_max[1] < 0.03)),
            common.Row("max local error z", "-", el_max[2] * 100, "cm", "-", None),
            common.Row("max formation error x", "up to 11 cm", ef_max[0] * 100, "cm", "> max local x",
                       bool(ef_max[0] > el_max[0])),
            common.Row(f"runs with formation x above local x (of {n})", "-", above, "", "-", None),
            common.Row("max formation error y", "-", ef_max[1] * 100, "cm", "-", None),
            common.Row("formation / local error RMS", "formation >> local", ratio, "", "> 1", bool(ratio > 1))]
    notes = [f"a 2 x 2 group, 0.4 m square, planned as one rigid body (eq. 10) over {DURATION:.0f} s, 3.6 m in x and 2 m in y, "
             "flown in the plant's real air (virtual_flights.REAL_AIR)",
             f"medians over {n} flight{'s' if n > 1 else ''} (seeds {seed}..{seed + n - 1}: new air and sensor noise); "
             f"the figure is the first; {len(t)} mocap frames of its trajectory phase",
             "the formation error is the lag all four share; ours is a few cm, not the paper's 11 cm, because the "
             "position loop's feedforward and the plant's linear drag leave little lag (no rotor drag, docs/physics.md), "
             "so one flight's extremes can put it either side of the local errors: the table gives medians"]
    return common.Result(NAME, TITLE, rows, figure, notes,
                         {"formation_max_m": ef_max.tolist(), "local_max_m": el_max.tolist(),
                          "per_run": {"formation_max_m": ef_all.tolist(), "local_max_m": el_all.tolist(),
                                      "rms_ratio": ratio_all.tolist()}})


if __name__ == "__main__":
    sys.exit(common.experiment_main(sys.modules[__name__]))
