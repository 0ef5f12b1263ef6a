"""Fig. 13 of Kushleyev et al. 2013 (sect. 6.3): vehicles flying close to each other's
paths, in three formations, 10 runs each.

- control: vehicle 1 alone along a 4 m line in x;
- same line: vehicles 2 (the leader), 3 and 4 along one line, 0.5 m apart, the followers
  in the leader's path (a rigid group of three, planned as one body, eq. 10);
- opposite lines: vehicles 5 and 7 along parallel lines 0.4 m either side of vehicle 6,
  which flies the other way between them.

Each run is a ``fly --plan`` of the configuration in the plant's real air (downwash on, docs/physics.md) and
a new seed (new air, new sensor noise); per run and vehicle, the standard deviation of
the position error per axis over the trajectory phase (report.py's errors).  The paper:
x deviations are the largest (lag), y and z stay under 5 cm, and in all 10 runs the
followers (3, 4) show a smaller σ_x than the leader (2) and the control (1), "an
indication of some drafting effect".  Ours is judged on the y, z bound and reports how
many runs show the paper's ordering; a wake model without a convected, decaying wake
behind a moving vehicle has no drafting to give (see the note it prints).

Usage: .venv/bin/python tools/experiments/fig13.py [--out DIR] [--quick] [--seed N]
"""
from __future__ import annotations

import sys

import numpy as np

import common
import virtual_flights as flights

NAME = "fig13"
TITLE = "Fig. 13: proximity effects, three formations, 10 runs each"
DURATION = 4.0          # [s] along the 4 m line
RUNS = 10
ROOM = {"min": [-3.0, -3.0, 0.0], "max": [3.0, 3.0, 2.5]}
VEHICLE = {"prism": [0.25, 0.25, 0.30], "safety_distance": 0.35}


def formations() -> dict:
    """name -> (scenario, the paper's vehicle numbers in sysid order)."""
    control = {"duration": DURATION, "room": ROOM, "vehicle": VEHICLE,
               "vehicles": [{"id": 1, "start": [-2.0, 0.0, 1.0], "goal": [2.0, 0.0, 1.0]}]}
    line = {"duration": DURATION, "room": ROOM, "vehicle": VEHICLE,
            "groups": [{"name": "line", "vehicles": [1, 2, 3],
                        "offsets": [[0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [-0.5, 0.0, 0.0]],
                        "start": [-1.8, 0.0, 1.0], "goal": [1.8, 0.0, 1.0]}]}
    opposite = {"duration": DURATION, "room": ROOM, "vehicle": VEHICLE,
                "vehicles": [{"id": 1, "start": [-2.0, 0.4, 1.0], "goal": [2.0, 0.4, 1.0]},
                             {"id": 2, "start": [2.0, 0.0, 1.0], "goal": [-2.0, 0.0, 1.0]},
                             {"id": 3, "start": [-2.0, -0.4, 1.0], "goal": [2.0, -0.4, 1.0]}]}
    return {"control": (control, [1]), "same line": (line, [2, 3, 4]), "opposite lines": (opposite, [5, 6, 7])}


def run(out_dir, quick=False, seed=1) -> common.Result:
    work = out_dir / "work" / NAME
    runs = 2 if quick else RUNS
    sigma: dict[int, list] = {}                  # paper's vehicle number -> [(3,) per run]
    for name, (scenario, numbers) in formations().items():
        slug = name.replace(" ", "-")
        plan_file = flights.plan(work, slug, scenario)
        cfg = {"layout": {"group_size": len(numbers)}}
        for r in range(runs):
            _, _, series = flights.fly(work, f"{slug}-{r}", len(numbers), cfg, plan_file=plan_file, seed=seed + r)
            for sysid, number in zip(sorted(series["tracks"]), numbers):
                e = flights.phase_errors(series, sysid, "trajectory")
                sigma.setdefault(number, []).append(e.std(axis=0))
    s = {k: np.array(v) for k, v in sigma.items()}          # (runs, 3)
    ordered = [bool(max(s[3][r, 0], s[4][r, 0]) < min(s[2][r, 0], s[1][r, 0])) for r in range(runs)]
    yz_max = max(float(a[:, 1:].max()) for a in s.values())

    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharey=True)
    for k, lab in enumerate("xyz"):
        for number, a in s.items():
            axes[k].plot(np.full(len(a), number), a[:, k] * 100, "o", ms=4)
        axes[k].set(title=f"σ_{lab}", xlabel="vehicle (paper's numbering)", xticks=sorted(s))
    axes[0].set_ylabel("std of the error over the run [cm]")
    fig.suptitle(f"Fig. 13b: {runs} runs per formation, downwash on")
    fig.tight_layout()
    figure = flights.save_figure(fig, out_dir, NAME)

    rows = [common.Row(f"vehicle {k} σ_x, median of runs", "-", float(np.median(a[:, 0])) * 100, "cm", "-", None)
            for k, a in sorted(s.items())]
    rows += [common.Row("runs with followers' σ_x below leader's and control's", f"{RUNS} of {RUNS}",
                        sum(ordered), f"of {runs}", "reported (see note)", None),
             common.Row("largest σ_y, σ_z of any vehicle and run", "< 5 cm", yz_max * 100, "cm", "< 5 cm",
                        bool(yz_max < 0.05))]
    notes = [f"{runs} runs per formation, seeds {seed}..{seed + runs - 1}; trajectory phase only; the plant's real air (downwash on)",
             "the paper's ordering comes from drafting behind a leader; the plant's wake model "
             "(docs/physics.md) acts below a vehicle (a jet along -b3, spreading) at its present position and is not "
             "convected behind a moving one, so it cannot produce drafting; beside a vehicle only the air its rotors "
             "draw in acts, pulling the vehicles of the line towards each other with a force that moves with the "
             "rigid formation (a steady offset, not a deviation): followers and leader fly through the same air "
             "statistics here"]
    return common.Result(NAME, TITLE, rows, figure, notes,
                         {"sigma_m": {str(k): a.tolist() for k, a in s.items()}, "ordered_runs": ordered})


if __name__ == "__main__":
    sys.exit(common.experiment_main(sys.modules[__name__]))
