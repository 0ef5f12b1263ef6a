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
                        "(Duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7; uav_trajectories' format)")
    p.add_argument("--time-limit", type=float, metavar="S",
                   help="MIQP time limit per solve [s] (default: the scenario's options.time_limit)")
    p.add_argument("--verbose", action="store_true", help="print solver progress")
    return p


def run(args) -> int:
    """Plan, write, report one line per fact; returns the exit status (see module doc)."""
    from microswarm.errors import ConfigError

    from .planning import plan_scenario
    from .scenario import load_scenario

    if not 0 < args.rate <= MAX_RATE:
        raise ConfigError(None, "--rate", f"must be a sample rate in (0, {MAX_RATE:g}] Hz, got {args.rate:g}")
    # where the results go is checked before the solve: a plan is never lost to a bad path
    for opt, path in (("--out", args.out), ("--export-csv", args.export_csv)):
        if path is not None and (Path(path).is_dir() or not Path(path).resolve().parent.is_dir()):
            raise ConfigError(None, opt, f"{path}: {'is a directory' if Path(path).is_dir() else 'its folder does not exist'}")
    if args.export_crazyswarm is not None:
        where = Path(args.export_crazyswarm)
        if where.exists() and not where.is_dir():
            raise ConfigError(None, "--export-crazyswarm", f"{where} exists and is not a directory")
        if not where.resolve().parent.is_dir():
            raise ConfigError(None, "--export-crazyswarm", f"{where}: its folder does not exist")
    scn = load_scenario(args.scenario)
    if args.verbose:
        scn.options["verbose"] = True
    if args.time_limit is not None:
        if not args.time_limit > 0:
            raise ConfigError(None, "--time-limit", "must be positive")
        scn.options["time_limit"] = args.time_limit
    if not scn.options["verbose"]:
        o = scn.options
        print(f"plan: planning {args.scenario} (MIQPs, if any, stop at a {100 * o['gap']:g} % gap or after "
              f"{o['time_limit']:g} s, up to {o['max_refinements']} re-solves; --verbose shows progress)",
              file=sys.stderr, flush=True)
    try:
        plan = plan_scenario(scn)
    except PlanError as e:
        print(f"plan: {args.scenario}: {e}", file=sys.stderr)
        return 1
    plan.save(args.out)
    if args.export_csv:
        plan.export_csv(args.export_csv, args.rate)
    if args.export_crazyswarm:
        from .crazyswarm_csv import write_csv
        out = Path(args.export_crazyswarm)
        out.mkdir(parents=True, exist_ok=True)
        for v in plan.vehicles:
            write_csv(v.to_reference(), out / f"vehicle-{v.sysid}.csv")
    i, c = plan.info, plan.check
    print(f"plan: {len(plan.vehicles)} vehicles, solver {i.get('solver')}, cost {i.get('total_cost', i.get('cost'))}, "
          f"min separation {c.get('min_separation_m')} m, check {'ok' if plan.ok else 'FAILED'} -> {args.out}")
    for v in c.get("violations", [])[:10]:
        print(f"plan: violation: {v['kind']} vehicles {v['vehicles']} at t={v['t_worst']:.3f} s "
              f"depth {1000 * v['depth']:.1f} mm at {v['where']}", file=sys.stderr)
    return 0 if plan.ok else 1
