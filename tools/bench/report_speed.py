"""Throughput of `microswarm report` and `microswarm replay --headless`, in log MB/s.

Flies a 20-vehicle, 10-minute hover once (`fly --sim 20 --fast`, a few minutes; cached in
/tmp), then times on it: reading the log, the whole report (JSON + plots), the report
without plots, and the headless replay (every 0.2 s snapshot rebuilt, the last rendered).
Aims (issue 6): the report well under the flight's 600 s, the replay at >= 50x real speed.

    .venv/bin/python tools/bench/report_speed.py [--log DIR] [--vehicles N] [--duration S]

Prints the figures and one JSON line.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from microswarm.bridge.logs import replay
from microswarm.bridge.logs import report
from microswarm.bridge.logs.reader import read_log


def ensure_log(path: Path, vehicles: int, duration: float) -> None:
    if (path / "manifest.json").exists():
        return
    print(f"flying {vehicles} vehicles for {duration:.0f} s (--fast) into {path} ...", flush=True)
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "microswarm.cli", "fly", "--sim", str(vehicles), "--duration", str(duration),
                    "--fast", "--headless", "--log", str(path)], check=True, stdout=subprocess.DEVNULL)
    print(f"  made in {time.monotonic() - t0:.0f} s")


def timed(fn, *args, **kw):
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        out = fn(*args, **kw)
    return time.perf_counter() - t0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--duration", type=float, default=600.0, help="scenario length [s]")
    ap.add_argument("--log", type=Path, default=None, help="default: /tmp/microswarm-bench-<N>x<S>")
    args = ap.parse_args()
    log = args.log or Path(f"/tmp/microswarm-bench-{args.vehicles}x{args.duration:.0f}")
    ensure_log(log, args.vehicles, args.duration)
    t_read, data = timed(read_log, log)
    mb, flight_s = data.bytes / 1e6, data.duration
    with tempfile.TemporaryDirectory() as out:
        t_report, _ = timed(report.write_report, log, out)
        t_json, _ = timed(report.write_report, log, out, plots=False)
    parser = argparse.ArgumentParser()
    replay.add_parser(parser.add_subparsers(dest="command"))
    t_replay, rc = timed(replay.run, parser.parse_args(["replay", str(log), "--headless"]))
    assert rc == 0
    figures = {
        "vehicles": len(data.vehicles), "flight_s": round(flight_s, 1), "log_mb": round(mb, 1),
        "read_s": round(t_read, 2), "read_mb_s": round(mb / t_read, 1),
        "report_s": round(t_report, 2), "report_mb_s": round(mb / t_report, 1),
        "report_no_plots_s": round(t_json, 2),
        "report_fraction_of_flight": round(t_report / flight_s, 4),
        "replay_headless_s": round(t_replay, 2), "replay_mb_s": round(mb / t_replay, 1),
        "replay_x_real_time": round(flight_s / t_replay, 1),
    }
    print(f"log: {len(data.vehicles)} vehicles, {flight_s:.0f} s of flight, {mb:.1f} MB ({log})")
    print(f"read:             {t_read:6.2f} s   {mb / t_read:6.1f} MB/s")
    print(f"report (+plots):  {t_report:6.2f} s   {mb / t_report:6.1f} MB/s   "
          f"{100 * t_report / flight_s:.2f} % of the flight's duration")
    print(f"report (no plots):{t_json:6.2f} s")
    print(f"replay headless:  {t_replay:6.2f} s   {mb / t_replay:6.1f} MB/s   {flight_s / t_replay:.0f}x real time")
    print(json.dumps({"bench": "report_speed", **figures}))


if __name__ == "__main__":
    main()
