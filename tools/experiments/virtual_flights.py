"""How the experiments fly: the product's own path, in virtual time.

Each flight is ``microswarm fly CONFIG --sim N --fast --headless --log DIR`` (with
``--scenario`` or ``--plan``), run in this process through ``microswarm.cli.main``: the
daemon's supervisor and group nodes, the C firmware at 600 Hz in the numpy plant, real
MAVLink bytes on the loopback radio.  What is measured is read back from the flight log
through its documented format (``bridge/logs/reader.py``) and the report's definitions
(``bridge/logs/report.py``: errors are mocap samples minus the reference at the sample's
time; phases from the references).  Plans are made by ``microswarm plan``.

Every flight is flown in the plant's real air (:data:`REAL_AIR`: downwash with trailing
wakes, inflow, ground and ceiling effect, battery sag, rotor drag, beside the default room
air; docs/physics.md) unless the experiment's configuration switches a term off.
"""
from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import numpy as np

from microswarm import cli
from microswarm.bridge.logs import report
from microswarm.bridge.logs.reader import read_log


REAL_AIR = {"downwash": True, "wake_trail": True, "inflow": True, "ground_effect": True, "ceiling_effect": True,
            "battery": True, "rotor_drag": True}


# --quick flights' take-off, settle and landing (config [flight]; the defaults are 2.5, 2.0
# and 2.5 s; 1.5 s to 1.3 m is 3.3 m/s^2 at peak, and 0.5 s is the position loop's 5 %
# settling time): what an experiment measures lies between them, and an experiment's own
# [flight] keys still win.  Set for a run by :func:`quick_phases`.
QUICK_PHASES = {"takeoff_time": 1.5, "settle_time": 0.5, "land_time": 1.5}
_PHASES: dict = {}

_LISTENERS: list = []      # callables(name) told of each flight flown, inside :func:`flown_by`


@contextlib.contextmanager
def flown_by(listener):
    """Within the block, ``listener(name)`` is called after each flight :func:`fly` completes
    (run_all's progress display)."""
    _LISTENERS.append(listener)
    try:
        yield
    finally:
        _LISTENERS.remove(listener)


@contextlib.contextmanager
def quick_phases(on: bool = True):
    """Within the block (when ``on``), every :func:`fly` takes off, settles and lands in
    :data:`QUICK_PHASES` (common.run_one's --quick)."""
    global _PHASES
    before, _PHASES = _PHASES, (dict(QUICK_PHASES) if on else {})
    try:
        yield
    finally:
        _PHASES = before


class FlightFailed(RuntimeError):
    """A flight or a plan the experiment needs did not complete (its output is attached)."""


def toml_text(doc: dict) -> str:
    """A configuration or scenario as TOML: top-level scalars, tables of scalars and lists,
    and arrays of tables (``vehicles``, ``groups``): the subset those files use."""
    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float, np.integer, np.floating)):
            return repr(float(v)) if isinstance(v, (float, np.floating)) else str(int(v))
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        return "[" + ", ".join(value(x) for x in v) + "]"

    lines = [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, (dict, list))] + [""]
    for name, table in doc.items():
        if not isinstance(table, (dict, list)):
            continue
        rows = table if isinstance(table, list) else [table]
        for row in rows:
            lines.append(f"[[{name}]]" if isinstance(table, list) else f"[{name}]")
            lines += [f"{k} = {value(v)}" for k, v in row.items()]
            lines.append("")
    return "\n".join(lines)


def _run_cli(argv: list[str]) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        status = cli.main(argv)
    if status != 0:
        raise FlightFailed(f"microswarm {' '.join(argv)} exited {status}:\n{out.getvalue()[-3000:]}")
    return out.getvalue()


def plan(work: Path, name: str, scenario: dict | Path, time_limit: float | None = None) -> Path:
    """``microswarm plan`` of a scenario (a dict written as TOML, or a file); the plan's path.
    ``time_limit``: ``plan --time-limit`` (MIQP seconds per solve; None: the scenario's own)."""
    work.mkdir(parents=True, exist_ok=True)
    if isinstance(scenario, dict):
        path = work / f"{name}.toml"
        path.write_text(toml_text(scenario))
        scenario = path
    out = work / f"{name}.plan.json"
    _run_cli(["plan", str(scenario), "--out", str(out)]
             + (["--time-limit", str(time_limit)] if time_limit is not None else []))
    return out


def fly(work: Path, name: str, n: int, config: dict, *, scenario: str = "hover", duration: float = 10.0,
        plan_file: Path | None = None, seed: int = 1):
    """One loopback flight of n vehicles; returns (the log read back, the report's analysis).

    ``config``: tables of the flight configuration (README "Configuration"), e.g.
    ``{"layout": {"spacing": 0.35}, "sim": {"downwash": False}}``, its ``sim`` table over
    :data:`REAL_AIR`; ``sim.seed`` is set from ``seed``; its ``flight`` table over the
    quick phases inside :func:`quick_phases`.  The log goes to ``work/name``
    (replaced)."""
    work.mkdir(parents=True, exist_ok=True)
    cfg = {k: dict(v) if isinstance(v, dict) else v for k, v in config.items()}
    cfg["sim"] = {**REAL_AIR, **cfg.get("sim", {}), "seed": int(seed)}
    if _PHASES:
        cfg["flight"] = {**_PHASES, **cfg.get("flight", {})}
    cfg_path = work / f"{name}.toml"
    cfg_path.write_text(toml_text(cfg))
    log_dir = work / name
    shutil.rmtree(log_dir, ignore_errors=True)
    argv = ["fly", str(cfg_path), "--sim", str(n), "--fast", "--headless", "--log", str(log_dir)]
    argv += ["--plan", str(plan_file)] if plan_file is not None else ["--scenario", scenario,
                                                                     "--duration", str(duration)]
    _run_cli(argv)
    for listener in _LISTENERS:
        listener(name)
    log = read_log(log_dir)
    analysis, series = report.analyse(log)
    return log, analysis, series


def phase_errors(series: dict, sysid: int, phase: str) -> np.ndarray:
    """(m, 3) errors [m] of one vehicle's mocap samples in a phase (report.PHASES)."""
    tr = series["tracks"][sysid]
    return tr.err[tr.phase == report.PHASES.index(phase)]


def phase_window(series: dict, sysid: int, phase: str):
    """(t, pos, ref) of one vehicle's samples in a phase: flight time [s], ENU [m]."""
    tr = series["tracks"][sysid]
    sel = tr.phase == report.PHASES.index(phase)
    return tr.t[sel], tr.pos[sel], tr.ref[sel]


def save_figure(fig, out_dir: Path, name: str) -> str:
    out_dir.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_dir / f"{name}.png", dpi=100)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return f"{name}.png"
