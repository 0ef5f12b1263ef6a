"""Swarm daemon in real time: who flew, setpoint rate and gaps, pose-to-link latency, daemon CPU.

Flies N loopback vehicles in real time the way a user does (`microswarm fly --sim N
--headless --log DIR`, the default group size of 5): the loopback world (plant, C
firmware, mocap model) runs in a simulator process of its own, reached over UDP and
NatNet like hardware; on a machine with two or more CPUs the simulator is pinned to
CPU 0 and the daemon (supervisor, mocap client, workers) to the others.  From the
flight's manifest and tlogs:

- vehicles that flew (out of N), landed and disarmed;
- per vehicle its setpoint rate over the steady hover (min and median over vehicles),
  the p99 and max gap between consecutive setpoints in its tlog;
- p50 / p99 latency from a pose written to the pose bus to its setpoint handed to the
  link (measured inside each worker);
- host failsafe events, tick overruns, the simulator's slips (it fell behind real time);
- daemon CPU per vehicle: the CPU time of the fly process and all its children, less
  the simulator's own, per vehicle per 100 Hz tick [us] and per vehicle [% of a core];
  and where it went, per process of the flight (the supervisor with its mocap reader
  thread, the mocap client, each worker, the simulator), in % of a core: the median over
  the flight's 1 s intervals (so the start-up's imports do not count), from /proc.

A size at which vehicles did not fly is reported as such (figures of the ones that did).

    .venv/bin/python tools/bench/swarm_latency.py [--sizes 20,100,200,250] [--duration 8] [--runs 1] [--realtime]
        [--before REV]

``--before REV`` flies git revision REV too, each of its flights just before the working
tree's same one (tools/bench/revision.py), so that a change is measured against the old code
on the same machine minutes apart.

250 is the top of the range (`layout.vehicles` 1..250, one MAVLink network).  A size whose
flight fails, or does not end within its time limit (killed then, and said so), is reported
as such, and the other sizes still run and print.  Judged against issue 24's targets: every
vehicle at >= 98 Hz over the hover, p99 setpoint gap <= 15 ms, no host failsafe event, no
simulator slip; pose-to-link p50 <= 1 ms and p99 <= 3 ms at 20 vehicles, p50 <= 2 ms at 250.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

EXE = str(Path(sys.executable).with_name("microswarm"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import revision  # noqa: E402 - tools/bench/revision.py, beside this file
# the host failsafes counted, by event kind (bridge/events.py EventKind values)
FAILSAFE_KINDS = ("mocap_lost", "mocap_lost_before_lift_off", "mocap_disarm", "link_lost", "left_room",
                  "stuck_on_floor", "worker_died", "worker_died_unreported")


def _cpus(placement: str) -> tuple[list[int], list[int]]:
    """(simulator's CPUs, daemon's CPUs): "apart" gives the simulator CPU 0 and the daemon
    the others; "shared" the simulator CPU 0 and the daemon every CPU (it takes what the
    simulator leaves of CPU 0); "free" pins neither (what `fly --sim N` without a config does)."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2 or placement == "free":
        return [], []
    return (cpus[:1], cpus[1:]) if placement == "apart" else (cpus[:1], cpus)


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _tree_cpu(root: int) -> dict[int, tuple[str, float]]:
    """{pid: (name, CPU seconds)} of ``root`` and its descendants now (from /proc)."""
    tick = os.sysconf("SC_CLK_TCK")
    stats = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            raw = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        name = raw[raw.index("(") + 1:raw.rindex(")")]
        fields = raw[raw.rindex(")") + 2:].split()
        stats[int(entry)] = (int(fields[1]), name, (int(fields[11]) + int(fields[12])) / tick)
    tree, grew = {root}, True
    while grew:
        more = {pid for pid, (ppid, _, _) in stats.items() if ppid in tree} - tree
        tree |= more
        grew = bool(more)
    return {pid: (stats[pid][1], stats[pid][2]) for pid in tree if pid in stats}


def _process_name(name: str, pid: int, root: int) -> str:
    if pid == root:
        return "supervisor"
    if name == "python":
        return "mocap client"           # libmotioncapture's child (mocap/sources.py), or the resource tracker
    return name.removeprefix("microswarm-")


def _cpu_by_process(samples: list, root: int) -> dict[str, float]:
    """{process: % of a core}, the median over 1 s intervals of the samples ``(t, {pid: (name, cpu_s)})``."""
    rates: dict[str, list[float]] = {}
    k = 0
    for j in range(1, len(samples)):
        (t0, a), (t1, b) = samples[k], samples[j]
        if t1 - t0 < 1.0:
            continue
        per: dict[str, float] = {}
        for pid, (name, cpu) in b.items():
            if pid in a:
                key = _process_name(name, pid, root)
                per[key] = per.get(key, 0.0) + 100 * (cpu - a[pid][1]) / (t1 - t0)
        for key, v in per.items():
            rates.setdefault(key, []).append(v)
        k = j
    return {key: round(float(np.median(v)), 1) for key, v in sorted(rates.items())}


def fly(n: int, duration: float, d: Path, placement: str = "apart", realtime: bool = False,
        tree: str | None = None) -> dict:
    sim_cpus, daemon_cpus = _cpus(placement)
    cfg = d / f"bench-{n}.toml"
    cfg.write_text(f"[sim]\ncpus = {sim_cpus}\n[daemon]\ncpus = {daemon_cpus}\n"
                   + ("realtime = true\n" if realtime else ""))
    log = d / f"log-{n}"
    cpu0, wall0 = _children_cpu(), time.monotonic()
    limit = 3 * duration + 120.0
    samples: list[tuple[float, dict]] = []
    with open(d / f"fly-{n}.out", "w+") as out:
        proc = subprocess.Popen([EXE, "fly", str(cfg), "--sim", str(n), "--duration", str(duration), "--headless",
                                 "--log", str(log), "--socket", str(d / f"ctl-{n}.sock")],
                                stdout=out, stderr=subprocess.STDOUT, text=True, cwd=d, env=revision.env_of(tree))
        try:
            while proc.poll() is None:
                if time.monotonic() - wall0 > limit:
                    proc.kill()
                    proc.wait()
                    return {"vehicles": n, "error": f"fly did not end within {limit:.0f} s (killed)"}
                samples.append((time.monotonic(), _tree_cpu(proc.pid)))
                time.sleep(0.25)
        finally:
            if proc.poll() is None:
                proc.kill()
        out.seek(0)
        text = out.read()
    r = subprocess.CompletedProcess(proc.args, proc.returncode, text, text)
    cpu, wall = _children_cpu() - cpu0, time.monotonic() - wall0
    processes = _cpu_by_process(samples, proc.pid)
    if r.returncode not in (0, 1) or not (log / "manifest.json").exists() or "Traceback (most recent call last)" in text:
        # (a daemon that raised still writes a finished manifest and exits 1: its traceback says why)
        return {"vehicles": n, "error": f"fly exited {r.returncode}:\n" + (r.stderr or r.stdout)[-1500:]}
    summary = json.loads((log / "manifest.json").read_text()).get("summary", {})
    from microswarm.bridge.logs.reader import read_log
    flight = read_log(log)
    rates, gaps, flew = [], [], 0
    for s in range(1, n + 1):
        ts = np.sort(flight.vehicles[s].sp_t) if s in flight.vehicles else np.zeros(0)
        if len(ts) < 2:
            continue                                                 # never flew (see the events)
        flew += 1
        steady = ts[(ts > ts[0] + 3.0) & (ts < ts[-1] - 3.0)]      # after take-off, before landing
        if len(steady) < 2:
            continue
        rates.append((len(steady) - 1) / (steady[-1] - steady[0]))
        gaps.append(np.diff(steady))
    gaps = np.concatenate(gaps) if gaps else np.zeros(0)
    lat = {k: v for k, v in summary.get("latency_ms", {}).items() if v}     # workers that sent setpoints
    sim = summary.get("sim", {})
    daemon_cpu = cpu - sim.get("cpu_s", 0.0)
    ticks = max(summary.get("flight_time_s", wall), 1e-9) * 100.0
    events = summary.get("events", [])
    out = {"vehicles": n, "flew": flew, "workers": len(summary.get("nodes", {})),
           "disarmed_at_end": sum(v["state"] == "disarmed" for v in summary.get("vehicles", {}).values()),
           "setpoint_rate_hz_min": round(min(rates), 2) if rates else None,
           "setpoint_rate_hz_median": round(float(np.median(rates)), 2) if rates else None,
           "gap_ms_p99": round(1e3 * float(np.percentile(gaps, 99)), 2) if len(gaps) else None,
           "gap_ms_max": round(1e3 * float(gaps.max()), 2) if len(gaps) else None,
           "latency_ms_p50": round(float(np.median([v["p50"] for v in lat.values()])), 3) if lat else None,
           "latency_ms_p99": round(float(max(v["p99"] for v in lat.values())), 3) if lat else None,
           "daemon_cpu_us_per_vehicle_tick": round(1e6 * daemon_cpu / ticks / n, 1),
           "daemon_cpu_percent_per_vehicle": round(100 * daemon_cpu / wall / n, 3),
           "sim_cpu_percent": round(100 * sim.get("cpu_s", 0.0) / wall, 1),
           "sim_slips": sim.get("slips"), "sim_slipped_ms": sim.get("slipped_ms"),
           "tick_overruns": summary.get("tick_overruns"),
           "host_failsafe_events": sum(e.get("kind") in FAILSAFE_KINDS for e in events),
           "events": len(events), "wall_s": round(wall, 1), "flight_time_s": summary.get("flight_time_s"),
           "policy": ((summary.get("scheduling") or {}).get("supervisor") or {}).get("policy"),
           "cpu_percent_by_process": processes}
    return out


def _meets(r: dict) -> bool | None:
    """Issue 24's targets for this flight (None where it did not run)."""
    if "error" in r or r.get("setpoint_rate_hz_min") is None:
        return None
    ok = (r["setpoint_rate_hz_min"] >= 98.0 and r["gap_ms_p99"] <= 15.0 and r["host_failsafe_events"] == 0
          and not r["sim_slips"])
    if r["vehicles"] <= 20 and r["latency_ms_p50"] is not None:
        ok &= r["latency_ms_p50"] <= 1.0 and r["latency_ms_p99"] <= 3.0
    elif r["vehicles"] >= 250 and r["latency_ms_p50"] is not None:
        ok &= r["latency_ms_p50"] <= 2.0
    return bool(ok)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="20,100,200,250", help="vehicle counts, comma-separated (1..250)")
    ap.add_argument("--duration", type=float, default=8.0, help="hover time [s] (plus take-off and landing)")
    ap.add_argument("--runs", type=int, default=1, help="flights of each size")
    ap.add_argument("--placement", choices=("apart", "shared", "free"), default="apart",
                    help="apart: the simulator on CPU 0, the daemon on the others; shared: the simulator on "
                         "CPU 0, the daemon on every CPU; free: neither pinned, as `fly --sim N` without a config "
                         "(default: %(default)s)")
    ap.add_argument("--before", metavar="REV",
                    help="also fly git revision REV, each of its flights just before the working tree's same "
                         "flight (the same machine, minutes apart: a ratio worth quoting)")
    ap.add_argument("--realtime", action="store_true",
                    help="fly with [daemon] realtime = true (SCHED_RR for the supervisor and workers; needs "
                         "CAP_SYS_NICE or an rtprio limit, else the daemon says so and flies without)")
    a = ap.parse_args()
    out = []
    with tempfile.TemporaryDirectory() as d:
        variants = ([(f"before {a.before}", revision.tree_of(a.before))] if a.before else []) + [("now", None)]
        runs = [(int(x), k, label, tree) for x in a.sizes.split(",") for k in range(a.runs) for label, tree in variants]
        for n, k, label, tree in runs:
            where = Path(d) / f"run{k}-{label.replace(' ', '-')}"
            try:
                where.mkdir(exist_ok=True)
                r = fly(n, a.duration, where, a.placement, a.realtime, tree)
            except Exception as exc:                 # noqa: BLE001 - one size's failure does not hide the others
                r = {"vehicles": n, "error": f"{type(exc).__name__}: {exc}"}
            r["run"] = k + 1
            r["revision"] = label
            r["meets_targets"] = _meets(r)
            out.append(r)
            tag = f" [{label}]" if a.before else ""
            if "error" in r:
                print(f"{n:4d} vehicles{tag}: the flight did not run: {r['error']}", flush=True)
                continue
            head = (f"{n:4d} vehicles{tag}, {r['workers']} workers ({r['policy']}): {r['flew']}/{n} flew, "
                    f"{r['disarmed_at_end']}/{n} landed")
            if r["setpoint_rate_hz_median"] is None:
                print(f"{head}; no vehicle reached a steady hover", flush=True)
                continue
            print(f"{head}; setpoints {r['setpoint_rate_hz_median']:.1f} Hz (min {r['setpoint_rate_hz_min']:.1f}), "
                  f"gap p99 {r['gap_ms_p99']:.1f} ms max {r['gap_ms_max']:.1f} ms, pose->link p50 "
                  f"{r['latency_ms_p50']:.2f} ms p99 {r['latency_ms_p99']:.2f} ms, daemon CPU "
                  f"{r['daemon_cpu_us_per_vehicle_tick']:.1f} us per vehicle per tick, sim CPU {r['sim_cpu_percent']} %, "
                  f"{r['host_failsafe_events']} failsafe events, {r['tick_overruns']} overruns, "
                  f"{r['sim_slips']} sim slips ({r['sim_slipped_ms']} ms); targets "
                  f"{'met' if r['meets_targets'] else 'not met'}", flush=True)
            print("      CPU by process [% of a core]: " + ", ".join(
                f"{k} {v}" for k, v in r["cpu_percent_by_process"].items()), flush=True)
    print(json.dumps({"bench": "swarm_latency", "runs": out}))


if __name__ == "__main__":
    main()
