"""The built-in scenarios' side of the commands (bridge/daemon/scenario.py): the idle
scenario's shutdown, and the others unchanged by it."""
from __future__ import annotations

from microswarm.bridge.commands import Arm, Disarm, Land
from microswarm.bridge.daemon.scenario import Scenario
from microswarm.bridge.phases import Phase

from support.server import time_limit  # noqa: F401 - every test bounded in time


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
