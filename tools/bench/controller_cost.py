"""Cost of one position-controller tick (bridge/control/position.py) at n vehicles: the compiled
controller (one C call, bridge/control/compiled) against its numpy reference, in one run (issue 24).

The state is a group in flight: vehicles moving on smooth references (``ReferenceBatch.sample``,
whose arrays are views of one table, as the group node passes them), errors of a few cm, tilted
attitudes, the default gains with every fifth vehicle on ArduPilot's (``vehicle_gains``).  Each
figure is the median over ``--repeat`` runs of timeit's mean over ``--number`` calls, the cases
alternating so that both see the same machine; warm (the calls repeat on the same arrays).

    .venv/bin/python tools/bench/controller_cost.py [--sizes 5,20,250] [--repeat 9] [--number 500]

``--node-sizes 20,250``: instead, ``GroupNode._control`` whole at each size [us per tick, wall]: the
reference sampled, the controller, the finiteness check and the failsafe attitude, the frame
change and the packing, the setpoints handed to the hop cycles.  One group node over its real
links (UDP to a socket per vehicle, as a worker builds them), every vehicle flying on a moving
reference, poses on the bus each tick; the rest of the tick (hop cycles, flush, mocap frames) runs
untimed.  The median over ``--repeat`` runs (each in a fresh interpreter) of the median over 300
ticks; ``--before REV`` measures git revision REV's code too, the two alternating in one run
(its tree built as tools/bench/worker_paths.py builds it).

    .venv/bin/python tools/bench/controller_cost.py --node-sizes 20,250 [--repeat 5] [--before REV]
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import timeit
import types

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


def measure_node(n: int, ticks: int = 300) -> dict:
    """GroupNode._control of an n-vehicle node in flight over its UDP links [us per tick]."""
    from microswarm.airframe import load_airframe as airframe
    from microswarm.bridge.daemon import workers
    from microswarm.bridge.daemon.group_node import GroupNode
    from microswarm.bridge.daemon.radio import RadioModule
    from microswarm.bridge.daemon.supervisor import node_settings, radio_timing
    from microswarm.bridge.mavlink.boundary import time_boot_ms
    from microswarm.bridge.phases import Phase
    from microswarm.clock import RealClock
    from microswarm.config import load_config
    from microswarm.mocap.pose_bus import PoseBus

    cfg = load_config(None, n_sim=n)
    specs = list(cfg.vehicles)
    clock = RealClock()
    clock.wall_epoch = time.time()
    veh, udp = {}, {}
    for s in specs:
        sock = veh[s.channel] = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        udp.setdefault(s.radio_module, {})[s.channel] = sock.getsockname()
    links = workers._udp_links(clock, types.SimpleNamespace(udp=udp, name="w1"))
    modules = {m: RadioModule(m, links[m], list(udp[m]), radio_timing(cfg)) for m in udp}
    wall = []
    with PoseBus(n) as bus:
        node = GroupNode("w1", specs, node_settings(cfg), airframe(), clock, bus, list(range(n)), modules)
        t0 = clock.now()
        node.take_over(t0, {s.sysid: Phase.FLYING for s in specs})
        start = np.array([s.start for s in specs], float) + [0.0, 0.0, 1.0]
        node.references = ref_mod.ReferenceBatch([ref_mod.smooth_move(p, p + [0.5, 0.3, 0.2], t0, 5.0, 0.0, 0.5)
                                                  for p in start])
        rot = Rotation.from_rotvec(np.random.default_rng(n).normal(0, 0.05, (n, 3))).as_quat()[:, [3, 0, 1, 2]]
        act = None
        for k in range(ticks):
            t = clock.now()
            ref = node.references.sample(t)
            pos = ref.pos + 0.01 * np.sin(k + np.arange(n))[:, None]
            bus.publish(np.arange(n), t - 0.002, pos, rot, pos, ref.vel)
            node.t, node._ms_now = t, time_boot_ms(t)
            node._poses(t)
            if act is None:
                act = node._supervise(t)
            w0 = time.perf_counter()
            node._control(t, act)
            wall.append(time.perf_counter() - w0)
            node._transmit(t)
            node._mocap_frames(t)
            node._ms_now = None
            for sock in veh.values():
                while True:
                    try:
                        sock.recv(65535)
                    except BlockingIOError:
                        break
            time.sleep(0.002)
    for s in veh.values():
        s.close()
    for link in {id(v.shared): v.shared for v in links.values()}.values():
        link.close()
    w = wall[ticks // 10:]
    return {"control_us": 1e6 * statistics.median(w), "control_p90_us": 1e6 * float(np.percentile(w, 90))}


def _node_variant(n: int, tree: str | None) -> dict:
    import revision
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--node-one", str(n)], capture_output=True,
                         text=True, env=revision.env_of(tree), timeout=600, cwd=tempfile.gettempdir())
    if out.returncode:
        raise RuntimeError(f"{tree or 'working tree'}: {out.stderr.strip()[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def node_main(args) -> int:
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import revision                                      # the older revision extracted and built

    variants = ([(f"before ({args.before})", revision.tree_of(args.before))] if args.before else []) + [("now", None)]
    sizes = [int(x) for x in args.node_sizes.split(",") if x]
    runs = {(name, n): [] for name, _ in variants for n in sizes}
    for _ in range(args.repeat):                         # alternating, so both see the same machine
        for name, tree in variants:
            for n in sizes:
                runs[(name, n)].append(_node_variant(n, tree))
    out = {}
    for (name, n), rs in runs.items():
        m = out.setdefault(name, {})[n] = {k: round(statistics.median(r[k] for r in rs), 1) for k in rs[0]}
        print(f"{n:4d} vehicles, {name:>20}: _control {m['control_us']:6.0f} us/tick wall "
              f"(p90 {m['control_p90_us']:6.0f} us; median of {args.repeat} runs)", flush=True)
    print(json.dumps({"bench": "controller_cost", "node_control_us": out, "before": args.before}))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5,20,250", help="vehicle counts, comma-separated")
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--number", type=int, default=500)
    ap.add_argument("--node-sizes", help="measure GroupNode._control whole at these vehicle counts instead")
    ap.add_argument("--before", metavar="REV", help="with --node-sizes: also measure this git revision's code")
    ap.add_argument("--node-one", type=int, help=argparse.SUPPRESS)   # one measurement, here, as JSON
    args = ap.parse_args(argv)
    if args.node_one:
        print(json.dumps(measure_node(args.node_one)))
        return 0
    if args.node_sizes:
        return node_main(args)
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
