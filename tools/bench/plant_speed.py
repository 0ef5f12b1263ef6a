"""Benchmark: wall time of one loopback Plant.step (and one Imu.sample) per call.

For each vehicle count n in N_VEHICLES: REPEATS runs of STEPS steps at 600 Hz of
vehicles placed at 1 m at hover rotor speed with the air disturbance on (placed
anew before each run, so that the open-loop vehicles are still airborne: 0.5 s),
and the same for vehicles resting on the floor (the contact path).  Then the same
airborne step with each effect beyond eq. 1-4 switched on alone (docs/physics.md:
ceiling, inflow, downwash, battery) and all together, the vehicles in a grid of
0.35 m (the paper's tightest, Fig. 12a) so that the downwash's pairwise arrays are
those of a real swarm.  Prints the median time per call and one JSON line
``{"bench": "plant_speed", "step_us": {"1": ..}, "floor_step_us": {..}, "imu_us": {..},
"effects_step_us": {"inflow": {"1": ..}, ..}}``.

    .venv/bin/python tools/bench/plant_speed.py
"""
from __future__ import annotations

import json
import math
import platform
import statistics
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
    "battery": {"battery": True},
    "all": {"ground_effect": True, "ceiling_height": 2.5, "inflow": True, "downwash": True, "battery": True},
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


def main() -> None:
    af = load_airframe()
    step_us, floor_us, imu_us = {}, {}, {}
    effects_us: dict[str, dict[str, float]] = {name: {} for name in EFFECTS}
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
            p = Plant(af, n, np.random.default_rng(1), **kw)

            def placed(p=p):
                p.set_pose(slice(None), grid)
                p.rotor_speed[:] = hover

            effects_us[name][str(n)] = _median_us(lambda p=p: p.step(hover, DT), placed, repeats=EFFECT_REPEATS)
        print("         with " + ", ".join(f"{name} {effects_us[name][str(n)]:6.1f} us" for name in EFFECTS)
              + f"  (grid of 0.35 m, median of {EFFECT_REPEATS} runs)")
    print(json.dumps({"bench": "plant_speed", "python": platform.python_version(),
                      "numpy": np.__version__, "step_us": step_us, "floor_step_us": floor_us,
                      "imu_us": imu_us, "effects_step_us": effects_us}))


if __name__ == "__main__":
    main()
