"""Pose-to-link latency of a group on the supervisor's host against one on a worker host.

For each size N, flies N vehicles of `microswarm sim` in real time with the hover scenario,
their groups (5 vehicles each) shared between the supervisor (`microswarm fly CONFIG`, the
first half) and one worker (`microswarm worker CONFIG --groups ...`, the second half) that
gets its poses over zenoh (TCP on 127.0.0.1 here; between hosts, add the network's own
latency). Side by side in one run, from the flight's summary:

- p50 / p99 latency from a pose written to the supervisor's pose bus to its setpoint handed
  to the link, for the supervisor's own workers and for the remote worker (measured inside
  each; the remote one's clock is the supervisor's as the worker estimates it, to within
  half the round trip it reports);
- the worker's measured clock offset and round trip;
- vehicles that flew and landed, and each side's setpoint rate (the median second of a few of
  its vehicles' tlogs).

On two or more CPUs the simulator is pinned to CPU 0, the supervisor and the worker to the
others.

    .venv/bin/python tools/bench/network_latency.py [--sizes 20,200] [--duration 8]
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

EXE = str(Path(sys.executable).with_name("microswarm"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpus() -> tuple[list[int], list[int]]:
    cpus = sorted(os.sched_getaffinity(0))
    return (cpus[:1], cpus[1:]) if len(cpus) >= 2 else ([], [])


def fly(n: int, duration: float, d: Path) -> dict:
    sim_cpus, daemon_cpus = _cpus()
    groups = [f"g{k + 1}" for k in range((n + 4) // 5)]
    remote = groups[len(groups) // 2:]
    udp_base, natnet, zport = 20000 + (os.getpid() % 200) * 100, _free_port(), _free_port()
    cfg = d / f"net-{n}.toml"
    cfg.write_text(f"""
[layout]
vehicles = {n}
[daemon]
udp_host = "127.0.0.1"
udp_base = {udp_base}
cpus = {daemon_cpus}
[sim]
cpus = {sim_cpus}
[mocap]
system = "optitrack"
hostname = "127.0.0.1"
port = {natnet}
connect_timeout = 30.0
[network]
listen = ["tcp/127.0.0.1:{zport}"]
connect = ["tcp/127.0.0.1:{zport}"]
insecure = true       # plain TCP on loopback: the bench measures zenoh, not TLS
remote_groups = {json.dumps(remote)}
""")
    sim = subprocess.Popen([EXE, "sim", "--vehicles", str(n), "--config", str(cfg), "--udp-base", str(udp_base),
                            "--natnet-port", str(natnet), "--duration", str(duration + 120)],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        sim.stdout.readline()
        worker = subprocess.Popen([EXE, "worker", str(cfg), "--groups", ",".join(remote), "--name", "remote",
                                   "--log", str(d / f"wrk-{n}")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)
        r = subprocess.run([EXE, "fly", str(cfg), "--headless", "--duration", str(duration),
                            "--log", str(d / f"sup-{n}")], capture_output=True, text=True, timeout=900)
        worker.communicate(timeout=60)
    finally:
        sim.kill()
        sim.wait()
    manifest = d / f"sup-{n}" / "manifest.json"
    if not manifest.exists():
        return {"vehicles": n, "error": (r.stderr or r.stdout)[-400:]}
    s = json.loads(manifest.read_text())["summary"]
    lat = s.get("latency_ms", {})
    local = [v for k, v in lat.items() if k != "remote"]
    rem = lat.get("remote", {})
    vehicles = s["vehicles"].values()
    remote_sysids = {str(v) for v in range(1, n + 1) if f"g{(v - 1) // 5 + 1}" in remote}

    def rate(sysids, where):
        """Median over a few vehicles of their median setpoints per second in flight (tlogs)."""
        from pymavlink import mavutil
        out = []
        for sysid in sorted(sysids, key=int)[:3]:
            conn = mavutil.mavlink_connection(str(where / f"vehicle-{sysid}.tlog"), dialect="common")
            times = []
            while (m := conn.recv_match(type="SET_ATTITUDE_TARGET")) is not None:
                times.append(m._timestamp)
            conn.close()
            if len(times) > 200:
                counts = np.histogram(times, bins=np.arange(times[0], times[-1], 1.0))[0]
                out.append(float(np.median(counts)))
        return float(np.median(out)) if out else 0.0
    return {"vehicles": n, "flew": sum(v["state"] == "disarmed" and v["setpoints"] > 0 for v in vehicles),
            "local_p50_ms": round(float(np.median([v["p50"] for v in local])), 3) if local else None,
            "local_p99_ms": round(float(max(v["p99"] for v in local)), 3) if local else None,
            "remote_p50_ms": round(rem.get("p50", float("nan")), 3), "remote_p99_ms": round(rem.get("p99", float("nan")), 3),
            "clock": s["nodes"].get("remote", {}).get("clock"),
            "local_setpoint_hz": rate({k for k in s["vehicles"] if k not in remote_sysids}, d / f"sup-{n}"),
            "remote_setpoint_hz": rate(remote_sysids, d / f"wrk-{n}")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="20,200", help="vehicle counts, comma-separated (default 20,200)")
    ap.add_argument("--duration", type=float, default=8.0, help="hover time of each flight [s] (default 8)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in [int(x) for x in args.sizes.split(",")]:
            print(f"flying {n} vehicles (half the groups on a worker) ...", file=sys.stderr, flush=True)
            t0 = time.monotonic()
            rows.append(fly(n, args.duration, Path(tmp)))
            print(f"  done in {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    print(f"{'vehicles':>8} {'flew':>5} {'local p50':>10} {'local p99':>10} {'remote p50':>11} {'remote p99':>11} "
          f"{'rtt':>7} {'offset':>8}  setpoint Hz local/remote")
    for r in rows:
        if "error" in r:
            print(f"{r['vehicles']:>8} failed: {r['error']}")
            continue
        c = r["clock"] or {}
        print(f"{r['vehicles']:>8} {r['flew']:>5} {r['local_p50_ms']:>8.2f}ms {r['local_p99_ms']:>8.2f}ms "
              f"{r['remote_p50_ms']:>9.2f}ms {r['remote_p99_ms']:>9.2f}ms {c.get('rtt_ms', 0):>5.2f}ms "
              f"{c.get('offset_ms', 0):>+6.2f}ms  {r['local_setpoint_hz']}/{r['remote_setpoint_hz']}")
    print(json.dumps({"bench": "network_latency", "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
