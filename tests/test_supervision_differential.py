"""The supervision's measure and step against the revision before their per-tick cost was cut.

The rules of BASE (``git show BASE:bridge/supervision/...``, loaded as modules of their own)
are the reference: on random telemetry, poses, references and states, tick after tick, the
new ``measure`` gives the same conditions and the new ``step`` the same states, actions,
events and ArduPilot questions; and the state passed to ``step`` never changes (its arrays
are made read-only: a write to one raises).
"""
from __future__ import annotations

import dataclasses
import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from microswarm.bridge.phases import Phase
from microswarm.bridge.supervision import conditions, limits, rules
from microswarm.onboard import FwState

BASE = "0075fa8"            # the supervision as it was before lazy conditions and copy-on-write
ROOT = Path(__file__).resolve().parents[1]
ROOM = conditions.walls((-2.0, -2.0, 0.0), (2.0, 2.0, 3.0))
LIMITS = dict(arm_timeout=0.5, arm_retries=2, disarm_delay=1.0)


def _old(name: str, path: str, tmp: Path):
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{BASE}:{path}"], capture_output=True, text=True)
    if src.returncode:
        pytest.skip(f"revision {BASE} not in this clone")
    file = tmp / f"{name}.py"
    file.write_text(src.stdout)
    spec = importlib.util.spec_from_file_location(name, file)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def old(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("base")
    return (_old("_conditions_base", "bridge/supervision/conditions.py", tmp),
            _old("_rules_base", "bridge/supervision/rules.py", tmp))


class _Tm:
    """A vehicle's telemetry as measure reads it (its acknowledgements taken once)."""

    def __init__(self, fw_state, armed, last_frame, battery, acks):
        self.fw_state, self.armed, self.last_frame, self.battery_remaining = fw_state, armed, last_frame, battery
        self.acks = list(acks)

    def take_arm_ack(self):
        return self.acks.pop(0) if self.acks else None

    take_termination_ack = take_arm_ack


class _Autopilots:
    """ArduPilot answers drawn from (row, t), and the questions asked."""

    def __init__(self, seed: int):
        self.seed, self.calls = seed, []

    def _draw(self, row, t) -> int:
        return hash((self.seed, row, round(t, 6))) % 3

    def before_arm(self, row, t):
        self.calls.append(("before_arm", row, t))
        return (True, False, None)[self._draw(row, t)]

    def landed(self, row, t):
        self.calls.append(("landed", row, t))
        return self._draw(row, t) != 1


def _times(rng, n, t, nan=0.3):
    x = t - rng.uniform(-1.0, 3.0, n)
    x[rng.random(n) < nan] = math.nan
    return x


def _random_state(rng, n: int, t: float) -> rules.State:
    s = rules.State.initial(n, fence_sent=rng.random(n) < 0.5)
    s.phase[:] = rng.integers(0, len(rules.PHASES), n)
    s.want[:] = rng.choice([conditions.NONE, rules.NO, rules.YES], n, p=[0.6, 0.2, 0.2])
    s.tries[:] = rng.integers(0, 4, n)
    s.refused[:] = rng.choice([conditions.NONE, 1, 4], n)
    s.failsafe_from[:] = rng.choice([conditions.NONE, *range(len(rules.PHASES))], n)
    s.floor_z[:] = rng.uniform(-0.1, 0.3, n)
    s.heartbeat_at[:] = t - rng.uniform(0, 2 * limits.GCS_HEARTBEAT, n)
    for f in ("sent_at", "pose_wait", "armed_at", "floor_since", "blind_since"):
        getattr(s, f)[:] = _times(rng, n, t)
    s.estop_until[:] = _times(rng, n, t + 0.5, nan=0.8)
    for f in ("takeoff_pending", "link_lost", "airborne", "out_of_room", "battery_low", "wild"):
        getattr(s, f)[:] = rng.random(n) < 0.3
    return s


def _inputs(rng, n: int, t: float, quiet: bool) -> dict:
    """measure's arguments but the telemetry and the waiting rows (quiet: every vehicle seen, inside, talking)."""
    p = 0.05 if quiet else 0.4
    unseen = np.where(rng.random(n) < p, rng.choice([0.05, 0.15, 0.6, 1.5, math.inf], n), rng.uniform(0, 0.01, n))
    pos = np.column_stack([rng.uniform(-2.0, 2.0, n), rng.uniform(-2.0, 2.0, n), rng.uniform(-0.05, 1.5, n)])
    out = rng.random(n) < p
    pos[out] += rng.choice([-1, 1], (out.sum(), 1)) * [0.3, 0.3, 2.0]
    R = np.tile(np.eye(3), (n, 1, 1))
    R[:, 2, 2] = rng.uniform(0.5, 1.0, n)
    return dict(unseen=unseen, seen=np.where(np.isinf(unseen), -math.inf, t - unseen), pos=pos, R=R,
                ref_pos=pos + rng.normal(0, 0.3, (n, 3)), ref_end=t + rng.uniform(-0.5, 0.5, n), room=ROOM,
                ardupilot=rng.random(n) < 0.3, accepted=0)


def _telemetry(rng, n: int, t: float, quiet: bool) -> list:
    p = 0.05 if quiet else 0.5
    fws = list(FwState)
    return [_Tm(fws[rng.integers(len(fws))] if rng.random() < p else FwState.FLYING, bool(rng.random() < 0.8),
                None if rng.random() < p / 4 else t - rng.uniform(0, 1.0 if rng.random() < p else 0.05),
                int(rng.choice([-1, 5, 10, 11, 90])), rng.choice([0, 4], rng.integers(0, 3)).tolist())
            for _ in range(n)]


def _frozen(s: rules.State) -> rules.State:
    for v in s.__dict__.values():
        v.setflags(write=False)
    return s


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return type(a) is type(b) and a == b


def _events(evs) -> list:
    return [(i, k, sorted((f, repr(v)) for f, v in fields.items())) for i, k, fields in evs]


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 12), quiet=st.booleans(),
       battery_limit=st.sampled_from([0, 10]))
def test_measure_and_step_equal_the_base_revision_tick_after_tick(old, seed, n, quiet, battery_limit):
    """GIVEN n vehicles in a random state (any phase, arm exchange, timers, flags), random
    telemetry (firmware state, armed, last frame, battery, acknowledgements waiting), poses,
    references and ArduPilot rows; the state's arrays read-only
    WHEN measured and stepped 8 ticks of 0.1 s by this tree and by BASE, each on its own copy
    of the telemetry, the state carried over (and by this tree once more on conditions whose
    lazy fields only the rules read)
    THEN every condition, every state field, every action, the events and the ArduPilot
    questions are the same each tick, and no step wrote to the state it was given."""
    old_cond, old_rules = old
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.0, 12.0)
    new_s = _frozen(_random_state(rng, n, t))
    old_s = old_rules.State(**{k: v.copy() for k, v in new_s.__dict__.items()})
    ap_new, ap_old = _Autopilots(seed), _Autopilots(seed)
    for _ in range(8):
        args = _inputs(rng, n, t, quiet)
        tel = _telemetry(rng, n, t, quiet)
        tel_old, tel_lazy = ([_Tm(m.fw_state, m.armed, m.last_frame, m.battery_remaining, m.acks) for m in tel]
                             for _ in range(2))
        waiting = dict(waiting_arm=np.isnan(new_s.estop_until) & (new_s.want != conditions.NONE),
                       waiting_termination=~np.isnan(new_s.estop_until))
        c_new = conditions.measure(t, telemetry=tel, battery_limit=battery_limit, **args, **waiting)
        c_old = old_cond.measure(t, telemetry=tel_old, battery_limit=battery_limit, **args, **waiting)
        c_lazy = conditions.measure(t, telemetry=tel_lazy, battery_limit=battery_limit, **args, **waiting)
        for f in dataclasses.fields(c_old):
            assert _same(getattr(c_old, f.name), getattr(c_new, f.name)), f.name
        assert [m.acks for m in tel] == [m.acks for m in tel_old]
        before = {k: v.copy() for k, v in new_s.__dict__.items()}
        s2, a_new = rules.step(new_s, c_new, ap_new, **LIMITS)
        o2, a_old = old_rules.step(old_s, c_old, ap_old, **LIMITS)
        assert all(_same(before[k], v) for k, v in new_s.__dict__.items())
        s3, a_lazy = rules.step(new_s, c_lazy, _Autopilots(seed), **LIMITS)       # its fields read by the rules only
        assert all(_same(v, getattr(s3, k)) for k, v in s2.__dict__.items())
        assert _events(a_lazy.events) == _events(a_new.events) and a_lazy.busy == a_new.busy
        for f in dataclasses.fields(o2):
            assert _same(getattr(o2, f.name), getattr(s2, f.name)), f.name
        for f in dataclasses.fields(a_old):
            if f.name != "events":
                assert _same(getattr(a_old, f.name), getattr(a_new, f.name)), f.name
        assert _events(a_new.events) == _events(a_old.events) and ap_new.calls == ap_old.calls
        new_s, old_s, t = _frozen(s2), o2, t + 0.1


def test_a_step_copies_only_what_it_writes():
    """GIVEN 20 vehicles flying, seen, talking, the heartbeat not due
    WHEN the rules step
    THEN the new state shares every array with the old one (nothing was written), and a tick
    that sends the heartbeat owns a new heartbeat_at while the old state keeps its times."""
    n, t = 20, 10.0
    s = rules.State.initial(n)
    s.phase[:], s.airborne[:], s.heartbeat_at[:] = rules.CODE[rules.Phase.FLYING], True, t
    tel = [_Tm(FwState.FLYING, True, t, 90, ()) for _ in range(n)]
    pos = np.tile([0.0, 0.0, 1.0], (n, 1))
    c = conditions.measure(t, unseen=np.zeros(n), seen=np.full(n, t), pos=pos, R=np.tile(np.eye(3), (n, 1, 1)),
                           ref_pos=pos, ref_end=np.full(n, t + 5), telemetry=tel, waiting_arm=np.zeros(n, bool),
                           waiting_termination=np.zeros(n, bool), room=ROOM, battery_limit=10,
                           ardupilot=np.zeros(n, bool), accepted=0)
    new, a = rules.step(_frozen(s), c, _Autopilots(0), **LIMITS)
    assert not a.busy and not a.events and all(new.__dict__[k] is v for k, v in s.__dict__.items())
    later, a = rules.step(new, dataclasses.replace(c, t=t + limits.GCS_HEARTBEAT), _Autopilots(0), **LIMITS)
    assert a.heartbeat.all() and later.heartbeat_at is not s.heartbeat_at and (s.heartbeat_at == t).all()


def _steady_state(rng, n: int, t: float) -> rules.State:
    """A hover's state (every vehicle flying and airborne, nothing pending), a few rows off it."""
    s = rules.State.initial(n, fence_sent=np.ones(n, bool))
    s.phase[:] = rules.CODE[Phase.FLYING]
    s.airborne[:] = True
    s.floor_z[:] = rng.uniform(-0.1, 0.3, n)
    s.heartbeat_at[:] = t - rng.uniform(0, 1.5 * limits.GCS_HEARTBEAT, n)
    off = rng.random(n) < 0.15                     # rows made unsteady, each in one way
    for i in np.flatnonzero(off).tolist():
        way = rng.integers(0, 7)
        if way == 0:
            s.estop_until[i] = t + 0.5
        elif way == 1:
            s.want[i] = rng.choice([rules.NO, rules.YES])
        elif way == 2:
            s.phase[i] = rng.integers(0, len(rules.PHASES))
        elif way == 3:
            s.link_lost[i] = True
        elif way == 4:
            s.airborne[i] = False
        elif way == 5:
            s.floor_since[i] = t - 0.5
        else:
            s.blind_since[i] = t - 0.05
    return s


@settings(max_examples=120, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 12), quiet=st.booleans(), battery_limit=st.sampled_from([0, 10]))
def test_the_quiet_path_steps_as_the_rules_do(seed, n, quiet, battery_limit):
    """GIVEN hover states (every vehicle flying and airborne, nothing pending; now and then a row
    off it in one way: an emergency stop, an arm, another phase, a link lost, not airborne, a
    floor or failsafe timer) and random conditions (quiet: nearly every vehicle seen, inside,
    high enough, talking), tick after tick
    WHEN rules.step runs with the quiet path and without it (the rules alone), on read-only
    states
    THEN both give the same state (every array) and the same actions and events."""
    rng = np.random.default_rng(seed)
    for k in range(8):
        t = 2.0 + 0.37 * k
        s0 = _frozen(_steady_state(rng, n, t))
        inputs = _inputs(rng, n, t, quiet)
        inputs["pos"][:, 2] = np.where(rng.random(n) < (0.9 if quiet else 0.5), s0.floor_z + 1.0, inputs["pos"][:, 2])
        inputs["pos"][rng.random(n) < 0.05, 0] += 5.0          # now and then one out of the room
        tel = _telemetry(rng, n, t, quiet)
        got = []
        for fast in (True, False):
            rules.QUIET_PATH = fast
            try:
                c = conditions.measure(t, telemetry=[_Tm(x.fw_state, x.armed, x.last_frame, x.battery_remaining, x.acks)
                                                     for x in tel], battery_limit=battery_limit,
                                       waiting_arm=s0.want != conditions.NONE, waiting_termination=s0.estop_until == s0.estop_until,
                                       **inputs)
                got.append(rules.step(s0, c, _Autopilots(seed), **LIMITS))
            finally:
                rules.QUIET_PATH = True
        (sa, aa), (sb, ab) = got
        for f in sa.__dict__:
            assert _same(getattr(sa, f), getattr(sb, f)), (k, f)
        for f in ("terminate", "fence", "arm", "arm_value", "heartbeat", "take_off", "hold_floor", "land_inside",
                  "land_here", "setpoints", "level", "descend"):
            assert _same(getattr(aa, f), getattr(ab, f)), (k, f)
        assert aa.busy == ab.busy and aa.events == ab.events, k


def test_a_steady_hover_takes_the_quiet_path():
    """GIVEN five vehicles hovering (flying, airborne, nothing pending), seen, inside the room,
    talking, their firmware flying, two of them due their base-station heartbeat
    WHEN the rules step
    THEN the quiet path takes the tick (it answers), and gives what the rules alone give: the
    heartbeats of the two, their time kept, every setpoint out, none level, all descending
    should they fail, no event."""
    n, t = 5, 3.0
    s0 = rules.State.initial(n, fence_sent=np.ones(n, bool))
    s0.phase[:], s0.airborne[:] = rules.CODE[Phase.FLYING], True
    s0.heartbeat_at[:] = [t - 0.2, t - 1.2, t - 0.5, t - 1.0, t - 0.1]
    s0 = _frozen(s0)
    pos = np.column_stack([np.linspace(-1, 1, n), np.zeros(n), np.full(n, 1.0)])
    tel = [_Tm(FwState.FLYING, True, t - 0.01, 80, []) for _ in range(n)]
    c = conditions.measure(t, unseen=np.full(n, 0.005), seen=np.full(n, t - 0.005), pos=pos,
                           R=np.tile(np.eye(3), (n, 1, 1)), ref_pos=pos, ref_end=np.full(n, t + 5.0), room=ROOM,
                           ardupilot=np.zeros(n, bool), accepted=0, telemetry=tel, battery_limit=10,
                           waiting_arm=np.zeros(n, bool), waiting_termination=np.zeros(n, bool))
    assert rules._quiet(s0, c) is not None
    rules.QUIET_PATH = False
    try:
        sb, ab = rules.step(s0, c, _Autopilots(0), **LIMITS)
    finally:
        rules.QUIET_PATH = True
    sa, aa = rules.step(s0, c, _Autopilots(0), **LIMITS)
    assert aa.heartbeat.tolist() == [False, True, False, True, False] and aa.busy and aa.events == []
    assert aa.setpoints.all() and not aa.level.any() and aa.descend.all()
    for f in sa.__dict__:
        assert _same(getattr(sa, f), getattr(sb, f)), f
    for f in ("terminate", "fence", "arm", "arm_value", "heartbeat", "take_off", "hold_floor", "land_inside",
              "land_here", "setpoints", "level", "descend"):
        assert _same(getattr(aa, f), getattr(ab, f)), f


class _Columns:
    """A compiled GroupTelemetry's columns as the quiet check reads them, from _Tm rows."""

    def __init__(self, tel):
        self.fw_code = np.array([conditions._FW[x.fw_state] for x in tel], np.int64)
        self.last_frame = np.array([math.nan if x.last_frame is None else x.last_frame for x in tel], float)
        self.battery = np.array([x.battery_remaining for x in tel], np.int64)


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 12), quiet=st.booleans(), battery_limit=st.sampled_from([0, 10]),
       early=st.booleans())
def test_the_compiled_quiet_check_answers_as_the_quiet_path(seed, n, quiet, battery_limit, early):
    """GIVEN hover states (a few rows off them in one way each) and random conditions (quiet:
    nearly every vehicle seen, inside, high enough, talking; unseen, NaN and infinite times,
    poses beyond every wall, firmware states of every kind, batteries unreported, low and
    full), early in a flight (the links' grace not yet over) or later
    WHEN the compiled check (bridge/supervision/compiled: one C call) and rules._quiet (the
    Python over measure's conditions) judge each tick of a steady state
    THEN they agree: the C call says quiet exactly when _quiet takes the tick."""
    from microswarm.bridge.supervision.compiled import QuietCheck
    rng = np.random.default_rng(seed)
    check = QuietCheck(ROOM)
    for k in range(8):
        t = (0.3 if early else 2.0) + 0.37 * k
        s0 = _frozen(_steady_state(rng, n, t))
        if not rules.steady(s0):
            continue
        inputs = _inputs(rng, n, t, quiet)
        inputs["pos"][:, 2] = np.where(rng.random(n) < (0.9 if quiet else 0.5), s0.floor_z + 1.0, inputs["pos"][:, 2])
        inputs["pos"][rng.random(n) < 0.05, rng.integers(0, 3)] += rng.choice([-5.0, 5.0, math.nan])
        tel = _telemetry(rng, n, t, quiet)
        c = conditions.measure(t, telemetry=tel, battery_limit=battery_limit, waiting_arm=np.zeros(n, bool),
                               waiting_termination=np.zeros(n, bool), **inputs)
        want = rules._quiet(s0, c) is not None
        got = check(t, s0, inputs["unseen"], _Columns(tel), inputs["pos"], battery_limit)
        assert got == want, k


def test_the_compiled_quiet_check_takes_a_steady_hover_and_refuses_each_alarm():
    """GIVEN five vehicles hovering as test_a_steady_hover_takes_the_quiet_path's, then the same
    with one thing changed for one vehicle each time: its firmware in failsafe, its telemetry
    silent 0.6 s, unseen 0.2 s, 1 cm above its floor, 10 cm beyond a wall, its battery at the
    landing limit
    WHEN the compiled check judges the tick
    THEN it takes the hover as quiet, and none of the six."""
    from microswarm.bridge.supervision.compiled import QuietCheck
    n, t = 5, 3.0
    s0 = rules.State.initial(n, fence_sent=np.ones(n, bool))
    s0.phase[:], s0.airborne[:] = rules.CODE[Phase.FLYING], True
    s0 = _frozen(s0)
    check = QuietCheck(ROOM)

    def judge(fw=FwState.FLYING, last=t - 0.01, unseen=0.005, z=1.0, x=0.0, battery=80):
        tel = [_Tm(FwState.FLYING, True, t - 0.01, 80, []) for _ in range(n)]
        tel[2] = _Tm(fw, True, last, battery, [])
        pos = np.column_stack([np.zeros(n), np.zeros(n), np.full(n, 1.0)])
        pos[2] = [x, 0.0, z]
        gone = np.full(n, 0.005)
        gone[2] = unseen
        return check(t, s0, gone, _Columns(tel), pos, 10)
    assert rules.steady(s0) and judge()
    assert not any([judge(fw=FwState.FAILSAFE), judge(last=t - 0.6), judge(unseen=0.2), judge(z=0.01),
                    judge(x=2.0 + limits.ROOM_MARGIN + 0.1), judge(battery=10)])
