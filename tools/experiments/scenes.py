"""What the team experiments (Fig. 14, 15) share: a planned scenario of planner/scenarios/
flown by its vehicles, judged on the flight's log: every vehicle flew its plan to the end,
tracking, the smallest separation, and clearance of the obstacles by the mocap positions."""
from __future__ import annotations

from pathlib import Path

import numpy as np

import common
import virtual_flights as flights
from microswarm.planner.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "planner" / "scenarios"


def inside_box(pos: np.ndarray, lo: np.ndarray, hi: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Samples (m, 3) whose prism (half extents ``half``) overlaps the box [lo, hi]."""
    return np.all((pos + half > lo) & (pos - half < hi), axis=1)


def fly_scene(out_dir: Path, work: Path, name: str, scenario_file: Path, seed: int,
              time_limit: float | None = None):
    """Plan the scenario (``time_limit``: the MIQP's per solve, None: the scenario's), fly it;
    returns (rows, series, analysis, scenario)."""
    sc = load_scenario(scenario_file)
    plan_file = flights.plan(work, name, scenario_file, time_limit)
    n = len(sc.vehicles) if sc.vehicles else sum(len(g.vehicles) for g in sc.groups)
    cfg = {"layout": {"group_size": 4}}
    _, an, series = flights.fly(work, name, n, cfg, plan_file=plan_file, seed=seed)
    rms = np.array([v["tracking_rms_m"] or np.nan for v in an["vehicles"].values()])
    sep = an["min_horizontal_separation_m"]
    half = 0.5 * np.asarray(sc.prism)
    hits = 0
    for tr in series["tracks"].values():
        air = tr.pos[:, 2] > 0.05                      # obstacles touch the floor; the floor is not one
        for lo, hi in sc.obstacles:
            hits += int(inside_box(tr.pos[air], np.asarray(lo), np.asarray(hi), half).sum())
    ended = sum(1 for v in an["vehicles"].values() if v["tracking_samples"] > 0 and not v["failsafe_events"])
    rows = [common.Row(f"{name}: vehicles that flew the plan, no failsafe", "all", ended, f"of {n}",
                       "all", ended == n),
            common.Row(f"{name}: tracking RMS, worst vehicle", "snapshots only", float(np.nanmax(rms)) * 100, "cm",
                       "< 5 cm", bool(np.nanmax(rms) < 0.05)),
            common.Row(f"{name}: smallest horizontal separation", "no collision", sep, "m",
                       f">= {sc.safety - 0.05:.2f} m (safety less 5 cm)", bool(sep is not None and sep >= sc.safety - 0.05))]
    if sc.obstacles:
        rows.append(common.Row(f"{name}: mocap samples with the prism in an obstacle", "none", hits, "", "0",
                               hits == 0))
    return rows, series, an, sc


def plot_paths(ax, series, sc, title: str, axes=(0, 1)) -> None:
    for tr in series["tracks"].values():
        sel = tr.phase >= 0
        ax.plot(tr.pos[sel, axes[0]], tr.pos[sel, axes[1]], lw=0.7)
    for lo, hi in sc.obstacles:
        ax.add_patch(__import__("matplotlib.patches", fromlist=["Rectangle"]).Rectangle(
            (lo[axes[0]], lo[axes[1]]), hi[axes[0]] - lo[axes[0]], hi[axes[1]] - lo[axes[1]], color="0.6"))
    lab = "xyz"
    ax.set(title=title, xlabel=f"{lab[axes[0]]} [m]", ylabel=f"{lab[axes[1]]} [m]", aspect="equal")
