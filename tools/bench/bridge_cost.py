"""Bridge CPU cost per vehicle per 100 Hz tick: telemetry in, poses, control, encode, send, log.

n vehicles in flight are ticked on synthetic poses (a pose bus filled each tick, the
loopback air as the link, a flight log to a temporary directory) with the telemetry a
vehicle sends (ATTITUDE_QUATERNION at 50 Hz, HEARTBEAT at 1 Hz, pymavlink-packed) on the
air; no plant and no firmware run, so the figure is the bridge's own.  In groups of 5
with radio modules of 5 (the default layout, the paper's grouping), hosted two ways:

- **worker**: one group node over all the groups, as a worker process hosts them;
- **node per group**: one group node per group, as before workers (and as ``--nodes
  inline`` still does): every node pays its fixed cost per tick.

Beside them, pymavlink's encode of one SET_ATTITUDE_TARGET in the same run, so the figure
reads as a multiple of the Python codec's floor (issue 11's aim: at most one at 200).

    .venv/bin/python tools/bench/bridge_cost.py [--ticks 300] [--sizes 20,100,200,1000]
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from microswarm.airframe import load_airframe
from microswarm.bridge.logs.writer import FlightLog
from microswarm.bridge.daemon.group_node import GroupNode
from microswarm.bridge.links.loopback import LoopbackLink, RadioMedium
from microswarm.bridge.daemon.radio import RadioModule, RadioTiming
from microswarm.bridge.control.reference import ReferenceBatch, hold
from microswarm.bridge.daemon.supervisor import node_settings
from microswarm.bridge.phases import Phase
from microswarm.clock import VirtualClock
from microswarm.config import VehicleSpec, load_config
from microswarm.mocap.pose_bus import PoseBus

GROUP = 5


def vehicles(n: int):
    """The default layout's vehicles; beyond MAVLink's 250 system ids (1000 vehicles: several
    radio networks' worth) the ids repeat, each vehicle still on a channel of its own."""
    cfg = load_config(None, n_sim=min(n, 250))
    specs = list(cfg.vehicles)
    for i in range(len(specs), n):
        g = i // GROUP
        specs.append(VehicleSpec(i % 250 + 1, (0.0, 0.0, 0.0), f"g{g + 1}", f"radio-g{g + 1}", i))
    return cfg, specs


def build(n: int, per_group_nodes: bool, log_dir: str):
    cfg, specs = vehicles(n)
    af = load_airframe()
    clock = VirtualClock()
    medium = RadioMedium(clock, 0.0, 0.0)
    bus = PoseBus(n)
    log = FlightLog(log_dir, None, sorted({v.sysid for v in specs}))
    modules, by_group = {}, {}
    for s in specs:
        if s.radio_module not in modules:
            chans = [x.channel for x in specs if x.radio_module == s.radio_module]
            modules[s.radio_module] = RadioModule(s.radio_module, LoopbackLink(medium, chans, name=s.radio_module),
                                                  chans, RadioTiming())
        by_group.setdefault(s.group, []).append(s)
    hosted = list(by_group.values()) if per_group_nodes else [specs]
    nodes = []
    for group in hosted:
        mods = {s.radio_module: modules[s.radio_module] for s in group}
        node = GroupNode(group[0].group if per_group_nodes else "w1", group, node_settings(cfg), af, clock, bus,
                         [specs.index(s) for s in group], mods, log=log)
        node.take_over(0.0, {s.sysid: Phase.FLYING for s in group})   # in flight: setpoints every tick
        for v in node.vehicles:
            v.tm.last_frame = 0.0
        node.references = ReferenceBatch([hold((p[0], p[1], 1.0)) for p in node.pos])
        nodes.append(node)
    return clock, bus, nodes, log, medium, specs


def telemetry(specs, ticks: int) -> list[list[tuple[int, bytes]]]:
    """Per tick, the (channel, bytes) the vehicles send: ATTITUDE_QUATERNION every other tick,
    a HEARTBEAT (flying, armed) once a second, each vehicle with its own sequence numbers."""
    mavs = [mavlink.MAVLink(None, srcSystem=s.sysid, srcComponent=1) for s in specs]
    out = []
    for k in range(ticks):
        sent = []
        for s, mav in zip(specs, mavs):
            parts = []
            if k % 2 == 0:
                parts.append(mav.attitude_quaternion_encode(10 * k, 1.0, 0, 0, 0, 0.01, 0.02, 0.03).pack(mav))
                mav.seq = (mav.seq + 1) % 256
            if k % 100 == 0:
                parts.append(mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                                                  mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 2, 4).pack(mav))
                mav.seq = (mav.seq + 1) % 256
            if parts:
                sent.append((s.channel, b"".join(parts)))
        out.append(sent)
    return out


def run(n: int, per_group_nodes: bool, ticks: int) -> float:
    """Median wall time per vehicle per tick [us] over ``ticks`` ticks."""
    with tempfile.TemporaryDirectory() as d:
        clock, bus, nodes, log, medium, specs = build(n, per_group_nodes, d)
        air = telemetry(specs, ticks)
        rng = np.random.default_rng(0)
        idx = np.arange(n)
        quat = np.tile([1.0, 0, 0, 0], (n, 1))
        base = np.array([[0.0, 0.0, 1.0]]) + rng.normal(0, 0.3, (n, 3))
        per_tick = []
        for k in range(ticks):
            t = k * 0.01
            clock.sleep_until(t)
            for ch, data in air[k]:
                medium.from_vehicle(ch, data, t - 0.005)
            pos = base + rng.normal(0, 0.003, (n, 3))
            bus.publish(idx, t - 0.008, pos, quat, pos, np.zeros((n, 3)))
            t0 = time.perf_counter()
            for node in nodes:
                node.tick(t)
            log.tick(t)                         # the host hands the tick's buffers to the writer
            per_tick.append(time.perf_counter() - t0)
            medium.take_for_vehicles(t + 1.0)   # the air is drained, as the fleet would
        frames = sum(v.tm.frames for node in nodes for v in node.vehicles)
        assert frames > n * ticks // 3, f"telemetry did not arrive ({frames} frames)"   # the fixture is real
        log.close()
        bus.close()
    return 1e6 * statistics.median(per_tick[20:]) / n


def codec_floor(reps: int = 20000) -> float:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    t0 = time.perf_counter()
    for i in range(reps):
        mav.set_attitude_target_encode(i, 1, 1, 0, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, 0.5).pack(mav)
    return 1e6 * (time.perf_counter() - t0) / reps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--sizes", default="20,100,200,1000")
    a = ap.parse_args()
    sizes = [int(x) for x in a.sizes.split(",")]
    floor = codec_floor()
    print(f"pymavlink SET_ATTITUDE_TARGET encode: {floor:.2f} us (the Python codec's floor)")
    out = {"codec_us": round(floor, 2), "worker": {}, "node_per_group": {}}
    for n in sizes:
        worker = run(n, False, a.ticks)
        per_group = run(n, True, a.ticks) if n <= 250 else None
        out["worker"][n] = round(worker, 2)
        out["node_per_group"][n] = round(per_group, 2) if per_group is not None else None
        extra = (f", {per_group:6.1f} us with a node per group ({per_group / floor:4.1f}x)"
                 if per_group is not None else "")
        print(f"{n:4d} vehicles in groups of {GROUP}: {worker:6.1f} us per vehicle per tick on one worker "
              f"({worker / floor:4.2f}x the encode){extra}", flush=True)
    print(json.dumps({"bench": "bridge_cost", **out}))


if __name__ == "__main__":
    main()
