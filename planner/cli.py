"""``microswarm plan``: scenario TOML -> PLAN.json (and optionally sampled CSV).

Exit status: 0 plan written and checked; 1 plan written but failing its sampled check
(or no feasible plan); ConfigError for a bad scenario file (the main CLI prints it on
one line and exits 2).
"""
from __future__ import annotations

import sys
from pathlib import Path

MAX_RATE = 10_000.0    # [Hz] the highest CSV sample rate (1e9 asked numpy for 89 GiB, after the solve)

from .errors import PlanError


def add_parser(subparsers):
    """Add the ``plan`` subcommand to an argparse subparsers object; returns its parser."""
    p = subparsers.add_parser(
        "plan", help="plan trajectories for a scenario (min-snap QPs, MIQPs)",
        description=("Plan minimum-snap trajectories for the vehicles of SCENARIO.toml (Kushleyev et al. "
                     "2013, 5.2-5.4): obstacles, separation and goal assignment as an MIQP, groups, "
                     "sub-regions, formations, time-separated team paths. The plan is sampled at "
                     "options.check_rate (>= 100 Hz) for room, obstacles and separation; a failing plan "
                     "is still written, marked failed, and fly refuses it. Scenario keys: README "
                     "\"Planning\"; examples in planner/scenarios/."),
        epilog="example: microswarm plan planner/scenarios/window.toml --out window.json --export-csv window.csv --rate 100")
    p.add_argument("scenario", metavar="SCENARIO.toml", help="scenario file (DESIGN.md \"Plans\")")
    p.add_argument("--out", required=True, metavar="PLAN.json", help="where to write the plan")
    p.add_argument("--export-csv", metavar="FILE", help="also write uniformly sampled states (CSV)")
    p.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="CSV sample rate [Hz] (default 100)")
    p.add_argument("--export-crazyswarm", metavar="DIR",
                   help="also write each vehicle's trajectory as a Crazyswarm polynomial CSV, DIR/vehicle-<sysid>.csv "
                        "(Duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7; uav_trajectories' format), in the "
                        "plan's world frame (fly them with --plan-frame world); pieces above degree 7 are fitted "
                        "by least squares within 0.5 mm and the error is printed")
    p.add_argument("--time-limit", type=float, metavar="S",
                   help="MIQP time limit per solve [s] (default: the scenario's options.time_limit)")
    p.add_argument("--verbose", action="store_true", help="print solver progress")
    return p


def _check_export_dir(where: Path) -> None:
    """``--export-crazyswarm DIR`` checked before the solve: DIR a directory or creatable, and
    writable (ConfigError otherwise: exit 2, one line, and no plan lost to it)."""
    import os

    from microswarm.errors import ConfigError
    if where.exists() and not where.is_dir():
        raise ConfigError(None, "--export-crazyswarm", f"{where} exists and is not a directory")
    parent = where if where.is_dir() else where.resolve().parent
    if not parent.is_dir():
        raise ConfigError(None, "--export-crazyswarm", f"{where}: its folder does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(None, "--export-crazyswarm", f"{parent}: not writable")


def export_crazyswarm(plan, where: Path) -> list:
    """Every vehicle's trajectory as ``where/vehicle-<sysid>.csv`` (planner/crazyswarm_csv.py);
    converted to degree 7 first, all of them, so that a failure leaves no directory and no
    file behind.  Returns the conversions (crazyswarm_csv.Degree7), in sysid order."""
    from .crazyswarm_csv import to_degree7, write_csv
    converted = [(v.sysid, *to_degree7(v.to_reference())) for v in sorted(plan.vehicles, key=lambda v: v.sysid)]
    made = not where.exists()
    where.mkdir(parents=True, exist_ok=True)
    written = []
    try:
        for sysid, tr, _ in converted:
            path = where / f"vehicle-{sysid}.csv"
            written.append(path)
            write_csv(tr, path)             # degree 7 already: written exactly
    except OSError:
        for path in written:
            path.unlink(missing_ok=True)
        if made:
            where.rmdir()
        raise
    return [how for _, _, how in converted]


def _export_line(hows: list, where: Path) -> str:
    from .crazyswarm_csv import CRAZYFLIE_PIECES, DEGREE
    n_in, n_out = sum(h.pieces_in for h in hows), sum(h.pieces_out for h in hows)
    most = max(h.pieces_out for h in hows)
    line = f"Crazyswarm CSVs of {len(hows)} vehicle{'s' if len(hows) != 1 else ''} -> {where}/vehicle-<sysid>.csv"
    if any(h.fitted for h in hows):
        err = max(h.max_position_error_m for h in hows)
        yaw = max(h.max_yaw_error_rad for h in hows)
        line += (f": degree {DEGREE} fitted by least squares (position, velocity and acceleration kept at every "
                 f"break), {n_out} pieces from {n_in}, largest error {1e3 * err:.2f} mm"
                 + (f" and {1e3 * yaw:.2f} mrad of yaw" if yaw > 0 else ""))
    else:
        line += f": {n_out} pieces, exact"
    if most > CRAZYFLIE_PIECES:
        line += (f"; warning: up to {most} pieces a vehicle, a Crazyflie's 4 KiB trajectory memory holds "
                 f"{CRAZYFLIE_PIECES}")
    return line


def run(args) -> int:
    """Plan, write, report one line per fact; returns the exit status (see module doc)."""
    from microswarm.errors import ConfigError

    from .planning import plan_scenario
    from .scenario import load_scenario
    from .summary import Progress, summary_lines

    if not 0 < args.rate <= MAX_RATE:
        raise ConfigError(None, "--rate", f"must be a sample rate in (0, {MAX_RATE:g}] Hz, got {args.rate:g}")
    # where the results go is checked before the solve: a plan is never lost to a bad path
    for opt, path in (("--out", args.out), ("--export-csv", args.export_csv)):
        if path is not None and (Path(path).is_dir() or not Path(path).resolve().parent.is_dir()):
            raise ConfigError(None, opt, f"{path}: {'is a directory' if Path(path).is_dir() else 'its folder does not exist'}")
    if args.export_crazyswarm is not None:
        _check_export_dir(Path(args.export_crazyswarm))
    scn = load_scenario(args.scenario)
    if args.verbose:
        scn.options["verbose"] = True
    if args.time_limit is not None:
        if not args.time_limit > 0:
            raise ConfigError(None, "--time-limit", "must be positive")
        scn.options["time_limit"] = args.time_limit
    verbose = scn.options["verbose"]
    if not verbose and not sys.stderr.isatty():
        o = scn.options
        print(f"plan: planning {args.scenario} (MIQPs, if any, stop at a {100 * o['gap']:g} % gap or after "
              f"{o['time_limit']:g} s, up to {o['max_refinements']} re-solves; --verbose shows the solver's progress)",
              file=sys.stderr, flush=True)
    try:
        # the solver's own lines (--verbose) go to stdout: no live line drawn over them
        with Progress(Path(args.scenario).name, enabled=not verbose) as progress:
            plan = plan_scenario(scn, progress)
    except PlanError as e:
        print(f"plan: {args.scenario}: {e}", file=sys.stderr)
        return 1
    plan.save(args.out)
    if args.export_csv:
        plan.export_csv(args.export_csv, args.rate)
    export = None
    if args.export_crazyswarm and not plan.ok:
        # a CSV carries no check: fly would re-check room and separation but not the obstacles
        print(f"plan: --export-crazyswarm {args.export_crazyswarm}: not written, the plan failed its sampled check",
              file=sys.stderr)
    elif args.export_crazyswarm:
        where = Path(args.export_crazyswarm)
        try:
            export = _export_line(export_crazyswarm(plan, where), where)
        except (OSError, ValueError) as exc:
            print(f"plan: --export-crazyswarm {where}: {exc} (the plan is in {args.out})", file=sys.stderr)
            return 1
    for line in summary_lines(plan, scn.options["check_rate"]):
        print(f"plan: {line}")
    if export:
        print(f"plan: {export}")
    print(f"plan: {'check ok' if plan.ok else 'check FAILED'} -> {args.out}")
    for v in plan.check.get("violations", [])[:10]:
        print(f"plan: violation: {v['kind']} vehicles {v['vehicles']} at t={v['t_worst']:.3f} s "
              f"depth {1000 * v['depth']:.1f} mm at {v['where']}", file=sys.stderr)
    return 0 if plan.ok else 1
