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


def one_run(work, plan_file, seed, drag_feedforward=False, rotor_drag=True):
    """(t, e_f (k, 3), e_l (k, 4, 3)) over the trajectory phase of one flight; ``drag_feedforward``:
    the controller feeds the airframe's drag forward (control.drag_feedforward), else the paper's;
    ``rotor_drag`` False switches the plant's rotor drag off (sim.rotor_drag)."""
    cfg = {"layout": {"group_size": 4}, "control": {"drag_feedforward": drag_feedforward},
           "sim": {"rotor_drag": rotor_drag}}
    tag = ("-ff" if drag_feedforward else "") + ("" if rotor_drag else "-no-rotor-drag")
    _, an, series = flights.fly(work, f"formation-{seed}{tag}", 4, cfg, plan_file=plan_file, seed=seed)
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
    aware = [one_run(work, plan_file, seed + k, drag_feedforward=True) for k in range(1 if quick else RUNS)]
    bare = [one_run(work, plan_file, seed + k, rotor_drag=False) for k in range(1 if quick else RUNS)]

    def maxima(rs):     # medians over flights of the formation's and the local errors' largest values
        return (np.median([np.abs(e_f).max(axis=0) for _, e_f, _ in rs], axis=0),
                np.median([np.abs(e_l).max(axis=(0, 1)) for _, _, e_l in rs], axis=0),
                int(sum(np.abs(e_f).max(axis=0)[0] > np.abs(e_l).max(axis=(0, 1))[0] for _, e_f, e_l in rs)))

    ef_aware, el_aware, _ = maxima(aware)
    ef_bare, el_bare, above_bare = maxima(bare)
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
            common.Row("formation / local error RMS", "formation >> local", ratio, "", "> 1", bool(ratio > 1)),
            common.Row("drag-aware controller: max formation error x", "-", ef_aware[0] * 100, "cm",
                       "below the paper controller's", bool(ef_aware[0] < ef_max[0])),
            common.Row("drag-aware controller: max local error x, y", "-", max(el_aware[:2]) * 100, "cm", "-", None),
            common.Row("without rotor drag: max formation error x", "-", ef_bare[0] * 100, "cm", "-", None),
            common.Row(f"without rotor drag: runs with formation x above local x (of {n})", "-", above_bare, "",
                       "-", None)]
    notes = [f"a 2 x 2 group, 0.4 m square, planned as one rigid body (eq. 10) over {DURATION:.0f} s, 3.6 m in x and 2 m in y, "
             "flown in the plant's real air (virtual_flights.REAL_AIR)",
             f"medians over {n} flight{'s' if n > 1 else ''} (seeds {seed}..{seed + n - 1}: new air and sensor noise); "
             f"the figure is the first; {len(t)} mocap frames of its trajectory phase",
             f"the formation error is the lag all four share. The switch that makes it: sim.rotor_drag "
             "(docs/physics.md: Faessler et al. 2018's linear rotor drag, Foerster 2015's coefficient scaled to this "
             "rotor), a drag growing with the air speed through the rotors that the paper's feed-forward (m a_T only) "
             f"leaves to the feedback, as lag: with it the formation x error is {ef_max[0] * 100:.2f} cm and above the "
             f"local errors in {above} of {n} flights; the same flights without it (the linear body drag alone) "
             f"{ef_bare[0] * 100:.2f} cm against local {el_bare[0] * 100:.2f} cm, above them in {above_bare} of {n}",
             f"the drag-aware rows fly the same plan and seeds with control.drag_feedforward = true (the airframe's "
             f"drag at the reference velocity fed forward, Faessler et al.): the shared lag falls to "
             f"{ef_aware[0] * 100:.2f} cm with local errors of {max(el_aware[:2]) * 100:.2f} cm; what is left is "
             "the average of four vehicles' own errors (about half of one) and the attitude loop's lag, not drag",
             "the local errors come from each vehicle's own air (room disturbance, the others' trailing wakes, "
             "sim.wake_trail) and sensor noise; the table gives medians"]
    return common.Result(NAME, TITLE, rows, figure, notes,
                         {"formation_max_m": ef_max.tolist(), "local_max_m": el_max.tolist(),
                          "drag_aware": {"formation_max_m": ef_aware.tolist(), "local_max_m": el_aware.tolist()},
                          "no_rotor_drag": {"formation_max_m": ef_bare.tolist(), "local_max_m": el_bare.tolist(),
                                            "runs_above": above_bare},
                          "per_run": {"formation_max_m": ef_all.tolist(), "local_max_m": el_all.tolist(),
                                      "rms_ratio": ratio_all.tolist()}})


if __name__ == "__main__":
    sys.exit(common.experiment_main(sys.modules[__name__]))
