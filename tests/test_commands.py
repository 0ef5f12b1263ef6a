"""The command interface: schema, a real Unix socket server polled like the 100 Hz loop, the
client, the idle scenario's shutdown, and ``microswarm ctl``'s arguments and exit status.

The supervisor is a small fake (fixed states, status and layout): the server only reads
``states()``, ``status()`` (``.as_dict()``, ``.vehicles``), ``t`` and ``scenario``, so the
fake pins exactly that contract.  Every test is bounded in time by SIGALRM, every socket
wait by a timeout.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

from microswarm.bridge.commands import (BY_NAME, Arm, Disarm, EStop, FollowTrajectory, GoTo, Hold, Land,
                                       TakeOff)
from microswarm.bridge.operator import client, schema
from microswarm.bridge.operator import server as server_mod
from microswarm.bridge.operator import ctl
from microswarm.bridge.control import reference as ref_mod
from microswarm.trajectory import sequence
from microswarm.bridge.daemon.scenario import Scenario
from microswarm.bridge.phases import Phase, Trigger, transition
from microswarm.errors import ConfigError

ROOM = ((-3.0, -3.0, 0.0), (3.0, 3.0, 2.5))
TEST_TIME_LIMIT = 20      # [s] per test, wall clock


@pytest.fixture(autouse=True)
def time_limit():
    def expired(*_):
        raise TimeoutError(f"test ran longer than {TEST_TIME_LIMIT} s")
    previous = signal.signal(signal.SIGALRM, expired)
    signal.alarm(TEST_TIME_LIMIT)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


# --- a fake supervisor ---------------------------------------------------------------------

class FakeStatus:
    def __init__(self, sup):
        self.sup = sup
        self.vehicles = [types.SimpleNamespace(sysid=s, group=g, pos=sup.pos.get(s)) for s, g in sup.group_of.items()]

    def as_dict(self):
        by_group: dict = {}
        for s, g in self.sup.group_of.items():
            by_group.setdefault(g, []).append({
                "sysid": s, "group": g, "radio_module": f"radio-{g}", "channel": s, "state": self.sup.state[s],
                "fw_state": "ok", "pos": self.sup.pos.get(s), "error_m": 0.004 if self.sup.pos.get(s) else None,
                "setpoint_hz": 100.0, "telemetry_hz": 50.0, "loss": float("nan"), "setpoint_age_ms": 4.0,
                "battery": 90, "link_lost": s == 4, "tracking_lost": False})
        return {"t": self.sup.t, "mocap_hz": 100.0,
                "groups": [{"name": g, "vehicles": vs, "formation_error_m": None, "local_error_m": None,
                            "tick_ms": 0.2, "cpu_percent": 3.0, "t": self.sup.t} for g, vs in by_group.items()],
                "events": [{"t": 0.1 * k, "source": "vehicle 1", "text": f"event {k}"} for k in range(30)],
                "title": "microswarm"}


class FakeSupervisor:
    """Four vehicles in two groups: 1, 2 flying in g1 at hover positions, 3 armed and 4
    disarmed in g2 (no pose yet for 4)."""

    def __init__(self, scenario=None):
        self.t = 12.5
        self.group_of = {1: "g1", 2: "g1", 3: "g2", 4: "g2"}
        self.state = {1: "flying", 2: "flying", 3: "armed", 4: "disarmed"}
        self.pos = {1: (0.0, 0.0, 1.0), 2: (0.35, 0.0, 1.0), 3: (0.0, 0.35, 0.0)}
        self.scenario = scenario

    def states(self):
        return dict(self.state)

    def layout(self):
        out = {}
        for s, g in self.group_of.items():
            out.setdefault(g, []).append(s)
        return out

    def status(self):
        return FakeStatus(self)


class Polled:
    """A server polled every 2 ms in a thread by a fake supervisor (the 100 Hz loop, faster)."""

    def __init__(self, path, sup=None, room=ROOM):
        self.server = server_mod.CommandServer(path, *room) if room else server_mod.CommandServer(path)
        self.sup = sup or FakeSupervisor()
        self.commands: list = []
        self.polls = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self):
        while not self._stop.is_set():
            new = self.server.poll(self.sup)
            self.commands += new
            for c in new:
                if isinstance(c, Arm) and hasattr(self.sup, "armed_by"):
                    self.sup.armed_by(c)
            self.polls += 1
            time.sleep(0.002)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5)
        assert not self._thread.is_alive()
        self.server.close()


@pytest.fixture
def sock_path(tmp_path):
    return tmp_path / "ms.sock"


def raw_client(path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(3.0)
    s.connect(str(path))
    return s


def read_line(s: socket.socket) -> dict:
    buf = b""
    while not buf.endswith(b"\n"):
        data = s.recv(65536)
        assert data, "server closed without a reply"
        buf += data
    return json.loads(buf)


def read_lines(s: socket.socket, n: int) -> list[dict]:
    buf = b""
    while buf.count(b"\n") < n:
        data = s.recv(65536)
        assert data, "server closed early"
        buf += data
    return [json.loads(x) for x in buf.splitlines()]


# --- the schema ----------------------------------------------------------------------------

LAYOUT = {"g1": [1, 2], "g2": [3, 4]}
V = {1, 2, 3, 4}


def validate(obj):
    return schema.validate_request(obj, *ROOM, vehicles=V, groups=LAYOUT)


@pytest.mark.parametrize("obj, expect", [
    ({}, "missing field 'cmd'"),
    ({"cmd": "fly-away"}, "unknown command 'fly-away'"),
    ({"cmd": 3}, "unknown command 3"),
    ({"cmd": "takeoff", "heigth": 1.0}, "unknown field 'heigth'"),
    ({"cmd": "ping", "target": "all"}, "unknown field 'target'"),
    ({"cmd": "land", "target": "some"}, "bad target"),
    ({"cmd": "land", "target": {"group": "g9"}}, "no group 'g9'"),
    ({"cmd": "land", "target": {"group": ""}}, "'group' must be a group name"),
    ({"cmd": "land", "target": {"vehicles": []}}, "non-empty list"),
    ({"cmd": "land", "target": {"vehicles": [7]}}, "no vehicle 7 in this flight"),
    ({"cmd": "land", "target": {"vehicles": [0]}}, "not a system id"),
    ({"cmd": "land", "target": {"vehicles": [True]}}, "not a system id"),   # bool is an int in Python
    ({"cmd": "land", "target": {"vehicles": ["1"]}}, "not a system id"),
    ({"cmd": "land", "target": {"group": "g1", "vehicles": [1]}}, "bad target"),
    ({"cmd": "land", "duration": -1}, "'duration' must be 0 or 0.01 .. 10000 s"),
    ({"cmd": "goto", "position": [0.1, 0, 1], "duration": 1e-300}, "'duration' must be 0 or 0.01"),  # divides to inf
    ({"cmd": "goto", "offset": [1e39, 0, 0]}, "within ±1000 m"),              # beyond float32: overflowed the pack
    ({"cmd": "takeoff", "duration": 1e300}, "'duration' must be 0 or 0.01 .. 10000 s"),
    ({"cmd": "land", "duration": "2"}, "'duration' must be a finite number"),
    ({"cmd": "takeoff", "height": 0.0}, "above the floor"),
    ({"cmd": "takeoff", "height": 3.0}, "outside the room"),
    ({"cmd": "takeoff", "height": None}, "finite number"),
    ({"cmd": "goto"}, "exactly one of 'position'"),
    ({"cmd": "goto", "position": [0, 0, 1], "offset": [0, 0, 1]}, "exactly one of 'position'"),
    ({"cmd": "goto", "position": [0, 0]}, "3 finite numbers"),
    ({"cmd": "goto", "position": [0, 0, "1"]}, "3 finite numbers"),
    ({"cmd": "goto", "offset": [0, 0, 1e999]}, "3 finite numbers"),            # 1e999 parses as inf
    ({"cmd": "goto", "position": [0, 3.2, 1]}, "outside the room"),
    ({"cmd": "goto", "position": [0, 0, -0.1]}, "outside the room"),
    ({"cmd": "goto", "position": [0, 0, 1], "duration": -0.5}, "must be 0 or 0.01"),
    ({"cmd": "trajectory"}, "exactly one of 'trajectory'"),
    ({"cmd": "trajectory", "trajectory": {"breaks": [0, 1]}}, "missing field 'coeffs'"),
    ({"cmd": "trajectory", "trajectory": {"breaks": [1, 0], "coeffs": {"x": [[0]], "y": [[0]], "z": [[1]]}}},
     "non-decreasing"),
    ({"cmd": "trajectory", "trajectory": {"breaks": [0, 2], "coeffs": {"x": [[0, 0, 0]], "y": [[0, 0, 0]],
                                                                        "z": [[0.9, -1.8, 1.0]]}}},
     "below 0.15 m above the floor at t = 0.78 s"),     # z = 1 - 1.8 t + 0.9 t^2: 10 cm at t = 1 s
    ({"cmd": "trajectory", "trajectories": {"one": {}}}, "not a system id"),
    ({"cmd": "trajectory", "trajectories": {"9": {}}}, "no vehicle 9"),
    ({"cmd": "trajectory", "trajectory": {"breaks": [0, 1], "coeffs": {"x": [[0]], "y": [[0]], "z": [[1]]}},
      "relative": 1}, "true or false"),
    ({"cmd": "plan"}, "'path' must be the path"),
    ({"cmd": "plan", "path": "PLAN.json"}, "must be absolute"),
    ({"cmd": "status", "events": -1}, "whole number"),
    ({"cmd": "ping", "id": [1]}, "'id' must be"),
])
def test_invalid_requests_are_refused_with_the_field_named(obj, expect):
    """GIVEN one request per case, each wrong in exactly one way (a missing or unknown command
    or field, a bad target, a bool or string as a system id, a negative or non-finite
    duration, a position outside the 6 x 6 x 2.5 m room, a backwards trajectory, a relative
    plan path ...), so that a message naming another fault does not match
    WHEN validated against the room and vehicles 1..4 in groups g1, g2
    THEN a CommandError is raised whose message contains the expected text naming the field."""
    with pytest.raises(schema.CommandError, match=None) as e:
        validate(obj)
    assert expect in str(e.value), str(e.value)


def test_valid_node_commands_become_the_typed_commands_group_nodes_read():
    """GIVEN requests with only some optional fields (one with a repeated vehicle in its
    target, one with an offset that would end 10 m outside the room)
    WHEN validated
    THEN each is its typed command (bridge/commands.py) with the absent fields None, meaning
    the flight's defaults (a None never flies: the node substitutes the configured value),
    vectors as floats and a vehicle target without repeats."""
    assert validate({"cmd": "takeoff"}).command == TakeOff()
    assert validate({"cmd": "takeoff", "height": 1, "duration": 2, "target": {"group": "g2"}}).command == TakeOff(
        {"group": "g2"}, height=1.0, duration=2.0)
    assert validate({"cmd": "goto", "position": [1, 2, 1]}).command == GoTo(position=(1.0, 2.0, 1.0))
    # an offset is not checked against the room (the node adds it to the reference; a
    # vehicle leaving the room lands by the host failsafe)
    g = validate({"cmd": "goto", "offset": [10, 0, 0], "duration": 3, "target": {"vehicles": [2, 1, 2]}})
    assert g.command == GoTo({"vehicles": [2, 1]}, offset=(10.0, 0.0, 0.0), duration=3.0)
    for kind, typed in (("arm", Arm), ("disarm", Disarm), ("hold", Hold), ("estop", EStop), ("land", Land)):
        assert validate({"cmd": kind, "id": "x1"}).command == typed()
    assert validate({"cmd": "ping", "id": 7}).id == 7
    assert validate({"cmd": "status"}).args == {"events": schema.STATUS_EVENTS}
    # without a room, only finiteness is checked
    assert schema.validate_request({"cmd": "goto", "position": [50, 0, 1]}).command.position == (50.0, 0.0, 1.0)


def test_inline_trajectories_round_trip_and_target_only_their_vehicles():
    """GIVEN inline trajectories for vehicles 1 and 2 (1 m moves over 2 s), vehicle 2's starting
    1 s later, so that shifting each to its own start would lose the team's time separation
    WHEN validated with target g1, then one trajectory with target "all", then with target g2
    THEN they round-trip through JSON to 1e-12 m; vehicle 2's starts at 0 s and holds its start
    until 1 s; the target becomes the vehicles that have a trajectory ([1, 2], then [1]), and a
    target holding none of them is refused."""
    a = ref_mod.smooth_move([0, 0, 1], [1, 0, 1], 0.0, 2.0)
    b = ref_mod.smooth_move([0.35, 0, 1], [1.35, 0, 1], 1.0, 2.0)   # starts 1 s later
    req = validate({"cmd": "trajectory", "trajectories": {"1": schema.trajectory_to_json(a), "2": schema.trajectory_to_json(b)},
                    "target": {"group": "g1"}})
    cmd = req.command
    assert isinstance(cmd, FollowTrajectory) and cmd.target == {"vehicles": [1, 2]} and cmd.relative is True
    ts = np.linspace(0, 3, 31)
    np.testing.assert_allclose(cmd.trajectories[1].sample(ts).pos, a.sample(ts).pos, atol=1e-12)
    # vehicle 2's trajectory now starts with vehicle 1's (at 0 s), holding its start until 1 s:
    # the nodes shift each relative trajectory to start now, so without this the 1 s of team
    # time separation would be lost
    t2 = cmd.trajectories[2]
    assert t2.t_start == 0.0
    np.testing.assert_allclose(t2.sample(ts).pos, b.sample(ts).pos, atol=1e-12)
    # a target naming vehicles without a trajectory keeps only those with one
    only = validate({"cmd": "trajectory", "trajectories": {"1": schema.trajectory_to_json(a)}, "target": "all"})
    assert only.command.target == {"vehicles": [1]}
    with pytest.raises(schema.CommandError, match="no vehicle of 'trajectories' is in target"):
        validate({"cmd": "trajectory", "trajectories": {"1": schema.trajectory_to_json(a)}, "target": {"group": "g2"}})


def test_a_trajectory_leaving_the_room_is_refused_where_it_leaves():
    """GIVEN a trajectory that starts and ends at 1 m but climbs to 2.8 m at its breakpoint at
    2 s, crossing the 2.5 m ceiling at about 1.3 s: a check of its ends alone would pass it,
    a check of its breakpoints alone would name 2.00 s
    WHEN validated
    THEN it is refused with the time it leaves the room, 1.xx s (found by sampling)."""
    out = sequence(ref_mod.smooth_move([0, 0, 1], [0, 0, 2.8], 0.0, 2.0),
                           ref_mod.smooth_move([0, 0, 2.8], [0, 0, 1], 2.0, 2.0))
    with pytest.raises(schema.CommandError, match=r"leaves the room at t = 1\.\d\d s"):
        validate({"cmd": "trajectory", "trajectory": schema.trajectory_to_json(out)})


def test_jsonable_replies_have_no_nan():
    """GIVEN a reply holding NaN, a numpy scalar, a numpy array and a tuple with inf
    WHEN encoded
    THEN it is strict JSON: NaN and inf are null, numpy values are plain numbers and lists."""
    line = schema.encode({"a": float("nan"), "b": np.float64(1.5), "c": np.arange(2), "d": (1, float("inf"))})
    assert json.loads(line) == {"a": None, "b": 1.5, "c": [0, 1], "d": [1, None]}


# --- the server ----------------------------------------------------------------------------

def test_requests_over_the_socket_and_commands_for_the_nodes(sock_path):
    """GIVEN the server on a real Unix socket, polled every 2 ms by the fake supervisor
    (1, 2 flying in g1; 3 armed, 4 disarmed in g2; 30 events), with the room set
    WHEN ping, takeoff to 1.2 m for all, goto by an offset for g1, goto to (9, 0, 1) m and
    two status requests are sent with the client
    THEN the replies are exact: ping echoes its id and t = 12.5 s; takeoff names all four and
    lists 1, 2 (flying) and 4 (disarmed) as ignored; the goto for g1 has nothing ignored; the
    goto outside the room is refused; status gives the last 3 (then 0) of 30 events, NaN as
    null; only the two accepted commands reach the nodes, in order; close() removes the socket
    file; no internal error is counted."""
    with Polled(sock_path) as p:
        assert client.send_command(sock_path, {"cmd": "ping", "id": "a"}) == {"ok": True, "cmd": "ping", "t": 12.5, "id": "a"}
        r = client.send_command(sock_path, {"cmd": "takeoff", "height": 1.2})
        # accepted for all four; the nodes lift only armed vehicle 3, the reply says so
        assert r == {"ok": True, "cmd": "takeoff", "vehicles": [1, 2, 3, 4],
                     "ignored": {"1": "flying", "2": "flying", "4": "disarmed"}}
        r = client.send_command(sock_path, {"cmd": "goto", "offset": [0.5, 0, 0], "target": {"group": "g1"}})
        assert r == {"ok": True, "cmd": "goto", "vehicles": [1, 2]}
        r = client.send_command(sock_path, {"cmd": "goto", "position": [9, 0, 1]})
        assert r["ok"] is False and "outside the room" in r["error"]
        st = client.send_command(sock_path, {"cmd": "status", "events": 3})["status"]
        assert [v["sysid"] for g in st["groups"] for v in g["vehicles"]] == [1, 2, 3, 4]
        assert st["events_total"] == 30 and [e["text"] for e in st["events"]] == ["event 27", "event 28", "event 29"]
        assert st["groups"][0]["vehicles"][0]["loss"] is None         # NaN travels as null
        assert client.send_command(sock_path, {"cmd": "status", "events": 0})["status"]["events"] == []
    # only the accepted node commands reach the nodes, in order
    assert [c.kind for c in p.commands] == ["takeoff", "goto"]
    assert p.commands[0] == TakeOff(height=1.2)
    assert not sock_path.exists()                                       # close() removed it
    assert p.server.internal_errors == 0


def test_partial_lines_are_kept_until_complete(sock_path):
    """GIVEN a server polled directly (no thread) and a client that sends half a request line
    WHEN it is polled 5 times, then the rest of the line arrives with a second line and half a
    third, then the end of the third with CRLF and a blank line
    THEN half a line gives no command and no reply; land and hold come out in order with their
    replies once complete; the third becomes Arm() (CRLF and blank lines are accepted)."""
    server = server_mod.CommandServer(sock_path, *ROOM)
    sup = FakeSupervisor()
    try:
        s = raw_client(sock_path)
        s.sendall(b'{"cmd": "la')
        for _ in range(5):
            assert server.poll(sup) == []
        s.setblocking(False)
        with pytest.raises(BlockingIOError):                      # no reply to half a line
            s.recv(100)
        s.setblocking(True)
        s.sendall(b'nd", "id": 1}\n{"cmd": "hold"}\n{"cmd": "ar')  # one and a half more
        out = []
        deadline = time.monotonic() + 3
        while len(out) < 2 and time.monotonic() < deadline:
            out += server.poll(sup)
        assert [c.kind for c in out] == ["land", "hold"]
        assert [r["cmd"] for r in read_lines(s, 2)] == ["land", "hold"]
        s.sendall(b'm"}\r\n\n')                                   # CRLF and blank lines are fine
        deadline = time.monotonic() + 3
        while not out[2:] and time.monotonic() < deadline:
            out += server.poll(sup)
        assert out[2] == Arm()
        s.close()
    finally:
        server.close()


def test_two_clients_get_their_own_replies_in_order(sock_path):
    """GIVEN two clients of one server, their requests interleaved (a: ping, hold; b: land;
    a: an unknown command)
    WHEN each reads its replies
    THEN each gets only its own, in its order (a1, a2 ok, a3 refused; b1 ok), and hold and land
    reach the nodes."""
    with Polled(sock_path) as p:
        a, b = raw_client(sock_path), raw_client(sock_path)
        a.sendall(b'{"cmd": "ping", "id": "a1"}\n{"cmd": "hold", "id": "a2"}\n')
        b.sendall(b'{"cmd": "land", "id": "b1"}\n')
        a.sendall(b'{"cmd": "nope", "id": "a3"}\n')
        ra, rb = read_lines(a, 3), read_lines(b, 1)
        assert [r["id"] for r in ra] == ["a1", "a2", "a3"] and [r["ok"] for r in ra] == [True, True, False]
        assert rb[0]["id"] == "b1" and rb[0]["ok"]
        a.close()
        b.close()
    assert sorted(c.kind for c in p.commands) == ["hold", "land"]


def test_malformed_json_gets_an_error_and_the_connection_goes_on(sock_path):
    """GIVEN one connection sending four lines: truncated JSON, a JSON list, bytes that are not
    UTF-8, and a valid land
    WHEN the replies are read
    THEN each bad line gets its own error (malformed JSON, not an object, not UTF-8) and the
    land is accepted on the same connection; only land reaches the nodes; 3 refused, 0
    internal errors."""
    with Polled(sock_path) as p:
        s = raw_client(sock_path)
        s.sendall(b'{"cmd": "land",\n[1, 2]\n\xff\xfe\n{"cmd": "land"}\n')
        r = read_lines(s, 4)
        assert "malformed JSON" in r[0]["error"]
        assert "JSON object, got list" in r[1]["error"]
        assert "not UTF-8" in r[2]["error"]
        assert r[3]["ok"] is True
        s.close()
    assert [c.kind for c in p.commands] == ["land"]
    assert p.server.refused == 3 and p.server.internal_errors == 0


def test_a_client_that_disconnects_mid_line_is_dropped_and_nothing_is_sent(sock_path):
    """GIVEN a client that sends an emergency stop without its newline, then closes
    WHEN the server polls on (waiting up to 3 s for the drop)
    THEN the client is dropped, others are still served (ping), and the incomplete estop never
    reaches the nodes: half a line is not a command."""
    with Polled(sock_path) as p:
        s = raw_client(sock_path)
        s.sendall(b'{"cmd": "estop"')                 # no newline: an emergency stop never completed
        time.sleep(0.05)
        s.close()
        deadline = time.monotonic() + 3
        while p.server.clients and time.monotonic() < deadline:
            time.sleep(0.01)
        assert p.server.clients == 0
        # the server goes on serving others
        assert client.send_command(sock_path, {"cmd": "ping"})["ok"]
    assert p.commands == []


def test_a_client_that_shuts_its_side_after_a_line_still_gets_the_reply(sock_path):
    """GIVEN a client that sends a complete ping and half a hold, then shuts its writing side
    WHEN it reads
    THEN it gets the ping's reply and then end of file: the complete line is served after the
    client's EOF, the half line dropped without a reply."""
    with Polled(sock_path):
        s = raw_client(sock_path)
        s.sendall(b'{"cmd": "ping"}\n{"cmd": "hold"')   # a complete line, then half of one
        s.shutdown(socket.SHUT_WR)
        assert read_line(s)["cmd"] == "ping"
        assert s.recv(100) == b""                        # then closed: the half line is dropped
        s.close()


def test_an_endless_line_is_refused_and_the_client_closed(sock_path, monkeypatch):
    """GIVEN a longest line of 1000 bytes and a client sending 5000 bytes without a newline
    WHEN it reads
    THEN it gets one error naming the 1000-byte bound, then end of file (closed); nothing
    reaches the nodes."""
    monkeypatch.setattr(server_mod, "MAX_LINE", 1000)
    with Polled(sock_path) as p:
        s = raw_client(sock_path)
        s.sendall(b"x" * 5000)
        r = read_line(s)
        assert "longer than 1000 bytes" in r["error"]
        assert s.recv(100) == b""
        s.close()
    assert p.commands == []


def test_an_emergency_stop_gets_through_17_idle_connections(sock_path):
    """GIVEN the server's 16 client slots (MAX_CLIENTS) and 17 connections opened one after
    the other and held idle (the first is then the longest idle one), as a stuck script or a
    hostile local process would hold them
    WHEN one more client connects and sends estop
    THEN it is answered ok and the estop reaches the nodes: a new connection is never refused,
    the longest-idle client gives up its slot instead and is told why before it is closed;
    the server never holds more than 16."""
    with Polled(sock_path) as p:
        held = []
        for _ in range(17):
            held.append(raw_client(sock_path))
            time.sleep(0.01)                             # accepted in this order (the poll is 2 ms)
        assert client.send_command(sock_path, {"cmd": "estop"}, timeout=3.0)["ok"]
        assert p.server.clients <= server_mod.MAX_CLIENTS and p.server.evicted >= 2
        told = read_line(held[0])
        assert "closed: idle" in told["error"] and held[0].recv(100) == b""
        for h in held:
            h.close()
    assert [c.kind for c in p.commands] == ["estop"]


def test_a_flood_of_requests_is_spread_over_ticks(sock_path):
    """GIVEN a server polled directly and 100 hold requests sent in one burst (already in the
    socket's buffer when sendall returns)
    WHEN polled until every request is served
    THEN no poll serves more than MAX_REQUESTS_PER_POLL (32) (and, in real time, the polls stop
    serving after POLL_TIME, so there may be more of them); all 100 are served, and 100 replies
    arrive."""
    server = server_mod.CommandServer(sock_path, *ROOM)
    sup = FakeSupervisor()
    try:
        s = raw_client(sock_path)
        s.sendall(b'{"cmd": "hold"}\n' * 100)
        time.sleep(0.05)
        per_poll = []
        while sum(per_poll) < 100 and len(per_poll) < 200:
            per_poll.append(len(server.poll(sup)))
        assert max(per_poll) <= server_mod.MAX_REQUESTS_PER_POLL and sum(per_poll) == 100, per_poll
        assert len(per_poll) >= 100 / server_mod.MAX_REQUESTS_PER_POLL
        assert len(read_lines(s, 100)) == 100
        s.close()
    finally:
        server.close()


def test_poll_never_raises_into_the_loop(sock_path):
    """GIVEN a supervisor whose states() raises RuntimeError
    WHEN land is sent twice
    THEN each gets an "internal error in the daemon" reply naming the exception (the server
    goes on serving), 2 internal errors are counted, nothing reaches the nodes."""
    class Broken(FakeSupervisor):
        def states(self):
            raise RuntimeError("supervisor bug")

    with Polled(sock_path, Broken()) as p:
        r = client.send_command(sock_path, {"cmd": "land"})
        assert r["ok"] is False and "internal error in the daemon: RuntimeError: supervisor bug" in r["error"]
        assert client.send_command(sock_path, {"cmd": "land"})["ok"] is False    # still serving
    assert p.server.internal_errors == 2 and p.commands == []


def test_socket_file_handling(tmp_path):
    """GIVEN a stale socket file (its listener closed), then a live server's socket, a plain file
    and a path longer than 107 bytes
    WHEN a server is made on each
    THEN the stale one is replaced by a socket of mode 0600; on the live one it is a
    ConfigError and the running server still polls; close() removes the file; the plain file
    is refused and left unchanged; the long path is refused."""
    path = tmp_path / "s.sock"
    # a stale socket (its daemon died) is replaced
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()
    with server_mod.CommandServer(path) as srv:
        assert oct(path.stat().st_mode & 0o777) == "0o600"
        # a live one (another daemon) is a configuration error naming the path
        with pytest.raises(ConfigError, match="another daemon is listening"):
            server_mod.CommandServer(path)
        assert srv.poll(FakeSupervisor()) == []
    assert not path.exists()
    plain = tmp_path / "file"
    plain.write_text("x")
    with pytest.raises(ConfigError, match="not a socket"):
        server_mod.CommandServer(plain)
    with pytest.raises(ConfigError, match="longer than 107 bytes"):
        server_mod.CommandServer(tmp_path / ("x" * 120))
    assert plain.read_text() == "x"


def test_client_errors_are_typed(tmp_path):
    """GIVEN no socket at the path, then a socket that accepts connections and never answers
    WHEN the client sends a ping, the second with a timeout of 0.2 s (the default is 2 s)
    THEN DaemonUnreachable for the first; DaemonTimeout for the second, after at least 0.2 s
    and naming 0.2 s: the given timeout was used, not the default."""
    with pytest.raises(client.DaemonUnreachable, match="no daemon is listening"):
        client.send_command(tmp_path / "none.sock", {"cmd": "ping"})
    # a socket that accepts but never answers
    mute = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    mute.bind(str(tmp_path / "mute.sock"))
    mute.listen(1)
    t0 = time.monotonic()
    with pytest.raises(client.DaemonTimeout, match=r"no reply .* within 0\.2 s"):
        client.send_command(tmp_path / "mute.sock", {"cmd": "ping"}, timeout=0.2)
    # a lower bound only (it waited, it did not fail at once); no upper bound on the wall
    # clock: the message shows which timeout was used, and SIGALRM bounds a hang
    assert time.monotonic() - t0 >= 0.2 - 1e-3
    mute.close()


def test_default_socket_path_is_in_a_private_directory(monkeypatch):
    """GIVEN XDG_RUNTIME_DIR set to /run/user/1000, then unset
    WHEN the default socket path is asked for
    THEN it is microswarm.sock in the directory microswarm under it, then in
    /tmp/microswarm-<uid>/: a directory of the daemon's own (mode 0700), not a name in /tmp
    that another user can take first."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", "/run/user/1000")
    assert client.default_socket_path() == Path("/run/user/1000/microswarm/microswarm.sock")
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert client.default_socket_path() == Path(f"/tmp/microswarm-{os.getuid()}/microswarm.sock")


def test_the_daemons_directory_is_made_private_and_anything_else_is_refused(tmp_path, monkeypatch):
    """GIVEN XDG_RUNTIME_DIR pointing at a fresh directory
    WHEN a server starts on the default path, and then its directory is opened to others, is
    replaced by a symbolic link to another directory, or (simulated) belongs to another uid
    THEN the first start makes microswarm/ with mode 0700 and serves there; each of the
    others is refused with a ConfigError naming the directory (a squatter's directory
    would receive the operator's commands)."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    d = tmp_path / "microswarm"
    with server_mod.CommandServer() as srv:
        assert srv.path == d / "microswarm.sock" and (d.stat().st_mode & 0o777) == 0o700
    d.chmod(0o755)
    with pytest.raises(ConfigError, match="mode 0755: others may enter it"):
        server_mod.CommandServer()
    d.chmod(0o700)
    d.rmdir()
    (tmp_path / "elsewhere").mkdir(mode=0o700)
    d.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ConfigError, match="is not a directory"):
        server_mod.CommandServer()
    d.unlink()
    d.mkdir(mode=0o700)
    monkeypatch.setattr(client.os, "getuid", lambda: os.geteuid() + 1)
    with pytest.raises(ConfigError, match="belongs to uid"):
        client.check_private_dir(d, create=False)


def test_the_client_and_the_server_check_each_others_user(sock_path, monkeypatch):
    """GIVEN a server and a client on one socket
    WHEN the client is made to believe it runs as another user (os.getuid patched, so the
    daemon's real uid is not its own)
    THEN the client refuses to send the command (a daemon of another user would receive it),
    and a server that believes the same refuses the client's connection and counts it:
    SO_PEERCRED is read on both sides; root stays trusted."""
    real = os.getuid()
    with Polled(sock_path) as p:
        assert client.send_command(sock_path, {"cmd": "ping"})["ok"]
        monkeypatch.setattr(client.os, "getuid", lambda: real + 1)
        if real != 0:
            with pytest.raises(client.DaemonUnreachable, match="refusing to send it commands"):
                client.send_command(sock_path, {"cmd": "land"})
        else:
            assert client.trusted_uid(0)                # root is trusted by everyone
        monkeypatch.setattr(client, "trusted_uid", lambda uid: False)
        monkeypatch.setattr(server_mod, "trusted_uid", lambda uid: False)
        s = raw_client(sock_path)
        assert "refused: uid" in read_line(s)["error"]
        s.close()
        assert p.server.refused_peers == 1
    assert p.commands == []


# --- trajectories and plans through the server ----------------------------------------------

def test_a_trajectory_far_from_its_flying_vehicle_is_refused(sock_path):
    """GIVEN vehicles 1 and 2 flying at (0, 0, 1) and (0.35, 0, 1) m, and a 1 m move over 2 s
    starting at (0, 0, 1) m, away from vehicle 2: for vehicle 2 its reference would jump 0.35 m
    WHEN it is sent (relative) to g1, to vehicle 1 alone, then to all as absolute (relative false)
    THEN g1 is refused naming vehicle 2 at 0.35 m from the start; vehicle 1 alone is accepted;
    the absolute one is accepted without the start check, 3 (armed) and 4 (disarmed) ignored;
    two commands reach the nodes, the first the trajectory ending at 2 s."""
    # away from vehicle 2 (towards -x): through it would be refused by the separation check
    traj = schema.trajectory_to_json(ref_mod.smooth_move([0, 0, 1], [-1, 0, 1], 0.0, 2.0))
    with Polled(sock_path) as p:
        r = client.send_command(sock_path, {"cmd": "trajectory", "trajectory": traj, "target": {"group": "g1"}})
        assert r["ok"] is False and "vehicle 2 is 0.35 m from the trajectory's start" in r["error"]
        r = client.send_command(sock_path, {"cmd": "trajectory", "trajectory": traj, "target": {"vehicles": [1]}})
        assert r == {"ok": True, "cmd": "trajectory", "vehicles": [1]}
        # an absolute trajectory (relative false) is flown on the flight clock as given (forced:
        # one path for 1 and 2 at once is a collision, bridge/operator/deconfliction.py)
        r = client.send_command(sock_path, {"cmd": "trajectory", "trajectory": traj, "relative": False, "force": True})
        assert r["ok"] and r["ignored"] == {"3": "armed", "4": "disarmed"} and "vehicle 1 would come within" in r["forced"]
    assert len(p.commands) == 2 and p.commands[0].trajectory.t_end == 2.0


def _save_moves(path, moves, duration=2.0, t0s=None):
    """A plan file whose check says it passed: each vehicle sysid of ``moves`` {sysid: (a, b)}
    a smooth move from a to b over ``duration`` [s], starting at ``t0s[sysid]`` (default 0)."""
    plan_mod = pytest.importorskip("microswarm.planner.plan")
    vehicles = []
    for sysid, (a, b) in moves.items():
        tr = ref_mod.smooth_move(a, b, (t0s or {}).get(sysid, 0.0), duration)
        vehicles.append(plan_mod.VehiclePlan(sysid, tr.breaks, tr.coeffs[..., :3], tr.coeffs[..., 3]))
    plan_mod.Plan(vehicles, {"ok": True}).save(path)


def _write_plan(path, starts, t0s=None):
    """0.5 m moves along x over 2 s from each vehicle's start {sysid: p0}."""
    _save_moves(path, {sysid: (p0, np.add(p0, [0.5, 0, 0])) for sysid, p0 in starts.items()}, t0s=t0s)


def test_plan_becomes_a_trajectory_command_for_its_vehicles_in_the_target(sock_path, tmp_path):
    """GIVEN a saved plan for vehicles 1 and 2 (0.5 m moves along y over 2 s), vehicle 2's starting 0.5 s
    later, so that a per-vehicle shift would lose the team's time separation
    WHEN it is sent with the default target, with target vehicles 2 and 3, with target g2
    (none of the plan), and from a missing file
    THEN a relative FollowTrajectory for 1 and 2, then one for 2 alone; g2 and the missing file
    are refused; vehicle 2's trajectory starts at 0 s and is still at its start
    (0.35, 0, 1) m at 0.5 s."""
    plan = tmp_path / "PLAN.json"
    # side by side along y, 0.35 m apart in x throughout (along x, 1 would fly into 2 while it waits)
    _save_moves(plan, {1: ((0.0, 0.0, 1.0), (0.0, 0.5, 1.0)), 2: ((0.35, 0.0, 1.0), (0.35, 0.5, 1.0))}, t0s={2: 0.5})
    with Polled(sock_path) as p:
        r = client.send_command(sock_path, {"cmd": "plan", "path": str(plan)})
        assert r == {"ok": True, "cmd": "plan", "vehicles": [1, 2]}
        r = client.send_command(sock_path, {"cmd": "plan", "path": str(plan), "target": {"vehicles": [2, 3]}})
        assert r == {"ok": True, "cmd": "plan", "vehicles": [2]}
        r = client.send_command(sock_path, {"cmd": "plan", "path": str(plan), "target": {"group": "g2"}})
        assert r["ok"] is False and "no vehicle of the plan is in target" in r["error"]
        r = client.send_command(sock_path, {"cmd": "plan", "path": str(tmp_path / "missing.json")})
        assert r["ok"] is False and "cannot read plan" in r["error"]
    cmd = p.commands[0]
    assert isinstance(cmd, FollowTrajectory) and cmd.target == {"vehicles": [1, 2]} and cmd.relative
    assert set(cmd.trajectories) == {1, 2}
    # the team's time separation survives: both start at 0, vehicle 2 moves from 0.5 s on
    assert cmd.trajectories[2].t_start == 0.0
    np.testing.assert_allclose(cmd.trajectories[2].sample(0.5).pos, [0.35, 0, 1], atol=1e-12)
    assert p.commands[1].target == {"vehicles": [2]} and set(p.commands[1].trajectories) == {2}


def _long_plan(path, duration=9000.0):
    """A plan for vehicles 1 and 2 from their hover positions, 0.5 m moves lasting
    ``duration`` [s]: its room check samples 2 x 50 Hz x duration states (a slow load)."""
    _save_moves(path, {1: ((0.0, 0.0, 1.0), (0.5, 0.0, 1.0)), 2: ((0.35, 0.0, 1.0), (0.85, 0.0, 1.0))}, duration)


@contextlib.contextmanager
def polled_by_hand(sock_path, sup=None):
    """A command server the test polls itself (as the 100 Hz loop would, one ``poll`` at a
    time), its fake supervisor and one raw client connected to it: (srv, sup, client)."""
    sup = sup or FakeSupervisor()
    srv = server_mod.CommandServer(sock_path, *ROOM)
    try:
        s = raw_client(sock_path)
        try:
            yield srv, sup, s
        finally:
            s.close()
    finally:
        srv.close()


def test_a_plan_is_read_and_checked_off_the_control_loop_in_real_time(sock_path, tmp_path):
    """GIVEN a real-time flight (no virtual clock) and a plan whose reading and room check
    take long (two 9000 s trajectories: 900,000 states sampled), followed on the same
    connection by a ping
    WHEN the server is polled as the 100 Hz loop polls it until both replies are in
    THEN the plan is accepted and reaches the nodes, then the ping is answered (replies in
    order); the poll that took the plan returned before the plan was ready, and the longest
    poll lasted under half the time the plan took (a plan read in the loop stalled it 27 to
    53 ms for 16 vehicles); the preparation is counted."""
    plan = tmp_path / "PLAN.json"
    _long_plan(plan)
    with polled_by_hand(sock_path) as (srv, sup, s):
        s.sendall(json.dumps({"cmd": "plan", "path": str(plan), "id": 1}).encode() + b"\n"
                  + json.dumps({"cmd": "ping", "id": 2}).encode() + b"\n")
        s.setblocking(False)
        got, commands, polls, buf = [], [], [], b""
        t0 = time.monotonic()
        while len(got) < 2 and time.monotonic() - t0 < 60:
            t = time.perf_counter()
            commands += srv.poll(sup)
            polls.append(time.perf_counter() - t)
            try:
                buf += s.recv(65536)
            except BlockingIOError:
                pass
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                got.append((json.loads(line), time.monotonic() - t0))
            time.sleep(0.01)
    assert [r["id"] for r, _ in got] == [1, 2] and got[0][0]["ok"] and got[0][0]["vehicles"] == [1, 2], got
    assert len(commands) == 1 and isinstance(commands[0], FollowTrajectory)
    took = got[0][1]
    assert len(polls) > 2 and srv.jobs_done == 1
    assert max(polls) < took / 2, (max(polls), took)


def test_an_estop_behind_a_plan_being_read_does_not_wait_for_it(sock_path, tmp_path):
    """GIVEN a real-time flight and, on one connection, a plan whose reading and checks take
    long (as above), then an emergency stop right behind it
    WHEN the server is polled as the 100 Hz loop polls it
    THEN the plan is refused ("an emergency stop came after it") and the estop accepted, in
    that order, and the estop reaches the nodes long before the plan could have been read:
    an emergency stop never waits for a request prepared off the loop."""
    plan = tmp_path / "PLAN.json"
    _long_plan(plan)
    with polled_by_hand(sock_path) as (srv, sup, s):
        s.sendall(json.dumps({"cmd": "plan", "path": str(plan), "id": 1}).encode() + b"\n")
        commands, t0 = [], time.monotonic()
        while srv.requests == 0 and time.monotonic() - t0 < 10:
            commands += srv.poll(sup)             # the plan is taken and its preparation starts
            time.sleep(0.01)
        s.sendall(json.dumps({"cmd": "estop", "id": 2}).encode() + b"\n")
        t_estop = time.monotonic()
        while not any(isinstance(c, EStop) for c in commands) and time.monotonic() - t_estop < 10:
            commands += srv.poll(sup)
            time.sleep(0.01)
        reached = time.monotonic() - t_estop
        replies = read_lines(s, 2)
    assert [r["id"] for r in replies] == [1, 2], replies
    assert replies[0]["ok"] is False and "an emergency stop came after it" in replies[0]["error"]
    assert replies[1]["ok"] is True and replies[1]["cmd"] == "estop"
    assert [type(c) for c in commands] == [EStop]
    assert reached < 1.0, reached                 # the plan alone takes about 2 s here


def test_in_virtual_time_a_plan_is_served_in_the_poll_that_reads_it(sock_path, tmp_path):
    """GIVEN a flight on a virtual clock (tests, --fast: the loop may wait, and a flight must
    stay deterministic) and a saved plan for vehicles 1 and 2
    WHEN the plan request is sent and the server polled once
    THEN that one poll returns the trajectory command and the reply is already written."""
    plan = tmp_path / "PLAN.json"
    _write_plan(plan, {1: (0.0, 0.0, 1.0), 2: (0.35, 0.0, 1.0)})
    sup = FakeSupervisor()
    sup.clock = types.SimpleNamespace(virtual=True)
    with polled_by_hand(sock_path, sup) as (srv, sup, s):
        s.sendall(json.dumps({"cmd": "plan", "path": str(plan)}).encode() + b"\n")
        deadline = time.monotonic() + 5
        commands: list = []
        while not srv.clients and time.monotonic() < deadline:
            commands += srv.poll(sup)      # accepts the connection; the line may come with it
            time.sleep(0.001)
        time.sleep(0.05)                   # the line is in the socket
        commands += srv.poll(sup)
        assert len(commands) == 1 and isinstance(commands[0], FollowTrajectory)
        assert read_line(s) == {"ok": True, "cmd": "plan", "vehicles": [1, 2]}
        assert srv.jobs_done == 0


def test_a_plan_whose_vehicles_would_touch_is_refused_whatever_its_file_says(sock_path, tmp_path):
    """GIVEN a plan whose file says its check passed, in which vehicles 1 (from (0, 0, 1) m) and 2
    (from (0.35, 0, 1) m) swap places at the same height over 2 s, and a server told the
    airframe's tip-to-tip span (0.21 m); and a plan where they move side by side, 0.35 m apart
    WHEN each is sent
    THEN the swap is refused naming both vehicles and when they come that close (before they
    meet at t = 1 s),
    nothing reaches the nodes for it; the side-by-side plan is accepted."""
    swap, side = tmp_path / "swap.json", tmp_path / "side.json"
    _save_moves(swap, {1: ((0.0, 0, 1), (0.35, 0, 1)), 2: ((0.35, 0, 1), (0.0, 0, 1))})
    _save_moves(side, {1: ((0.0, 0, 1), (0.0, 1.0, 1)), 2: ((0.35, 0, 1), (0.35, 1.0, 1))})
    with Polled(sock_path) as p:
        p.server.separation = 0.21
        r = client.send_command(sock_path, {"cmd": "plan", "path": str(swap)})
        assert r["ok"] is False and "vehicles 1 and 2 come within 0.21 m" in r["error"], r
        t = float(r["error"].split("t = ")[1].split(" s")[0])
        assert 0.6 < t < 1.0                 # the 0.21 m box is entered before they meet at 1 s
        r = client.send_command(sock_path, {"cmd": "plan", "path": str(side)})
        assert r == {"ok": True, "cmd": "plan", "vehicles": [1, 2]}
    assert len(p.commands) == 1


def test_plan_refused_when_it_failed_its_check_or_names_unknown_vehicles(sock_path, tmp_path):
    """GIVEN a plan saved as failing its check (a violation), and a plan for vehicle 9, not in
    the flight
    WHEN each is sent
    THEN both are refused, saying why, and nothing reaches the nodes."""
    plan_mod = pytest.importorskip("microswarm.planner.plan")
    failed = tmp_path / "failed.json"
    tr = ref_mod.smooth_move([0, 0, 1], [0.5, 0, 1], 0.0, 2.0)
    plan_mod.Plan([plan_mod.VehiclePlan(1, tr.breaks, tr.coeffs[..., :3], tr.coeffs[..., 3])],
                  {"ok": False, "violations": ["too close"]}).save(failed)
    other = tmp_path / "other.json"
    _write_plan(other, {9: (0.0, 0.0, 1.0)})
    with Polled(sock_path) as p:
        r = client.send_command(sock_path, {"cmd": "plan", "path": str(failed)})
        assert r["ok"] is False and "refused" in r["error"] and "violates its check" in r["error"]
        r = client.send_command(sock_path, {"cmd": "plan", "path": str(other)})
        assert r["ok"] is False and "vehicle 9 is not in this flight" in r["error"]
    assert p.commands == []


def test_plan_without_the_planner_is_a_clear_error(sock_path, tmp_path, monkeypatch):
    """GIVEN the planner's module made unimportable
    WHEN a plan is sent (its file does not exist either)
    THEN it is refused with "the planner is not available in this daemon", not an internal
    error nor a file error."""
    monkeypatch.setitem(sys.modules, "microswarm.planner.plan", None)    # import now fails
    with Polled(sock_path):
        r = client.send_command(sock_path, {"cmd": "plan", "path": str(tmp_path / "PLAN.json")})
    assert r["ok"] is False and "the planner is not available in this daemon" in r["error"]


# --- shutdown and the idle scenario ---------------------------------------------------------

FLIGHT = {"takeoff_time": 2.0, "settle_time": 1.0, "land_time": 3.0, "step_size": 0.3,
          "arm_timeout": 0.3, "arm_retries": 5}


def test_idle_sends_nothing_until_shutdown_then_lands_everyone_and_ends():
    """GIVEN the idle scenario of 600 s, vehicles flying (1), armed (2), disarmed (3), arming (4)
    WHEN stepped for 1 s, then asked to shut down and stepped on
    THEN nothing before the shutdown; then land for all over the 3 s land time and disarm for
    2 and 4 only (never the flying one: disarming in the air drops it); not done while one is
    landing, done once each is disarmed or failed."""
    sc = Scenario("idle", 600.0, FLIGHT, 1.0)
    states = {1: "flying", 2: "armed", 3: "disarmed", 4: "arming"}
    assert all(sc.step(0.01 * k, states) == [] for k in range(100))
    sc.request_shutdown()
    cmds = sc.step(1.0, states)
    assert cmds == [Land(duration=3.0), Disarm({"vehicles": [2, 4]})]
    assert sc.step(1.01, {1: "landing", 2: "disarmed", 3: "disarmed", 4: "disarmed"}) == [] and not sc.done
    sc.step(4.0, {1: "disarmed", 2: "disarmed", 3: "disarmed", 4: "failed"})
    assert sc.done


def test_idle_lands_at_its_duration_and_gives_up_waiting_after_the_landing_timeout():
    """GIVEN the idle scenario of 5 s, one vehicle flying, the land time 3 s
    WHEN stepped at 4.99 s and 5 s, then with the vehicle still landing 4.9 s and 5.1 s after
    the landing reference ended
    THEN nothing before 5 s, land at 5 s; not done at 4.9 s past the landing, done at 5.1 s
    (the 5 s landing timeout)."""
    sc = Scenario("idle", 5.0, FLIGHT, 1.0)
    assert sc.step(4.99, {1: "flying"}) == []
    assert sc.step(5.0, {1: "flying"})[0].kind == "land"
    sc.step(5.0 + 3.0 + 4.9, {1: "landing"})
    assert not sc.done
    sc.step(5.0 + 3.0 + 5.1, {1: "landing"})
    assert sc.done


def test_shutdown_over_the_socket_reaches_the_scenario_and_refuses_new_flight(sock_path):
    """GIVEN the idle scenario behind the server
    WHEN shutdown is sent, then takeoff, estop for vehicle 1 and status
    THEN the scenario and the server have the shutdown; takeoff is refused (shutting down),
    estop still accepted, status reports shutdown_requested; only the estop reaches the nodes."""
    sc = Scenario("idle", 600.0, FLIGHT, 1.0)
    with Polled(sock_path, FakeSupervisor(scenario=sc)) as p:
        assert client.send_command(sock_path, {"cmd": "shutdown"})["ok"]
        assert sc.shutdown and p.server.shutdown_requested
        r = client.send_command(sock_path, {"cmd": "takeoff"})
        assert r["ok"] is False and "shutting down" in r["error"]
        assert client.send_command(sock_path, {"cmd": "estop", "target": {"vehicles": [1]}})["ok"]
        assert client.send_command(sock_path, {"cmd": "status"})["status"]["shutdown_requested"] is True
    assert [c.kind for c in p.commands] == ["estop"]


def test_shutdown_without_a_scenario_is_refused(sock_path):
    """GIVEN a supervisor without a scenario
    WHEN shutdown is sent
    THEN it is refused: there is no scenario that ends on request."""
    with Polled(sock_path):
        r = client.send_command(sock_path, {"cmd": "shutdown"})
    assert r["ok"] is False and "no scenario that ends on request" in r["error"]


def test_the_scenario_waits_for_the_nodes_verdict_on_arming():
    """GIVEN the hover scenario with arm_timeout 0.3 s and 5 retries (a node waits up to 1.5 s
    for a fresh pose, then 1.5 s for an acknowledgement)
    WHEN its vehicle is still arming 2.6 s after the arm (a loaded host's late mocap), then armed
    THEN it is still waited for and taken off (a 2.5 s timeout once raced the node and ended the
    flight with nothing said); a vehicle never answered ends the flight after 4 s as a failure."""
    sc = Scenario("hover", 10.0, FLIGHT, 1.0)
    assert sc.step(0.0, {1: Phase.DISARMED}) == [Arm()]
    assert sc.step(2.6, {1: Phase.ARMING}) == []
    assert sc.step(3.4, {1: Phase.ARMED})[0].kind == "takeoff" and sc.failure is None
    silent = Scenario("hover", 10.0, FLIGHT, 1.0)
    silent.step(0.0, {1: Phase.DISARMED})
    assert silent.step(3.9, {1: Phase.ARMING}) == []
    assert silent.step(4.1, {1: Phase.ARMING})[0].kind == "land"
    assert silent.failure == "no vehicle armed within 4.0 s of the arm command: nothing was flown"
    assert silent.step(4.2, {1: Phase.DISARMED}) == [] and silent.done


def test_existing_scenarios_are_unchanged_without_a_shutdown():
    """GIVEN the hover scenario of 10 s
    WHEN stepped disarmed at 0 s, armed at 0.5 s, then asked to shut down while taking off
    THEN arm, then takeoff, as without the shutdown feature; after the request, land at once."""
    sc = Scenario("hover", 10.0, FLIGHT, 1.0)
    assert sc.step(0.0, {1: "disarmed"}) == [Arm()]
    assert sc.step(0.5, {1: "armed"})[0].kind == "takeoff"
    sc.request_shutdown()
    assert sc.step(0.6, {1: "taking off"})[0].kind == "land"


# --- one transition table: the server's replies, the group nodes, the paper's sequence ------

PHASES = list(Phase)          # vehicle k + 1 in PHASES[k]: one vehicle in every phase
NODE_REQUESTS = {             # a valid request of every node command, for all vehicles
    Trigger.ARM: {"cmd": "arm"},
    Trigger.DISARM: {"cmd": "disarm"},
    Trigger.TAKEOFF: {"cmd": "takeoff"},
    Trigger.LAND: {"cmd": "land"},
    Trigger.GOTO: {"cmd": "goto", "position": [0, 0, 1]},
    Trigger.HOLD: {"cmd": "hold"},
    # absolute: no start check (and the fake has no poses), so no vehicle's phase is refused
    Trigger.TRAJECTORY: {"cmd": "trajectory", "relative": False,
                         "trajectory": schema.trajectory_to_json(ref_mod.smooth_move([0, 0, 1], [0.5, 0, 1], 0.0, 2.0))},
    Trigger.ESTOP: {"cmd": "estop"},
}


class EveryPhase(FakeSupervisor):
    """One group of one vehicle in every phase, system ids 1..9 in the order of Phase."""

    def __init__(self):
        super().__init__()
        self.group_of = {k + 1: "g1" for k in range(len(PHASES))}
        self.state = {k + 1: ph for k, ph in enumerate(PHASES)}
        self.pos = {}


@pytest.mark.flight
def test_the_servers_ignored_reply_is_what_the_group_nodes_do(sock_path, loopback_flight):
    """GIVEN one vehicle in each of the 9 phases, both behind the command server (a fake
    supervisor) and in the real group nodes of an unflown 9-vehicle loopback flight (two
    nodes), so that a server or a node with its own idea of the phases disagrees somewhere
    WHEN each of the 8 node commands is sent to all through the socket, and the command the
    server hands on is applied to the nodes, every vehicle first put back in its phase
    THEN for every (phase, command) pair the reply lists the vehicle as ignored (with its
    phase) exactly when phases.transition(phase, command) is None, and exactly then the node
    leaves it alone (same reference, no arm or disarm wanted, no termination, same phase);
    otherwise the node acts and moves it to the table's phase."""
    f = loopback_flight(n=len(PHASES))
    try:
        nodes = f.sup.host.nodes
        vehicles = {v.sysid: (node, v) for node in nodes for v in node.vehicles}
        assert sorted(vehicles) == list(range(1, len(PHASES) + 1)) and len(nodes) > 1
        for trigger, request in NODE_REQUESTS.items():
            with Polled(sock_path, EveryPhase()) as p:
                r = client.send_command(sock_path, request)
            assert r["ok"] and r["vehicles"] == sorted(vehicles), r
            assert [c.kind for c in p.commands] == [trigger]
            before = {}
            for s, (node, v) in vehicles.items():
                v.state, v.want_armed, v.estop_until, v.takeoff_after_arm = PHASES[s - 1], None, None, None
                before[s] = node.references[v.index]
            for node in nodes:
                node.command(p.commands[0])
            for s, (node, v) in vehicles.items():
                phase, after = PHASES[s - 1], transition(PHASES[s - 1], trigger)
                acted = (node.references[v.index] is not before[s] or v.want_armed is not None
                         or v.estop_until is not None or v.state != phase or v.takeoff_after_arm is not None)
                assert (str(s) in r.get("ignored", {})) == (after is None), (trigger, phase, r)
                assert acted == (after is not None), (trigger, phase)
                if after is None:
                    assert r["ignored"][str(s)] == phase.value
                assert v.state == (after or phase), (trigger, phase, v.state)
    finally:
        f.sup.close()
        f.log.close()


# The paper's flight sequence (section 6.1) and failsafes (6.2), and the table of
# docs/commands.md, written out here, not read from bridge/phases.py.
EVERY = {"disarmed", "arming", "armed", "taking off", "flying", "landing", "failsafe", "terminated", "failed"}
AIRBORNE = {"taking off", "flying", "landing", "failsafe"}
GROUND = {"disarmed", "arming", "armed", "failed", "terminated"}
APPLIES_IN = {                          # command -> the phases it acts in
    # on the ground only: in the air an arm stopped the setpoints while it waited (the vehicle's
    # failsafe) and a disarm drops the vehicle; estop everywhere (the firmware's answer moves
    # the phase)
    "arm": GROUND, "disarm": GROUND, "estop": EVERY,
    "takeoff": {"armed", "arming"},                     # while arming: kept, flown once armed
    "land": AIRBORNE,
    "goto": {"taking off", "flying"},
    "trajectory": {"taking off", "flying"},
    "hold": {"taking off", "flying", "landing"},        # a hold stops a landing where it is
}
MOVES_TO = {"takeoff": "taking off", "land": "landing", "goto": "flying", "trajectory": "flying",
            "hold": "flying"}          # arm, disarm, estop leave the phase to the vehicle's answer
SEQUENCE = [                            # (phase, trigger, next phase) of one flight and its failsafes
    ("disarmed", "arm sent", "arming"),
    ("arming", "arm accepted", "armed"),
    ("armed", "takeoff", "taking off"),
    ("taking off", "climbed", "flying"),
    ("flying", "goto", "flying"),
    ("flying", "trajectory", "flying"),
    ("flying", "land", "landing"),
    ("landing", "vehicle disarmed", "disarmed"),
    ("flying", "mocap lost", "failsafe"),
    ("failsafe", "land", "landing"),
    ("flying", "left room", "landing"),
    ("flying", "battery low", "landing"),
    ("flying", "estop", "flying"),
    ("flying", "termination done", "terminated"),
    ("arming", "arm failed", "failed"),
]


def test_the_transition_table_is_the_papers_flight_sequence():
    """GIVEN the phases each operator command acts in and moves to, and one flight's sequence
    with its failsafes, written out by hand from the paper and docs/commands.md (not derived
    from the table, so a wrong entry in the table fails here)
    WHEN phases.transition is asked for every (phase, command) pair and every step
    THEN a command applies exactly in its listed phases and moves to its listed phase (arm,
    disarm and estop keep it): arm and disarm only on the ground, take-off from armed (or
    kept while arming),
    land from every airborne phase,
    estop from every phase, goto and trajectory never from disarmed or landing; and each step
    of the sequence goes to its next phase."""
    assert set(APPLIES_IN) == set(BY_NAME) == set(NODE_REQUESTS)    # every operator command, once
    assert {ph.value for ph in Phase} == EVERY
    for cmd, phases in APPLIES_IN.items():
        for ph in EVERY:
            got = transition(Phase(ph), Trigger(cmd))
            want = (MOVES_TO.get(cmd, ph) if ph in phases else None)
            if (cmd, ph) == ("takeoff", "arming"):       # the node keeps it until the arm's answer
                want = ph
            assert got == want, (cmd, ph, got, want)
    assert all(transition(Phase(ph), Trigger.ESTOP) is not None for ph in EVERY)
    assert not {"disarmed", "landing"} & APPLIES_IN["goto"]
    for ph, trigger, nxt in SEQUENCE:
        assert transition(Phase(ph), Trigger(trigger)) == nxt, (ph, trigger)
    # a failsafe is not re-entered, and nothing flies a vehicle that is terminated or failed
    assert transition(Phase.FAILSAFE, Trigger.MOCAP_LOST) is None
    for ph in ("terminated", "failed"):
        assert all(transition(Phase(ph), Trigger(c)) is None for c in ("takeoff", "land", "goto", "hold", "trajectory"))


# --- microswarm ctl -------------------------------------------------------------------------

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
    """GIVEN the polled server with the fake supervisor, and a one-vehicle plan if the planner is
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
        _save_moves(plan, {1: ((0.0, 0.0, 1.0), (-0.5, 0.0, 1.0))})    # away from vehicle 2, at (0.35, 0, 1)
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
        assert "   1 g1       flying        +0.00   +0.00   +1.00     4.0" in table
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
    """GIVEN g2 with vehicles 3 and 4 disarmed; the fake arms 3 as soon as the arm command
    reaches it, 4 never arms; ctl waits 0.5 s for arming (the firmware disarms a vehicle left
    armed without setpoints for 1 s, so the take-off must follow each arm at once)
    WHEN `ctl takeoff --arm --group g2 --height 1.1` runs
    THEN arm for g2, then takeoff to 1.1 m for vehicle 3 alone; exit 1, saying 3 took off and
    4 did not arm within 0.5 s."""
    class Arming(FakeSupervisor):
        def armed_by(self, cmd):
            self.state[3] = "armed"

    monkeypatch.setattr(ctl, "ARM_WAIT", 0.5)
    with Polled(sock_path, Arming()) as p:
        p.sup.state.update({3: "disarmed"})
        rc = run_ctl("takeoff", "--arm", "--group", "g2", "--height", "1.1", "--socket", sock_path)
    assert rc == 1
    cap = capsys.readouterr()
    assert "armed and took off 1 vehicle (3)" in cap.out
    assert "1 vehicle did not arm within 0.5 s: 4 (disarmed)" in cap.err
    assert p.commands[0] == Arm({"group": "g2"})
    assert p.commands[1] == TakeOff({"vehicles": [3]}, height=1.1)


def test_group_targets_use_the_supervisors_layout_not_a_status_snapshot(sock_path):
    """GIVEN a supervisor whose status lacks group g2 (its worker has not reported yet)
    WHEN a command targets g2
    THEN the group is resolved from the supervisor's layout() and every vehicle of it is named."""
    class ProcessLike(FakeSupervisor):
        def status(self):
            st = FakeStatus(self)
            st.vehicles = [v for v in st.vehicles if v.group == "g1"]
            return st

    with Polled(sock_path, ProcessLike()) as p:
        r = client.send_command(sock_path, {"cmd": "land", "target": {"group": "g2"}})
    assert r == {"ok": True, "cmd": "land", "vehicles": [3, 4], "ignored": {"3": "armed", "4": "disarmed"}}
    assert p.commands == [Land({"group": "g2"})]


def test_every_command_is_recorded_with_its_peer_and_result(sock_path):
    """GIVEN a supervisor that keeps the flight's events
    WHEN a client sends land (accepted), a goto outside the room (refused) and a status
    (read-only)
    THEN the events hold one line per command with the client's pid and the result, and
    nothing for the status: the flight log's audit trail of who commanded what."""
    sup = FakeSupervisor()
    sup.events = []
    with Polled(sock_path, sup):
        assert client.send_command(sock_path, {"cmd": "land"})["ok"]
        assert not client.send_command(sock_path, {"cmd": "goto", "position": [9, 0, 1]})["ok"]
        assert client.send_command(sock_path, {"cmd": "status"})["ok"]
    me = f"operator (pid {os.getpid()})"
    assert [(e.source, e.text.split(":")[0], e.text.split(": ")[1][:7]) for e in sup.events] == [
        (me, "land", "ok"), (me, "goto", "refused")]


def test_readmit_names_groups_of_the_flight_and_is_refused_for_a_group_that_was_not_lost(sock_path):
    """GIVEN a flight whose group g2 was lost with its worker on another host (the
    supervisor's readmit answers for lost groups only; bridge/network/remote.py's own
    readmission is tested in test_network)
    WHEN the operator sends readmit for g2, then for g1 (never lost), for g9 (no such group),
    without groups, and with a number for a group
    THEN g2 is readmitted; g1 is refused ("none of g1 was lost"); g9, no groups and a number
    are refused by the schema with their reason; only g2 reached the supervisor."""
    sup = FakeSupervisor()
    lost = {"g2"}
    asked = []

    def readmit(groups):
        asked.append(list(groups))
        back = [g for g in groups if g in lost]
        lost.difference_update(back)
        return back
    sup.readmit = readmit
    with Polled(sock_path, sup):
        r = client.send_command(sock_path, {"cmd": "readmit", "groups": ["g2"]})
        assert r["ok"] and r["groups"] == ["g2"]
        r = client.send_command(sock_path, {"cmd": "readmit", "groups": ["g1"]})
        assert not r["ok"] and "none of g1 was lost" in r["error"]
        assert "no group 'g9'" in client.send_command(sock_path, {"cmd": "readmit", "groups": ["g9"]})["error"]
        assert "list of group names" in client.send_command(sock_path, {"cmd": "readmit"})["error"]
        assert "list of group names" in client.send_command(sock_path, {"cmd": "readmit", "groups": [3]})["error"]
    assert asked == [["g2"], ["g1"]]


def test_a_flood_of_short_requests_is_bounded_and_the_others_are_served(sock_path):
    """GIVEN the server polled as the 100 Hz loop polls it, and a client that sends 200,000
    short `hold` lines as fast as it can (about 3 MB) without reading its replies
    WHEN it floods while a second client asks for the status
    THEN the server holds at most MAX_BUFFERED bytes of unserved lines for the flooder (the
    rest waits in the kernel: the flood grew the daemon from 79 MB to 474 MB in 20 s), the
    audit trail has a handful of events for the flood (one per 10 s, with its count) instead
    of one per request, and the second client gets its status reply in time."""
    import socket as socket_mod
    from microswarm.bridge.operator.server import MAX_BUFFERED
    sup = FakeSupervisor()
    sup.events = []
    with Polled(sock_path, sup) as p:
        flooder = socket_mod.socket(socket_mod.AF_UNIX, socket_mod.SOCK_STREAM)
        flooder.connect(str(sock_path))
        flooder.setblocking(False)
        line, sent, peak, dropped = b'{"cmd":"hold"}\n', 0, 0, False
        deadline = time.monotonic() + 5.0
        while sent < 200_000 and time.monotonic() < deadline:
            try:
                flooder.send(line * 1000)
                sent += 1000
            except BlockingIOError:
                time.sleep(0.001)
            except (BrokenPipeError, ConnectionResetError):
                # served fast enough, the flooder's unread replies passed MAX_REPLY_BACKLOG
                # and the server closed it, as designed: the flood is over either way
                dropped = True
                break
            peak = max([peak] + [len(c.inbuf) for c in list(p.server._clients.values())])
        # a drop comes only once the unread replies (86 bytes each here) fill the backlog
        assert not dropped or sent >= server_mod.MAX_REPLY_BACKLOG // 100, sent
        t0 = time.monotonic()
        reply = client.send_command(sock_path, {"cmd": "status"}, timeout=5.0)
        assert reply["ok"] and time.monotonic() - t0 < 5.0
        flooder.close()
    assert peak <= MAX_BUFFERED + 65536, peak
    holds = [e for e in sup.events if "hold: ok" in e.text]
    assert 1 <= len(holds) <= 3, len(holds)
