"""The ``microswarm`` command line (DESIGN.md "Command line").

Exit status: 0 success, 2 usage or configuration error (one line naming the file,
the key and what is wrong), 1 failure at run time.  No traceback for an error a
user can make.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from microswarm import __version__
from microswarm.errors import ConfigError

SCENARIOS = ("hover", "step", "idle")   # bridge/daemon/scenario.py; kept here so --help needs no heavy import


def _default_spacing_cm() -> int:
    """The default grid's spacing [cm], as the configuration's schema gives it (--help quotes it)."""
    from microswarm.config import SCHEMA
    return round(100 * SCHEMA["layout"]["spacing"].default)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse's own convention)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    top = _Parser(prog="microswarm", description=(
        "Fly swarms of micro quadrotors under motion capture (Kushleyev et al. 2013): "
        "a flight daemon, onboard firmware in the loop, flight logs."))
    top.add_argument("--version", action="version", version=f"microswarm {__version__}")
    sub = top.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    fly = sub.add_parser("fly", help="fly vehicles (loopback with --sim N)", description=(
        "Take off, fly a scenario and land. With --sim N the vehicles are loopback vehicles: "
        "a numpy plant with the real C firmware at 600 Hz, MAVLink bytes both ways. "
        f"Without CONFIG a built-in room, airframe and grid layout of {_default_spacing_cm()} cm spacing "
        "(layout.spacing) are used."),
        epilog="example: microswarm fly --sim 4 --scenario step --headless --fast --log")
    fly.add_argument("config", nargs="?", metavar="CONFIG.toml", help="flight configuration (see README)")
    fly.add_argument("--sim", type=int, metavar="N", help="fly N loopback vehicles")
    what = fly.add_mutually_exclusive_group()
    what.add_argument("--plan", metavar="PLAN.json",
                      help="fly the trajectories of a plan (microswarm plan): take off to each vehicle's "
                           "start, fly the plan, land; the vehicles start on the floor under the plan's starts. "
                           "Also Crazyswarm polynomial CSVs, A.csv,B.csv,... (the k-th flies vehicle k), each "
                           "flown relative to its vehicle's grid position at the hover height (--plan-frame)")
    fly.add_argument("--plan-frame", choices=("grid", "world"), default="grid",
                     help="how Crazyswarm CSVs of --plan are placed: grid moves each onto its vehicle's start cell "
                          "at the hover height (Crazyswarm's relative=True); world flies them where they are written "
                          "(relative=False), the vehicles starting under their first points, checked against the "
                          "room and the separation. A PLAN.json flies where it is written in both (default: grid)")
    what.add_argument("--scenario", default="hover", metavar="NAME",
                     help=f"what to fly after take-off: {' | '.join(SCENARIOS)} (default: hover at 1.0 m; "
                          "idle waits for `microswarm ctl` commands)")
    fly.add_argument("--duration", type=float, default=10.0, metavar="SECONDS",
                     help="length of the scenario between take-off and landing [s] (default: 10)")
    fly.add_argument("--headless", action="store_true", help="no live status; print a summary at the end")
    fly.add_argument("--fast", action="store_true",
                     help="virtual time, as fast as the machine allows (default: real time)")
    fly.add_argument("--nodes", choices=("inline", "process"), default=None,
                     help="run the groups in this process (inline) or in a pool of worker processes "
                          "(process; real time: the loopback world in a simulator process of its own, reached "
                          "over UDP and NatNet as hardware is) (default: daemon.nodes of the config: process "
                          "in real time, inline with --fast)")
    fly.add_argument("--socket", type=Path, default=None, metavar="PATH",
                     help="command socket for `microswarm ctl` (default: $XDG_RUNTIME_DIR/microswarm/microswarm.sock "
                          "or /tmp/microswarm-$UID/microswarm.sock, in a directory of mode 0700)")
    fly.add_argument("--gcs", action="append", default=[], metavar="URL",
                     help="a ground-station endpoint (repeatable; also [gcs] endpoints): udpout:HOST:PORT sends to "
                          "one listening there (QGroundControl: udpout:127.0.0.1:14550), udpin:HOST:PORT listens "
                          "and serves every peer, tcpin:HOST:PORT accepts TCP clients (MAVProxy: "
                          "--master=tcp:HOST:PORT). Each gets every vehicle's telemetry and position")
    fly.add_argument("--foxglove", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                     help="serve the flight live to Foxglove over its WebSocket protocol on 127.0.0.1:PORT (default "
                          "8765; in Foxglove: Open connection, Foxglove WebSocket, ws://127.0.0.1:PORT): the 3D scene, "
                          "poses, references, states and events, from a process of its own")
    fly.add_argument("--log", nargs="?", const="", default=None, metavar="DIR",
                     help="write a flight log to DIR (without DIR: a timestamped directory under ./flights/)")
    worker = sub.add_parser("worker", help="fly some groups of a flight whose supervisor runs on another host",
                            description=(
        "Host the named groups of CONFIG on this machine, with their radio links and the tlogs of their "
        "vehicles, for a supervisor (`microswarm fly CONFIG` with [network] listen and remote_groups) on "
        "another host, reached over zenoh. Poses, commands, status and liveness cross the network "
        "(docs/network.md), over TLS with mutual authentication ([network] ca_file, cert_file, key_file; "
        "plain tcp/ only with [network] insecure = true). Ends when the supervisor ends the flight (exit 0) "
        "or is lost (exit 1)."),
        epilog="example: microswarm worker lab.toml --groups g3,g4 --connect tls/10.0.0.1:7447 --log flights/w2")
    worker.add_argument("config", metavar="CONFIG.toml", help="the flight's configuration (the supervisor's)")
    worker.add_argument("--groups", required=True, metavar="NAME[,NAME...]", help="the groups this host flies")
    worker.add_argument("--connect", default=None, metavar="ENDPOINT",
                        help="the supervisor's zenoh endpoint, e.g. tls/10.0.0.1:7447 (default: network.connect)")
    worker.add_argument("--log", default=None, metavar="DIR",
                        help="write the tlogs of this host's vehicles into DIR (the supervisor writes the manifest)")
    worker.add_argument("--name", default=None, help="this worker's name in events (default: HOSTNAME-PID)")
    from microswarm.bridge.operator import ctl as ctl_cmd
    from microswarm.bridge.loopback import sim_server
    from microswarm.bridge.logs import replay as replay_cmd
    from microswarm.bridge.logs import report as report_cmd
    from microswarm.bridge.logs import mcap_export as export_cmd
    from microswarm.planner import cli as plan_cmd
    sim_server.add_parser(sub)
    ctl_cmd.add_parser(sub)
    plan_cmd.add_parser(sub)
    replay_cmd.add_parser(sub)
    report_cmd.add_parser(sub)
    export_cmd.add_parser(sub)
    return top


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        if args.command == "fly":
            from microswarm.bridge.daemon.flight import run_fly
            return run_fly(args)
        if args.command == "report":
            from microswarm.bridge.logs import report as report_cmd
            return report_cmd.run(args)
        if args.command == "export":
            from microswarm.bridge.logs import mcap_export as export_cmd
            return export_cmd.run(args)
        if args.command == "replay":
            from microswarm.bridge.logs import replay as replay_cmd
            return replay_cmd.run(args)
        if args.command == "plan":
            from microswarm.planner import cli as plan_cmd
            return plan_cmd.run(args)
        if args.command == "ctl":
            from microswarm.bridge.operator import ctl as ctl_cmd
            return ctl_cmd.run(args)
        if args.command == "sim":
            from microswarm.bridge.loopback import sim_server
            return sim_server.run(args)
        if args.command == "worker":
            from microswarm.bridge.daemon.remote_worker import run_worker
            return run_worker(args)
    except ConfigError as exc:
        print(f"microswarm {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"microswarm {args.command}: interrupted", file=sys.stderr)
        return 1
    return 2


if __name__ == "__main__":
    sys.exit(main())
