"""The host never sends what it would not fly (issue 23, item 6): goto, takeoff, land and
trajectories are checked against the other vehicles' references for the safety distance
(eq. 15's horizontal box) over their duration (bridge/operator/deconfliction.py)."""
import numpy as np
import pytest

from microswarm.bridge.commands import GoTo, Land, TakeOff
from microswarm.bridge.control import reference as ref_mod
from microswarm.bridge.control.reference import reference_to_status
from microswarm.bridge.operator.deconfliction import Deconfliction
from microswarm.bridge.operator.schema import CommandError
from microswarm.bridge.operator.server import CommandSocket
from microswarm.bridge.phases import Phase
from microswarm.bridge.status import VehicleStatus
from microswarm.config import SAFETY_DISTANCE

from flights import build_flight, fly

GO_AT = 5.0        # [s] hovering since the take-off (2.5 s) and 2.5 s of settling


def _rest7(u):
    """The rest-to-rest profile written out (s(0) = 0, s(1) = 1), not taken from reference.py."""
    return 35 * u**4 - 84 * u**5 + 70 * u**6 - 20 * u**7


@pytest.fixture(scope="module")
def readme_goto(tmp_path_factory):
    """The README's `ctl goto 0.5 0 1.2 --duration 3 --vehicles 1` on the 4-vehicle hover,
    through the command server of a real in-process flight (virtual time): at GO_AT as is,
    then a goto below the floor by offset, then at GO_AT + 0.5 with "force": true."""
    replies = {}
    holder = {}

    def submit(name, request):
        def act(t):
            holder["server"].submit(request, "test", lambda r: replies.__setitem__(name, r))
        return act
    goto = {"cmd": "goto", "position": [0.5, 0.0, 1.2], "duration": 3.0, "target": {"vehicles": [1]}}
    actions = [(GO_AT, submit("plain", goto)),
               (GO_AT + 0.2, submit("floor", {"cmd": "goto", "offset": [0, 0, -2.0], "target": {"vehicles": [2]}})),
               (GO_AT + 0.5, submit("forced", {**goto, "force": True}))]
    server = holder["server"] = CommandSocket(tmp_path_factory.mktemp("sock") / "ms.sock")
    try:
        f = build_flight(tmp_path_factory.mktemp("deconf") / "log", 4, duration=8.0, actions=actions, commands=server)
        fly(f)
    finally:
        server.close()
    f.replies = replies
    return f


@pytest.mark.flight
def test_the_readmes_goto_that_passes_a_neighbour_is_refused_with_both_ids_and_the_time(readme_goto):
    """GIVEN the 4-vehicle hover (grid 0.5 m) and the README's goto of vehicle 1 to (0.5, 0, 1.2)
    over 3 s, which passes vehicle 2
    WHEN it is sent without force, then with force
    THEN the first is refused: "goto: vehicle 1 would come within D m of vehicle 2 at t + T s
    (safety distance 0.35 m)", D and T those of the rest-to-rest path written out here against
    vehicle 2's hover point (1 cm, 0.05 s), and vehicle 1 does not move before the forced one;
    the forced one is flown, its reply and an event say so, and the mocap then shows the pair
    closer than the safety distance (the check's prediction was real)."""
    f = readme_goto
    r = f.replies["plain"]
    assert not r["ok"] and "goto: vehicle 1 would come within" in r["error"] and "of vehicle 2 at t + " in r["error"]
    assert r["error"].endswith(f"(safety distance {SAFETY_DISTANCE:g} m)")
    d_said = float(r["error"].split("within ")[1].split(" m")[0])
    t_said = float(r["error"].split("at t + ")[1].split(" s")[0])
    p1 = np.array(next(v.start for v in f.cfg.vehicles if v.sysid == 1))[:2]
    p2 = np.array(next(v.start for v in f.cfg.vehicles if v.sysid == 2))[:2]
    tau = np.linspace(0, 3.0, 30001)
    path = p1 + (np.array([0.5, 0.0]) - p1) * _rest7(tau / 3.0)[:, None]
    gap = np.abs(path - p2).max(axis=1)
    assert abs(d_said - gap.min()) < 0.01 and abs(t_said - tau[np.argmin(gap)]) < 0.06, (d_said, t_said, gap.min())
    forced = f.replies["forced"]
    assert forced["ok"] and "would come within" in forced["forced"]
    assert [e for e in f.summary["events"] if "flown, as forced" in e["text"]]
    mocap = {s: [(f.t_of(m._timestamp), m.x, m.y) for m in f.tlog(s, ("ATT_POS_MOCAP",))] for s in (1, 2)}
    before = [(t, x, y) for t, x, y in mocap[1] if GO_AT < t < GO_AT + 0.5]
    assert max(abs(x - p1[1]) + abs(y - p1[0]) for _, x, y in before) < 0.05    # NED: x north = ENU y
    two = {round(t, 2): (x, y) for t, x, y in mocap[2]}
    close = [max(abs(x - two[round(t, 2)][0]), abs(y - two[round(t, 2)][1])) for t, x, y in mocap[1]
             if GO_AT + 0.5 < t < GO_AT + 3.5 and round(t, 2) in two]
    assert min(close) < SAFETY_DISTANCE


@pytest.mark.flight
def test_a_goto_below_the_floor_is_refused_in_the_reply(readme_goto):
    """GIVEN the same flight
    WHEN vehicle 2 is sent 2 m down by offset (the node would refuse it below its floor)
    THEN the reply is a refusal naming the goal and the floor, never {"ok": true}."""
    r = readme_goto.replies["floor"]
    assert not r["ok"] and "vehicle 2's goal" in r["error"] and "below 0.15 m" in r["error"], r


def _status(sysid, state, pos, traj=None, t_set=0.0):
    return VehicleStatus(sysid, "g1", "m0", sysid, state, "flying", tuple(pos), None, 100.0, 100.0, 0.0, None, -1,
                         reference=reference_to_status(traj, t_set) if traj is not None else None)


def test_a_pair_already_too_close_may_part_and_land_but_not_come_closer():
    """GIVEN vehicles 1 and 2 hovering 0.2 m apart in x (closer than 0.35 m: a forced flight)
    WHEN vehicle 1 is told to land, to go 0.5 m away, and to go 0.1 m closer
    THEN landing and parting are accepted (they make nothing worse), coming closer is refused."""
    dc = Deconfliction(SAFETY_DISTANCE, (-3, -3, 0), (3, 3, 2.5))
    a, b = np.array([0.0, 0.0, 1.0]), np.array([0.2, 0.0, 1.0])
    vs = [_status(1, Phase.FLYING, a, ref_mod.hold(a)), _status(2, Phase.FLYING, b, ref_mod.hold(b))]
    states = {1: Phase.FLYING, 2: Phase.FLYING}
    assert dc.check(Land({"vehicles": [1]}, duration=2.0), 1.0, vs, states, [1]) is None
    assert dc.check(GoTo({"vehicles": [1]}, offset=(-0.5, 0, 0), duration=2.0), 1.0, vs, states, [1]) is None
    with pytest.raises(CommandError, match="vehicle 1 would come within 0.10 m of vehicle 2"):
        dc.check(GoTo({"vehicles": [1]}, offset=(0.1, 0, 0), duration=2.0), 1.0, vs, states, [1])


def test_a_takeoff_under_a_hovering_vehicle_and_a_goto_into_a_just_sent_move_are_refused():
    """GIVEN vehicle 1 on the floor at the origin (armed), vehicle 2 hovering right above it at
    1 m (eq. 15: never underneath each other), vehicle 3 hovering 1 m away in y
    WHEN vehicle 1 is told to take off; then vehicle 2 is sent 1 m along y onto vehicle 3's
    column's side and, before any status shows that move (a stale status), vehicle 3 is sent
    to the same point
    THEN the take-off is refused naming vehicles 1 and 2; the second goto is refused against
    the move just sent (the status alone still shows vehicle 2 at the origin)."""
    dc = Deconfliction(SAFETY_DISTANCE, (-3, -3, 0), (3, 3, 2.5))
    up, side = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 1.0])
    vs = [_status(1, Phase.ARMED, (0.0, 0.0, 0.0)), _status(2, Phase.FLYING, up, ref_mod.hold(up)),
          _status(3, Phase.FLYING, side, ref_mod.hold(side))]
    states = {1: Phase.ARMED, 2: Phase.FLYING, 3: Phase.FLYING}
    with pytest.raises(CommandError, match="takeoff: vehicle 1 would come within 0.00 m of vehicle 2 at t \\+ 0.0 s"):
        dc.check(TakeOff({"vehicles": [1]}, height=1.0), 2.0, vs, states, [1])
    mid = (0.6, 0.5, 1.0)
    assert dc.check(GoTo({"vehicles": [2]}, position=mid, duration=2.0), 2.0, vs, states, [2]) is None
    with pytest.raises(CommandError, match="goto: vehicle 3 would come within .* of vehicle 2"):
        dc.check(GoTo({"vehicles": [3]}, position=mid, duration=2.0), 2.1, vs, states, [3])
