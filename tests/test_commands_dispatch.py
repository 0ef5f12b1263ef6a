"""The command server's dispatch (bridge/operator/dispatch.py): each request's reply and the
node command it becomes, against the flight it is given (support/flight.py's table flight
through the real socket): replies exact, the phases' ignored vehicles, a trajectory's start,
plans read and checked, shutdown, readmission, and errors that never reach the loop."""
from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest

from microswarm.bridge.commands import FollowTrajectory, Land, TakeOff
from microswarm.bridge.control import reference as ref_mod
from microswarm.bridge.daemon.scenario import Scenario
from microswarm.bridge.operator import client, schema

from support.flight import TableFlight
from support.plans import save_moves, write_plan
from support.server import SETTINGS, Polled, sock_path, time_limit  # noqa: F401 - fixtures


def test_requests_over_the_socket_and_commands_for_the_nodes(sock_path):
    """GIVEN the server on a real Unix socket, polled every 2 ms, of the table flight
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
    assert p.dispatch.internal_errors == 0


def test_poll_never_raises_into_the_loop(sock_path):
    """GIVEN a flight whose states() raises RuntimeError
    WHEN land is sent twice
    THEN each gets an "internal error in the daemon" reply naming the exception (the server
    goes on serving), 2 internal errors are counted, nothing reaches the nodes."""
    class Broken(TableFlight):
        def states(self):
            raise RuntimeError("supervisor bug")

    with Polled(sock_path, Broken()) as p:
        r = client.send_command(sock_path, {"cmd": "land"})
        assert r["ok"] is False and "internal error in the daemon: RuntimeError: supervisor bug" in r["error"]
        assert client.send_command(sock_path, {"cmd": "land"})["ok"] is False    # still serving
    assert p.dispatch.internal_errors == 2 and p.commands == []


def test_group_targets_use_the_supervisors_layout_not_a_status_snapshot(sock_path):
    """GIVEN a flight whose status lacks group g2 (its worker has not reported yet)
    WHEN a command targets g2
    THEN the group is resolved from the flight's layout() and every vehicle of it is named."""
    class ProcessLike(TableFlight):
        def status(self):
            st = super().status()
            st.groups = [g for g in st.groups if g.name == "g1"]
            return st

    with Polled(sock_path, ProcessLike()) as p:
        r = client.send_command(sock_path, {"cmd": "land", "target": {"group": "g2"}})
    assert r == {"ok": True, "cmd": "land", "vehicles": [3, 4], "ignored": {"3": "armed", "4": "disarmed"}}
    assert p.commands == [Land({"group": "g2"})]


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
    save_moves(plan, {1: ((0.0, 0.0, 1.0), (0.0, 0.5, 1.0)), 2: ((0.35, 0.0, 1.0), (0.35, 0.5, 1.0))}, t0s={2: 0.5})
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


def test_a_plan_whose_vehicles_would_touch_is_refused_whatever_its_file_says(sock_path, tmp_path):
    """GIVEN a plan whose file says its check passed, in which vehicles 1 (from (0, 0, 1) m) and 2
    (from (0.35, 0, 1) m) swap places at the same height over 2 s, and a server told the
    airframe's tip-to-tip span (0.21 m); and a plan where they move side by side, 0.35 m apart
    WHEN each is sent
    THEN the swap is refused naming both vehicles and when they come that close (before they
    meet at t = 1 s),
    nothing reaches the nodes for it; the side-by-side plan is accepted."""
    swap, side = tmp_path / "swap.json", tmp_path / "side.json"
    save_moves(swap, {1: ((0.0, 0, 1), (0.35, 0, 1)), 2: ((0.35, 0, 1), (0.0, 0, 1))})
    save_moves(side, {1: ((0.0, 0, 1), (0.0, 1.0, 1)), 2: ((0.35, 0, 1), (0.35, 1.0, 1))})
    with Polled(sock_path, settings=dataclasses.replace(SETTINGS, separation=0.21)) as p:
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
    write_plan(other, {9: (0.0, 0.0, 1.0)})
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


FLIGHT = {"takeoff_time": 2.0, "settle_time": 1.0, "land_time": 3.0, "step_size": 0.3,
          "arm_timeout": 0.3, "arm_retries": 5}


def test_shutdown_over_the_socket_reaches_the_scenario_and_refuses_new_flight(sock_path):
    """GIVEN the idle scenario behind the server
    WHEN shutdown is sent, then takeoff, estop for vehicle 1 and status
    THEN the scenario and the server have the shutdown; takeoff is refused (shutting down),
    estop still accepted, status reports shutdown_requested; only the estop reaches the nodes."""
    sc = Scenario("idle", 600.0, FLIGHT, 1.0)
    with Polled(sock_path, TableFlight(scenario=sc)) as p:
        assert client.send_command(sock_path, {"cmd": "shutdown"})["ok"]
        assert sc.shutdown and p.dispatch.shutdown_requested
        r = client.send_command(sock_path, {"cmd": "takeoff"})
        assert r["ok"] is False and "shutting down" in r["error"]
        assert client.send_command(sock_path, {"cmd": "estop", "target": {"vehicles": [1]}})["ok"]
        assert client.send_command(sock_path, {"cmd": "status"})["status"]["shutdown_requested"] is True
    assert [c.kind for c in p.commands] == ["estop"]


def test_shutdown_without_a_scenario_is_refused(sock_path):
    """GIVEN a flight without a scenario
    WHEN shutdown is sent
    THEN it is refused: there is no scenario that ends on request."""
    with Polled(sock_path):
        r = client.send_command(sock_path, {"cmd": "shutdown"})
    assert r["ok"] is False and "no scenario that ends on request" in r["error"]


def test_readmit_names_groups_of_the_flight_and_is_refused_for_a_group_that_was_not_lost(sock_path):
    """GIVEN a flight whose group g2 was lost with its worker on another host (the
    supervisor's readmit answers for lost groups only; bridge/network/remote.py's own
    readmission is tested in test_network)
    WHEN the operator sends readmit for g2, then for g1 (never lost), for g9 (no such group),
    without groups, and with a number for a group
    THEN g2 is readmitted; g1 is refused ("none of g1 was lost"); g9, no groups and a number
    are refused by the schema with their reason; only g1 and g2 reached the flight."""
    flight = TableFlight(lost={"g2"})
    with Polled(sock_path, flight):
        r = client.send_command(sock_path, {"cmd": "readmit", "groups": ["g2"]})
        assert r["ok"] and r["groups"] == ["g2"]
        r = client.send_command(sock_path, {"cmd": "readmit", "groups": ["g1"]})
        assert not r["ok"] and "none of g1 was lost" in r["error"]
        assert "no group 'g9'" in client.send_command(sock_path, {"cmd": "readmit", "groups": ["g9"]})["error"]
        assert "list of group names" in client.send_command(sock_path, {"cmd": "readmit"})["error"]
        assert "list of group names" in client.send_command(sock_path, {"cmd": "readmit", "groups": [3]})["error"]
    assert flight.readmit_asked == [["g2"], ["g1"]]
