"""The compiled bookkeeping of received frames (bridge/mavlink/codec/rx_book.c) against the Python
one it replaces on the hot path (``GroupTelemetry(compiled=False)``: VehicleTelemetry._count_seq
and the loop of _feed_c as they were), tick after tick, on real MAVLink bytes packed by pymavlink:
in-sequence streams, losses, wraps at 256, reboots, spoofers' single frames, bursts and takeovers,
two talkers interleaved, HEARTBEATs of every state, acknowledgements, other systems, corrupted
bytes, the host's own writes (pending_arm, assume, take_ack) and ArduPilot rows (pymavlink's
parser, the same bookkeeping on the compiled group's arrays).
"""
from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.mavlink.codec import BOOK_SWITCH, RxBook
from microswarm.bridge.mavlink import telemetry
from microswarm.bridge.mavlink.telemetry import FW_STATES, GroupTelemetry, VehicleTelemetry
from microswarm.bridge.supervision import conditions

ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
FLYING, FAILSAFE, TERMINATED = (FW_STATES.index(s) for s in ("flying", "failsafe", "terminated"))
TICK = 1 / 128                    # [s] a tick near the node's 10 ms, binary-exact: times differ by exact
                                  # multiples of it, so that a limit of 0.25 s is met exactly (not 0.3 s)


def _state(tm) -> dict:
    """Every field of a VehicleTelemetry, the list-valued ones as lists."""
    d = {f.name: getattr(tm, f.name) for f in dataclasses.fields(VehicleTelemetry) if f.name not in ("_alone", "ap")}
    d["acks"] = list(d["acks"])
    for k in ("_candidate", "_pending"):
        d[k] = None if d[k] is None else list(d[k])
    if tm.ap is not None:
        d["ap"] = (tm.ap.mode, tm.ap.sensors_health, dict(tm.ap.counts))
    return d


def _heartbeat(mav, rng):
    """Flying mostly; now and then a state that stops setpoints, disarmed, or any mode."""
    u = rng.random()
    base, mode = ((ARMED, FLYING) if u < 0.6 else (ARMED, TERMINATED) if u < 0.7 else (0, TERMINATED) if u < 0.75
                  else (ARMED, FAILSAFE) if u < 0.85 else (0, 0) if u < 0.92
                  else (int(rng.choice([0, ARMED])), int(rng.integers(0, 9))))
    return mav.heartbeat_encode(2, 0, base, mode, 4)


def _message(mav, rng, tick: int, p_state: float, state=None):
    """A frame of mav's: a HEARTBEAT (of ``state`` (base_mode, custom_mode), else random) with
    probability p_state, else SYS_STATUS, COMMAND_ACK, a peer's HEARTBEAT or ATTITUDE_QUATERNION."""
    v = rng.random()
    if v < p_state:
        return _heartbeat(mav, rng) if state is None else mav.heartbeat_encode(2, 0, *state, 4)
    if v < p_state + 0.05:
        return mav.sys_status_encode(0, 0, 0, 0, 12000, -1, int(rng.integers(-1, 100)), 0, 0, 0, 0, 0, 0)
    if v < p_state + 0.09:
        command = int(rng.choice([mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_FLIGHTTERMINATION]))
        target = (255, 190) if rng.random() < 0.8 else (255, 0)
        return mav.command_ack_encode(command, int(rng.choice([0, 0, 4])), 0, 0, *target)
    if v < p_state + 0.10:                # a HEARTBEAT of another component of the vehicle's system
        peer = mavlink.MAVLink(None, srcSystem=mav.srcSystem, srcComponent=154)
        peer.seq = mav.seq
        return _heartbeat(peer, rng), peer
    return mav.attitude_quaternion_encode(tick, 1.0, 0, 0, 0, 0, 0, 0)


class _Sky:
    """What n vehicles' channels carry, tick after tick: each vehicle's stream (losses, reboots,
    silences), a spoofer on its system now and then (single frames, bursts, takeovers while the
    vehicle is silent), another system's frames, a corrupted byte."""

    def __init__(self, rng, sysids, rates: dict, key: bytes | None = None):
        self.rng, self.sysids, self.r = rng, sysids, rates
        self.mavs = [mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in sysids]
        if key is not None:               # the vehicles sign (MAVLink 2); spoofers and others cannot
            for m in self.mavs:
                m.signing.secret_key, m.signing.sign_outgoing, m.signing.timestamp = key, True, 1
        self.spoofers = [mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in sysids]
        for m in self.mavs + self.spoofers:
            m.seq = int(rng.integers(256))
        self.stranger = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
        self.quiet_until = np.zeros(len(sysids))
        self.burst = np.zeros(len(sysids), int)          # ticks of a spoofer's burst left
        self.state = [(ARMED, FLYING)] * len(sysids)      # what each vehicle's HEARTBEATs say

    @staticmethod
    def _pack(mav, msg) -> bytes:
        if isinstance(msg, tuple):
            msg, mav = msg
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return frame

    def tick(self, tick: int):
        rng, r, now = self.rng, self.r, tick * TICK
        rows, parts = [], []
        for row in range(len(self.sysids)):
            mav, frames = self.mavs[row], []
            if now >= self.quiet_until[row]:
                if rng.random() < r["silence"]:
                    self.quiet_until[row] = now + rng.uniform(0.1, 0.8)
                u = rng.random()
                if u < r["reboot"]:
                    mav.seq = int(rng.integers(256))                        # a new stream
                elif u < r["reboot"] + r["gap"]:
                    mav.seq = (mav.seq + int(rng.integers(1, 17))) % 256     # lost, still one stream
                elif u < r["reboot"] + r["gap"] + r["big_gap"]:
                    mav.seq = (mav.seq + int(rng.integers(17, 256))) % 256  # lost beyond the stream's gap
                elif u < r["reboot"] + r["gap"] + r["big_gap"] + 0.01:
                    mav.seq = (mav.seq - 1) % 256                             # a duplicate
                if rng.random() < r["change"]:                              # its state changes
                    self.state[row] = _heartbeat(mav, rng).base_mode, _heartbeat(mav, rng).custom_mode
                for _ in range(int(rng.choice([0, 1, 1, 1, 2, 3]))):
                    frames.append(self._pack(mav, _message(mav, rng, tick, r["state"], self.state[row])))
            spoofer = self.spoofers[row]
            if self.burst[row] == 0 and rng.random() < r["burst"]:
                self.burst[row] = int(rng.integers(1, 40))
                if rng.random() < 0.5:                                      # near the vehicle's sequence
                    spoofer.seq = (mav.seq + int(rng.integers(-3, 20))) % 256
            if self.burst[row] > 0:
                self.burst[row] -= 1
                for _ in range(int(rng.integers(1, 7))):
                    frames.insert(int(rng.integers(len(frames) + 1)),
                                  self._pack(spoofer, _message(spoofer, rng, tick, 0.3)))
            elif rng.random() < r["inject"]:
                if rng.random() < 0.5:
                    spoofer.seq = int(rng.integers(256))
                frames.insert(int(rng.integers(len(frames) + 1)), self._pack(spoofer, _heartbeat(spoofer, rng)))
            if rng.random() < r["stranger"]:
                frames.insert(int(rng.integers(len(frames) + 1)),
                              self._pack(self.stranger, _message(self.stranger, rng, tick, 0.3)))
            if frames and rng.random() < r["corrupt"]:
                k = int(rng.integers(len(frames)))
                f = bytearray(frames[k])
                f[int(rng.integers(len(f)))] ^= int(rng.integers(1, 256))
                frames[k] = bytes(f)
            while frames:                                  # one or two frames a datagram
                k = 2 if len(frames) > 1 and rng.random() < 0.2 else 1
                rows.append(row)
                parts.append(b"".join(frames[:k]))
                frames = frames[k:]
        rows = np.array(rows, np.int32)                    # rows interleaved, each row's datagrams in order
        order = np.empty(len(rows), np.intp)
        slots = rows[rng.permutation(len(rows))]
        for row in range(len(self.sysids)):
            order[slots == row] = np.flatnonzero(rows == row)
        parts = [parts[k] for k in order.tolist()]
        lens = np.array([len(p) for p in parts], np.uint32)
        return rows[order], (np.cumsum(lens) - lens).astype(np.uint32), lens, b"".join(parts)


def _host(rng, fast: GroupTelemetry, ref: GroupTelemetry) -> None:
    """What the group node writes or takes of its vehicles' telemetry, the same on both."""
    for a, b in zip(fast.vehicles, ref.vehicles):
        u = rng.random()
        if u < 0.01:
            a.pending_arm = b.pending_arm = bool(rng.random() < 0.5)
        elif u < 0.013:
            armed = bool(rng.random() < 0.5)
            a.assume(armed)
            b.assume(armed)
        elif u < 0.03:
            assert a.take_arm_ack() == b.take_arm_ack()
            assert a.take_termination_ack() == b.take_termination_ack()


@contextlib.contextmanager
def _limits(gap: int, switch: int, silence: float):
    """telemetry.py's stream limits set to these for the groups made inside (both read them)."""
    saved = telemetry.IN_SEQUENCE_GAP, telemetry.STREAM_SWITCH, telemetry.STREAM_SILENCE
    telemetry.IN_SEQUENCE_GAP, telemetry.STREAM_SWITCH, telemetry.STREAM_SILENCE = gap, switch, silence
    try:
        yield
    finally:
        telemetry.IN_SEQUENCE_GAP, telemetry.STREAM_SWITCH, telemetry.STREAM_SILENCE = saved


def _fly(seed: int, n: int, ticks: int, rates: dict, ardupilot: bool, spy=None, limits=None, signed=False):
    if limits is not None:
        with _limits(*limits):
            return _fly(seed, n, ticks, rates, ardupilot, spy, signed=signed)
    rng = np.random.default_rng(seed)
    sysids = [int(s) for s in rng.choice(np.arange(1, 200), n, replace=False)]
    autopilots = ["ardupilot" if ardupilot and i == n - 1 else "microswarm" for i in range(n)]
    key = bytes(rng.integers(0, 256, 32, np.uint8)) if signed else None
    fast = GroupTelemetry(sysids, autopilots=autopilots, key=key)
    ref = GroupTelemetry(sysids, autopilots=autopilots, key=key, compiled=False)
    assert fast.compiled and not ref.compiled
    if spy is not None:
        spy(fast)
    phases = rates if isinstance(rates, list) else [rates]
    sky = _Sky(rng, sysids, phases[0], key)
    for tick in range(ticks):
        sky.r = phases[tick // 300 % len(phases)]
        _host(rng, fast, ref)
        rows, offs, lens, data = sky.tick(tick)
        got = fast.feed_records(rows, offs, lens, data, tick * TICK, True)
        want = ref.feed_records(rows, offs, lens, data, tick * TICK, True)
        assert got[0].tolist() == want[0].tolist(), tick
        assert [got[1][a:a + m] for a, m in zip(got[2].tolist(), got[3].tolist())] == \
               [want[1][a:a + m] for a, m in zip(want[2].tolist(), want[3].tolist())], tick
        for a, b in zip(fast.vehicles, ref.vehicles):
            assert _state(a) == _state(b), (tick, a.sysid)
        assert fast._foreign.tolist() == ref._foreign.tolist(), tick
        _same_conditions(fast, ref, tick * TICK)
    return fast, ref


def _same_conditions(fast: GroupTelemetry, ref: GroupTelemetry, t: float) -> None:
    """The supervision's telemetry conditions read from the compiled group's columns are the
    ones read a vehicle at a time from the reference's objects."""
    n = len(ref.vehicles)
    args = dict(unseen=np.zeros(n), seen=np.zeros(n), pos=np.zeros((n, 3)), R=np.tile(np.eye(3), (n, 1, 1)),
                ref_pos=np.zeros((n, 3)), ref_end=np.zeros(n), waiting_arm=np.zeros(n, bool),
                waiting_termination=np.zeros(n, bool), room=conditions.walls((-1, -1, 0), (1, 1, 2)), battery_limit=30,
                ardupilot=np.zeros(n, bool), accepted=0)
    a = conditions.measure(t, telemetry=fast.vehicles, columns=fast, **args)
    b = conditions.measure(t, telemetry=ref.vehicles, **args)
    for name in ("fw_failsafe", "fw_terminated", "fw_disarmed", "link_silent", "battery", "battery_low", "armed"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"t {t}: {name}")
    np.testing.assert_array_equal(a._fw, b._fw)
    np.testing.assert_array_equal(a._last, b._last)


RATES = st.fixed_dictionaries({
    "silence": st.sampled_from([0.0, 0.005, 0.03]), "reboot": st.sampled_from([0.0, 0.003, 0.02]),
    "gap": st.sampled_from([0.0, 0.03, 0.2]), "big_gap": st.sampled_from([0.0, 0.005, 0.05]),
    "state": st.sampled_from([0.02, 0.1, 0.4]), "change": st.sampled_from([0.0, 0.01, 0.1]), "burst": st.sampled_from([0.0, 0.005, 0.03]),
    "inject": st.sampled_from([0.0, 0.01, 0.1]), "stranger": st.sampled_from([0.0, 0.02]),
    "corrupt": st.sampled_from([0.0, 0.02])})


LIMITS = st.sampled_from([(telemetry.IN_SEQUENCE_GAP, telemetry.STREAM_SWITCH, telemetry.STREAM_SILENCE),
                          (16, 20, 0.25), (3, 4, 0.125), (1, 2, 0.0625)])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 5), rates=RATES, ardupilot=st.booleans(), limits=LIMITS,
       signed=st.sampled_from([False, False, True]))
def test_the_compiled_bookkeeping_equals_the_python_one_tick_after_tick(seed, n, rates, ardupilot, limits, signed):
    """GIVEN n vehicles' channels over 150 ticks of 1/128 s at random rates of silences, reboots,
    losses within and beyond IN_SEQUENCE_GAP (and wraps at 256), HEARTBEATs of every state,
    SYS_STATUS, acknowledgements (to us and to others), a peer component's HEARTBEATs, spoofers'
    frames (single, bursts, takeovers), another system's frames and corrupted bytes; the host
    setting pending_arm, assuming a state, taking acknowledgements; an ArduPilot row or not; the
    stream limits telemetry.py's or others (tighter, and silences a tick's exact multiple); signing
    on (the vehicles sign, the others cannot) or off
    WHEN a compiled GroupTelemetry and a Python one (compiled=False) are fed the same datagrams
    THEN after every tick both return the same frames and every field of every vehicle
    (counters, stream, candidate, pending report, states, acknowledgements, bad counts) and
    each row's count of other systems' frames are the same."""
    _fly(seed, n, 150, rates, ardupilot, limits=limits, signed=signed)


def test_every_rare_path_is_taken_and_equal_on_a_long_random_run():
    """GIVEN 6 vehicles over 3000 ticks, 3 s calm (losses, changes of state, rare reboots) and 3 s
    hostile (spoofers' bursts and single frames, reboots, silences) in turn
    WHEN the compiled and the Python GroupTelemetry are fed the same datagrams
    THEN every field is the same after every tick, and the run took each rare path: loss
    counted, frames out of sequence, reports withdrawn and believed (confirmed), HEARTBEATs out of
    sequence not believed, other systems' and bad frames, and stream switches of the C alone
    and switches handed back to Python to believe the HEARTBEAT kept of the new stream."""
    switches = []

    def spy(fast):                        # count the frames C hands back for a switch
        feed = fast._book.feed

        def counted(j, now):
            got = feed(j, now)
            if got < fast._book.tick.m and fast._book.tick.stop == BOOK_SWITCH:
                switches.append(got)
            return got
        fast._book.feed = counted

    calm = dict(silence=0.005, reboot=0.002, gap=0.05, big_gap=0.002, state=0.2, change=0.02, burst=0.0,
                inject=0.002, stranger=0.01, corrupt=0.01)
    hostile = dict(silence=0.02, reboot=0.01, gap=0.05, big_gap=0.01, state=0.15, change=0.02, burst=0.02,
                   inject=0.03, stranger=0.01, corrupt=0.01)
    confirmed = []
    confirm = telemetry.VehicleTelemetry._confirm

    def counted_confirm(self, now):       # a report believed: its pending report gone, the state its
        before = self._pending
        confirm(self, now)
        if before is not None and self._pending is None:
            confirmed.append(self.sysid)
    telemetry.VehicleTelemetry._confirm = counted_confirm
    try:
        fast, ref = _fly(7, 6, 3000, [calm, hostile], False, spy)
    finally:
        telemetry.VehicleTelemetry._confirm = confirm
    vs = ref.vehicles
    assert sum(v.lost for v in vs) > 100 and sum(v.out_of_sequence for v in vs) > 100
    assert sum(v.refuted for v in vs) > 5 and sum(v.unconfirmed for v in vs) > 5 and len(confirmed) > 5
    assert sum(v.bad for v in vs) > 10 and fast._foreign.sum() > 10
    assert len(switches) > 0
    assert sum(v.lost for v in fast.vehicles) == sum(v.lost for v in vs)


def test_the_book_refuses_rows_outside_the_group_and_a_full_output():
    """GIVEN a book of 3 rows
    WHEN a tick's record names row 3, or the records are taken twice in one tick
    THEN IndexError, then RuntimeError (the output full), never a write past the arrays."""
    from microswarm.bridge.mavlink.codec import RECORD
    book = RxBook([1, 2, 3], 16, 20, 0.3, np.zeros((3, 5), np.uint32))
    rec = np.zeros(4, RECORD)
    rec["row"], rec["sysid"], rec["msgid"] = [0, 1, 2, 0], [1, 2, 3, 1], mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    book.start(rec)
    assert book.feed(0, 0.0) == 4 and book.frames.tolist() == [2, 1, 1]
    with pytest.raises(RuntimeError):
        book.feed(0, 0.0)
    rec["row"][2] = 3
    book.start(rec)
    with pytest.raises(IndexError):
        book.feed(0, 0.0)
