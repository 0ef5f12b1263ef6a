"""``microswarm ctl``: send one command to a running daemon and report its answer.

Each sub-command builds one request of the command interface (``bridge/operator/schema.py``,
``docs/commands.md``), sends it to the daemon's Unix socket and prints the reply in
one line (``status``: a table).  Exit status: 0 when the daemon accepted, 1 when it
refused or nothing listens (one line on stderr saying why), 2 for a usage error.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from microswarm.bridge.operator.client import CommandClientError, default_socket_path, send_command

COMMANDS = ("status", "ping", "arm", "disarm", "takeoff", "land", "goto", "hold", "plan", "estop", "shutdown",
            "readmit")
UNTARGETED = ("status", "ping", "shutdown", "readmit")


def _vehicles(text: str) -> list[int]:
    try:
        ids = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected system ids like 1,2,3, got {text!r}") from None
    if not ids or any(not 1 <= s <= 250 for s in ids):
        raise argparse.ArgumentTypeError(f"expected system ids 1..250 like 1,2,3, got {text!r}")
    return ids


def _finite(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return x


def _seconds(text: str) -> float:
    x = _finite(text)
    if x < 0:
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {text!r}")
    return x


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``ctl`` and its sub-commands to the top-level subparsers; returns the ctl parser."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--socket", type=Path, default=None, metavar="PATH",
                        help=f"the daemon's command socket (default: {default_socket_path()})")
    common.add_argument("--timeout", type=_seconds, default=2.0, metavar="S",
                        help="seconds to wait for the reply (default: 2)")
    common.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
    targeted = argparse.ArgumentParser(add_help=False, parents=[common])
    tg = targeted.add_argument_group("target (default: --all)").add_mutually_exclusive_group()
    tg.add_argument("--all", action="store_true", help="every vehicle of the flight")
    tg.add_argument("--group", metavar="NAME", help="the vehicles of one group")
    tg.add_argument("--vehicles", type=_vehicles, metavar="1,2,3", help="these system ids")

    ctl = subparsers.add_parser("ctl", help="send a command to a running daemon", description=(
        "Send one command to a running `microswarm fly` over its command socket (JSON lines, "
        "docs/commands.md). Exit status 0 when the daemon accepted it, 1 when it refused it "
        "or no daemon listens, 2 for a usage error."),
        epilog="example: microswarm ctl takeoff --height 1.2 --group g1")
    sub = ctl.add_subparsers(dest="ctl_command", metavar="COMMAND", parser_class=type(ctl))
    ctl.set_defaults(ctl_parser=ctl)

    def add(name, help_, parents):
        return sub.add_parser(name, help=help_, description=help_[0].upper() + help_[1:] + ".", parents=parents)

    add("status", "print every vehicle's state and position", [common]).add_argument(
        "--events", type=int, default=5, metavar="N", help="recent events to show (default: 5)")
    add("ping", "check that the daemon answers", [common])
    add("arm", "arm vehicles", [targeted])
    add("disarm", "disarm vehicles (motors off: only on the ground)", [targeted])
    p = add("takeoff", "take off armed vehicles", [targeted])
    p.add_argument("--arm", action="store_true",
                   help="arm the targeted vehicles first and take each off as soon as it is armed (the "
                        "firmware disarms a vehicle left armed without setpoints for 1 s)")
    p.add_argument("--height", type=_finite, metavar="H", help="hover height [m] (default: the flight's)")
    p.add_argument("--duration", type=_seconds, metavar="S", help="take-off time [s] (default: the flight's)")
    p = add("land", "land flying vehicles (they disarm on the ground)", [targeted])
    p.add_argument("--duration", type=_seconds, metavar="S", help="landing time [s] (default: the flight's)")
    p = add("goto", "fly to a position, or by an offset from the current reference", [targeted])
    p.add_argument("position", nargs="*", type=_finite, metavar="X Y Z", help="world ENU position [m]")
    p.add_argument("--offset", nargs=3, type=_finite, metavar=("DX", "DY", "DZ"),
                   help="move by this much [m] instead of to X Y Z")
    p.add_argument("--duration", type=_seconds, default=None, metavar="S",
                   help="a smooth rest-to-rest move over S seconds (default 0: a step)")
    add("hold", "hover where the reference is now", [targeted])
    p = add("plan", "fly the trajectories of a PLAN.json (its vehicles within the target)", [targeted])
    p.add_argument("plan", type=Path, metavar="PLAN.json")
    for name in ("takeoff", "land", "goto", "plan"):     # the daemon refuses a move that comes too close
        sub.choices[name].add_argument("--force", action="store_true",
                                       help="fly it even if it brings two vehicles within the safety distance")
    add("estop", "emergency stop: flight termination (motors off, the vehicles fall)", [targeted])
    add("shutdown", "end the flight: land every vehicle, then the daemon exits", [common])
    add("readmit", "let a worker on another host take groups lost earlier in this flight", [common]).add_argument(
        "groups", nargs="+", metavar="GROUP", help="the groups (their worker was lost)")
    return ctl


def request_of(args) -> dict:
    """The request object of parsed ``ctl`` arguments; raises ValueError for a usage error."""
    kind = args.ctl_command
    obj: dict = {"cmd": kind}
    if kind not in UNTARGETED:
        if args.group is not None:
            obj["target"] = {"group": args.group}
        elif args.vehicles is not None:
            obj["target"] = {"vehicles": args.vehicles}
        else:
            obj["target"] = "all"
    if kind == "status":
        if args.events < 0:
            raise ValueError("--events must be >= 0")
        obj["events"] = args.events
    elif kind == "takeoff":
        for k in ("height", "duration"):
            if getattr(args, k) is not None:
                obj[k] = getattr(args, k)
    elif kind == "land" and args.duration is not None:
        obj["duration"] = args.duration
    elif kind == "goto":
        if args.offset is not None:
            if args.position:
                raise ValueError("give X Y Z or --offset DX DY DZ, not both")
            obj["offset"] = args.offset
        elif len(args.position) != 3:
            raise ValueError(f"expected X Y Z (3 numbers) or --offset DX DY DZ, got {len(args.position)} numbers")
        else:
            obj["position"] = args.position
        if args.duration is not None:
            obj["duration"] = args.duration
    elif kind == "readmit":
        obj["groups"] = list(args.groups)
    if getattr(args, "force", False):
        obj["force"] = True
    elif kind == "plan":
        path = args.plan.expanduser().resolve()
        if not path.is_file():
            raise ValueError(f"{args.plan}: no such file")
        obj["path"] = str(path)
    return obj


def run(args) -> int:
    """``microswarm ctl``; returns the exit status (0 accepted, 1 refused or unreachable, 2 usage)."""
    kind = getattr(args, "ctl_command", None)
    if kind is None:
        args.ctl_parser.print_usage(sys.stderr)
        print("microswarm ctl: error: a command is required "
              f"({', '.join(COMMANDS)})", file=sys.stderr)
        return 2
    prog = f"microswarm ctl {kind}"
    try:
        obj = request_of(args)
    except ValueError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    try:
        if kind == "takeoff" and args.arm:
            return _arm_and_take_off(args, obj, prog)
        reply = send_command(args.socket, obj, timeout=args.timeout)
    except CommandClientError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    if not reply.get("ok"):
        print(f"{prog}: refused: {reply.get('error', 'no reason given')}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(reply["status"] if kind == "status" else reply, indent=1))
    elif kind == "status":
        print(format_status(reply["status"]))
    else:
        print(format_reply(kind, reply))
    return 0


ARM_WAIT = 5.0      # [s] ``takeoff --arm``: how long to wait for the vehicles to arm
ARM_POLL = 0.02     # [s] between status requests while waiting


def _arm_and_take_off(args, takeoff: dict, prog: str) -> int:
    """Arm the target, then send the take-off to each vehicle as soon as the daemon
    reports it armed (within ARM_WAIT s).  Exit 0 when every targeted vehicle took off."""
    import time
    reply = send_command(args.socket, {"cmd": "arm", "target": takeoff["target"]}, timeout=args.timeout)
    if not reply.get("ok"):
        print(f"{prog}: arm refused: {reply.get('error', 'no reason given')}", file=sys.stderr)
        return 1
    waiting, lifted = list(reply["vehicles"]), []
    states: dict = {}
    deadline = time.monotonic() + ARM_WAIT
    while waiting and time.monotonic() < deadline:
        st = send_command(args.socket, {"cmd": "status", "events": 0}, timeout=args.timeout)
        if not st.get("ok"):
            break
        states = {v["sysid"]: v["state"] for g in st["status"]["groups"] for v in g["vehicles"]}
        armed = [s for s in waiting if states.get(s) == "armed"]
        if armed:
            r = send_command(args.socket, {**takeoff, "target": {"vehicles": armed}}, timeout=args.timeout)
            if not r.get("ok"):
                print(f"{prog}: refused: {r.get('error', 'no reason given')}", file=sys.stderr)
                return 1
            lifted += armed
            waiting = [s for s in waiting if s not in armed]
        waiting = [s for s in waiting if states.get(s) != "failed"]
        time.sleep(ARM_POLL)
    left = [s for s in reply["vehicles"] if s not in lifted]
    if args.json:
        print(json.dumps({"ok": not left, "cmd": "takeoff", "vehicles": lifted,
                          "not_armed": {str(s): states.get(s) for s in left}}, indent=1))
    elif lifted:
        print(f"takeoff: armed and took off {_plural(len(lifted), 'vehicle')} ({_idlist(lifted)})")
    if left:
        print(f"{prog}: {_plural(len(left), 'vehicle')} did not arm within {ARM_WAIT:g} s: "
              + ", ".join(f"{s} ({states.get(s, 'unknown')})" for s in left), file=sys.stderr)
        return 1
    return 0


def format_reply(kind: str, reply: dict) -> str:
    if kind == "ping":
        t = reply.get("t")
        return "daemon answers" + (f" (flight time {t:.2f} s)" if isinstance(t, (int, float)) else "")
    if kind == "shutdown":
        return f"shutdown accepted: {reply.get('ending', 'the flight ends')}"
    if kind == "readmit":
        return f"readmitted: {', '.join(reply.get('groups', []))} (a worker may join for them again)"
    ids = reply.get("vehicles", [])
    line = f"{kind}: accepted for {_plural(len(ids), 'vehicle')} ({_idlist(ids)})"
    ignored = reply.get("ignored") or {}
    if ignored:
        line += (f"; {len(ignored)} of them will ignore it in their state: "
                 + ", ".join(f"{s} ({st})" for s, st in ignored.items()))
    if reply.get("forced"):
        line += f"; forced: {reply['forced']}"
    return line


def format_status(st: dict) -> str:
    """A compact table of a FlightStatus dict: one line per vehicle, then recent events."""
    groups = st.get("groups", [])
    vehicles = [v for g in groups for v in g["vehicles"]]
    head = (f"t = {st.get('t', 0.0):.2f} s   mocap {st.get('mocap_hz', 0.0):.1f} Hz   "
            f"{_plural(len(vehicles), 'vehicle')} in {_plural(len(groups), 'group')}")
    if st.get("shutdown_requested"):
        head += "   shutting down"
    lines = [head, f"{'id':>4} {'group':<8} {'state':<11} {'x':>7} {'y':>7} {'z':>7} {'err cm':>7} "
                   f"{'sp Hz':>6} {'tm Hz':>6} {'loss':>6} {'batt':>5}  flags"]
    for v in vehicles:
        p = v.get("pos")
        xyz = " ".join(f"{c:+7.2f}" for c in p) if p else f"{'-':>7} {'-':>7} {'-':>7}"
        err = f"{100 * v['error_m']:7.1f}" if v.get("error_m") is not None else f"{'-':>7}"
        batt = f"{v['battery']:4d}%" if isinstance(v.get("battery"), int) and v["battery"] >= 0 else f"{'-':>5}"
        flags = ",".join(f for f, on in (("link lost", v.get("link_lost")), ("unseen", v.get("tracking_lost"))) if on)
        lines.append(f"{v['sysid']:>4} {v['group']:<8.8} {v['state']:<11} {xyz} {err} "
                     f"{v.get('setpoint_hz') or 0.0:6.1f} {v.get('telemetry_hz') or 0.0:6.1f} "
                     f"{100 * (v.get('loss') or 0.0):5.1f}% {batt}  {flags}")
    events = st.get("events", [])
    if events:
        lines.append(f"events (last {len(events)} of {st.get('events_total', len(events))}):")
        lines += [f"  {e['t']:8.2f} s  {e['source']}: {e['text']}" for e in events]
    return "\n".join(lines)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _idlist(ids) -> str:
    return ", ".join(map(str, ids)) if len(ids) <= 12 else f"{ids[0]}..{ids[-1]}"
