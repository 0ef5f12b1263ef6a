"""Every experiment of Kushleyev et al. 2013 in loopback, and one summary page.

Runs each experiment of tools/experiments/ in turn (each flies the real C firmware in the
numpy plant through the daemon, in virtual time; see flights.py), writes each one's
figure (PNG), table (Markdown) and data (JSON) into OUT, and OUT/index.md: one table of
every experiment with its verdict, then every experiment's table with the paper's value
beside ours.  Exit status 0 when every row is within its tolerance, 1 when one is not.

Usage: .venv/bin/python tools/experiments/run_all.py [--out DIR] [--quick] [--seed N]
       [--only fig06,fig12,...]
The full run (the paper's durations and run counts) takes about 13 minutes on one core;
--quick flies short versions (a smoke run, not the paper's experiment).
"""
from __future__ import annotations

import contextlib
import importlib
import json
import sys
import threading
import time
import traceback
from pathlib import Path

import common

EXPERIMENTS = ("fig05", "fig06", "fig07", "fig08", "fig11", "fig12", "fig13", "fig14", "fig15", "scaling")


class _Bars:
    """rich progress bars on stderr: one for the whole run (seconds, against the last run's wall
    times in OUT/index.json when it has them, else experiments) and one per experiment (its
    last wall time, or a count of flights when there is none)."""

    def __init__(self, progress, previous: dict[str, float], names: list[str]):
        self.progress, self.console, self.previous = progress, progress.console, previous
        known = all(n in previous for n in names)
        self.unit = "s" if known else "experiments"
        self.whole = progress.add_task("all experiments", total=sum(previous[n] for n in names) if known
                                       else len(names))

    @contextlib.contextmanager
    def experiment(self, name: str):
        import virtual_flights
        t0, total = time.monotonic(), self.previous.get(name)
        task = self.progress.add_task(name, total=total)
        flown = [0]

        def tick(_flight=None):
            elapsed = time.monotonic() - t0
            self.progress.update(task, completed=min(elapsed, total) if total else None,
                                 description=f"{name}: {flown[0]} flights")

        def on_flight(flight):
            flown[0] += 1
            tick()

        stop = threading.Event()
        ticker = threading.Thread(target=lambda: [tick() for _ in iter(lambda: stop.wait(0.5), True)], daemon=True)
        ticker.start()
        try:
            with virtual_flights.flown_by(on_flight):
                yield
        finally:
            stop.set()
            ticker.join()
            self.progress.update(self.whole, advance=self.previous[name] if self.unit == "s" else 1)
            self.progress.remove_task(task)


@contextlib.contextmanager
def _progress(index: Path, names: list[str], quick: bool):
    """The run's progress display (rich, on stderr; plain lines when stderr is not a terminal)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn, \
        TimeRemainingColumn
    previous = {}
    try:
        doc = json.loads(index.read_text())
        if bool(doc.get("quick")) == quick:
            previous = {k: float(v["seconds"]) for k, v in doc["experiments"].items()}
    except (OSError, ValueError, KeyError, TypeError):
        pass
    columns = (TextColumn("{task.description}"), BarColumn(), TaskProgressColumn(), TimeElapsedColumn(),
               TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), transient=False) as progress:
        yield _Bars(progress, previous, names)


def main() -> int:
    ap = common.parser("run_all", __doc__)
    ap.add_argument("--only", default="", metavar="NAMES",
                    help="comma-separated experiments to run (default: all of " + ", ".join(EXPERIMENTS) + ")")
    args = ap.parse_args()
    names = [n for n in args.only.split(",") if n] or list(EXPERIMENTS)
    unknown = [n for n in names if n not in EXPERIMENTS]
    if unknown:
        ap.error(f"unknown experiment {', '.join(unknown)}; choose from {', '.join(EXPERIMENTS)}")
    results, failed = [], {}
    t0 = time.monotonic()
    with _progress(args.out / "index.json", names, args.quick) as bars:
        for k, name in enumerate(names, 1):
            module = importlib.import_module(name)
            try:
                with bars.experiment(name):
                    r = common.run_one(module, args.out, args.quick, args.seed)
            except Exception as exc:       # one broken experiment is reported, the others still run
                failed[name] = f"{type(exc).__name__}: {exc}"
                bars.console.print(traceback.format_exc(), markup=False, highlight=False)
                continue
            results.append(r)
            bars.console.print(f"[{k}/{len(names)}] {name}: {'ok' if r.ok else 'OUTSIDE TOLERANCE'} in "
                               f"{r.seconds:.0f} s", markup=False, highlight=False)
    lines = ["# Kushleyev et al. 2013 in loopback: every experiment", "",
             f"{'Quick (smoke) runs: short flights, few runs. ' if args.quick else ''}"
             f"Seed {args.seed}; {time.monotonic() - t0:.0f} s in all. Each experiment's own page: "
             "its figure, the table (paper, ours, tolerance, verdict) and its notes.", "",
             "| experiment | rows within tolerance | verdict | wall time |", "|---|---|---|---|"]
    for r in results:
        judged = [x for x in r.rows if x.within is not None]
        lines.append(f"| [{r.title}]({r.name}.md) | {sum(bool(x.within) for x in judged)} of {len(judged)} | "
                     f"{'ok' if r.ok else '**outside**'} | {r.seconds:.0f} s |")
    for name, err in failed.items():
        lines.append(f"| {name} | - | **failed**: {err.splitlines()[0]} | - |")
    lines.append("")
    for r in results:
        lines.append(r.markdown().replace("## ", "## ", 1))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "index.md").write_text("\n".join(lines))
    (args.out / "index.json").write_text(json.dumps(
        {"seed": args.seed, "quick": args.quick,
         "experiments": {r.name: {"ok": r.ok, "seconds": round(r.seconds, 1)} for r in results},
         "failed": failed}, indent=1))
    print(f"written: {args.out / 'index.md'}", file=sys.stderr)
    return 0 if not failed and all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
