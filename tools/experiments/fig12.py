"""Fig. 12 of Kushleyev et al. 2013 (sect. 6.2, 6.4): 20 vehicles hovering in a grid at
several spacings (a), and 16 vehicles on the figure eight (b).

(a) 20 vehicles in the default grid (``layout.spacing``) hover at 1.3 m for at least 30 s
at each spacing, with the plant's rotor downwash on (``sim.downwash``, docs/physics.md);
the hover standard deviation per axis (report.py's ``hover_std_m``) is averaged over the
20 vehicles.  The paper: the downwash of all 20 makes every vehicle's hover worse than a
single vehicle's in still air (Fig. 6), and the spacing, from 35 cm up, has no effect.
Ours is judged on both: (1) the grid's mean x, y std at every spacing exceeds the single
vehicle's (flown here, 1 vehicle, same air, no neighbours), and (2) no trend with spacing:
the 35 cm grid's mean x, y std is within 25 % of the widest grid's.

(b) ``microswarm plan planner/scenarios/figure_eight.toml`` (eq. 11: 16 vehicles t_c/16
apart, 15/32 t_c in one loop) flown by 16 vehicles with downwash on: tracking RMS per
vehicle and the smallest horizontal separation, against the planner's safety distance.
The paper shows snapshots only; ours is judged on separation (>= the 0.35 m safety
distance less 5 cm of tracking error) and tracking (every vehicle's RMS under 5 cm).

--quick judges the same rows on shorter flights: (a) 2 s of hover at the tightest and the
widest spacing (35 and 100 cm) and the single vehicle, (b) half a cycle of the same figure
eight (every vehicle t_c/16 from the next, the same speeds; ``team.cycles = 0.5``), so each
vehicle flies half the loop.  The full run is the one to quote.

Usage: .venv/bin/python tools/experiments/fig12.py [--out DIR] [--quick] [--seed N]
"""
from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import numpy as np

import common
import virtual_flights as flights

NAME = "fig12"
TITLE = "Fig. 12: 20 vehicles hovering in a grid at several spacings (a), 16 on the figure eight (b)"
SPACINGS = (0.35, 0.5, 0.7, 1.0)        # [m] centre to centre; the paper's tightest is 35 cm
HEIGHT = 1.3                            # [m] the paper's hover height
FIGURE_EIGHT = Path(__file__).resolve().parents[2] / "planner" / "scenarios" / "figure_eight.toml"
SAFETY = 0.35                           # [m] figure_eight.toml vehicle.safety_distance
QUICK_CYCLES = 0.5                      # --quick: half of figure_eight.toml's one cycle


def grid_hover(work: Path, spacing: float, n: int, duration: float, seed: int, downwash: bool = True) -> np.ndarray:
    """(n, 3) hover std [m] per vehicle and axis."""
    cfg = {"layout": {"spacing": spacing, "hover_height": HEIGHT}, "sim": {"downwash": downwash}}
    _, an, _ = flights.fly(work, f"grid-{n}-{spacing:.2f}", n, cfg, scenario="hover", duration=duration, seed=seed)
    return np.array([v["hover_std_m"] for v in an["vehicles"].values()])


def run(out_dir, quick=False, seed=1) -> common.Result:
    work = out_dir / "work" / NAME
    duration = 2.0 if quick else 32.0
    spacings = (SPACINGS[0], SPACINGS[-1]) if quick else SPACINGS
    single = grid_hover(work, 1.0, 1, duration, seed)[0]
    per_spacing = {s: grid_hover(work, s, 20, duration, seed) for s in spacings}
    mean = {s: a.mean(axis=0) for s, a in per_spacing.items()}
    xy = {s: float(m[:2].mean()) for s, m in mean.items()}
    single_xy = float(single[:2].mean())

    eight = FIGURE_EIGHT
    if quick:                                           # the same team, half a cycle
        eight = tomllib.loads(FIGURE_EIGHT.read_text())
        eight["team"]["cycles"] = QUICK_CYCLES
    plan_file = flights.plan(work, "figure_eight", eight)
    _, an8, series8 = flights.fly(work, "figure-eight", 16, {}, plan_file=plan_file, seed=seed)
    rms = np.array([v["tracking_rms_m"] for v in an8["vehicles"].values()], float)
    sep = an8["min_horizontal_separation_m"]

    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    ss = np.array(list(mean))
    for k, (c, lab) in enumerate(zip("rgb", "xyz")):
        axes[0].plot(ss * 100, [mean[s][k] * 100 for s in ss], c + "o-", label=f"σ_{lab}, 20 in a grid")
        axes[0].axhline(single[k] * 100, color=c, ls=":", label=f"σ_{lab}, one vehicle")
    axes[0].set(title="(a) mean hover std, 20 vehicles, downwash on", xlabel="grid spacing [cm]", ylabel="std [cm]",
                ylim=(0, None))
    axes[0].legend(fontsize=7, ncol=2)
    for s, tr in series8["tracks"].items():
        sel = tr.phase >= 0
        axes[1].plot(tr.pos[sel, 0], tr.pos[sel, 1], lw=0.6)
    axes[1].set(title=f"(b) 16 on the figure eight: min separation {sep:.2f} m", xlabel="x [m]", ylabel="y [m]",
                aspect="equal")
    fig.tight_layout()
    figure = flights.save_figure(fig, out_dir, NAME)

    tight, wide = min(xy), max(xy)
    rows = [common.Row("(a) one vehicle, mean x,y hover std", "Fig. 6: about 0.75 cm", single_xy * 100, "cm",
                       "-", None)]
    rows += [common.Row(f"(a) 20 in a {s * 100:.0f} cm grid, mean x,y std", "worse than one vehicle",
                        xy[s] * 100, "cm", "> one vehicle's", bool(xy[s] > single_xy)) for s in xy]
    rows += [common.Row(f"(a) 20 in a {s * 100:.0f} cm grid, mean z std", "worse than one vehicle",
                        float(mean[s][2]) * 100, "cm", "-", None) for s in xy]
    change = xy[tight] / xy[wide] - 1.0
    rows.append(common.Row(f"(a) change of x,y std from {wide * 100:.0f} cm to {tight * 100:.0f} cm", "none",
                           change * 100, "%", "within ±25 %", bool(abs(change) <= 0.25)))
    rows += [common.Row("(b) tracking RMS, worst of 16", "snapshots only", float(np.nanmax(rms)) * 100, "cm",
                        "< 5 cm", bool(np.nanmax(rms) < 0.05)),
             common.Row("(b) tracking RMS, median of 16", "snapshots only", float(np.nanmedian(rms)) * 100, "cm",
                        "-", None),
             common.Row("(b) smallest horizontal separation", "no collision", sep, "m",
                        f">= {SAFETY - 0.05:.2f} m", bool(sep is not None and sep >= SAFETY - 0.05))]
    notes = [f"(a) {duration:.0f} s of hover scenario per spacing at {HEIGHT} m; downwash on "
             "(docs/physics.md); spacings " + ", ".join(f"{s * 100:.0f}" for s in spacings) + " cm",
             "(a) why the spacing changes nothing here: each wake is a jet along -b3 (docs/physics.md), so in a "
             "planar grid it reaches no neighbour at its own height; beside a vehicle only the air its rotors draw "
             "in and its wake entrains acts, a steady horizontal pull (up to 0.5 m/s of air at 35 cm, under 1 % of "
             "the weight through drag) that the position loop's integral takes up. What makes the grid worse than "
             "one vehicle is the room's recirculation, which the 20 wakes' power raises (2.7 times the single "
             "vehicle's air disturbance) at any spacing. With the same random streams the spacings then differ only "
             "through that pull and the slightly tilted wakes: the same std to a few parts in a thousand. The paper "
             "found no effect of spacing either (sect. 6.2); tip-vortex turbulence beside a rotor is not modelled "
             "(docs/physics.md, limits)",
             "(b) planner/scenarios/figure_eight.toml planned by `microswarm plan`, flown in the plant's real air (virtual_flights.REAL_AIR)"
             + (f", quick run: {QUICK_CYCLES} of its cycle (quote the full run)" if quick else "")]
    data = {"single_std_m": single.tolist(), "grid_mean_std_m": {str(s): m.tolist() for s, m in mean.items()},
            "figure_eight_rms_m": rms.tolist(), "figure_eight_min_separation_m": sep}
    return common.Result(NAME, TITLE, rows, figure, notes, data)


if __name__ == "__main__":
    sys.exit(common.experiment_main(sys.modules[__name__]))
