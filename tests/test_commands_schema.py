"""The command schema (bridge/operator/schema.py): requests checked field by field against
the room, the vehicles and the groups, and turned into the typed commands the group nodes
read; replies encoded as strict JSON."""
from __future__ import annotations

import json

import numpy as np
import pytest

from microswarm.bridge.commands import Arm, Disarm, EStop, FollowTrajectory, GoTo, Hold, Land, TakeOff
from microswarm.bridge.control import reference as ref_mod
from microswarm.bridge.operator import schema
from microswarm.trajectory import sequence

from support.server import ROOM, time_limit  # noqa: F401 - every test bounded in time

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
