"""What every experiment of tools/experiments/ shares: its command line, its result
(a table of the paper's value beside ours, with the tolerance ours is judged by) and
how the result is written (Markdown, JSON, the figure's PNG) for ``run_all`` to index.

An experiment module defines ``NAME`` (file stem, e.g. ``fig12a``), ``TITLE`` and
``run(out_dir, quick, seed) -> Result``; its ``if __name__ == "__main__"`` calls
:func:`experiment_main`.  ``quick`` shortens every flight (the tests run that way; take-off, settle and landing
too: virtual_flights.QUICK_PHASES);
without it the experiment flies what the paper flew (durations, run counts).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")           # files only: no display on a lab's base station either

DEFAULT_OUT = Path("build/experiments")


@dataclasses.dataclass
class Row:
    """One compared quantity: the paper's value (text: the paper often gives only a bound
    or a word), ours (a number), the tolerance ours is judged by, and the verdict."""

    quantity: str
    paper: str
    ours: float
    unit: str
    tolerance: str
    within: bool | None          # None: no verdict (shown for context)

    def cells(self) -> list[str]:
        verdict = {True: "yes", False: "**no**", None: "-"}[self.within]
        return [self.quantity, self.paper, f"{_fmt(self.ours)} {self.unit}".strip(), self.tolerance, verdict]


@dataclasses.dataclass
class Result:
    name: str
    title: str
    rows: list[Row]
    figure: str | None = None               # the PNG's file name in out_dir
    notes: list[str] = dataclasses.field(default_factory=list)
    data: dict = dataclasses.field(default_factory=dict)   # the measured series, for the JSON
    seconds: float = float("nan")           # wall time the experiment took

    @property
    def ok(self) -> bool:
        return all(r.within is not False for r in self.rows)

    def markdown(self) -> str:
        head = ["quantity", "paper", "ours", "tolerance", "within"]
        lines = [f"## {self.title}", ""]
        if self.figure:
            lines += [f"![{self.name}]({self.figure})", ""]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r.cells()) + " |" for r in self.rows]
        lines += [""] + [f"- {n}" for n in self.notes]
        lines += ["", f"_{self.seconds:.0f} s wall time._", ""]
        return "\n".join(lines)


def _fmt(x: float) -> str:
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, str):
        return x
    if not math.isfinite(x):
        return str(x)
    return f"{x:.3g}" if abs(x) < 1000 else f"{x:.0f}"


def write(result: Result, out_dir: Path) -> None:
    """<name>.md and <name>.json in out_dir (the PNG is the experiment's to save)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{result.name}.md").write_text(result.markdown())
    doc = dataclasses.asdict(result)
    doc["ok"] = result.ok
    (out_dir / f"{result.name}.json").write_text(json.dumps(doc, indent=1, default=_jsonable, allow_nan=True))


def _jsonable(x):
    try:
        import numpy as np
        if isinstance(x, np.ndarray):
            return x.tolist()
        if isinstance(x, np.generic):
            return x.item()
    except ImportError:
        pass
    raise TypeError(f"not JSON: {type(x).__name__}")


def parser(name: str, doc: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=f"tools/experiments/{name}.py", description=doc,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT,
                    help=f"folder for the figure, the table (.md) and the data (.json) (default {DEFAULT_OUT})")
    ap.add_argument("--quick", action="store_true",
                    help="short flights and few runs: a smoke run, not the paper's experiment")
    ap.add_argument("--seed", type=int, default=1, help="seed of every random draw (default 1)")
    return ap


def run_one(module, out_dir: Path, quick: bool, seed: int) -> Result:
    """Run one experiment module, time it, write its files; returns its result."""
    import virtual_flights          # the daemon and plant: loaded when an experiment runs
    t0 = time.monotonic()
    with virtual_flights.quick_phases(quick):
        result = module.run(out_dir, quick=quick, seed=seed)
    result.seconds = time.monotonic() - t0
    write(result, out_dir)
    return result


def experiment_main(module) -> int:
    """The command line of one experiment: exit 0 when every row is within its tolerance,
    1 when one is not, 2 on a usage error."""
    args = parser(module.NAME, module.__doc__).parse_args()
    print(f"{module.NAME}: {module.TITLE}{' (quick)' if args.quick else ''} ...", file=sys.stderr, flush=True)
    result = run_one(module, args.out, args.quick, args.seed)
    print(result.markdown())
    print(f"written: {args.out / (result.name + '.md')}", file=sys.stderr)
    return 0 if result.ok else 1
