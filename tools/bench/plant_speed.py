"""Benchmark: wall time of one loopback Plant.step (and one Imu.sample) per call.

For each vehicle count n in N_VEHICLES: REPEATS runs of STEPS steps at 600 Hz of
vehicles placed at 1 m at hover rotor speed with the air disturbance on (placed
anew before each run, so that the open-loop vehicles are still airborne: 0.5 s),
and the same for vehicles resting on the floor (the contact path).  Then the same
airborne step with each effect beyond eq. 1-4 switched on alone (docs/physics.md:
ceiling, inflow, downwash, downwash with trailing wakes, battery, rotor drag) and all together
(the trailing wakes in place of the present-position jets), the vehicles in a grid of
0.35 m (the paper's tightest, Fig. 12a) so that the downwash's pairwise arrays are
those of a real swarm.  Prints the median time per call and one JSON line
``{"bench": "plant_speed", "step_us": {"1": ..}, "floor_step_us": {..}, "imu_us": {..},
"effects_step_us": {"inflow": {"1": ..}, ..}}``.  ``--against TREE`` also times the effects
with the plant of another checkout (``git worktree add /tmp/old REV``), each effect of both
measured back to back in one run, and adds ``"against_effects_step_us"`` to the JSON line.

    .venv/bin/python tools/bench/plant_speed.py [--against TREE]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import platform
import statistics
import sys
import time

import numpy as np

from microswarm.airframe import load_airframe
from microswarm.bridge.loopback.plant import Plant
from microswarm.bridge.loopback.sensors import Imu
from microswarm.onboard import ONBOARD

N_VEHICLES = (1, 20, 100, 200)
STEPS = 300
REPEATS = 41
EFFECT_REPEATS = 21
DT = ONBOARD.tick_dt
EFFECTS = {
    "ceiling": {"ceiling_height": 2.5},
    "inflow": {"inflow": True},
    "downwash": {"downwash": True},
    "trail": {"downwash": True, "wake_trail": True},
    "battery": {"battery": True},
    "rotor drag": {"rotor_drag": True},
    "all": {"ground_effect": True, "ceiling_height": 2.5, "inflow": True, "downwash": True, "wake_trail": True,
            "battery": True, "rotor_drag": True},
}


def _median_us(fn, reset=lambda: None, steps: int = STEPS, repeats: int = REPEATS) -> float:
    runs = []
    for _ in range(repeats):
        reset()
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        runs.append((time.perf_counter() - t0) / steps)
    return 1e6 * statistics.median(runs)


def _grid(n: int, spacing: float = 0.35, z: float = 1.0) -> np.ndarray:
    cols = math.ceil(math.sqrt(n))
    return np.array([((k % cols) * spacing, (k // cols) * spacing, z) for k in range(n)])


def _plant_of(tree: str):
    """The Plant class of another checkout's bridge/loopback/plant.py, with the modules beside it
    (its package loaded under another name; the rest of microswarm is ours)."""
    folder = f"{tree}/bridge/loopback"
    spec = importlib.util.spec_from_file_location("plant_against", f"{folder}/__init__.py",
                                                  submodule_search_locations=[folder])
    if spec is None or not os.path.exists(f"{folder}/plant.py"):
        raise SystemExit(f"plant_speed: no bridge/loopback/plant.py under {tree}")
    package = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = package         # its dataclasses look their module up there
    spec.loader.exec_module(package)
    return importlib.import_module("plant_against.plant").Plant


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--against", metavar="TREE", help="also time the effects with the plant of this checkout")
    args = ap.parse_args()
    classes = {"": Plant} | ({"against": _plant_of(args.against)} if args.against else {})
    af = load_airframe()
    step_us, floor_us, imu_us = {}, {}, {}
    effects_us: dict[str, dict[str, dict[str, float]]] = {c: {name: {} for name in EFFECTS} for c in classes}
    for n in N_VEHICLES:
        plant = Plant(af, n, np.random.default_rng(1))
        hover = np.full((n, 4), af.hover_rotor_speed)

        def airborne():
            plant.set_pose(slice(None), (0.0, 0.0, 1.0))
            plant.rotor_speed[:] = hover

        step_us[str(n)] = _median_us(lambda: plant.step(hover, DT), airborne)
        imu = Imu(af, n, np.random.default_rng(2))
        imu_us[str(n)] = _median_us(lambda: imu.sample(plant))
        ground = Plant(af, n, np.random.default_rng(1))
        idle = np.full((n, 4), af.rotor_speed_min)
        floor_us[str(n)] = _median_us(lambda: ground.step(idle, DT))
        print(f"n = {n:3d}: Plant.step {step_us[str(n)]:6.1f} us airborne, {floor_us[str(n)]:6.1f} us"
              f" on the floor; Imu.sample {imu_us[str(n)]:6.1f} us  (median of {REPEATS} runs of {STEPS})")
        grid = _grid(n)
        for name, kw in EFFECTS.items():
            for c, cls in classes.items():       # back to back: the ratio of one moment of the machine
                try:
                    p = cls(af, n, np.random.default_rng(1), **kw)
                except TypeError:                # an older plant without this effect
                    effects_us[c][name][str(n)] = math.nan
                    continue

                def placed(p=p):
                    p.set_pose(slice(None), grid)
                    p.rotor_speed[:] = hover

                effects_us[c][name][str(n)] = _median_us(lambda p=p: p.step(hover, DT), placed,
                                                         repeats=EFFECT_REPEATS)
        for c in classes:
            print(f"{'against' if c else '':>8s} with " + ", ".join(f"{name} {effects_us[c][name][str(n)]:6.1f} us"
                                                               for name in EFFECTS)
                  + f"  (grid of 0.35 m, median of {EFFECT_REPEATS} runs)")
    out = {"bench": "plant_speed", "python": platform.python_version(), "numpy": np.__version__,
           "step_us": step_us, "floor_step_us": floor_us, "imu_us": imu_us, "effects_step_us": effects_us[""]}
    if args.against:
        out["against"], out["against_effects_step_us"] = args.against, effects_us["against"]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
