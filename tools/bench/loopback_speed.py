"""Loopback speed: simulated seconds per wall second for 1, 20 and 100 vehicles (``--sizes``), firmware included.

Every vehicle is armed over MAVLink (COMMAND_LONG) and hovers at 1 m under
SET_ATTITUDE_TARGET frames made by the bridge's codec (GroupCodec), streamed at 100 Hz as the
bridge does, so the firmware runs its full path (parser, estimator, failsafe, eq. 6,
mixer, telemetry).  The thrust of each frame comes from a vertical hold on the plant's
truth (one numpy pass), standing in for the bridge's position loop.

Timed: ``LoopbackFleet.advance_to`` (IMU model, one C call for the fleet's firmware, the
plant, the mocap model) plus feeding the frames (``FirmwareFleet.rx_many``, one C call) and
collecting the vehicles' bytes every 10 ms (``FirmwareFleet.tx_all``, one C call), which is
what the loopback costs a flight; encoding the frames is the bridge's cost and is timed apart.  Median of RUNS runs.

Then, for 100 vehicles (``--breakdown N``), the same loop unrolled to time each part of one
600 Hz tick.

``--world N``: the simulator of ``fly --sim N`` instead (SimWorld: the vehicles on their UDP
ports, mocap served by the NatNet server), driven over real sockets as the daemon drives it
(arm, then a setpoint per vehicle per 10 ms, a NatNet client reading every frame), as fast as
it goes: its cost per 10 ms of simulated time, median over the run, for the batched paths
and, run for run in alternation, for the per-vehicle paths they replaced (one FFI call per
delivered datagram and per vehicle's telemetry, a float32 step copied to a new float64
array, NatNet frames packed body by body, each endpoint read until a read finds nothing),
then the parts of one 10 ms of the batched world.

    .venv/bin/python tools/bench/loopback_speed.py [--runs 5] [--seconds 2] [--sizes 1,20,100,250] [--breakdown 250]
    .venv/bin/python tools/bench/loopback_speed.py --world 250 [--runs 5] [--seconds 2]

Prints the figures and one JSON line.  Single-threaded: pin it (taskset -c 0) for one core.
"""
from __future__ import annotations

import argparse
import json
import math
import socket
import statistics
import struct
import time

import numpy as np

from microswarm.airframe import GRAVITY, load_airframe
from microswarm.bridge.loopback.fleet import LoopbackFleet
from microswarm.bridge.mavlink.boundary import GroupCodec
from microswarm.clock import VirtualClock
from microswarm.onboard import ONBOARD

AF = load_airframe()
HOVER = AF.hover_thrust_normalised
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
SP_EVERY = ONBOARD.tick_hz // 100   # firmware ticks per 100 Hz setpoint


class Swarm:
    """n loopback vehicles armed and hovering, driven the way the bridge drives them."""

    def __init__(self, n: int, seed: int = 1):
        self.n = n
        self.clock = VirtualClock()
        xy = 0.35 * np.stack(np.meshgrid(np.arange(16), np.arange(16)), -1).reshape(-1, 2)[:n]
        starts = np.column_stack([xy, np.ones(n)])
        self.fleet = LoopbackFleet(AF, range(1, n + 1), starts, np.random.default_rng(seed))
        self.fw = self.fleet.firmware
        self.codec = GroupCodec(range(1, n + 1))
        for i in range(n):
            self.fw.rx(i, self.codec.arm(i, True))
        self.encode_s = 0.0
        self.rx_bytes = 0

    def frames(self) -> list[bytes]:
        """One SET_ATTITUDE_TARGET per vehicle: level, thrust from a vertical hold at 1 m."""
        t0 = time.perf_counter()
        p = self.fleet.plant
        acc = 36.0 * (1.0 - p.pos[:, 2]) - 12.0 * p.vel[:, 2]
        thrust = np.clip(HOVER * (1.0 + acc / GRAVITY), 0.0, 1.0)
        rest = np.zeros((self.n, 3))
        out, _ = self.codec.control(np.arange(self.n), int(round(self.clock.now() * 1e3)),
                                    np.tile(LEVEL, (self.n, 1)), rest, thrust, rest, rest, rest)
        self.encode_s += time.perf_counter() - t0
        return out

    def run(self, seconds: float) -> float:
        """Fly ``seconds`` of virtual time; returns the wall time [s] spent outside encoding."""
        self.encode_s = 0.0
        t_wall = time.perf_counter()
        end = self.fleet.time + seconds
        while self.fleet.time < end - 1e-9:
            self.fw.rx_many(list(enumerate(self.frames())))
            self.fleet.advance_to(self.fleet.time + SP_EVERY * self.fleet.dt)
            self.clock.sleep_until(self.fleet.time)
            self.rx_bytes += sum(map(len, self.fw.tx_all()))   # the radio listens once per 10 ms
        return time.perf_counter() - t_wall - self.encode_s


def speed(n: int, runs: int, seconds: float) -> dict:
    rates, enc = [], []
    for r in range(runs):
        s = Swarm(n, seed=r + 1)
        s.run(0.5)                                    # take-off transient, caches warm
        wall = s.run(seconds)
        rates.append(seconds / wall)
        enc.append(s.encode_s / (seconds * 100 * n))
        states = {s.fw.status(i)["state_name"] for i in range(n)}
        assert states == {"flying"}, f"n={n}: vehicles in states {states}"
        z = s.fleet.plant.pos[:, 2]
        assert np.all(np.abs(z - 1.0) < 0.2), "a vehicle left its hover height"
    return {"n": n, "sim_s_per_wall_s": statistics.median(rates),
            "min": min(rates), "max": max(rates), "encode_us_per_frame": 1e6 * statistics.median(enc)}


def breakdown(n: int = 100, seconds: float = 1.0) -> dict:
    """Per-tick cost [us] of each part of LoopbackFleet.advance_to's loop, unrolled here."""
    s = Swarm(n)
    s.run(0.5)
    f, fw = s.fleet, s.fw
    parts = dict.fromkeys(("setpoint_rx", "imu_sample", "firmware_step", "plant_step",
                           "mocap_capture", "tx_collect"), 0.0)
    ticks = int(round(seconds * ONBOARD.tick_hz))
    pc = time.perf_counter
    for k in range(ticks):
        if k % SP_EVERY == 0:
            frames = s.frames()
            t0 = pc()
            fw.rx_many(list(enumerate(frames)))
            parts["setpoint_rx"] += pc() - t0
        t0 = pc()
        gyro, accel = f.imu.sample(f.plant)
        t1 = pc()
        rotor = fw.step(gyro, accel, out=f._rotor_cmd)
        t2 = pc()
        f.plant.step(rotor, f.dt)
        t3 = pc()
        f.ticks += 1
        parts["imu_sample"] += t1 - t0
        parts["firmware_step"] += t2 - t1
        parts["plant_step"] += t3 - t2
        if f.ticks % f.mocap_every == 0:
            t0 = pc()
            f.mocap.capture(f.time, f.plant)
            parts["mocap_capture"] += pc() - t0
        if f.ticks % SP_EVERY == 0:
            t0 = pc()
            fw.tx_all()
            parts["tx_collect"] += pc() - t0
    return {k: 1e6 * v / ticks for k, v in parts.items()}


class World:
    """``fly --sim N``'s simulator (SimWorld) on free ports, driven over UDP as the daemon
    drives it, with a NatNet client on its command port; ``legacy``: through the per-vehicle
    paths the batched ones replaced (for the comparison, same seed)."""

    def __init__(self, n: int, seed: int = 1, legacy: bool = False):
        from microswarm.bridge.loopback.sim_server import SimWorld
        from microswarm.config import load_config
        from microswarm.mocap import natnet_server as nn
        cfg = load_config(None, n_sim=n)
        rng = np.random.default_rng(seed)
        for _ in range(16):
            base = int(rng.integers(20000, 60000 - 256))
            try:
                self.world = SimWorld(cfg, AF, base, 0)
                break
            except OSError:
                continue
        else:
            raise SystemExit("no free UDP ports for the vehicles")
        self.n, self.t, self.legacy = n, 0.0, legacy
        self.codec = GroupCodec([v.sysid for v in cfg.vehicles])
        self.socks = []
        for v in cfg.vehicles:                    # the daemon's side: a socket per vehicle
            k = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            k.bind(("127.0.0.1", 0))
            k.setblocking(False)
            k.connect(("127.0.0.1", base + v.sysid - 1))
            self.socks.append(k)
        self.natnet = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # a NatNet client
        self.natnet.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.natnet.bind(("127.0.0.1", 0))
        self.natnet.setblocking(False)
        for message in (nn.NAT_CONNECT, nn.NAT_REQUEST_MODELDEF):   # frames come once it has asked both
            self.natnet.sendto(struct.pack("<HH", message, 0), ("127.0.0.1", self.world.natnet.command_port))
            time.sleep(0.05)
        for i, k in enumerate(self.socks):
            k.send(self.codec.arm(i, True))
        self.frames = 0
        if legacy:
            fw = self.world.fleet.firmware
            self._bufs = [np.zeros((n, k), np.float32) for k in (3, 3, 4)]
            self._ptrs = [_ffi().from_buffer("float[]", b) for b in self._bufs]

    def _setpoints(self) -> None:
        p = self.world.fleet.plant
        acc = 36.0 * (1.0 - p.pos[:, 2]) - 12.0 * p.vel[:, 2]
        thrust = np.clip(HOVER * (1.0 + acc / GRAVITY), 0.0, 1.0)
        rest = np.zeros((self.n, 3))
        out, _ = self.codec.control(np.arange(self.n), int(round(self.t * 1e3)), np.tile(LEVEL, (self.n, 1)),
                                    rest, thrust, rest, rest, rest)
        for k, frame in zip(self.socks, out):
            k.send(frame)

    def _drain(self) -> None:
        for k in [*self.socks, self.natnet]:
            while True:
                try:
                    k.recv(65535)
                except BlockingIOError:
                    break
                if k is self.natnet:
                    self.frames += 1

    def run(self, seconds: float) -> list[float]:
        """``seconds`` of simulated time, 10 ms at a time; the wall time [s] of each 10 ms."""
        costs = []
        for _ in range(int(round(seconds / 0.01))):
            self._setpoints()                     # the daemon's work: not timed
            self.t += 0.01
            t0 = time.perf_counter()
            self._legacy_step(self.t) if self.legacy else self.world.step(self.t)
            costs.append(time.perf_counter() - t0)
            self._drain()
        return costs

    # -- the per-vehicle paths, as they were ------------------------------------------------
    def _legacy_step(self, t: float) -> None:
        w = self.world
        f, fw = w.fleet, w.fleet.firmware
        (g32, a32, r32), (pg, pa, pr) = self._bufs, self._ptrs
        target = int(round(t * ONBOARD.tick_hz + 1e-9))
        while f.ticks < target:
            for channel, data in _legacy_take(w.io):
                fw.rx(f._vehicle_on[channel], data)
            gyro, accel = f.imu.sample(f.plant)
            g32[...], a32[...] = gyro, accel
            fw._lib.fw_fleet_step(fw._p, f.n, pg, pa, pr)
            f.plant.step(r32.astype(np.float64), f.dt)
            f.ticks += 1
            if f.ticks % f.mocap_every == 0:
                f.mocap.capture(f.time, f.plant)
            if f.ticks % f.tx_every == 0:
                now = f.time
                for i, channel in f.channel_of.items():
                    data = fw.tx(i)
                    if data:
                        w.io.from_vehicle(channel, data, now)
        for frame in f.mocap.ready(t):
            w.frame_no += 1
            poses = {int(w.sysid_of[i]): (frame.pos[i], frame.quat[i]) for i in frame.vehicle}
            w.natnet._send_frame(_legacy_frame(w.natnet, w.frame_no, frame.t_sample, poses, t - frame.t_sample))

    def close(self) -> None:
        self.world.close()
        for k in [*self.socks, self.natnet]:
            k.close()


def _ffi():
    from microswarm.bridge.loopback import firmware
    return firmware._ffi


def _legacy_take(io) -> list:
    out = []
    for key, _ in io._ready.select(0):
        ep = io.endpoints[key.data]
        while (data := ep.recv(0.0)) is not None:
            out.append((key.data, data))
    return out


def _legacy_frame(server, frame_number, t, poses, latency, marker_error=0.0) -> bytes:
    from microswarm.mocap import natnet_server as nn
    rbs = []
    for i in sorted(set(server.bodies) | {int(k) for k in poses}):
        pose = poses.get(i)
        vals = [float(v) for v in (*pose[0], *pose[1])] if pose is not None else []
        if len(vals) == 7 and all(math.isfinite(v) for v in vals):
            x, y, z, qw, qx, qy, qz = vals
            rbs.append(struct.pack("<i3f4ffh", i, x, y, z, qx, qy, qz, qw, marker_error, 0x01))
        else:
            rbs.append(struct.pack("<i3f4ffh", i, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0x00))
    stamp = max(0, int(round(t * nn.CLOCK_HZ)))
    later = max(0, int(round((t + latency) * nn.CLOCK_HZ)))
    payload = b"".join([struct.pack("<iii", int(frame_number) & 0x7FFFFFFF, 0, 0), struct.pack("<i", len(rbs)),
                        *rbs, struct.pack("<iiii", 0, 0, 0, 0), struct.pack("<IId", 0, 0, float(t)),
                        struct.pack("<QQQ", stamp, later, later), struct.pack("<hi", 0, 0)])
    return struct.pack("<HH", nn.NAT_FRAMEOFDATA, len(payload)) + payload


def _timed(obj, name: str, parts: dict, label: str) -> None:
    """Wrap obj.name to add its wall time to parts[label]."""
    f = getattr(obj, name)
    pc = time.perf_counter
    def timed(*a, **kw):
        t0 = pc()
        try:
            return f(*a, **kw)
        finally:
            parts[label] = parts.get(label, 0.0) + pc() - t0
    setattr(obj, name, timed)


def world_cost(n: int, runs: int, seconds: float) -> dict:
    """Per-10 ms cost [ms] of the batched world and of the per-vehicle one, run in alternation."""
    per = {"batched": [], "per_vehicle": []}
    for r in range(runs):
        for legacy in (r % 2 == 1, r % 2 == 0):          # alternate which goes first
            w = World(n, seed=r + 1, legacy=legacy)
            try:
                w.run(0.5)                                # take-off transient, caches warm
                costs = w.run(seconds)
                states = {w.world.fleet.firmware.status(i)["state_name"] for i in range(n)}
                assert states == {"flying"}, f"n={n}: vehicles in states {states}"
                assert w.frames >= 0.9 * 100 * (seconds + 0.5), f"NatNet client got {w.frames} frames"
            finally:
                w.close()
            per["per_vehicle" if legacy else "batched"].append(1e3 * statistics.median(costs))
    w = World(n, seed=99)
    parts: dict[str, float] = {}
    f = w.world.fleet
    for obj, name, label in [(w.world.io, "take_for_vehicles", "udp_receive"), (f.firmware, "rx_many", "firmware_rx"),
                             (f.imu, "sample", "imu_sample"), (f.firmware, "step", "firmware_step"),
                             (f.plant, "step", "plant_step"), (f.mocap, "capture", "mocap_capture"),
                             (f.firmware, "tx_all", "firmware_tx"), (w.world.io, "from_vehicle", "udp_send"),
                             (w.world.natnet, "frame_arrays", "natnet_pack"), (w.world.natnet, "_send_frame", "natnet_send")]:
        _timed(obj, name, parts, label)
    try:
        w.run(0.5)
        parts.clear()
        steps = len(w.run(seconds))
    finally:
        w.close()
    return {"n": n, "batched_ms_per_10ms": statistics.median(per["batched"]),
            "per_vehicle_ms_per_10ms": statistics.median(per["per_vehicle"]), "runs": per,
            "parts_ms_per_10ms": {k: 1e3 * v / steps for k, v in parts.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=2.0, help="virtual seconds timed per run")
    ap.add_argument("--sizes", default="1,20,100", help="vehicle counts timed, comma-separated (1..250)")
    ap.add_argument("--breakdown", type=int, default=100, metavar="N", help="vehicles of the per-tick breakdown")
    ap.add_argument("--world", type=int, metavar="N", help="time fly --sim N's simulator (1..250) instead")
    args = ap.parse_args()
    if args.world is not None:
        if not 1 <= args.world <= 250:
            ap.error("--world: 1..250 vehicles")
        r = world_cost(args.world, args.runs, args.seconds)
        print(f"simulator of {r['n']} vehicles, wall time per 10 ms simulated (median of {args.runs} runs' medians):")
        print(f"  batched     {r['batched_ms_per_10ms']:6.2f} ms   runs {[round(x, 2) for x in r['runs']['batched']]}")
        print(f"  per vehicle {r['per_vehicle_ms_per_10ms']:6.2f} ms   runs {[round(x, 2) for x in r['runs']['per_vehicle']]}")
        print("  parts of the batched world (each timed by a wrapper, which adds a little):")
        for k, v in r["parts_ms_per_10ms"].items():
            print(f"    {k:14s} {v:6.3f} ms")
        print(json.dumps({"bench": "loopback_speed_world", **r}))
        return
    sizes = [int(x) for x in args.sizes.split(",")]
    if not all(1 <= n <= 250 for n in [*sizes, args.breakdown]):
        ap.error("--sizes, --breakdown: 1..250 vehicles")
    results = [speed(n, args.runs, args.seconds) for n in sizes]
    for r in results:
        print(f"{r['n']:4d} vehicles: {r['sim_s_per_wall_s']:7.2f} simulated s per wall s "
              f"(median of {args.runs}; {r['min']:.2f} .. {r['max']:.2f}), "
              f"bridge encode {r['encode_us_per_frame']:.1f} us per frame (not included)")
    b = breakdown(args.breakdown)
    total = sum(b.values())
    print(f"{args.breakdown} vehicles, per 600 Hz tick (setpoint rx and tx collection amortised over their 100 Hz):")
    for k, v in b.items():
        print(f"  {k:14s} {v:8.1f} us  {100 * v / total:5.1f} %")
    print(f"  {'total':14s} {total:8.1f} us  -> {1e6 / 600 / total:.2f} x real time")
    print(json.dumps({"bench": "loopback_speed", "speed": results, "breakdown_vehicles": args.breakdown,
                      "tick_breakdown_us": b, "tick_total_us": total}))


if __name__ == "__main__":
    main()
