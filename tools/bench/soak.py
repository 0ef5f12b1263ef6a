"""Soak: a long loopback flight with the process's memory and CPU sampled, to show that nothing
grows without bound (events, acknowledgements, latency samples, log buffers).

N vehicles (default 20) take off, hover for the flight time asked (default an hour of
virtual time: ``--fast``, the whole daemon in one process) and land, logged to a temporary
flight log as `fly` logs.  Every SAMPLE seconds of flight time the resident set size
(/proc/self/statm) and the process CPU time are sampled; at the end the growth of the
resident set over the hover's second half is printed (the first half includes the heap
warming up), with a PNG of the curve (``--png``) and one JSON line.

    .venv/bin/python tools/bench/soak.py [--vehicles 20] [--minutes 60] [--png soak.png]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, default=20)
    p.add_argument("--minutes", type=float, default=60.0, help="hover time [min of flight time]")
    p.add_argument("--sample", type=float, default=30.0, help="flight seconds between samples")
    p.add_argument("--png", default=None, help="write the memory curve here")
    args = p.parse_args()

    import numpy as np
    from microswarm import airframe as airframe_mod
    from microswarm.bridge.daemon.flight import gains_from, manifest_for
    from microswarm.bridge.daemon.scenario import Scenario
    from microswarm.bridge.daemon.supervisor import Supervisor
    from microswarm.bridge.logs.writer import FlightLog
    from microswarm.bridge.loopback.build import build_loopback
    from microswarm.clock import VirtualClock
    from microswarm.config import load_config

    cfg = load_config(None, n_sim=args.vehicles)
    af = airframe_mod.load_airframe()
    clock = VirtualClock()
    samples: list[tuple[float, float, float, float]] = []   # flight time, wall, RSS [MiB], CPU [s]
    wall0 = time.monotonic()
    next_at = [0.0]

    def sample(status) -> None:
        if status.t >= next_at[0]:
            ru = resource.getrusage(resource.RUSAGE_SELF)
            samples.append((status.t, time.monotonic() - wall0, rss_mib(), ru.ru_utime + ru.ru_stime))
            next_at[0] = status.t + args.sample
            if len(samples) % 20 == 1:
                print(f"  t = {status.t / 60:6.1f} min  RSS {samples[-1][2]:7.1f} MiB  wall {samples[-1][1]:6.0f} s",
                      file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory() as d:
        fleet, medium, links = build_loopback(cfg, af, clock, np.random.default_rng(cfg["sim"]["seed"]))
        log = FlightLog(os.path.join(d, "log"), manifest_for(cfg, af), [v.sysid for v in cfg.vehicles])
        scenario = Scenario("hover", 60.0 * args.minutes, cfg["flight"], cfg["layout"]["hover_height"])
        sup = Supervisor.in_process(cfg, af, clock, links, fleet=fleet, scenario=scenario, log=log,
                                    gains=gains_from(cfg, af), on_status=sample)
        try:
            summary = sup.run()
        finally:
            log.close()
            sup.close()
        log_mib = sum(os.path.getsize(os.path.join(d, "log", f)) for f in os.listdir(os.path.join(d, "log"))) / 2**20
    t = np.array([s[0] for s in samples])
    rss = np.array([s[2] for s in samples])
    half = t >= t[-1] / 2
    slope = float(np.polyfit(t[half] / 3600.0, rss[half], 1)[0]) if half.sum() > 2 else float("nan")
    landed = sum(v["state"] == "disarmed" for v in summary["vehicles"].values())
    print(f"soak: {args.vehicles} vehicles, {t[-1] / 60:.1f} min of flight in {samples[-1][1]:.0f} s wall; "
          f"{landed}/{args.vehicles} landed disarmed; log {log_mib:.0f} MiB")
    print(f"  RSS {rss[0]:.1f} -> {rss.max():.1f} MiB (peak), {rss[-1]:.1f} MiB at the end; "
          f"growth over the second half {slope:+.2f} MiB per hour of flight; events {len(summary['events'])}")
    if args.png:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(7, 3.2))
        ax.plot(t / 60.0, rss, lw=1.2)
        ax.set(xlabel="flight time [min]", ylabel="resident set [MiB]",
               title=f"soak: {args.vehicles} loopback vehicles, one process (virtual time)")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.png, dpi=120)
        print(f"  curve: {args.png}")
    print(json.dumps({"bench": "soak", "vehicles": args.vehicles, "flight_min": round(t[-1] / 60, 2),
                      "wall_s": round(samples[-1][1], 1), "rss_start_mib": round(float(rss[0]), 1),
                      "rss_peak_mib": round(float(rss.max()), 1), "rss_end_mib": round(float(rss[-1]), 1),
                      "growth_mib_per_hour": round(slope, 3), "landed": landed, "events": len(summary["events"])}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
