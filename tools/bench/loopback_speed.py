"""Loopback speed: simulated seconds per wall second for 1, 20 and 100 vehicles, firmware included.

Every vehicle is armed over MAVLink (COMMAND_LONG) and hovers at 1 m under
SET_ATTITUDE_TARGET frames made by the bridge's codec (GroupCodec), streamed at 100 Hz as the
bridge does, so the firmware runs its full path (parser, estimator, failsafe, eq. 6,
mixer, telemetry).  The thrust of each frame comes from a vertical hold on the plant's
truth (one numpy pass), standing in for the bridge's position loop.

Timed: ``LoopbackFleet.advance_to`` (IMU model, one C call for the fleet's firmware, the
plant, the mocap model) plus feeding the frames (``FirmwareFleet.rx``) and collecting the
vehicles' bytes every 10 ms (``FirmwareFleet.tx``), which is what the loopback costs a
flight; encoding the frames is the bridge's cost and is timed apart.  Median of RUNS runs.

Then, for 100 vehicles, the same loop unrolled to time each part of one 600 Hz tick.

    .venv/bin/python tools/bench/loopback_speed.py [--runs 5] [--seconds 2]

Prints the figures and one JSON line.  Single-threaded: pin it (taskset -c 0) for one core.
"""
from __future__ import annotations

import argparse
import json
import statistics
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
        xy = 0.35 * np.stack(np.meshgrid(np.arange(10), np.arange(10)), -1).reshape(-1, 2)[:n]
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
            for i, f in enumerate(self.frames()):
                self.fw.rx(i, f)
            self.fleet.advance_to(self.fleet.time + SP_EVERY * self.fleet.dt)
            self.clock.sleep_until(self.fleet.time)
            for i in range(self.n):                   # the radio listens once per 10 ms
                self.rx_bytes += len(self.fw.tx(i))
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
            for i, fr in enumerate(frames):
                fw.rx(i, fr)
            parts["setpoint_rx"] += pc() - t0
        t0 = pc()
        gyro, accel = f.imu.sample(f.plant)
        t1 = pc()
        rotor = fw.step(gyro, accel)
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
            for i in range(n):
                fw.tx(i)
            parts["tx_collect"] += pc() - t0
    return {k: 1e6 * v / ticks for k, v in parts.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=2.0, help="virtual seconds timed per run")
    args = ap.parse_args()
    results = [speed(n, args.runs, args.seconds) for n in (1, 20, 100)]
    for r in results:
        print(f"{r['n']:4d} vehicles: {r['sim_s_per_wall_s']:7.2f} simulated s per wall s "
              f"(median of {args.runs}; {r['min']:.2f} .. {r['max']:.2f}), "
              f"bridge encode {r['encode_us_per_frame']:.1f} us per frame (not included)")
    b = breakdown()
    total = sum(b.values())
    print("100 vehicles, per 600 Hz tick (setpoint rx and tx collection amortised over their 100 Hz):")
    for k, v in b.items():
        print(f"  {k:14s} {v:8.1f} us  {100 * v / total:5.1f} %")
    print(f"  {'total':14s} {total:8.1f} us  -> {1e6 / 600 / total:.2f} x real time")
    print(json.dumps({"bench": "loopback_speed", "speed": results, "tick_breakdown_us_n100": b,
                      "tick_total_us_n100": total}))


if __name__ == "__main__":
    main()
