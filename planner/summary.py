"""What ``microswarm plan`` says: a progress line while it solves and a summary of the plan.

The summary is computed from the plan's trajectories (sampled at the check's rate), not
taken on trust from the solver: per vehicle its duration, peak speed and peak
acceleration; the smallest horizontal separation of eq. 15 (Chebyshev, max(|dx|, |dy|),
as the sampled check measures it) with its pair and time; and from the solver what it
proved (the gap between its plan and its bound) and how long it took.  Numbers are printed
to what they mean: positions and separations to the millimetre, times to 10 ms, speeds
to the cm/s, a gap to 0.1 %.

The progress line is drawn by rich on a terminal (stderr) and redrawn 4 times a second with
the elapsed time; piped, each stage that ends is one plain line instead.
"""
from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np

from .check import sample_positions


@dataclasses.dataclass(frozen=True)
class VehicleFigures:
    """One vehicle's trajectory: sysid, duration [s], peak speed [m/s], peak acceleration [m/s^2]."""

    sysid: int
    duration_s: float
    peak_speed_mps: float
    peak_acceleration_mps2: float


@dataclasses.dataclass(frozen=True)
class Separation:
    """The smallest horizontal separation (eq. 15) [m] between two vehicles, their sysids and
    the time [s] it happens; None for a plan of one vehicle."""

    distance_m: float
    pair: tuple[int, int]
    t_s: float


def vehicle_figures(plan, rate: float = 200.0) -> list[VehicleFigures]:
    """Duration and peaks of each vehicle's trajectory, sampled at ``rate`` [Hz] (>= 100)."""
    out = []
    for v in plan.vehicles:
        tr = v.to_reference()
        ts = np.linspace(tr.t_start, tr.t_end, max(2, int(np.ceil(tr.duration * max(rate, 100.0))) + 1))
        s = tr.sample(ts)
        out.append(VehicleFigures(v.sysid, tr.duration, float(np.linalg.norm(s.vel, axis=1).max()),
                                  float(np.linalg.norm(s.acc, axis=1).max())))
    return out


def min_separation(plan, rate: float = 200.0) -> Separation | None:
    """The smallest horizontal separation max(|dx|, |dy|) [m] of any two vehicles over the
    plan's span, sampled at ``rate`` [Hz], with the pair and the time; None below two vehicles."""
    if len(plan.vehicles) < 2:
        return None
    refs = [v.to_reference() for v in plan.vehicles]
    ts, P = sample_positions(refs, min(r.t_start for r in refs), max(r.t_end for r in refs), max(rate, 100.0))
    ids = [v.sysid for v in plan.vehicles]
    best = None
    for i in range(len(ids) - 1):
        sep = np.abs(P[i + 1:, :, :2] - P[i, None, :, :2]).max(axis=2)      # (n - i - 1, m)
        j, k = np.unravel_index(np.argmin(sep), sep.shape)
        if best is None or sep[j, k] < best.distance_m:
            best = Separation(float(sep[j, k]), (ids[i], ids[i + 1 + j]), float(ts[k]))
    return best


def solver_line(info: dict) -> str:
    """What the solver proved and how long it took, from ``Plan.info``."""
    solver = info.get("solver", "?")
    parts = [f"solver {solver}"]
    cost = info.get("total_cost", info.get("cost"))
    if cost is not None:
        parts.append(f"cost (eq. 12) {cost:.4g}")
    gaps = [info.get("gap")] + [r.get("gap") for r in info.get("regions", []) if isinstance(r, dict)]
    gaps = [g for g in gaps if g is not None]
    if gaps:
        bound = info.get("bound")
        parts.append(f"proven gap {100 * max(gaps):.1f} %" + (f" (bound {bound:.4g})" if bound is not None else ""))
    elif solver.startswith(("minsnap", "hungarian")):
        parts.append("optimal (one convex QP per vehicle)" if solver == "hungarian" else "optimal (one convex QP)")
    elif solver.startswith("miqp"):
        parts.append("gap unknown (no bound)")
    if info.get("t_solve_s") is not None:
        first = info.get("t_first_s")
        parts.append(f"solved in {info['t_solve_s']:.2f} s" + (f" (first plan at {first:.2f} s)" if first is not None else ""))
    if info.get("refinements"):
        parts.append(f"{info['refinements']} re-solve{'s' if info['refinements'] > 1 else ''} after the sampled check")
    if info.get("plan_time_s") is not None:
        parts.append(f"planned in {info['plan_time_s']:.2f} s")
    return ", ".join(parts)


MAX_ROWS = 20      # lines of vehicle figures; beyond, the vehicles with the largest peak accelerations


def _figures_text(f: VehicleFigures) -> str:
    return (f"{f.duration_s:.2f} s, peak speed {f.peak_speed_mps:.2f} m/s, "
            f"peak acceleration {f.peak_acceleration_mps2:.2f} m/s^2")


def summary_lines(plan, rate: float = 200.0) -> list[str]:
    """The summary of a checked plan, one fact a line (without the ``plan:`` prefix).
    Vehicles whose figures read the same are one line ("vehicles 1-16: ...")."""
    from microswarm.sightings import vehicle_set
    figs = vehicle_figures(plan, rate)
    n = len(figs)
    span = max(f.duration_s for f in figs)
    lines = [f"{n} vehicle{'s' if n != 1 else ''}, {span:.2f} s; {solver_line(plan.info)}"]
    sep = min_separation(plan, rate)
    chk = plan.check
    verdict = "check ok" if plan.ok else f"check FAILED ({len(chk.get('violations', []))} violations)"
    if sep is None:
        lines.append(f"one vehicle: no separation to keep; {verdict}")
    else:
        lines.append(f"min separation {sep.distance_m:.3f} m (horizontal, eq. 15) between vehicles {sep.pair[0]} "
                     f"and {sep.pair[1]} at t = {sep.t_s:.2f} s; {verdict}")
    if chk.get("min_clearance_m") is not None:
        lines[-1] += f"; min obstacle clearance {chk['min_clearance_m']:.3f} m"
    same: dict[str, list] = {}
    for f in figs:
        same.setdefault(_figures_text(f), []).append(f)
    rows = sorted(same.items(), key=lambda kv: -kv[1][0].peak_acceleration_mps2)
    if len(rows) > MAX_ROWS:
        lines.append(f"the {MAX_ROWS} largest peak accelerations of {n} vehicles:")
        rows = rows[:MAX_ROWS]
    else:
        rows.sort(key=lambda kv: kv[1][0].sysid)
    for text, group in rows:
        lines.append(f"  {vehicle_set([f.sysid for f in group], n)}: {text}")
    return lines


class Progress:
    """The planner's progress: ``stage(text)`` names what runs now, ``done(text)`` reports a
    stage that ended.  On a terminal a rich live line on stderr shows the stage and the time
    elapsed (redrawn 4 Hz from its own thread: the solver is never called back); otherwise
    only the ``done`` lines are printed, plain.  A context manager; ``enabled=False`` is silent."""

    def __init__(self, label: str, enabled: bool = True, stream=None):
        self.label, self.enabled = label, enabled
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.perf_counter()
        self.text = "starting"
        self._live = None
        self._console = None

    def __rich__(self):
        from rich.text import Text
        return Text(f"plan: {self.label}: {self.text} ({time.perf_counter() - self.t0:.1f} s)")

    def __enter__(self) -> "Progress":
        if self.enabled and self.stream.isatty():
            from rich.console import Console
            from rich.live import Live
            self._console = Console(file=self.stream)
            self._live = Live(self, console=self._console, refresh_per_second=4, transient=True)
            self._live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._live is not None:
            self._live.__exit__(*exc)
            self._live = None

    def stage(self, text: str) -> None:
        self.text = text

    def done(self, text: str) -> None:
        if not self.enabled:
            return
        line = f"plan: {text}"
        if self._console is not None:
            self._console.print(line, markup=False, highlight=False)
        else:
            print(line, file=self.stream, flush=True)
