"""Requests prepared off the control loop (bridge/operator/jobs.py, through the dispatcher):
a slow plan in real time never stalls the loop, an emergency stop never waits for it, and in
virtual time every request is served in the poll that reads it."""
from __future__ import annotations

import json
import time

from microswarm.bridge.commands import EStop, FollowTrajectory

from support.flight import TableFlight
from support.plans import long_plan, write_plan
from support.server import polled_by_hand, read_line, read_lines, sock_path, time_limit  # noqa: F401 - fixtures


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
    long_plan(plan)
    with polled_by_hand(sock_path) as (srv, flight, s):
        s.sendall(json.dumps({"cmd": "plan", "path": str(plan), "id": 1}).encode() + b"\n"
                  + json.dumps({"cmd": "ping", "id": 2}).encode() + b"\n")
        s.setblocking(False)
        got, commands, polls, buf = [], [], [], b""
        t0 = time.monotonic()
        while len(got) < 2 and time.monotonic() - t0 < 60:
            t = time.perf_counter()
            commands += srv.poll()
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
    assert len(polls) > 2 and srv.dispatch.jobs_done == 1
    assert max(polls) < took / 2, (max(polls), took)


def test_an_estop_behind_a_plan_being_read_does_not_wait_for_it(sock_path, tmp_path):
    """GIVEN a real-time flight and, on one connection, a plan whose reading and checks take
    long (as above), then an emergency stop right behind it
    WHEN the server is polled as the 100 Hz loop polls it
    THEN the plan is refused ("an emergency stop came after it") and the estop accepted, in
    that order, and the estop reaches the nodes long before the plan could have been read:
    an emergency stop never waits for a request prepared off the loop."""
    plan = tmp_path / "PLAN.json"
    long_plan(plan)
    with polled_by_hand(sock_path) as (srv, flight, s):
        s.sendall(json.dumps({"cmd": "plan", "path": str(plan), "id": 1}).encode() + b"\n")
        commands, t0 = [], time.monotonic()
        while srv.dispatch.requests == 0 and time.monotonic() - t0 < 10:
            commands += srv.poll()             # the plan is taken and its preparation starts
            time.sleep(0.01)
        s.sendall(json.dumps({"cmd": "estop", "id": 2}).encode() + b"\n")
        t_estop = time.monotonic()
        while not any(isinstance(c, EStop) for c in commands) and time.monotonic() - t_estop < 10:
            commands += srv.poll()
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
    write_plan(plan, {1: (0.0, 0.0, 1.0), 2: (0.35, 0.0, 1.0)})
    with polled_by_hand(sock_path, TableFlight(virtual=True)) as (srv, flight, s):
        s.sendall(json.dumps({"cmd": "plan", "path": str(plan)}).encode() + b"\n")
        deadline = time.monotonic() + 5
        commands: list = []
        while not srv.socket.clients and time.monotonic() < deadline:
            commands += srv.poll()      # accepts the connection; the line may come with it
            time.sleep(0.001)
        time.sleep(0.05)                   # the line is in the socket
        commands += srv.poll()
        assert len(commands) == 1 and isinstance(commands[0], FollowTrajectory)
        assert read_line(s) == {"ok": True, "cmd": "plan", "vehicles": [1, 2]}
        assert srv.dispatch.jobs_done == 0
