"""Benchmark: wall time of one loopback Plant.step (and one Imu.sample) per call.

For each vehicle count n in N_VEHICLES: REPEATS runs of STEPS steps at 600 Hz of
vehicles placed at 1 m at hover rotor speed with the air disturbance on (placed
anew before each run, so that the open-loop vehicles are still airborne: 0.5 s),
and the same for vehicles resting on the floor (the contact path).  Prints the
median time per call and one JSON line
``{"bench": "plant_speed", "step_us": {"1": ..}, "floor_step_us": {..}, "imu_us": {..}}``.

    .venv/bin/python tools/bench/plant_speed.py
"""
from __future__ import annotations

import json
import platform
import statistics
import time

import numpy as np

from microswarm.airframe import load_airframe
from microswarm.bridge.loopback.plant import Plant
from microswarm.bridge.loopback.sensors import Imu
from microswarm.onboard import ONBOARD

N_VEHICLES = (1, 20, 100)
STEPS = 300
REPEATS = 41
DT = ONBOARD.tick_dt


def _median_us(fn, reset=lambda: None, steps: int = STEPS, repeats: int = REPEATS) -> float:
    runs = []
    for _ in range(repeats):
        reset()
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        runs.append((time.perf_counter() - t0) / steps)
    return 1e6 * statistics.median(runs)


def main() -> None:
    af = load_airframe()
    step_us, floor_us, imu_us = {}, {}, {}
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
    print(json.dumps({"bench": "plant_speed", "python": platform.python_version(),
                      "numpy": np.__version__, "step_us": step_us, "floor_step_us": floor_us,
                      "imu_us": imu_us}))


if __name__ == "__main__":
    main()
