"""Cost of one position-controller tick (bridge/control/position.py) at n vehicles: the compiled
controller (one C call, bridge/control/compiled) against its numpy reference, in one run (issue 24).

The state is a group in flight: vehicles moving on smooth references (``ReferenceBatch.sample``,
whose arrays are views of one table, as the group node passes them), errors of a few cm, tilted
attitudes, the default gains with every fifth vehicle on ArduPilot's (``vehicle_gains``).  Each
figure is the median over ``--repeat`` runs of timeit's mean over ``--number`` calls, the cases
alternating so that both see the same machine; warm (the calls repeat on the same arrays).

    .venv/bin/python tools/bench/controller_cost.py [--sizes 5,20,250] [--repeat 9] [--number 500]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import timeit

import numpy as np
from scipy.spatial.transform import Rotation

from microswarm.airframe import load_airframe
from microswarm.bridge.control import reference as ref_mod
from microswarm.bridge.control.position import PositionController, PositionGains, reference_update
from microswarm.bridge.mavlink import ardupilot


def cases(n: int):
    """The compiled and the numpy tick of one n-vehicle group, and what each returns agreeing."""
    af = load_airframe()
    rng = np.random.default_rng(n)
    start = rng.uniform(-2, 2, (n, 3)) + [0, 0, 1.5]
    refs = ref_mod.ReferenceBatch([ref_mod.smooth_move(p, p + rng.uniform(-1, 1, 3), 0.0, 3.0, 0.0, rng.uniform(-3, 3))
                                   for p in start])
    ref = refs.sample(1.2)
    pos = ref.pos + rng.normal(0, 0.03, (n, 3))
    vel = ref.vel + rng.normal(0, 0.05, (n, 3))
    R = Rotation.from_rotvec(rng.normal(0, 0.1, (n, 3))).as_matrix()
    ap = PositionGains.for_attitude_lag(af.mass, ardupilot.ATTITUDE_TC, ardupilot.VERTICAL_TC)
    vg = {i: ap for i in range(0, n, 5)}
    c_ctl = PositionController(af, n, None, vg)
    py_ctl = PositionController(af, n, None, vg, compiled=False)
    a, b = c_ctl.update(pos, vel, R, ref, 0.01), reference_update(py_ctl, pos, vel, R, ref, 0.01)
    worst = max(float(np.max(np.abs(getattr(a, f) - getattr(b, f)))) for f in ("quat", "thrust", "body_rates", "R_des"))
    return {"compiled": lambda: c_ctl.update(pos, vel, R, ref, 0.01),
            "numpy": lambda: reference_update(py_ctl, pos, vel, R, ref, 0.01)}, worst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5,20,250", help="vehicle counts, comma-separated")
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--number", type=int, default=500)
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    out = {}
    for n in sizes:
        fns, worst = cases(n)
        runs = {k: [] for k in fns}
        for _ in range(args.repeat):
            for name, fn in fns.items():
                runs[name].append(1e6 * timeit.timeit(fn, number=args.number) / args.number)
        us = {name: round(statistics.median(r), 2) for name, r in runs.items()}
        out[n] = dict(us, speedup=round(us["numpy"] / us["compiled"], 1), max_abs_difference=worst)
        print(f"n = {n:4d}: compiled {us['compiled']:8.2f} us   numpy {us['numpy']:8.2f} us   "
              f"x {out[n]['speedup']:5.1f}   largest difference {worst:.1e}   "
              f"(median of {args.repeat} x {args.number})")
    print(json.dumps({"bench": "controller_cost", "us_per_update": out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
