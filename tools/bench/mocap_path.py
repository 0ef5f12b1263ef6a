"""The mocap path's CPU per frame: the libmotioncapture client child and the daemon side.

What `microswarm fly --sim N` runs for its mocap, measured alone: a NatNet server in a
process of its own (mocap/natnet_server.py, N rigid bodies at 100 Hz, moving and turning),
read by MotionCaptureSource (mocap/sources.py: the `python -c` client child and the reader
thread) and ingested by MocapNode.tick (mocap/node.py: checks, velocity and attitude-rate
filters, sightings, pose bus), ticked as each frame arrives.  After a 1.5 s warm-up, over
``--seconds``:

- child: CPU time (user + system, /proc) of the client child per frame it delivered [us];
- daemon: CPU time of the measuring process (reader thread + waits + ticks) per frame [us],
  and of that the source's reader thread (/proc schedstat), the loop's waits on the source
  (thread CPU time around MotionCaptureSource.wait: its wake-up) and the ticks alone (thread
  CPU time around MocapNode.tick) [us]; "source" is the reader thread and the waits together;
- send to pose bus: from the server's send of a frame (its time travels as vehicle 1's x) to
  the pose bus slot the tick published (its t_pub), p50 and p99 [us] (the latency the daemon's
  workers see, less the wake-up of a worker).

``--before REV`` also measures the mocap code of git revision REV (its microswarm/ and
mocap/ trees, extracted under /tmp, its mocap/compiled library built there as the Makefile
does, put first on the path of a child interpreter), in the
same run, beside the working tree's.  CPU times, so a busy machine changes them less than
wall times, but it still does (caches, frequency): compare figures of one run.  Prints one
line per size and variant and one JSON line.  ``--placement apart`` (the default) puts the
server on the first CPU and the measured process and its client child on the others, as
tools/bench/swarm_latency.py places the simulator and the daemon.

    .venv/bin/python tools/bench/mocap_path.py [--sizes 20,250] [--seconds 5] [--before REV] [--repeat R]
                                               [--placement apart|free]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np

CLOCK_WRAP = 8.0   # [s] the send time travels as vehicle 1's x, time.monotonic() modulo this (float32: < 1 us)
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import revision  # noqa: E402 - tools/bench/revision.py: an older revision's tree, built once

# the simulator's role: N bodies in a grid, each circling and yawing, 100 Hz, until killed
_SERVER = r"""
import sys, time
import numpy as np
from microswarm.mocap.natnet_server import NatNetServer
n, CLOCK_WRAP = int(sys.argv[1]), float(sys.argv[2])
srv = NatNetServer({i: f"vehicle{i}" for i in range(1, n + 1)}, command_port=0)   # any free port, as the simulator
print("ready", srv.command_port, flush=True)      # bound: a client may connect now
ids = np.arange(1, n + 1)
grid = np.stack([ids % 16 * 0.35, ids // 16 * 0.35, np.ones(n)], 1)
t0, k = time.monotonic(), 0
while True:
    t = 0.01 * k
    ph = 0.1 * ids
    pos = grid + 0.05 * np.stack([np.sin(t + ph), np.cos(t + ph), np.zeros(n)], 1)
    yaw, roll = 0.5 * t + ph, 0.1 * np.sin(2 * t + ph)
    quat = np.stack([np.cos(yaw / 2) * np.cos(roll / 2), np.cos(yaw / 2) * np.sin(roll / 2),
                     np.sin(yaw / 2) * np.sin(roll / 2), np.sin(yaw / 2) * np.cos(roll / 2)], 1)
    pos[0, 0] = time.monotonic() % CLOCK_WRAP      # the send time, for the latency figure
    srv.publish_arrays(k, t, ids, pos, quat, latency=0.004)
    k += 1
    time.sleep(max(0.0, t0 + 0.01 * k - time.monotonic()))
"""


def _cpu_s(pid: int, tid: int | None = None) -> float:
    """CPU time [s] of process pid (user + system, /proc/pid/stat: clock ticks, its exited
    threads included) or of its thread tid (/proc/.../schedstat: nanoseconds; a thread's
    ticks in stat are 10 ms samples, too coarse for a few hundred us a frame)."""
    if tid is not None:
        with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
            return int(f.read().split()[0]) * 1e-9
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cpus(placement: str) -> tuple[list[int], list[int]]:
    """(the server's CPUs, the measured daemon side's and its child's): "apart" as
    tools/bench/swarm_latency.py places the simulator and the daemon (one CPU for the server,
    the others for the daemon), "free" where the scheduler likes."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2 or placement == "free":
        return cpus, cpus
    return cpus[:1], cpus[1:]


def measure(n: int, seconds: float, placement: str = "free") -> dict:
    """One size, in this interpreter (whatever microswarm it imports)."""
    from microswarm.clock import RealClock
    from microswarm.mocap.node import MocapNode
    from microswarm.mocap.pose_bus import PoseBus
    from microswarm.mocap.sources import MotionCaptureSource
    server_cpus, daemon_cpus = _cpus(placement)
    server = subprocess.Popen([sys.executable, "-c", _SERVER, str(n), str(CLOCK_WRAP)], stdout=subprocess.PIPE,
                              text=True)
    os.sched_setaffinity(server.pid, server_cpus)
    os.sched_setaffinity(0, daemon_cpus)                 # the client child inherits it
    ready = server.stdout.readline().split()
    if len(ready) != 2 or ready[0] != "ready":
        raise RuntimeError(f"the NatNet server did not start (status {server.wait()})")
    port = int(ready[1])
    clock = RealClock()
    try:
        src = MotionCaptureSource("optitrack", "127.0.0.1", {f"vehicle{i}": i - 1 for i in range(1, n + 1)}, clock,
                                  connect_timeout=15.0, port_command=port, latency_s=0.004)
        with src, PoseBus(n) as bus:
            node = MocapNode(src, n, bus)
            child = src._proc.pid
            reader = src._thread.native_id

            slot0 = bus._data[0]             # vehicle 1's pose-bus slot: x [1] is the send time, t_pub [15]

            def run(until: float, latency: list) -> tuple[float, float]:
                tick_s = wait_s = 0.0
                while time.monotonic() < until:
                    t0 = time.thread_time()
                    arrived = src.wait(0.05)
                    t1 = time.thread_time()
                    wait_s += t1 - t0
                    if arrived:
                        frames = node.frames
                        node.tick(clock.now())
                        tick_s += time.thread_time() - t1
                        if node.frames != frames:
                            latency.append(slot0[15] - slot0[1])
                return tick_s, wait_s

            run(time.monotonic() + 1.5, [])
            frames0, c0, d0, r0 = node.frames, _cpu_s(child), time.process_time(), _cpu_s(os.getpid(), reader)
            latency: list = []
            tick_s, wait_s = run(time.monotonic() + seconds, latency)
            frames, c1, d1 = node.frames - frames0, _cpu_s(child), time.process_time()
            r1 = _cpu_s(os.getpid(), reader)
            samples = node.samples
    finally:
        server.kill()
        server.wait()
    per = 1e6 / max(frames, 1)
    lat = np.sort(np.mod(latency, CLOCK_WRAP)) * 1e6 if latency else np.full(1, np.nan)
    return dict(bodies=n, frames=frames, hz=frames / seconds, child_us=(c1 - c0) * per,
                daemon_us=(d1 - d0) * per, reader_us=(r1 - r0) * per, wait_us=wait_s * per, tick_us=tick_s * per,
                latency_p50_us=float(np.percentile(lat, 50)), latency_p99_us=float(np.percentile(lat, 99)), samples_per_frame=samples / max(node.frames, 1))


def _run_variant(n: int, seconds: float, tree: str | None, placement: str) -> dict:
    env = revision.env_of(tree)
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--one", str(n), "--seconds", str(seconds),
                          "--placement", placement],
                         capture_output=True, text=True, env=env, timeout=120 + 2 * seconds)
    if out.returncode:
        raise RuntimeError(f"{n} bodies ({tree or 'working tree'}): {out.stderr.strip()[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20,250")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--before", metavar="REV", help="also measure the mocap code of this git revision")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each variant; their medians are printed too")
    ap.add_argument("--placement", choices=("apart", "free"), default="apart",
                    help="apart: the server on one CPU, the daemon side on the others (as swarm_latency.py); "
                         "free: anywhere")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)   # one size, here, printed as JSON
    args = ap.parse_args()
    if args.one:
        r = measure(args.one, args.seconds, args.placement)
        import microswarm.mocap.sources as s
        r["code"] = os.path.dirname(os.path.dirname(os.path.abspath(s.__file__)))
        print(json.dumps(r))
        return
    variants = ([(f"before ({args.before})", revision.tree_of(args.before))] if args.before else []) + [("now", None)]
    results, keys = [], ("hz", "child_us", "daemon_us", "reader_us", "wait_us", "tick_us", "latency_p50_us",
                         "latency_p99_us")
    for n in (int(s) for s in args.sizes.split(",")):
        runs = {name: [] for name, _ in variants}
        for rep in range(args.repeat):          # the variants alternate: a change of load falls on both
            for name, tree in variants:
                r = _run_variant(n, args.seconds, tree, args.placement)
                r["variant"], r["repeat"] = name, rep
                results.append(r)
                runs[name].append(r)
                _line(n, name, r)
        if args.repeat > 1:
            for name, rs in runs.items():
                med = {k: statistics.median(r[k] for r in rs) for k in keys}
                med["source_us"] = statistics.median(_source_us(r) for r in rs)
                med["two_us"] = statistics.median(_source_us(r) + r["tick_us"] for r in rs)
                _line(n, f"median of {len(rs)}, {name}", med)
    print(json.dumps({"bench": "mocap_path", "seconds": args.seconds, "before": args.before,
                      "placement": args.placement, "results": results}))


def _source_us(r: dict) -> float:
    """The source's CPU a frame: its reader thread and the loop's waits on it."""
    return r["reader_us"] + r.get("wait_us", 0.0)


def _line(n: int, name: str, r: dict) -> None:
    source = r.get("source_us", _source_us(r))
    print(f"{n:4d} bodies, {name:>18}: {r['hz']:5.1f} frames/s; child {r['child_us']:7.0f} us/frame, "
          f"daemon {r['daemon_us']:7.0f} us/frame (of it source {source:5.0f} = reader thread "
          f"{r['reader_us']:5.0f} + waits {r.get('wait_us', 0.0):5.0f}, MocapNode.tick {r['tick_us']:5.0f} us; "
          f"the two {r.get('two_us', source + r['tick_us']):5.0f}); send to pose bus p50 "
          f"{r['latency_p50_us']:5.0f} us, p99 {r['latency_p99_us']:5.0f} us", flush=True)


if __name__ == "__main__":
    main()
