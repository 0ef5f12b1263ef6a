"""``microswarm ctl`` (bridge/operator/ctl.py): its arguments, the requests they make, and its
exit status and output against a real command server."""
from __future__ import annotations

import argparse
import json

import pytest

from microswarm.bridge.commands import Arm, TakeOff
from microswarm.bridge.operator import ctl
from microswarm.bridge.phases import Phase

from support.flight import TableFlight
from support.plans import save_moves
from support.server import Polled, sock_path, time_limit  # noqa: F401 - fixtures


def ctl_parser():
    class P(argparse.ArgumentParser):
        def error(self, message):
            self.exit(2, f"{self.prog}: error: {message}\n")
    top = P(prog="microswarm")
    ctl.add_parser(top.add_subparsers(dest="command", parser_class=P))
    return top


def run_ctl(*argv) -> int:
    return ctl.run(ctl_parser().parse_args(["ctl", *map(str, argv)]))


@pytest.mark.parametrize("argv, expect", [
    (["takeoff"], {"cmd": "takeoff", "target": "all"}),
    (["takeoff", "--height", "1.2", "--duration", "3", "--group", "g1"],
     {"cmd": "takeoff", "target": {"group": "g1"}, "height": 1.2, "duration": 3.0}),
    (["land", "--vehicles", "1,3"], {"cmd": "land", "target": {"vehicles": [1, 3]}}),
    (["goto", "1", "-0.5", "1.5", "--duration", "2"],
     {"cmd": "goto", "target": "all", "position": [1.0, -0.5, 1.5], "duration": 2.0}),
    (["goto", "--offset", "0", "0", "-0.2", "--all"], {"cmd": "goto", "target": "all", "offset": [0.0, 0.0, -0.2]}),
    (["hold"], {"cmd": "hold", "target": "all"}),
    (["estop"], {"cmd": "estop", "target": "all"}),
    (["arm", "--vehicles", "2"], {"cmd": "arm", "target": {"vehicles": [2]}}),
    (["disarm"], {"cmd": "disarm", "target": "all"}),
    (["shutdown"], {"cmd": "shutdown"}),
    (["ping"], {"cmd": "ping"}),
    (["status", "--events", "2"], {"cmd": "status", "events": 2}),
])
def test_ctl_arguments_make_requests(argv, expect):
    """GIVEN `microswarm ctl` arguments of every command (targets by group and vehicles,
    positional and --offset vectors, options given and left out)
    WHEN parsed and turned into a request
    THEN the request is exactly the expected JSON object: given numbers as floats, absent
    options left out, target "all" by default."""
    assert ctl.request_of(ctl_parser().parse_args(["ctl", *argv])) == expect


@pytest.mark.parametrize("argv", [
    ["takeoff", "--height", "nan"], ["land", "--duration", "-1"], ["land", "--vehicles", "1,x"],
    ["land", "--vehicles", "0"], ["land", "--group", "g1", "--vehicles", "1"], ["goto", "1", "2", "--offset", "1"],
    ["fly"], ["plan"],
])
def test_ctl_usage_errors_exit_2(argv, capsys):
    """GIVEN wrong ctl arguments (NaN height, negative duration, bad or zero vehicle ids, group and
    vehicles both, a position and an offset, unknown command, plan without a path)
    WHEN parsed
    THEN the parser exits with status 2 and no traceback."""
    with pytest.raises(SystemExit) as e:
        ctl_parser().parse_args(["ctl", *argv])
    assert e.value.code == 2
    assert "Traceback" not in capsys.readouterr().err


def test_ctl_against_a_daemon(sock_path, tmp_path, capsys, monkeypatch):
    """GIVEN the polled server of the table flight (support/flight.py), and a one-vehicle plan if the planner is
    installed
    WHEN ctl runs ping, takeoff for g2, goto outside the room, a goto with 2 numbers, land on a
    vehicle not in the flight, plan of a missing file, plan by a relative path, status (table
    and --json) and shutdown; then status after the server is closed
    THEN exit 0 with the expected line for accepted requests (naming the vehicle that ignores
    it and its state), 1 with one line on stderr for refused ones, 2 for usage errors; the
    status table has the time, the vehicles, the link-lost flag and the last 5 of 30 events;
    only takeoff (and the plan's trajectory) reach the nodes; with no daemon, exit 1 and one
    line."""
    plan = tmp_path / "PLAN.json"
    have_planner = True
    try:
        save_moves(plan, {1: ((0.0, 0.0, 1.0), (-0.5, 0.0, 1.0))})    # away from vehicle 2, at (0.35, 0, 1)
    except pytest.skip.Exception:
        have_planner = False
    with Polled(sock_path) as p:
        assert run_ctl("ping", "--socket", sock_path) == 0
        assert "daemon answers (flight time 12.50 s)" in capsys.readouterr().out
        assert run_ctl("takeoff", "--group", "g2", "--socket", sock_path) == 0
        out = capsys.readouterr().out
        assert "takeoff: accepted for 2 vehicles (3, 4); 1 of them will ignore it in their state: 4 (disarmed)" in out
        assert run_ctl("goto", 0, 9, 1, "--socket", sock_path) == 1          # refused: one line, exit 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("microswarm ctl goto: refused:") and "outside the room" in err
        assert run_ctl("goto", 0, 1, "--socket", sock_path) == 2             # usage: exit 2
        assert "expected X Y Z" in capsys.readouterr().err
        assert run_ctl("land", "--vehicles", "9", "--socket", sock_path) == 1
        assert "no vehicle 9 in this flight" in capsys.readouterr().err
        assert run_ctl("plan", tmp_path / "nope.json", "--socket", sock_path) == 2
        assert "nope.json: no such file" in capsys.readouterr().err
        if have_planner:                                                     # a relative path is made absolute
            monkeypatch.chdir(tmp_path)
            assert run_ctl("plan", "PLAN.json", "--socket", sock_path) == 0
            assert "plan: accepted for 1 vehicle (1)" in capsys.readouterr().out
        assert run_ctl("status", "--socket", sock_path) == 0
        table = capsys.readouterr().out
        assert "t = 12.50 s" in table and "4 vehicles in 2 groups" in table
        assert "   1 g1       flying        +0.00   +0.00   +1.00     0.4" in table
        assert "link lost" in table and "events (last 5 of 30):" in table
        assert run_ctl("status", "--json", "--socket", sock_path) == 0
        assert json.loads(capsys.readouterr().out)["mocap_hz"] == 100.0
        assert run_ctl("shutdown", "--socket", sock_path) == 1               # no scenario here
        assert "refused" in capsys.readouterr().err
    assert [c.kind for c in p.commands] == ["takeoff"] + (["trajectory"] if have_planner else [])
    # nothing listens any more: exit 1, one line, no traceback
    assert run_ctl("status", "--socket", sock_path) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no daemon is listening on" in err


def test_ctl_without_a_command_exits_2(capsys):
    """GIVEN `microswarm ctl` with no command
    WHEN run
    THEN exit 2, saying a command is required."""
    assert ctl.run(ctl_parser().parse_args(["ctl"])) == 2
    assert "a command is required" in capsys.readouterr().err


def test_ctl_takeoff_arm_takes_each_vehicle_off_once_armed(sock_path, capsys, monkeypatch):
    """GIVEN g2 with vehicles 3 and 4 disarmed; the flight arms 3 as soon as the arm command
    reaches it, 4 never arms; ctl waits 0.5 s for arming (the firmware disarms a vehicle left
    armed without setpoints for 1 s, so the take-off must follow each arm at once)
    WHEN `ctl takeoff --arm --group g2 --height 1.1` runs
    THEN arm for g2, then takeoff to 1.1 m for vehicle 3 alone; exit 1, saying 3 took off and
    4 did not arm within 0.5 s."""
    flight = TableFlight(state={1: Phase.FLYING, 2: Phase.FLYING, 3: Phase.DISARMED, 4: Phase.DISARMED})

    def answer(commands):
        if any(isinstance(c, Arm) for c in commands):
            flight.state[3] = Phase.ARMED

    monkeypatch.setattr(ctl, "ARM_WAIT", 0.5)
    with Polled(sock_path, flight, on_commands=answer) as p:
        rc = run_ctl("takeoff", "--arm", "--group", "g2", "--height", "1.1", "--socket", sock_path)
    assert rc == 1
    cap = capsys.readouterr()
    assert "armed and took off 1 vehicle (3)" in cap.out
    assert "1 vehicle did not arm within 0.5 s: 4 (disarmed)" in cap.err
    assert p.commands[0] == Arm({"group": "g2"})
    assert p.commands[1] == TakeOff({"vehicles": [3]}, height=1.1)
