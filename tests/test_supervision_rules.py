"""The supervision's rules (bridge/supervision/rules.py), one rule or table row a test.

Each test hand-builds the conditions of a few vehicles (no sockets, no flight): a quiet
vehicle seen by mocap, talking, disarmed on the floor of a room, and changes what the rule
reads.  Beside the firing vehicle stands one that must not fire, so that a rule that acts on
the wrong rows fails.  The flights of tests/test_failsafes.py are the behavioural guard of the
whole; these pin each rule.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from microswarm.bridge.control.failsafe import FAILSAFE_THRUST, failsafe_attitude
from microswarm.bridge.events import EventKind as K
from microswarm.bridge.phases import Phase, Trigger, transition
from microswarm.bridge.supervision import limits, rules
from microswarm.bridge.supervision.conditions import NONE, Conditions, measure, walls
from microswarm.onboard import FwState

T = 10.0                  # [s] flight time of the step (past the link's grace)
LIMITS = dict(arm_timeout=0.5, arm_retries=3, disarm_delay=10.0)


def conds(n: int = 2, t: float = T, **rows) -> Conditions:
    """n quiet vehicles: seen now, at z = 0 with the reference there, inside the room, level,
    telemetry flowing and armed, battery full, reference not ended, no acknowledgement.
    ``rows``: a field's array, or {row: value} to change some rows."""
    f = dict(unseen=np.zeros(n), never_seen=np.zeros(n, bool), z=np.zeros(n), ref_z=np.zeros(n),
             cos_tilt=np.ones(n), outside=np.zeros(n, bool), battery=np.full(n, 90), armed=np.ones(n, bool),
             fw_failsafe=np.zeros(n, bool), fw_terminated=np.zeros(n, bool), fw_disarmed=np.zeros(n, bool),
             link_silent=np.zeros(n, bool), ref_ended=np.zeros(n, bool), arm_result=np.full(n, NONE, np.int16),
             termination_accepted=np.zeros(n, bool), ardupilot=np.zeros(n, bool))
    for k, v in rows.items():
        if k in f and isinstance(v, dict):
            for i, x in v.items():
                f[k][i] = x
        else:
            f[k] = v
    u = f["unseen"]
    f.setdefault("battery_limit", 0)
    lim = f["battery_limit"]
    f.update(blind=u > limits.MOCAP_FAILSAFE, lost=u > limits.MOCAP_DISARM, pose_fresh=u <= limits.ARM_POSE_AGE,
             on_ground=f["z"] < limits.ON_GROUND_Z, arm_accepted=f["arm_result"] == 0,
             battery_low=(f["battery"] >= 0) & (f["battery"] <= lim) & (lim > 0),
             link_grace=t > limits.LINK_LOST + limits.GCS_HEARTBEAT)
    return Conditions(t=t, **f)


def state(n: int = 2, **rows) -> rules.State:
    """n vehicles in the initial state (disarmed), with {row: value} of some fields changed
    (a phase as a Phase); the heartbeat just sent (not due)."""
    s = rules.State.initial(n)
    s.heartbeat_at[:] = T
    for k, changes in rows.items():
        for i, x in changes.items():
            getattr(s, k)[i] = rules.CODE[x] if isinstance(x, Phase) else x
    return s


class Autopilots:
    """An ArduPilot session's answers, and the calls the rules made."""

    def __init__(self, ready=True, landed=True):
        self.ready, self.is_landed, self.calls = ready, landed, []

    def before_arm(self, row, t):
        self.calls.append(("before_arm", row, t))
        return self.ready

    def landed(self, row, t):
        self.calls.append(("landed", row, t))
        return self.is_landed


def step(s, c, autopilots=None):
    return rules.step(s, c, autopilots or Autopilots(), **LIMITS)


def phases(s) -> list:
    return [s.phase_of(i) for i in range(len(s.phase))]


def kinds(a) -> list:
    return [(i, k) for i, k, _ in a.events]


def flying(n=2, **more):
    """Vehicle 0 flying, airborne, taken off from z = 0; the others disarmed (unless ``more``)."""
    more["phase"] = {0: Phase.FLYING, **more.get("phase", {})}
    more["airborne"] = {0: True, **more.get("airborne", {})}
    return state(n, **more)


# --- the table -------------------------------------------------------------------------------
def test_the_array_table_is_the_transition_table():
    """GIVEN bridge/phases.py's transition() and the rules' NEXT arrays
    WHEN every (trigger, phase) pair is looked up in both
    THEN they agree (NONE where the trigger does not apply): one table, two views."""
    for trig in Trigger:
        for p in Phase:
            q = transition(p, trig)
            assert rules.NEXT[trig][rules.CODE[p]] == (NONE if q is None else rules.CODE[q]), (trig, p)


# --- 1. emergency stop ------------------------------------------------------------------------
def test_a_pending_estop_comes_first_and_alone():
    """GIVEN vehicle 0 flying with a termination pending (until T + 0.5), unseen for 2 s, its
    link silent and its firmware in failsafe; vehicle 1 quiet
    WHEN the rules step
    THEN vehicle 0 gets the termination again and nothing else: no event, no heartbeat, no
    disarm, its phase unchanged; vehicle 1 gets none."""
    s = flying(estop_until={0: T + 0.5}, heartbeat_at={0: -math.inf})
    new, a = step(s, conds(unseen={0: 2.0}, link_silent={0: True}, fw_failsafe={0: True}))
    assert a.terminate.tolist() == [True, False] and a.events == []
    assert not a.heartbeat[0] and new.want[0] == NONE and new.phase_of(0) is Phase.FLYING
    assert not a.setpoints[0]                   # no setpoints while the termination is sent


def test_an_acknowledged_estop_terminates():
    """GIVEN vehicles 0 and 1 with a termination pending, only 0's acknowledged as accepted
    WHEN the rules step (before the termination's time is up)
    THEN vehicle 0 is terminated with the event, its termination no longer sent; vehicle 1's
    is sent again."""
    s = flying(estop_until={0: T + 0.5, 1: T + 0.5})
    new, a = step(s, conds(termination_accepted={0: True}))
    assert phases(new)[0] is Phase.TERMINATED and math.isnan(new.estop_until[0])
    assert kinds(a) == [(0, K.TERMINATION_ACKNOWLEDGED)] and a.terminate.tolist() == [False, True]


def test_an_estop_not_acknowledged_in_time_gives_up_terminated():
    """GIVEN vehicle 0's termination pending until just before T, vehicle 1's until after
    WHEN the rules step at T with no acknowledgement
    THEN vehicle 0 is terminated with the event saying ESTOP_REPEAT; vehicle 1's is sent again."""
    new, a = step(flying(estop_until={0: T - 0.01, 1: T + 0.01}), conds())
    assert phases(new)[0] is Phase.TERMINATED and phases(new)[1] is Phase.DISARMED
    assert a.events == [(0, K.TERMINATION_NOT_ACKNOWLEDGED, {"within": limits.ESTOP_REPEAT})]
    assert a.terminate.tolist() == [False, True]


# --- 2. arm and disarm ------------------------------------------------------------------------
def test_a_first_arm_sends_the_fence_then_the_arm_and_waits_for_its_timeout():
    """GIVEN vehicle 0 to be armed (nothing sent yet), vehicle 1 disarmed with nothing wanted
    WHEN the rules step at T, and again 0.1 s later (inside arm_timeout)
    THEN at T vehicle 0 is arming, gets the geofence and an arm (try 1); 0.1 s later nothing
    is sent; vehicle 1 never gets either."""
    s = state(want={0: rules.YES})
    s1, a = step(s, conds())
    assert phases(s1) == [Phase.ARMING, Phase.DISARMED]
    assert a.fence.tolist() == [True, False] and a.arm.tolist() == [True, False] and a.arm_value[0]
    assert s1.tries[0] == 1 and s1.sent_at[0] == T
    s2, a = step(s1, conds(t=T + 0.1))
    assert not a.arm.any() and not a.fence.any() and s2.tries[0] == 1


def test_an_arm_is_retried_without_the_fence_then_given_up():
    """GIVEN vehicle 0 arming with the fence sent and its arm sent arm_timeout ago, try 1
    WHEN the rules step, then (tries spent) once more after another timeout
    THEN the arm goes again (try 2) without the fence; at arm_retries tries the event "no
    acknowledgement after 3 arm commands" and the vehicle failed."""
    s = state(want={0: rules.YES}, phase={0: Phase.ARMING}, fence_sent={0: True}, tries={0: 1},
              sent_at={0: T - LIMITS["arm_timeout"]})
    s1, a = step(s, conds())
    assert a.arm.tolist() == [True, False] and not a.fence.any() and s1.tries[0] == 2
    s1.tries[0], s1.sent_at[0] = LIMITS["arm_retries"], T - LIMITS["arm_timeout"]
    s2, a = step(s1, conds())
    assert not a.arm.any() and phases(s2)[0] is Phase.FAILED and s2.want[0] == NONE
    assert a.events == [(0, K.NO_ACKNOWLEDGEMENT, {"tries": 3, "what": "arm"})]


def test_an_accepted_arm_arms_and_flies_the_kept_takeoff():
    """GIVEN vehicles 0 and 1 arming, both acknowledged as accepted; vehicle 0 with a take-off
    kept, standing at z = 0.02
    WHEN the rules step
    THEN both are armed since T, nothing more is sent; vehicle 0 takes off from its height
    (floor 0.02, not airborne), vehicle 1 stays armed on the floor (level, idle)."""
    s = state(want={0: rules.YES, 1: rules.YES}, phase={0: Phase.ARMING, 1: Phase.ARMING},
              takeoff_pending={0: True}, sent_at={0: T - 0.1, 1: T - 0.1})
    new, a = step(s, conds(arm_result={0: 0, 1: 0}, z={0: 0.02}))
    assert phases(new) == [Phase.TAKING_OFF, Phase.ARMED] and (new.want == NONE).all()
    assert a.take_off.tolist() == [True, False] and not a.arm.any() and not new.takeoff_pending.any()
    assert new.floor_z[0] == 0.02 and not new.airborne[0] and new.armed_at[1] == T
    assert a.level.tolist() == [False, True] and not a.descend.any()


def test_an_accepted_disarm_disarms():
    """GIVEN vehicle 0 armed with a disarm being sent, acknowledged as accepted
    WHEN the rules step
    THEN it is disarmed, nothing wanted, its setpoints stop; vehicle 1 (armed) keeps its."""
    s = state(want={0: rules.NO}, phase={0: Phase.ARMED, 1: Phase.ARMED}, sent_at={0: T - 0.1})
    new, a = step(s, conds(arm_result={0: 0}))
    assert phases(new) == [Phase.DISARMED, Phase.ARMED] and a.setpoints.tolist() == [False, True]


def test_a_refused_arm_is_told_with_its_result_and_counted_in_the_give_up():
    """GIVEN vehicle 0's arm refused (MAV_RESULT 4) on its last try
    WHEN the rules step, then step again once its timeout has passed
    THEN the refusal is told with its result code (the node names it); the give-up says
    "refused" with that result, and the vehicle failed."""
    s = state(want={0: rules.YES}, phase={0: Phase.ARMING}, fence_sent={0: True}, tries={0: 3}, sent_at={0: T - 0.1})
    s1, a = step(s, conds(arm_result={0: 4}))
    assert a.events == [(0, K.ARM_REFUSED, {"what": "arm", "result": 4})] and s1.refused[0] == 4
    s1.sent_at[0] = T - 1.0
    s2, a = step(s1, conds())
    assert a.events == [(0, K.REFUSED_AFTER_RETRIES, {"tries": 3, "what": "arm", "result": 4})]
    assert phases(s2)[0] is Phase.FAILED


def test_an_arm_waits_for_a_fresh_pose_then_fails():
    """GIVEN vehicle 0 to be armed, never seen by mocap; vehicle 1 to be armed, seen
    WHEN the rules step at T and again arm_timeout x arm_retries later
    THEN vehicle 0 is arming but no arm is sent; later "not armed: no mocap pose" and failed;
    vehicle 1's arm is sent at once."""
    s = state(want={0: rules.YES, 1: rules.YES})
    c = dict(unseen={0: math.inf}, never_seen={0: True})
    s1, a = step(s, conds(**c))
    assert phases(s1) == [Phase.ARMING, Phase.ARMING] and a.arm.tolist() == [False, True]
    s2, a = step(s1, conds(t=T + 1.6, **c))
    assert phases(s2)[0] is Phase.FAILED and (0, K.NOT_ARMED_NO_POSE) in kinds(a)


def test_a_second_arm_waits_for_a_pose_as_long_as_the_first():
    """GIVEN vehicle 0 whose first arm waited for a pose (never seen at T), was sent once seen
    and accepted, then disarmed
    WHEN it is armed again 5 s later, unseen, and the rules step
    THEN it is arming and waits (no arm sent, no "not armed" event, not failed): its wait for
    a pose begins with this arm, not with the first one's."""
    unseen = dict(unseen={0: math.inf}, never_seen={0: True})
    s, _ = step(rules.arm(state(), [0], True), conds(**unseen))
    s, a = step(s, conds(t=T + 0.2))
    assert a.arm[0] and a.arm_value[0]
    s, _ = step(s, conds(t=T + 0.3, arm_result={0: 0}))
    s, _ = step(rules.arm(s, [0], False), conds(t=T + 0.4))
    s, _ = step(s, conds(t=T + 0.5, arm_result={0: 0}))
    assert phases(s)[0] is Phase.DISARMED
    s, a = step(rules.arm(s, [0], True), conds(t=T + 5.0, unseen={0: 0.5}))
    assert phases(s)[0] is Phase.ARMING and a.events == [] and not a.arm.any() and s.want[0] == rules.YES


def test_an_ardupilot_vehicle_is_made_ready_before_its_arm():
    """GIVEN vehicle 1 an ArduPilot vehicle to be armed, its session not ready yet (None),
    vehicle 0 a microswarm one to be armed
    WHEN the rules step
    THEN the session is asked for vehicle 1 only; it is arming with no arm sent, vehicle 0's
    arm goes; with the session's False it fails."""
    s = state(want={0: rules.YES, 1: rules.YES})
    ap = Autopilots(ready=None)
    s1, a = step(s, conds(ardupilot={1: True}), ap)
    assert ap.calls == [("before_arm", 1, T)] and a.arm.tolist() == [True, False]
    assert phases(s1) == [Phase.ARMING, Phase.ARMING] and s1.want[1] == rules.YES
    s2, _ = step(s1, conds(ardupilot={1: True}), Autopilots(ready=False))
    assert phases(s2)[1] is Phase.FAILED and s2.want[1] == NONE


def test_an_armed_vehicle_idle_for_the_disarm_delay_is_disarmed():
    """GIVEN vehicles 0 and 1 armed on the floor, 0 since disarm_delay ago, 1 since 1 ms less
    WHEN the rules step twice
    THEN vehicle 0 gets the event and a disarm wanted, sent on the next step; vehicle 1 stays
    armed, nothing sent."""
    s = state(phase={0: Phase.ARMED, 1: Phase.ARMED}, armed_at={0: T - 10.0, 1: T - 9.999})
    s1, a = step(s, conds())
    assert a.events == [(0, K.ARMED_IDLE_DISARMED, {"delay": 10.0})]
    assert s1.want.tolist() == [rules.NO, NONE] and not a.arm.any() and math.isnan(s1.armed_at[0])
    _, a = step(s1, conds(t=T + 0.01))
    assert a.arm.tolist() == [True, False] and not a.arm_value[0]


# --- 3. to 5. firmware, heartbeat, link ---------------------------------------------------------
def test_the_firmwares_failsafe_and_termination_move_the_phase_once():
    """GIVEN vehicle 0 flying whose firmware reports its failsafe, vehicle 1 armed whose
    firmware reports terminated
    WHEN the rules step twice
    THEN vehicle 0 is in failsafe, vehicle 1 terminated, each told once."""
    c = conds(fw_failsafe={0: True}, fw_terminated={1: True})
    s1, a = step(flying(phase={1: Phase.ARMED}), c)
    assert phases(s1) == [Phase.FAILSAFE, Phase.TERMINATED]
    assert kinds(a) == [(0, K.VEHICLE_FAILSAFE), (1, K.VEHICLE_TERMINATED)]
    assert step(s1, c)[1].events == []


def test_the_heartbeat_goes_once_a_gcs_heartbeat():
    """GIVEN vehicle 0's last HEARTBEAT GCS_HEARTBEAT ago, vehicle 1's just under
    WHEN the rules step, and again 10 ms later
    THEN only vehicle 0 gets one, stamped now, the actions busy; 10 ms later none, not busy
    (the node skips the actions' frames)."""
    new, a = step(state(heartbeat_at={0: T - 1.0, 1: T - 0.99}), conds())
    assert a.heartbeat.tolist() == [True, False] and new.heartbeat_at[0] == T and a.busy
    _, a = step(new, conds(t=T + 0.001))
    assert not a.heartbeat.any() and not a.busy


def test_a_silent_link_is_lost_after_the_grace_and_back_when_it_talks():
    """GIVEN vehicle 0 silent, vehicle 1 talking
    WHEN the rules step early in the flight (inside LINK_LOST + GCS_HEARTBEAT), then at T,
    then at T with vehicle 0 talking again
    THEN nothing early; at T "link lost" for vehicle 0 only, told once; then "link back"."""
    c = conds(link_silent={0: True}, t=1.0)
    s0, a = step(state(), c)
    assert a.events == [] and not s0.link_lost.any()
    s1, a = step(s0, conds(link_silent={0: True}))
    assert kinds(a) == [(0, K.LINK_LOST)] and s1.link_lost.tolist() == [True, False]
    assert step(s1, conds(link_silent={0: True}))[1].events == []
    s2, a = step(s1, conds())
    assert kinds(a) == [(0, K.LINK_BACK)] and not s2.link_lost.any()


# --- 6. in flight ------------------------------------------------------------------------------
def test_unseen_for_mocap_disarm_disarms_once():
    """GIVEN vehicles 0 and 1 airborne in the host failsafe from flying, 0 unseen for just over
    MOCAP_DISARM, 1 for just under
    WHEN the rules step, then twice more
    THEN vehicle 0: the event, a disarm wanted (sent on the next step), its interrupted phase
    forgotten; the third step tells nothing more and does not restart the disarm's tries;
    vehicle 1 untouched."""
    fs, was = Phase.FAILSAFE, rules.CODE[Phase.FLYING]
    s = state(phase={0: fs, 1: fs}, airborne={0: True, 1: True}, failsafe_from={0: was, 1: was},
              blind_since={0: T - 0.9, 1: T - 0.9})
    c = conds(unseen={0: 1.01, 1: 0.99})
    s1, a = step(s, c)
    assert kinds(a) == [(0, K.MOCAP_DISARM)] and s1.want.tolist() == [rules.NO, NONE]
    assert phases(s1) == [fs, fs] and s1.failsafe_from.tolist() == [NONE, was]
    s2, a = step(s1, c)
    assert a.arm.tolist() == [True, False] and s2.tries[0] == 1
    s3, a = step(s2, c)
    assert a.events == [] and s3.tries[0] == 1


def test_a_vehicle_not_lifted_off_is_disarmed_but_not_put_in_failsafe():
    """GIVEN vehicle 0 taking off, not airborne, unseen for more than MOCAP_DISARM
    WHEN the rules step
    THEN the disarm is asked, its phase stays taking off (no failsafe), its setpoints idle."""
    new, a = step(state(phase={0: Phase.TAKING_OFF}), conds(unseen={0: 1.5}))
    assert phases(new)[0] is Phase.TAKING_OFF and new.want[0] == rules.NO
    assert a.level[0] and not a.descend[0]


def test_lift_off_counts_only_seen_and_above_its_floor():
    """GIVEN vehicles 0, 1, 2 taking off from z = 0.2: 0 at 0.26 and seen, 1 at 0.26 but
    unseen 0.2 s, 2 at 0.24 and seen
    WHEN the rules step
    THEN only vehicle 0 counts as airborne."""
    s = state(3, phase={0: Phase.TAKING_OFF, 1: Phase.TAKING_OFF, 2: Phase.TAKING_OFF},
              floor_z={0: 0.2, 1: 0.2, 2: 0.2})
    new, _ = step(s, conds(3, z=np.array([0.26, 0.26, 0.24]), ref_z=np.full(3, 0.5), unseen={1: 0.2}))
    assert new.airborne.tolist() == [True, False, False]


def test_stuck_on_the_floor_for_its_time_idles_and_disarms():
    """GIVEN vehicle 0 flying with its reference 0.5 m up but at its floor, tilted 90 deg, on
    the floor since STUCK_ON_FLOOR ago; vehicle 1 the same since just under
    WHEN the rules step
    THEN vehicle 0: the event (2.0 s, 3 cm, 0.50 m, 90 deg), held on the floor, armed (idle),
    a disarm asked, no longer airborne; vehicle 1 keeps flying with its timer."""
    s = flying(phase={1: Phase.FLYING}, floor_since={0: T - 2.0, 1: T - 1.99})
    new, a = step(s, conds(ref_z=np.full(2, 0.5), cos_tilt=np.zeros(2)))
    assert a.events == [(0, K.STUCK_ON_FLOOR, {"for_s": 2.0, "cm": 3.0, "up": 0.5, "tilt": 90.0})]
    assert a.hold_floor.tolist() == [True, False] and phases(new) == [Phase.ARMED, Phase.FLYING]
    assert new.want[0] == rules.NO and not new.airborne[0] and math.isnan(new.floor_since[0])
    assert new.floor_since[1] == T - 1.99


def test_the_stuck_timer_starts_on_the_floor_and_stops_when_unseen():
    """GIVEN vehicle 0 flying on its floor with its reference up (no timer yet), vehicle 1
    the same with a timer running but unseen for 0.2 s, vehicle 2 on its floor with its
    reference there too (a landing's end) and a timer running
    WHEN the rules step
    THEN vehicle 0's timer starts now; vehicle 1's stops (unseen: the floor is not known);
    vehicle 2's stops (it is meant to be there)."""
    s = flying(3, phase={1: Phase.FLYING, 2: Phase.FLYING}, floor_since={1: T - 1.0, 2: T - 1.0})
    new, a = step(s, conds(3, ref_z=np.array([0.5, 0.5, 0.0]), unseen={1: 0.2}))
    assert new.floor_since[0] == T and np.isnan(new.floor_since[1:]).all() and not a.hold_floor.any()


def test_leaving_the_room_lands_inside_once():
    """GIVEN vehicle 0 flying outside the room, vehicle 1 (disarmed) outside too
    WHEN the rules step twice
    THEN vehicle 0 lands inside the room (told once, landed once); vehicle 1 is not in flight:
    nothing."""
    c = conds(outside=np.ones(2, bool))
    s1, a = step(flying(), c)
    assert a.land_inside.tolist() == [True, False] and kinds(a) == [(0, K.LEFT_ROOM)]
    assert phases(s1)[0] is Phase.LANDING
    _, a = step(s1, c)
    assert not a.land_inside.any() and a.events == []


def test_a_low_battery_lands_where_it_is_once_and_never_with_no_limit():
    """GIVEN vehicle 0 flying at 12 %, vehicle 1 flying at 13 %, vehicle 2 landing at 5 %, the
    limit 12 %
    WHEN the rules step, and the same with the limit 0 (never)
    THEN vehicle 0 lands here with "battery low: 12 % left"; vehicle 2 lands on as it was;
    with limit 0, nothing."""
    s = flying(3, phase={1: Phase.FLYING, 2: Phase.LANDING}, airborne={1: True, 2: True})
    charge = np.array([12, 13, 5])
    s1, a = step(s, conds(3, battery=charge, battery_limit=12, z=np.ones(3), ref_z=np.ones(3)))
    assert a.land_here.tolist() == [True, False, False]
    assert phases(s1) == [Phase.LANDING, Phase.FLYING, Phase.LANDING]
    assert a.events == [(0, K.BATTERY_LOW, {"charge": 12, "limit": 12})]
    assert not step(s, conds(3, battery=charge, battery_limit=0))[1].land_here.any()


# --- 7., 8. ends of take-off and landing, the vehicle's own disarm ---------------------------------
def test_a_takeoff_whose_reference_ended_is_flying_if_armed():
    """GIVEN vehicles 0 and 1 taking off with their reference ended, 0 armed, 1 not (yet)
    WHEN the rules step
    THEN vehicle 0 is flying, vehicle 1 still taking off."""
    s = state(phase={0: Phase.TAKING_OFF, 1: Phase.TAKING_OFF}, airborne={0: True, 1: True})
    new, _ = step(s, conds(ref_ended=np.ones(2, bool), armed={1: False}, z=np.full(2, 0.5), ref_z=np.full(2, 0.5)))
    assert phases(new) == [Phase.FLYING, Phase.TAKING_OFF]


def test_a_landing_ended_on_the_floor_asks_the_disarm_after_the_land_detector():
    """GIVEN vehicles 0 and 1 landing, their references ended, on the floor, armed; 1 an
    ArduPilot vehicle whose land detector has not fired
    WHEN the rules step
    THEN vehicle 0's disarm is asked; the session is asked for vehicle 1 only, which waits."""
    s = state(phase={0: Phase.LANDING, 1: Phase.LANDING}, airborne={0: True, 1: True})
    ap = Autopilots(landed=False)
    new, a = step(s, conds(ref_ended=np.ones(2, bool), z=np.full(2, 0.01), ardupilot={1: True}), ap)
    assert new.want.tolist() == [rules.NO, NONE] and ap.calls == [("landed", 1, T)]


def test_a_vehicle_that_disarmed_itself_is_told_unless_it_ended_a_landing():
    """GIVEN vehicle 0 flying at 1 m and vehicle 1 landing at 1 cm, both reporting disarmed;
    vehicle 2 landing at 1 cm, reporting disarmed, its disarm being sent
    WHEN the rules step
    THEN vehicles 0 and 1 are disarmed; only vehicle 0's is told ("while flying"); vehicle 2
    waits for its disarm's acknowledgement, still landing."""
    s = flying(3, phase={1: Phase.LANDING, 2: Phase.LANDING}, want={2: rules.NO}, sent_at={2: T - 0.1})
    new, a = step(s, conds(3, z=np.array([1.0, 0.01, 0.01]), ref_z=np.array([1.0, 0.0, 0.0]),
                           armed=np.zeros(3, bool), fw_disarmed=np.ones(3, bool)))
    assert phases(new) == [Phase.DISARMED, Phase.DISARMED, Phase.LANDING]
    assert a.events == [(0, K.VEHICLE_DISARMED_ITSELF, {"phase": "flying"})]


# --- 9. the host mocap failsafe -------------------------------------------------------------------
def test_unseen_for_mocap_failsafe_levels_and_descends_then_resumes():
    """GIVEN vehicle 0 flying, airborne, at 1 m; vehicle 1 flying, airborne, seen
    WHEN vehicle 0 is unseen for 0.11 s (one step), then seen again 0.4 s later
    THEN first: failsafe with "unseen by mocap for 100 ms", its setpoint level and descending,
    vehicle 1's its own; then: back to flying with "mocap back after 500 ms: flying"."""
    s = flying(phase={1: Phase.FLYING}, airborne={1: True})
    z = dict(z=np.ones(2), ref_z=np.ones(2))
    s1, a = step(s, conds(unseen={0: 0.11}, **z))
    assert phases(s1) == [Phase.FAILSAFE, Phase.FLYING] and s1.blind_since[0] == T
    assert a.events == [(0, K.MOCAP_LOST, {"ms": 100.0})]
    assert a.level.tolist() == [True, False] and a.descend.tolist() == [True, True]
    s2, a = step(s1, conds(t=T + 0.4, **z))
    assert phases(s2) == [Phase.FLYING, Phase.FLYING] and math.isnan(s2.blind_since[0])
    assert kinds(a) == [(0, K.MOCAP_BACK_RESUMED)] and a.events[0][2]["ms"] == pytest.approx(500.0)
    assert str(a.events[0][2]["phase"]) == "flying" and not a.level.any()


def test_unseen_before_lift_off_idles_without_failsafe():
    """GIVEN vehicle 0 taking off, not yet airborne, unseen for 0.2 s
    WHEN the rules step
    THEN "before lift-off" is told, the phase stays, its setpoint is level with no thrust."""
    new, a = step(state(phase={0: Phase.TAKING_OFF}), conds(unseen={0: 0.2}))
    assert kinds(a) == [(0, K.MOCAP_LOST_BEFORE_LIFT_OFF)] and phases(new)[0] is Phase.TAKING_OFF
    assert a.level[0] and not a.descend[0]


def test_mocap_back_after_the_disarm_began_does_not_resume():
    """GIVEN vehicle 0 in failsafe from flying, its MOCAP_DISARM disarm being sent
    WHEN it is seen again
    THEN it stays in failsafe and nothing is told."""
    s = state(phase={0: Phase.FAILSAFE}, airborne={0: True}, failsafe_from={0: rules.CODE[Phase.FLYING]},
              blind_since={0: T - 1.0}, want={0: rules.NO}, sent_at={0: T - 0.1}, tries={0: 1})
    new, a = step(s, conds(z=np.ones(2)))
    assert phases(new)[0] is Phase.FAILSAFE and a.events == [] and math.isnan(new.blind_since[0])


def test_a_setpoint_not_finite_is_told_once_and_levelled():
    """GIVEN vehicles 0 and 1 whose setpoints go out, 0's not finite
    WHEN checked twice, then once with 0's finite again, then not finite again
    THEN the event for vehicle 0 the first and the last time only."""
    s, go = state(), np.ones(2, bool)
    s, ev = rules.wild_setpoints(s, go, np.array([False, True]))
    assert [(i, k) for i, k, _ in ev] == [(0, K.SETPOINT_NOT_FINITE)] and s.wild.tolist() == [True, False]
    s, ev = rules.wild_setpoints(s, go, np.array([False, True]))
    assert ev == []
    s, ev = rules.wild_setpoints(s, go, np.ones(2, bool))
    s, ev = rules.wild_setpoints(s, go, np.array([False, True]))
    assert [(i, k) for i, k, _ in ev] == [(0, K.SETPOINT_NOT_FINITE)]


# --- the host failsafe attitude, and the conditions ------------------------------------------------
def test_the_failsafe_attitude_is_level_at_the_heading_and_descends_only_airborne():
    """GIVEN 3 commands (tilted, with rates and thrust 0.8), attitudes yawed 90 deg; row 0
    overridden and airborne, row 1 overridden on the floor, row 2 not overridden
    WHEN the failsafe attitude is applied
    THEN row 0 is level at yaw 90 deg (w = z = cos 45 deg), no rates, FAILSAFE_THRUST x hover;
    row 1 the same attitude with no thrust; row 2 as commanded; the inputs are unchanged."""
    q = np.tile([0.9, 0.3, 0.3, 0.1], (3, 1))
    rates, thrust = np.full((3, 3), 0.5), np.full(3, 0.8)
    R = np.tile(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), (3, 1, 1))
    q2, r2, t2 = failsafe_attitude(q, rates, thrust, R, np.array([True, True, False]),
                                   np.array([True, False, True]), 0.4)
    c = math.cos(math.pi / 4)
    assert q2[0] == pytest.approx([c, 0, 0, c]) and q2[1] == pytest.approx([c, 0, 0, c])
    assert (r2[:2] == 0).all() and t2.tolist() == pytest.approx([FAILSAFE_THRUST * 0.4, 0.0, 0.8])
    assert (q2[2] == q[2]).all() and (r2[2] == 0.5).all() and (q == [0.9, 0.3, 0.3, 0.1]).all()


class _Tm:
    def __init__(self, fw_state=FwState.DISARMED, armed=False, last_frame=None, battery=-1, acks=()):
        self.fw_state, self.armed, self.last_frame, self.battery_remaining = fw_state, armed, last_frame, battery
        self.acks = list(acks)

    def take_arm_ack(self):
        return self.acks.pop(0) if self.acks else None

    take_termination_ack = take_arm_ack


def test_the_conditions_are_measured_from_poses_telemetry_and_references():
    """GIVEN 3 vehicles: 0 seen, inside, talking, armed, 20 % battery, an accepted ack waiting;
    1 unseen 0.5 s, 0.1 m beyond the room's +x wall, never heard, its firmware in failsafe;
    2 never seen, above the ceiling, with an ack but not waiting for one
    WHEN measured at T with the battery limit 20 %
    THEN blind, outside, silent, battery low, failsafe and the acknowledgement are each
    vehicle's own, and vehicle 2's acknowledgement is left unread."""
    tms = [_Tm(FwState.FLYING, True, T - 0.01, 20, [0]), _Tm(FwState.FAILSAFE), _Tm(acks=[0])]
    pos = np.array([[0.0, 0.0, 1.0], [2.1, 0.0, 1.0], [0.0, 0.0, 3.1]])
    c = measure(T, unseen=np.array([0.0, 0.5, math.inf]), seen=np.array([T, T - 0.5, -math.inf]), pos=pos,
                R=np.tile(np.eye(3), (3, 1, 1)), ref_pos=pos, ref_end=np.array([T, T + 1, 0.0]), telemetry=tms,
                waiting_arm=np.array([True, True, False]), waiting_termination=np.zeros(3, bool),
                room=walls((-2.0, -2.0, 0.0), (2.0, 2.0, 3.0)), battery_limit=20, ardupilot=np.zeros(3, bool),
                accepted=0)
    assert c.blind.tolist() == [False, True, True] and c.never_seen.tolist() == [False, False, True]
    assert c.outside.tolist() == [False, True, True] and c.link_silent.tolist() == [False, True, True]
    assert c.battery_low.tolist() == [True, False, False] and c.fw_failsafe.tolist() == [False, True, False]
    assert c.arm_accepted.tolist() == [True, False, False] and tms[2].acks == [0]
    assert c.ref_ended.tolist() == [True, False, True] and c.armed.tolist() == [True, False, False]


def test_only_the_firing_row_of_250_acts():
    """GIVEN 250 vehicles flying and seen, vehicle 137 unseen for 0.2 s
    WHEN the rules step
    THEN only vehicle 137 goes to failsafe and is told; every other row keeps flying with its
    own setpoint; no frame or reference is to be sent (not busy)."""
    n = 250
    s = state(n, phase={i: Phase.FLYING for i in range(n)}, airborne={i: True for i in range(n)})
    new, a = step(s, conds(n, unseen={137: 0.2}, z=np.ones(n), ref_z=np.ones(n)))
    assert kinds(a) == [(137, K.MOCAP_LOST)] and np.flatnonzero(a.level).tolist() == [137]
    assert [p for p in phases(new)].count(Phase.FAILSAFE) == 1 and phases(new)[137] is Phase.FAILSAFE
    assert not a.busy and a.setpoints.all()
