"""Built-in scenarios: the flight sequence as commands to the group nodes.

A scenario is a small state machine: each tick it looks at the vehicles' states
(read from their telemetry by the nodes) and returns the commands to send, the
same commands an operator sends with ``microswarm ctl``.  Every scenario arms all
vehicles, takes off together once every vehicle has answered the arm, settles, flies
its part, lands and ends when every vehicle is disarmed (or failed); it ends early once
every vehicle is down before that (landed or disarmed by failsafes).

``idle`` is the exception: it sends nothing and leaves the flight to the operator
(``microswarm ctl``).  It ends at its duration, or after a ``shutdown`` request
(:meth:`Scenario.request_shutdown`, called by the command server), landing every
vehicle first.  A shutdown request ends the other scenarios early the same way.
"""
from __future__ import annotations

from microswarm.bridge.commands import Arm, Command, Disarm, FollowTrajectory, GoTo, Land, TakeOff
from microswarm.bridge.phases import Phase

SCENARIOS = ("hover", "step", "idle")   # and "plan", made by ``fly --plan`` with the plan's trajectories
END_STATES = (Phase.DISARMED, Phase.FAILED, Phase.TERMINATED)
LANDING_TIMEOUT = 5.0   # [s] after the landing reference ends, stop waiting for disarms
STATUS_LAG = 1.0        # [s] a node's state may take to reach the scenario (snapshots every 0.2 s, a loaded host)
ARMED_WAIT = 0.5        # [s] the first armed vehicle waits this long for the others (half of FS_ARMED_TO)
PREFLIGHT_WAIT = 65.0   # [s] the take-off waits this long for the vehicles of ``wait_for`` (an autopilot's
                        # mode and pre-arm checks, bridge/mavlink/ardupilot.py PREFLIGHT_TIMEOUT, plus lag)


class Scenario:
    def __init__(self, name: str, duration: float, flight: dict, hover_height: float, plan: dict | None = None,
                 wait_for: frozenset = frozenset()):
        """``plan``: {sysid: PiecewisePolynomial} for the "plan" scenario: each vehicle takes
        off to its trajectory's start, then all fly their trajectories together (their
        relative timing kept), then land; ``duration`` is ignored."""
        if name not in SCENARIOS + ("plan",) or (name == "plan") != (plan is not None):
            raise ValueError(name)
        self.name, self.duration, self.fl, self.height = name, duration, flight, hover_height
        self.plan = plan
        self.wait_for = wait_for          # sysids the take-off waits for, armed or failed (ArduPilot vehicles)
        if plan is not None:
            t0 = min(tr.t_start for tr in plan.values())
            self.duration = max(tr.t_end for tr in plan.values()) - t0
        self.phase = "start"
        self.t_arm = self.t_takeoff = self.t_go = self.t_land = None
        self.t_first_armed: float | None = None
        self.done = False
        self.shutdown = False
        self.failure: str | None = None   # why the flight failed as a whole (the daemon exits 1 with it)

    def request_shutdown(self) -> None:
        """End the flight: at the next step every vehicle is landed, and the scenario is
        done once each is in an end state (or the landing timeout has passed)."""
        self.shutdown = True

    def _land_all(self, t: float, states: dict[int, Phase]) -> list[Command]:
        """Land the flying vehicles and disarm the ones armed on the ground (a take-off
        never comes now); a landing vehicle disarms by itself on the floor."""
        self.phase, self.t_land = "landing", t
        cmds: list[Command] = [Land(duration=self.fl["land_time"])]
        grounded = sorted(s for s, st in states.items() if st in (Phase.ARMED, Phase.ARMING))
        if grounded:
            cmds.append(Disarm({"vehicles": grounded}))
        return cmds

    def step(self, t: float, states: dict[int, Phase]) -> list[Command]:
        """Commands to send at flight time t [s], given each vehicle's state by system id."""
        fl = self.fl
        if self.phase not in ("landing", "done") and (
                self.shutdown or (self.name == "idle" and t >= self.duration)):
            return self._land_all(t, states)
        if self.name == "idle" and self.phase != "landing":
            self.phase = "operator"
            return []
        if self.phase == "start":
            self.phase, self.t_arm = "arming", t
            return [Arm()]
        if self.phase == "arming":
            # every vehicle answered, or the first armed vehicle has waited ARMED_WAIT: go with
            # the armed ones (a vehicle armed without setpoints disarms itself after the
            # firmware's FS_ARMED_TO, 1 s, so waiting for a silent vehicle's arm retries would
            # ground the whole swarm); one that arms later is not taken off, and its firmware
            # disarms it after FS_ARMED_TO
            # the last word is the nodes': a vehicle waits up to arm_timeout * arm_retries for a
            # fresh pose, then as long again for an acknowledgement, before its node declares it
            # failed; this timeout only ends a flight whose nodes never answered at all
            timeout = 2 * fl["arm_timeout"] * fl["arm_retries"] + STATUS_LAG
            answered = states and all(s in (Phase.ARMED, Phase.FAILED) for s in states.values())
            if any(s == Phase.ARMED for s in states.values()):
                self.t_first_armed = t if self.t_first_armed is None else self.t_first_armed
            waited = self.t_first_armed is not None and t - self.t_first_armed >= ARMED_WAIT
            if t - self.t_arm < PREFLIGHT_WAIT and any(states.get(s) not in (Phase.ARMED, Phase.FAILED)
                                                       for s in self.wait_for if s in states):
                return []
            if answered and not any(s == Phase.ARMED for s in states.values()):
                self.failure = "no vehicle armed: every vehicle failed to arm (the events say why)"
                return self._land_all(t, states)
            if answered or waited:
                self.phase, self.t_takeoff = "takeoff", t
                if self.plan is not None:      # each vehicle to the height its trajectory starts at
                    return [TakeOff({"vehicles": [s]}, height=float(tr.sample(tr.t_start).pos[2]),
                                    duration=fl["takeoff_time"]) for s, tr in self.plan.items()]
                return [TakeOff(height=self.height, duration=fl["takeoff_time"])]
            if t - self.t_arm > timeout:         # nobody armed: nothing to fly
                self.failure = f"no vehicle armed within {timeout:.1f} s of the arm command: nothing was flown"
                return self._land_all(t, states)
            return []
        if self.phase in ("takeoff", "scenario") and states and all(s in END_STATES for s in states.values()):
            self.phase, self.done = "done", True     # every vehicle is down (failsafes): nothing left to fly
            return []
        if self.phase == "takeoff" and t >= self.t_takeoff + fl["takeoff_time"] + fl["settle_time"]:
            self.phase, self.t_go = "scenario", t
            if self.name == "step":
                return [GoTo(offset=(fl["step_size"], 0.0, 0.0))]
            if self.plan is not None:
                return [FollowTrajectory(trajectories=dict(self.plan), relative=True)]
            return []
        if self.phase == "scenario":
            if self.name == "step" and not getattr(self, "_z_done", False) and t >= self.t_go + self.duration / 2:
                self._z_done = True
                return [GoTo(offset=(0.0, 0.0, fl["step_size"]))]
            if t >= self.t_go + self.duration:
                self.phase, self.t_land = "landing", t
                return [Land(duration=fl["land_time"])]
            return []
        if self.phase == "landing":
            landed = all(s in END_STATES for s in states.values())
            if landed or t > self.t_land + fl["land_time"] + LANDING_TIMEOUT:
                self.done = True
        return []
