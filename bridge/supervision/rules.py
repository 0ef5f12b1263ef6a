"""Supervision, stage 2: the vehicles' phases, timers and flags stepped on the conditions.

:class:`State` holds every per-vehicle fact the supervision keeps between ticks (the phase of
``bridge/phases.py``, the arm/disarm exchange, the timers of the failsafes, the flags that fire
an event once); only this module writes it: :func:`step` once a tick, and the command
functions (:func:`arm`, :func:`took_off`, :func:`reference_set`, :func:`estop`,
:func:`taken_over`) when an operator's command arrives.  Each returns a new State.

:func:`step` applies the rules in this priority, each over every vehicle at once (a vehicle's
later rule sees what its earlier ones did this tick):

1. an emergency stop pending: the termination's acknowledgement, or its time up, or sent again;
   nothing else applies to that vehicle this tick;
2. the arm or disarm being sent (acknowledged, refused, waiting for a pose, retried, given up),
   or an armed vehicle idle on the floor for flight.disarm_delay: disarmed;
3. the firmware reports its failsafe or termination;
4. the base station's HEARTBEAT, once a GCS_HEARTBEAT;
5. link lost and back;
6. in flight: unseen for MOCAP_DISARM (disarm), lift-off, stuck on the floor, out of the room,
   battery low;
7. the take-off's reference ended: flying; the landing's ended on the floor: disarm;
8. the vehicle disarmed itself;
9. the host mocap failsafe of a vehicle whose setpoints go out: level and descend when it is
   unseen for MOCAP_FAILSAFE (idle if it has not lifted off), back to the interrupted phase
   when poses return (unless the MOCAP_DISARM disarm has begun).

The phase changes are the transition table's (:func:`microswarm.bridge.phases.transition`,
as an array :data:`NEXT`; mocap back returns, where the table lets it, to the phase the
failsafe interrupted); an ArduPilot vehicle's session is asked through :class:`Autopilots`
where the rules need it (before its arm is sent, and at the end of its landing).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Protocol

import numpy as np

from microswarm.bridge.events import EventKind as K
from microswarm.bridge.phases import ARMED_OR_FLYING, FLYING, SETPOINTS, Phase, Trigger, transition
from microswarm.bridge.supervision import limits
from microswarm.bridge.supervision.actions import Actions
from microswarm.bridge.supervision.conditions import NONE, Conditions, count

PHASES = tuple(Phase)                           # a phase's code: its index here
CODE = {p: k for k, p in enumerate(PHASES)}
# NEXT[trigger][code]: the code of transition(phase, trigger), NONE where it does not apply
NEXT = {trig: np.array([NONE if (q := transition(p, trig)) is None else CODE[q] for p in PHASES], np.intp)
        for trig in Trigger}
assert all(len(row) == len(Phase) for row in NEXT.values())


def _in(phases) -> np.ndarray:
    return np.array([p in phases for p in PHASES])


IN_FLYING, IN_SETPOINTS, IN_ARMED_OR_FLYING = _in(FLYING), _in(SETPOINTS), _in(ARMED_OR_FLYING)
IN_STEERABLE = _in({Phase.TAKING_OFF, Phase.FLYING})
IN_STOPPED = _in({Phase.FAILSAFE, Phase.TERMINATED})
IN_ENDING = _in({Phase.TAKING_OFF, Phase.LANDING})        # a reference's end moves them
ARMED, TAKING_OFF, LANDING, FAILSAFE = (CODE[p] for p in (Phase.ARMED, Phase.TAKING_OFF, Phase.LANDING,
                                                           Phase.FAILSAFE))
NO, YES = 0, 1                                  # State.want: NONE (nothing to send), NO (disarm), YES (arm)
_any = count                                    # a mask's any() (a thirtieth of its cost on few rows)


@dataclasses.dataclass
class State:
    """Per vehicle (row i: the node's vehicle i); NaN: no such time, NONE: no such code.  The
    arrays are written in place only on a copy (:meth:`copy`, or a step's :class:`_Own`), inside
    this module; States may share an array that neither writes."""

    phase: np.ndarray           # code of its Phase (PHASES)
    want: np.ndarray            # arm (YES) or disarm (NO) to be sent until acknowledged, else NONE
    tries: np.ndarray           # arm or disarm commands sent for it
    sent_at: np.ndarray         # flight time the last was sent
    refused: np.ndarray         # MAV_RESULT of its last refusal, NONE
    pose_wait: np.ndarray       # flight time its arm began to wait for a fresh pose
    takeoff_pending: np.ndarray  # a take-off given while arming: flown once armed
    armed_at: np.ndarray        # flight time its arm was acknowledged (idle on the floor since)
    estop_until: np.ndarray     # flight termination repeated until this flight time
    fence_sent: np.ndarray      # the room's geofence went to it
    heartbeat_at: np.ndarray    # flight time of the last HEARTBEAT to it
    link_lost: np.ndarray
    airborne: np.ndarray        # has left its floor since it took off (the host failsafe applies)
    floor_z: np.ndarray         # [m] its height when told to take off
    floor_since: np.ndarray     # flight time since which it is meant to be up but is on its floor
    out_of_room: np.ndarray     # landed for leaving the room once: not again
    battery_low: np.ndarray     # landed for its battery once: not again
    blind_since: np.ndarray     # flight time the host mocap failsafe began
    failsafe_from: np.ndarray   # code of the phase that failsafe interrupted, NONE
    wild: np.ndarray            # its last controller output was not finite

    @classmethod
    def initial(cls, n: int, fence_sent=None) -> "State":
        nan, no = np.full(n, math.nan), np.zeros(n, bool)
        return cls(phase=np.full(n, CODE[Phase.DISARMED], np.intp), want=np.full(n, NONE, np.int8),
                   tries=np.zeros(n, np.int32), sent_at=nan, refused=np.full(n, NONE, np.int16), pose_wait=nan.copy(),
                   takeoff_pending=no, armed_at=nan.copy(), estop_until=nan.copy(),
                   fence_sent=no.copy() if fence_sent is None else np.asarray(fence_sent, bool).copy(),
                   heartbeat_at=np.full(n, -math.inf), link_lost=no.copy(), airborne=no.copy(), floor_z=np.zeros(n),
                   floor_since=nan.copy(), out_of_room=no.copy(), battery_low=no.copy(), blind_since=nan.copy(),
                   failsafe_from=np.full(n, NONE, np.intp), wild=no.copy())

    def copy(self) -> "State":
        new = object.__new__(State)
        new.__dict__.update({k: v.copy() for k, v in self.__dict__.items()})
        return new

    def shared(self) -> "State":
        """A State of the same arrays (a step's: each copied by :class:`_Own` before it writes it)."""
        new = object.__new__(State)
        new.__dict__.update(self.__dict__)
        return new

    def phase_of(self, i: int) -> Phase:
        return PHASES[self.phase[i]]


class _Own:
    """The arrays a step writes: ``w.phase`` is its State's own copy of ``phase`` (made on the
    first write, and then the State's), so that the State passed to the step never changes and a
    tick copies only what it writes (the usual tick: nothing)."""

    __slots__ = ("_s", "_owned")

    def __init__(self, s: State):
        self._s, self._owned = s, set()

    def __getattr__(self, name: str) -> np.ndarray:
        d = self._s.__dict__
        if name not in self._owned:
            d[name] = d[name].copy()
            self._owned.add(name)
        return d[name]


class Autopilots(Protocol):
    """An ArduPilot vehicle's session, by row (``bridge/mavlink/ardupilot.py``)."""

    def before_arm(self, row: int, t: float) -> bool | None: ...
    def landed(self, row: int, t: float) -> bool: ...


def _to(phase: np.ndarray, rows: np.ndarray, trigger: Trigger) -> None:
    """phase[rows] (a mask or row numbers) moved by the table on ``trigger``; unchanged where
    it does not apply."""
    if not len(rows) or (rows.dtype == bool and not _any(rows)):
        return
    nxt = NEXT[trigger][phase[rows]]
    phase[rows] = np.where(nxt != NONE, nxt, phase[rows])


def _ask_disarm(s: State, rows) -> None:
    s.want[rows], s.tries[rows], s.sent_at[rows] = NO, 0, math.nan


class _Told:
    """The events of one step, each with its row."""

    def __init__(self):
        self.events = []

    def __call__(self, mask, kind: K, **fields) -> None:
        """An event of each row of ``mask``; a field given as an array is that row's value."""
        for i in np.flatnonzero(mask).tolist():
            self.events.append((i, kind, {k: _item(v[i]) if isinstance(v, np.ndarray) else v
                                          for k, v in fields.items()}))


def _item(x):
    return x.item() if isinstance(x, np.generic) else x


QUIET_PATH = True    # step takes the steady hover's tick by _quiet (False: every tick by the rules below)
_steady = [(), False]   # the State arrays _steady_state last looked at, and its answer


def _steady_state(s: State) -> bool:
    """No rule but the base station's heartbeat can fire on this state whatever the conditions
    say of the flight, telemetry and time: no emergency stop, nothing to arm or disarm, none
    armed on its floor, no link lost, every flying vehicle airborne, no floor or failsafe
    timer, none taking off or landing.  Kept on the arrays' identity (a State's arrays are
    never written in place: a step or a command writes copies), so a hover asks once."""
    arrays = (s.estop_until, s.want, s.phase, s.link_lost, s.airborne, s.floor_since, s.blind_since)
    kept, answer = _steady
    if len(kept) == len(arrays) and all(a is b for a, b in zip(kept, arrays)):
        return answer
    answer = not (_any(s.estop_until == s.estop_until) or _any(s.want != NONE) or _any(s.phase == ARMED)
                  or _any(s.link_lost) or _any(IN_FLYING[s.phase] > s.airborne)
                  or _any(s.floor_since == s.floor_since) or _any(IN_ENDING[s.phase])
                  or _any(s.blind_since == s.blind_since))
    _steady[0], _steady[1] = arrays, answer
    return answer


def _quiet(state: State, c: Conditions) -> tuple[State, Actions] | None:
    """The step of a tick in which no rule fires (a steady hover), in a third of the numpy
    calls, or None when one might (then the rules decide): the state steady, no firmware
    alarm, no link silent, none unseen, no flying vehicle on its floor, none outside the room,
    none low on battery.  What it returns is what the rules return then: the heartbeats due
    (and their time kept), the setpoints of the phases that have them, none level, the
    airborne ones descending should they be failed; tests/test_supervision_rules.py checks it
    against them."""
    if not _steady_state(state):
        return None
    if not getattr(c, "_fw_quiet", False) and (_any(c.fw_failsafe) or _any(c.fw_terminated) or _any(c.fw_disarmed)):
        return None
    if (c.link_grace and _any(c.link_silent)) or _any(c.blind) or _any(c.lost):
        return None
    if _any(IN_FLYING[state.phase] & (c.z < state.floor_z + limits.ON_GROUND_Z)) or _any(c.outside) \
            or _any(c.battery_low):
        return None
    return quiet_step(state, c.t)


def steady(state: State) -> bool:
    """Whether no rule but the base station's heartbeat can fire on ``state`` whatever the
    conditions (:func:`_steady_state`; kept on the state's arrays)."""
    return _steady_state(state)


def quiet_step(state: State, t: float) -> tuple[State, Actions]:
    """:func:`step` at flight time t of a tick known to be quiet (:func:`_quiet`'s checks, or
    the compiled check of bridge/supervision/compiled, passed on a :func:`steady` state): the
    heartbeats due, the setpoints of the phases that have them, none level, the airborne ones
    descending should they be failed."""
    s, n = state.shared(), len(state.phase)
    heartbeat = t - s.heartbeat_at >= limits.GCS_HEARTBEAT
    busy = bool(_any(heartbeat))
    if busy:
        _Own(s).heartbeat_at[heartbeat] = t
    no = np.zeros(n, bool)
    return s, Actions.of(terminate=no, fence=no, arm=no, arm_value=no, heartbeat=heartbeat, take_off=no,
                         hold_floor=no, land_inside=no, land_here=no, setpoints=IN_SETPOINTS[s.phase],
                         level=np.zeros(n, bool), descend=s.airborne.copy(), busy=busy, events=[])


def step(state: State, c: Conditions, autopilots: Autopilots, *, arm_timeout: float, arm_retries: int,
         disarm_delay: float, quiet: bool = True) -> tuple[State, Actions]:
    """The new state and the actions at the conditions ``c`` (module docstring: the order).
    Each rule first asks whether any row can fire (one count), so that a tick in which nothing
    happens costs a few dozen numpy calls whatever the number of vehicles (and a steady hover's
    tick a third of them: :func:`_quiet`; ``quiet=False``: not asked, the caller has judged the
    tick not quiet already).  ``state`` is never changed; the new State shares with it the
    arrays this tick did not write."""
    if quiet and QUIET_PATH and (taken := _quiet(state, c)) is not None:
        return taken
    s, t, n = state.shared(), c.t, len(state.phase)
    w = _Own(s)                          # s's arrays to write (copied on the first write)
    no = np.zeros(n, bool)               # (a mask below is replaced, never written in place)
    told = _Told()
    terminate = fence = arm_send = take_off = hold_floor = land_inside = land_here = new_ref = no

    # 1. emergency stop: nothing else for the vehicle this tick
    estop = s.estop_until == s.estop_until             # not NaN
    stopping = bool(_any(estop))
    go = ~estop                # (no emergency stop, the usual tick: every row goes, go & x is x)
    if stopping:
        acked = estop & c.termination_accepted
        late = estop & ~acked & (t > s.estop_until)
        told(acked, K.TERMINATION_ACKNOWLEDGED)
        told(late, K.TERMINATION_NOT_ACKNOWLEDGED, within=limits.ESTOP_REPEAT)
        done = acked | late
        w.estop_until[done] = math.nan
        _to(w.phase, done, Trigger.TERMINATION_DONE)
        terminate = estop & ~done

    # 2. arm or disarm
    arming = go & (s.want != NONE) if stopping else s.want != NONE
    if _any(arming):
        fence, arm_send, take_off = no.copy(), no.copy(), no.copy()
        _arm(s, w, c, arming, told, autopilots, fence, arm_send, take_off, arm_timeout, arm_retries, t)
        new_ref = take_off
    arm_value = s.want == YES if _any(arm_send) else no      # of the rows sent: what was sent
    idle = s.phase == ARMED
    if _any(idle):
        idle = idle & go & ~arming & (t - s.armed_at >= disarm_delay)       # NaN: never
    if _any(idle):
        told(idle, K.ARMED_IDLE_DISARMED, delay=disarm_delay)
        _ask_disarm(w, idle)
        w.armed_at[idle] = math.nan

    # 3. the firmware's own failsafe or termination
    fw = c.fw_failsafe | c.fw_terminated
    if _any(fw):
        fw &= go & ~IN_STOPPED[s.phase]
    if _any(fw):
        term = fw & c.fw_terminated
        told(term, K.VEHICLE_TERMINATED)
        told(fw & ~term, K.VEHICLE_FAILSAFE)
        _to(w.phase, term, Trigger.VEHICLE_TERMINATED)
        _to(w.phase, fw & ~term, Trigger.VEHICLE_FAILSAFE)

    # 4. the base station's heartbeat
    heartbeat = t - s.heartbeat_at >= limits.GCS_HEARTBEAT
    if stopping:
        heartbeat &= go
    if _any(heartbeat):
        w.heartbeat_at[heartbeat] = t

    # 5. link lost, link back
    lost = go & c.link_silent & ~s.link_lost if c.link_grace and _any(c.link_silent) else no
    back = go & ~c.link_silent & s.link_lost if _any(s.link_lost) else no
    if _any(lost) or _any(back):
        told(lost, K.LINK_LOST, after=limits.LINK_LOST)
        told(back, K.LINK_BACK)
        w.link_lost[lost], w.link_lost[back] = True, False

    # 6. in flight
    fly = go & IN_FLYING[s.phase] if stopping else IN_FLYING[s.phase]
    if _any(fly):
        disarm = fly & c.lost & (s.want != NO) if _any(c.lost) else no
        if _any(disarm):
            told(disarm, K.MOCAP_DISARM, after=limits.MOCAP_DISARM)
            _to(w.phase, disarm & s.airborne, Trigger.MOCAP_DISARM)
            _ask_disarm(w, disarm)
            w.failsafe_from[disarm] = NONE
        rising = fly > s.airborne                    # (bool a > b: a and not b)
        if _any(rising):
            w.airborne[rising & (c.z > s.floor_z + limits.AIRBORNE_HEIGHT) & ~c.blind] = True
        stuck = fly & (c.z < s.floor_z + limits.ON_GROUND_Z)          # on its floor ...
        if _any(stuck):                                               # ... meant to be up, seen
            stuck &= (c.ref_z >= s.floor_z + limits.STUCK_REF_HEIGHT) & IN_STEERABLE[s.phase] & ~c.blind
        timing = s.floor_since == s.floor_since          # not NaN
        if _any(timing):
            w.floor_since[fly & ~stuck] = math.nan
        if _any(stuck):
            w.floor_since[stuck & np.isnan(s.floor_since)] = t
            fire = stuck & (t - s.floor_since >= limits.STUCK_ON_FLOOR)
            if _any(fire):
                tilt = np.degrees(np.arccos(np.clip(c.cos_tilt, -1.0, 1.0)))
                told(fire, K.STUCK_ON_FLOOR, for_s=t - s.floor_since, cm=100 * limits.ON_GROUND_Z,
                     up=c.ref_z - s.floor_z, tilt=tilt)
                hold_floor = fire
                _to(w.phase, fire, Trigger.STUCK_ON_FLOOR)
                _ask_disarm(w, fire)
                w.floor_since[fire], w.airborne[fire], w.armed_at[fire] = math.nan, False, math.nan
        if _any(c.outside):
            land_inside = fly & ~s.out_of_room & c.outside
        if _any(land_inside):
            w.out_of_room[land_inside] = True
            told(land_inside, K.LEFT_ROOM)
            _to(w.phase, land_inside, Trigger.LEFT_ROOM)
        if _any(c.battery_low):
            land_here = fly & ~s.battery_low & c.battery_low & IN_STEERABLE[s.phase]
        if _any(land_here):
            w.battery_low[land_here] = True
            told(land_here, K.BATTERY_LOW, charge=c.battery, limit=c.battery_limit)
            _to(w.phase, land_here, Trigger.BATTERY_LOW)
        if _any(hold_floor) or _any(land_inside) or _any(land_here):
            new_ref = new_ref | hold_floor | land_inside | land_here

    # 7. the take-off's and the landing's ends
    if _any(IN_ENDING[s.phase]):
        taking, landing = s.phase == TAKING_OFF, s.phase == LANDING
        ended = go & c.ref_ended & ~new_ref
        _to(w.phase, ended & taking & c.armed, Trigger.CLIMBED)
        landed = ended & landing & c.on_ground & (s.want == NONE) & c.armed
        if _any(landed):
            for i in np.flatnonzero(landed & c.ardupilot).tolist():     # ArduPilot: its land detector first
                landed[i] = autopilots.landed(i, t)
            _ask_disarm(w, landed)

    # 8. the vehicle disarmed itself (at the end of a landing on the floor, not an event)
    itself = c.fw_disarmed
    if _any(itself):
        itself = itself & go & IN_ARMED_OR_FLYING[s.phase] & ~c.armed & (s.want == NONE)
    if _any(itself):
        told(itself & ~((s.phase == LANDING) & c.on_ground), K.VEHICLE_DISARMED_ITSELF,
             phase=np.array([p.value for p in PHASES])[s.phase])
        _to(w.phase, itself, Trigger.VEHICLE_DISARMED)

    # 9. the host mocap failsafe of a vehicle whose setpoints go out
    setpoints = IN_SETPOINTS[s.phase] & np.isnan(s.estop_until) if stopping else IN_SETPOINTS[s.phase]
    watch = c.blind | (s.blind_since == s.blind_since)     # or not NaN
    if _any(watch):
        watch &= setpoints & IN_FLYING[s.phase]
    if _any(watch):
        _mocap_failsafe(s, w, c, watch, told, t)

    on_floor = s.phase == ARMED
    if told.events:
        told.events.sort(key=lambda e: e[0])      # by vehicle, each one's in the order of the rules
    return s, Actions.of(terminate=terminate, fence=fence, arm=arm_send, arm_value=arm_value, heartbeat=heartbeat,
                      take_off=take_off, hold_floor=hold_floor, land_inside=land_inside, land_here=land_here,
                      setpoints=setpoints, level=c.blind | on_floor, descend=s.airborne > on_floor,
                      busy=bool(_any(terminate) or _any(arm_send) or _any(fence) or _any(heartbeat)
                                or _any(new_ref)), events=told.events)


def _arm(s: State, w: "_Own", c: Conditions, arming, told: _Told, autopilots: Autopilots, fence, arm_send, take_off,
         arm_timeout: float, arm_retries: int, t: float) -> None:
    """Rule 2: send the arm or disarm until the vehicle acknowledges it (timeout, retries)."""
    want_arm = s.want == YES
    acc = arming & c.arm_accepted
    if _any(acc):
        _to(w.phase, acc & want_arm, Trigger.ARM_ACCEPTED)
        _to(w.phase, acc & ~want_arm, Trigger.DISARM_ACCEPTED)
        w.armed_at[acc] = np.where(want_arm[acc], t, math.nan)
        w.want[acc], w.refused[acc] = NONE, NONE
        take_off |= acc & s.takeoff_pending & (s.phase == ARMED)
        if _any(take_off):
            took_off_rows(w, take_off, c.z)
        w.takeoff_pending[acc] = False
    rest = arming & ~acc
    refused = rest & (c.arm_result != NONE)
    if _any(refused):
        w.refused[refused] = c.arm_result[refused]
        told(refused, K.ARM_REFUSED, what=np.where(want_arm, "arm", "disarm"), result=c.arm_result)
    for i in np.flatnonzero(rest & want_arm & c.ardupilot).tolist():   # made ready first (its mode, pre-arm)
        ready = autopilots.before_arm(i, t)
        if not ready:
            _to(w.phase, np.array([i]), Trigger.ARM_SENT if ready is None else Trigger.ARM_FAILED)
            if ready is not None:
                w.want[i] = NONE
            rest[i] = False
    # never arm a vehicle the mocap does not see now (never seen, or its last pose stale): it
    # could not take off; wait for a fresh pose as long as the retries last
    blind = rest & want_arm & ~c.pose_fresh
    if _any(blind):
        start = blind & np.isnan(s.pose_wait)
        w.pose_wait[start] = t
        _to(w.phase, start, Trigger.ARM_SENT)
        give_up = blind & (t - s.pose_wait > arm_timeout * arm_retries)
        told(give_up & c.never_seen, K.NOT_ARMED_NO_POSE)
        told(give_up & ~c.never_seen, K.NOT_ARMED_STALE_POSE, age=c.unseen)
        _to(w.phase, give_up, Trigger.ARM_FAILED)
        w.want[give_up] = NONE
        rest &= ~blind
    due = rest & ~(t - s.sent_at < arm_timeout)            # NaN: never sent
    spent = due & (s.tries >= arm_retries)
    if _any(spent):
        what = np.where(want_arm, "arm", "disarm")
        told(spent & (s.refused == NONE), K.NO_ACKNOWLEDGEMENT, tries=s.tries, what=what)
        told(spent & (s.refused != NONE), K.REFUSED_AFTER_RETRIES, tries=s.tries, what=what, result=s.refused)
        _to(w.phase, spent & want_arm, Trigger.ARM_FAILED)
        w.want[spent] = NONE
    send = due & ~spent
    _to(w.phase, send & want_arm, Trigger.ARM_SENT)
    fence |= send & want_arm & ~s.fence_sent
    w.fence_sent[fence] = True
    arm_send |= send
    w.tries[send] += 1
    w.sent_at[send] = t


def took_off_rows(s, rows, z) -> None:
    """A take-off's effect on the state (in place on a copy, or through a step's :class:`_Own`): taking off from
    its height now, not airborne, no failsafe, no timers."""
    _to(s.phase, rows, Trigger.TAKEOFF)
    s.airborne[rows], s.failsafe_from[rows], s.blind_since[rows], s.floor_since[rows] = False, NONE, math.nan, math.nan
    s.floor_z[rows] = z[rows]
    s.armed_at[rows], s.takeoff_pending[rows] = math.nan, False


def _mocap_failsafe(s: State, w: "_Own", c: Conditions, watch, told: _Told, t: float) -> None:
    """Rule 9: the failsafe on entry (airborne vehicles only), back to the interrupted phase
    when poses return, unless the MOCAP_DISARM disarm has begun."""
    ms = 1e3 * limits.MOCAP_FAILSAFE
    enter = watch & c.blind & np.isnan(s.blind_since)
    if _any(enter):
        w.blind_since[enter] = t
        told(enter & ~s.airborne, K.MOCAP_LOST_BEFORE_LIFT_OFF, ms=ms)
        fail = enter & s.airborne & (s.phase != FAILSAFE)
        w.failsafe_from[fail] = s.phase[fail]
        _to(w.phase, fail, Trigger.MOCAP_LOST)
        told(fail, K.MOCAP_LOST, ms=ms)
    back = watch & ~c.blind & ~np.isnan(s.blind_since)
    if _any(back):
        gone = 1e3 * (t - s.blind_since + limits.MOCAP_FAILSAFE)
        w.blind_since[back] = math.nan
        going_on = back & (s.want != NO)
        resume = going_on & (s.failsafe_from != NONE) & (NEXT[Trigger.MOCAP_BACK][s.phase] != NONE)
        w.phase[resume] = s.failsafe_from[resume]         # where the table lets it: the phase it interrupted
        w.failsafe_from[resume] = NONE
        told(resume, K.MOCAP_BACK_RESUMED, ms=gone, phase=np.array(PHASES, object)[s.phase])
        told(going_on & ~resume, K.MOCAP_BACK, ms=gone)


# --- the operator's commands (GroupNode.command) ---------------------------------------------
def arm(state: State, rows, want: bool) -> State:
    """An arm (``want``) or disarm to be sent to ``rows`` until acknowledged."""
    s = state.copy()
    s.want[rows], s.tries[rows], s.sent_at[rows], s.refused[rows] = YES if want else NO, 0, math.nan, NONE
    s.takeoff_pending[rows] = False
    s.pose_wait[rows] = math.nan        # each arm waits for a pose from its own start
    return s


def keep_takeoff(state: State, rows) -> State:
    """A take-off given while arming, flown once armed."""
    s = state.copy()
    s.takeoff_pending[rows] = True
    return s


def took_off(state: State, rows, z) -> State:
    """A take-off flown now from height z (n,)."""
    s = state.copy()
    took_off_rows(s, rows, z)
    return s


def reference_set(state: State, rows, trigger: Trigger) -> State:
    """A new reference for ``rows`` on a command (land, goto, hold, trajectory): the table's phase."""
    s = state.copy()
    _to(s.phase, rows, trigger)
    return s


def estop(state: State, rows, t: float) -> State:
    """A flight termination for ``rows``, sent until acknowledged or ESTOP_REPEAT has passed."""
    s = state.copy()
    s.estop_until[rows] = t + limits.ESTOP_REPEAT
    return s


def taken_over(state: State, flying) -> State:
    """Vehicles adopted from another node: flying (and airborne) where ``flying``, else disarmed."""
    s = state.copy()
    s.phase[:] = np.where(flying, CODE[Phase.FLYING], CODE[Phase.DISARMED])
    s.airborne[:] = flying
    return s


def wild_setpoints(state: State, setpoints, finite) -> tuple[State, list]:
    """The controller's output checked (rows ``setpoints`` went out): a vehicle whose setpoint is
    not finite gets the host failsafe's instead (``level``) and, the first time, an event."""
    s = state.copy()
    wild = setpoints & ~finite
    events = [(i, K.SETPOINT_NOT_FINITE, {}) for i in np.flatnonzero(wild & ~s.wild).tolist()]
    s.wild[setpoints] = wild[setpoints]
    return s, events
