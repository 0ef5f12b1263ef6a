"""Fig. 6 of Kushleyev et al. 2013 (sect. 4.2): one vehicle hovering (a), and its response
to a step of the position reference in x and in z (b).

(a) ``fly --sim 1 --scenario hover``: the standard deviation of the position error per
axis over the hover phase (report.py's ``hover_std_m``), against the paper's "about
0.75 cm for x and y and about 0.2 cm for z".
(b) ``fly --sim 1 --scenario step``: a 0.5 m step of the reference in x, then in z; rise
time (10 % to 90 %), overshoot and 5 % settling time of each, from the mocap samples.  The
paper shows the curves without numbers: ours are judged against the design the default
gains were chosen for (bridge/control/position.py: zeta 0.95, wn 7 rad/s in x, y and
9 rad/s in z): overshoot under 10 %, settling within 2 s.

Usage: .venv/bin/python tools/experiments/fig06.py [--out DIR] [--quick] [--seed N]
"""
from __future__ import annotations

import sys

import numpy as np

import common
import virtual_flights as flights

NAME = "fig06"
TITLE = "Fig. 6: hover error (a) and position step responses (b), one vehicle"
STEP = 0.5                  # [m] flight.step_size


WINDOW = 3.0                # [s] after a step in which it is judged (the z step comes 4 s after x)


def step_metrics(t: np.ndarray, y: np.ndarray, t0: float, y0: float, size: float) -> dict:
    """Rise time (10-90 %), overshoot [fraction of the step] and 5 % settling time [s] of a
    response y(t) to a step of ``size`` at t0 from y0, over WINDOW seconds."""
    s = (y - y0) / size
    after = (t >= t0) & (t <= t0 + WINDOW)
    t, s = t[after] - t0, s[after]
    rise = t[np.argmax(s >= 0.9)] - t[np.argmax(s >= 0.1)]
    outside = np.flatnonzero(np.abs(s - 1.0) > 0.05)
    settle = t[outside[-1] + 1] if len(outside) and outside[-1] + 1 < len(t) else (0.0 if not len(outside) else np.inf)
    return {"rise_s": float(rise), "overshoot": float(max(s.max() - 1.0, 0.0)), "settle_s": float(settle)}


def run(out_dir, quick=False, seed=1) -> common.Result:
    work = out_dir / "work" / NAME
    hover_s = 10.0 if quick else 30.0
    _, an, series = flights.fly(work, "hover", 1, {}, scenario="hover", duration=hover_s, seed=seed)
    std = np.array(an["vehicles"]["1"]["hover_std_m"])
    _, _, st = flights.fly(work, "step", 1, {"flight": {"step_size": STEP}}, scenario="step",
                           duration=8.0, seed=seed)
    tr = st["tracks"][1]
    # the steps are jumps of the reference: find them in the reference itself
    ref_t, ref = tr.t, tr.ref
    ok = np.all(np.isfinite(ref), axis=1)
    jumps = {}
    for axis in (0, 2):
        d = np.diff(ref[ok, axis])
        k = np.flatnonzero(np.abs(d - STEP) < 0.05)
        if len(k):
            i = np.flatnonzero(ok)[k[0]]
            jumps[axis] = (ref_t[i + 1], ref[i, axis])
    metrics = {ax: step_metrics(tr.t, tr.pos[:, ax], t0, y0, STEP) for ax, (t0, y0) in jumps.items()}

    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    t_h, pos, refh = flights.phase_window(series, 1, "hover")
    for k, (c, lab) in enumerate(zip("rgb", "xyz")):
        axes[0].plot(t_h - t_h[0], (pos[:, k] - refh[:, k]) * 100, c, lw=0.7, label=f"e_{lab}")
    axes[0].set(title="(a) hover error", xlabel="t [s]", ylabel="error [cm]")
    axes[0].legend()
    for ax_i, (axis, lab) in zip((1, 2), ((0, "x"), (2, "z"))):
        if axis in jumps:
            t0 = jumps[axis][0]
            sel = (tr.t > t0 - 0.5) & (tr.t < t0 + 3.0)
            axes[ax_i].plot(tr.t[sel] - t0, tr.ref[sel, axis], "k--", label="reference")
            axes[ax_i].plot(tr.t[sel] - t0, tr.pos[sel, axis], "b", label="mocap")
        axes[ax_i].set(title=f"(b) step in {lab}", xlabel="t [s]", ylabel=f"{lab} [m]")
        axes[ax_i].legend()
    fig.tight_layout()
    figure = flights.save_figure(fig, out_dir, NAME)

    rows = [
        common.Row("(a) hover std x", "about 0.75 cm", std[0] * 100, "cm", "0.375-1.5 cm (x 1/2 to 2)",
                   bool(0.375 <= std[0] * 100 <= 1.5)),
        common.Row("(a) hover std y", "about 0.75 cm", std[1] * 100, "cm", "0.375-1.5 cm (x 1/2 to 2)",
                   bool(0.375 <= std[1] * 100 <= 1.5)),
        common.Row("(a) hover std z", "about 0.2 cm", std[2] * 100, "cm", "0.1-0.4 cm (x 1/2 to 2)",
                   bool(0.1 <= std[2] * 100 <= 0.4)),
    ]
    for axis, lab in ((0, "x"), (2, "z")):
        m = metrics.get(axis)
        if m is None:
            rows.append(common.Row(f"(b) {lab} step", "curve shown", float("nan"), "", "step found", False))
            continue
        rows += [common.Row(f"(b) {lab} step rise time 10-90 %", "curve only", m["rise_s"], "s", "-", None),
                 common.Row(f"(b) {lab} step overshoot", "curve only", m["overshoot"] * 100, "%",
                            "< 10 % (design: zeta 0.95)", bool(m["overshoot"] < 0.10)),
                 common.Row(f"(b) {lab} step 5 % settling", "curve only", m["settle_s"], "s", "< 2 s",
                            bool(m["settle_s"] < 2.0))]
    notes = [f"hover: {an['vehicles']['1']['hover_samples']} mocap samples over {hover_s:.0f} s of flight "
             f"(scenario time), default room air (bridge/loopback/plant.py Disturbance)",
             "step: the step scenario, 0.5 m in x then in z (flight.step_size)"]
    return common.Result(NAME, TITLE, rows, figure, notes,
                         {"hover_std_m": std.tolist(), "steps": {("x", "y", "z")[a]: m for a, m in metrics.items()}})


if __name__ == "__main__":
    sys.exit(common.experiment_main(sys.modules[__name__]))
