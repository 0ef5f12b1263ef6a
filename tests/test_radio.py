"""The radio hopper (bridge/daemon/radio.py) and the loopback air (bridge/links/loopback.py).

Capacity follows from the timing; a slot sends only the newest setpoint; the age of a
setpoint at its slot is measured; two modules on one channel in one slot collide.
"""
import numpy as np
import pytest

from microswarm.bridge.links.loopback import LoopbackLink, RadioMedium
from microswarm.bridge.daemon.radio import HopCycles, RadioModule, RadioTiming
from microswarm.bridge.daemon.supervisor import check_radio_capacity
from microswarm.clock import VirtualClock
from microswarm.config import load_config
from microswarm.errors import ConfigError


class RecordingLink:
    """A link that keeps what it was asked to send: (channel, bytes, slot)."""

    def __init__(self):
        self.sent = []

    def send(self, channel, data, slot=None):
        self.sent.append((channel, data, slot))


# --- capacity ----------------------------------------------------------------------------

def test_default_timing_serves_five_vehicles_at_100_hz_and_refuses_six_with_the_numbers():
    """GIVEN the paper's module timing: 10 ms frame, 0.2 ms tune + 1.8 ms slot; 5 visits are exactly
    10 ms, so a capacity computed with a strict inequality or without the round-off tolerance
    would give 4: the edge case is the default
    WHEN a module is made with 5 vehicles, then with 6
    THEN the capacity is 5, five fit, and six are refused at start with ConfigError giving the
    numbers (6 vehicles, 10 ms, holds 5, 0.2 ms tune, 1.8 ms slot)."""
    timing = RadioTiming()
    assert timing.capacity == 5
    RadioModule("m", RecordingLink(), [1, 2, 3, 4, 5], timing)          # fits
    with pytest.raises(ConfigError) as exc:
        RadioModule("m", RecordingLink(), [1, 2, 3, 4, 5, 6], timing)
    msg = str(exc.value)
    print(f"refused: {msg}")
    for number in ("6 vehicles", "10 ms", "holds 5", "0.2 ms tune", "1.8 ms slot"):
        assert number in msg, f"{number!r} missing from {msg!r}"


def test_capacity_follows_the_timing_not_a_constant():
    """GIVEN a shorter slot, a slower tune and a 50 Hz frame (a hard-coded 5 fails all three)
    WHEN their capacities are computed
    THEN they are 6 (10 / 1.5 ms), 4 (10 / 2.5 ms) and 10 (twice the visits)."""
    assert RadioTiming(slot=0.0013, tune=0.0002).capacity == 6     # 10 / 1.5 = 6.67
    assert RadioTiming(slot=0.0018, tune=0.0007).capacity == 4     # 10 / 2.5 = 4
    assert RadioTiming(frame=0.02).capacity == 10                   # 50 Hz: twice the visits


def test_flight_configuration_with_six_vehicles_on_one_module_is_refused(tmp_path):
    """GIVEN a configuration whose layout puts 6 vehicles on one module (groups and modules of 6),
    and the default layout of 10 vehicles (modules of 5)
    WHEN the daemon's start-up capacity check is run on each
    THEN the first is refused with "6 vehicles do not fit" and the default passes."""
    cfg_file = tmp_path / "six.toml"
    cfg_file.write_text("[layout]\ngroup_size = 6\nmodule_size = 6\n")
    cfg = load_config(cfg_file, n_sim=6)
    assert len({v.radio_module for v in cfg.vehicles}) == 1
    with pytest.raises(ConfigError, match="6 vehicles do not fit"):
        check_radio_capacity(cfg)
    # and the same layout with the default 5 passes
    check_radio_capacity(load_config(None, n_sim=10))


def test_two_vehicles_of_one_module_on_one_channel_are_refused():
    """GIVEN a module asked to serve vehicles 3 and 3 (one channel twice)
    WHEN it is made
    THEN ConfigError says two vehicles are on one channel."""
    with pytest.raises(ConfigError, match="two vehicles on one channel"):
        RadioModule("m", RecordingLink(), [3, 3], RadioTiming())


# --- slots: newest setpoint, superseded count, age -------------------------------------------

def test_a_slot_sends_only_the_newest_setpoint_and_counts_the_superseded():
    """GIVEN three setpoints for channel 7 offered before one frame (distinct payloads, so sending
    the first or all three would show) and one for channel 4
    WHEN the frame runs, then a second frame with no new setpoint
    THEN channel 7 got sp-3 alone and two were counted superseded, channel 4 its one setpoint;
    the second frame re-sends nothing (setpoints never queue); each frame returns what it put on
    the air (channel, frames, slot start, with a setpoint), the log's record of it."""
    link = RecordingLink()
    m = RadioModule("m", link, [4, 7], RadioTiming())
    m.submit_setpoint(7, b"sp-1", 0.000)
    m.submit_setpoint(7, b"sp-2", 0.003)
    m.submit_setpoint(7, b"sp-3", 0.006)
    m.submit_setpoint(4, b"other", 0.006)
    m.queue(7, b"arm")
    sent = m.run_frame(0.010)
    assert [(ch, data) for ch, data, _ in link.sent] == [(4, b"other"), (7, b"armsp-3")]
    assert sent == [(4, [b"other"], pytest.approx(0.0102), True), (7, [b"arm", b"sp-3"], pytest.approx(0.0122), True)]
    assert m.stats[7].sent == 1 and m.stats[7].superseded == 2
    assert m.stats[4].sent == 1 and m.stats[4].superseded == 0
    # the next frame has no new setpoint: nothing is re-sent (setpoints never queue)
    assert m.run_frame(0.020) == []
    assert len(link.sent) == 2 and m.stats[7].sent == 1


def test_command_frames_go_with_the_setpoint_in_the_slot_and_are_never_superseded():
    """GIVEN two queued command frames (arm, mocap) and a setpoint for one channel
    WHEN the frame runs
    THEN the slot carries both commands, in order, then the setpoint, in one transmission, and
    both commands are counted sent (not superseded like setpoints)."""
    link = RecordingLink()
    m = RadioModule("m", link, [7], RadioTiming())
    m.queue(7, b"arm")
    m.queue(7, b"mocap")
    m.submit_setpoint(7, b"sp", 0.0)
    m.run_frame(0.0)
    assert link.sent[0][1] == b"armmocapsp"
    assert m.stats[7].commands_sent == 2 and m.stats[7].sent == 1


def test_setpoint_age_at_transmit_is_measured_from_each_channels_own_slot():
    """GIVEN five setpoints made 3 ms before the frame starts, one per channel; slot k starts at
    frame + k * 2 ms + 0.2 ms tune, so the ages differ per channel: an age taken from the frame
    start (3 ms for all) or from submission (0) fails
    WHEN the frame runs
    THEN the ages are 3.2, 5.2, 7.2, 9.2, 11.2 ms; the slots are consecutive, 1.8 ms long, 2 ms
    apart and inside the 10 ms frame; and the age percentile of the last channel is 11.2 ms."""
    link = RecordingLink()
    chans = [11, 12, 13, 14, 15]
    m = RadioModule("m", link, chans, RadioTiming())
    for ch in chans:
        m.submit_setpoint(ch, bytes([ch]), 0.097)
    m.run_frame(0.100)
    ages_ms = [1e3 * m.stats[ch].last_age for ch in chans]
    print("setpoint age at transmit by slot [ms]: " + ", ".join(f"{a:.1f}" for a in ages_ms))
    assert ages_ms == pytest.approx([3.2, 5.2, 7.2, 9.2, 11.2], abs=1e-9)
    # the slots themselves: consecutive, 1.8 ms long, 2 ms apart, inside the 10 ms frame
    slots = [slot for _, _, slot in link.sent]
    assert slots[0] == pytest.approx((0.1002, 0.1020))
    assert all(b[0] - a[0] == pytest.approx(0.002) for a, b in zip(slots, slots[1:]))
    assert slots[-1][1] <= 0.110 + 1e-12
    assert m.age_percentiles(15, (50,))[0] == pytest.approx(0.0112)


# --- collisions on the loopback air ------------------------------------------------------

def _air():
    clock = VirtualClock()
    return clock, RadioMedium(clock, latency=0.002, loss=0.0)


def test_two_modules_on_one_channel_in_the_same_slot_collide_and_both_are_lost():
    """GIVEN modules A and B on one loopback air, each with channel 3 first in its hop cycle (same
    slot), and A with a second channel 5 that nobody else uses
    WHEN both run the same frame and the air delivers
    THEN neither frame on channel 3 arrives, one collision is counted for channel 3 only (B's
    link counts its frame dropped), and channel 5 is unaffected."""
    clock, air = _air()
    a = RadioModule("A", LoopbackLink(air, [3, 5], name="A"), [3, 5], RadioTiming())
    b = RadioModule("B", LoopbackLink(air, [3], name="B"), [3], RadioTiming())
    a.submit_setpoint(3, b"from-A", 0.0)
    a.submit_setpoint(5, b"A-on-5", 0.0)
    b.submit_setpoint(3, b"from-B", 0.0)
    a.run_frame(0.0)
    b.run_frame(0.0)
    clock.sleep_until(0.02)
    delivered = air.take_for_vehicles(clock.now())
    assert delivered == [(5, b"A-on-5")]
    assert dict(air.collisions) == {3: 1}
    assert b.link.stats.dropped_tx == 1


def test_one_channel_in_different_slots_does_not_collide():
    """GIVEN channel 3 in A's first slot and in B's second slot (B visits 7 first): the same
    frequency, but the slots [0.2, 2.0] and [2.2, 4.0] ms do not overlap
    WHEN both run the same frame and the air delivers
    THEN both frames arrive, in slot order, and no collision is counted."""
    clock, air = _air()
    a = RadioModule("A", LoopbackLink(air, [3], name="A"), [3], RadioTiming())
    b = RadioModule("B", LoopbackLink(air, [7, 3], name="B"), [7, 3], RadioTiming())
    a.submit_setpoint(3, b"from-A", 0.0)
    b.submit_setpoint(3, b"from-B", 0.0)
    a.run_frame(0.0)
    b.run_frame(0.0)
    clock.sleep_until(0.02)
    assert air.take_for_vehicles(clock.now()) == [(3, b"from-A"), (3, b"from-B")]
    assert sum(air.collisions.values()) == 0


def test_slots_that_only_touch_do_not_collide_and_one_module_never_collides_with_itself():
    """GIVEN transmissions put on the air directly: A and B on channel 3 in slots that only touch
    (one starts as the other ends), two overlapping ones of A on channel 4, then C on channel 3
    overlapping B's
    WHEN the collisions are counted and the air delivers
    THEN the touching slots and A's own overlap do not collide; C's does, with B's frame (one
    collision on channel 3, both lost), and A's frames on 3 and 4 all arrive."""
    clock, air = _air()
    air.transmit("A", 3, b"1", (0.000, 0.001))
    air.transmit("B", 3, b"2", (0.001, 0.002))     # starts as the other ends: no overlap
    air.transmit("A", 4, b"3", (0.000, 0.001))
    air.transmit("A", 4, b"4", (0.0005, 0.0015))   # overlaps, but one module sends one at a time
    assert sum(air.collisions.values()) == 0
    air.transmit("C", 3, b"5", (0.0015, 0.0025))   # overlaps B's frame 2: both lost, frame 1 kept
    assert dict(air.collisions) == {3: 1}
    clock.sleep_until(0.01)
    assert air.take_for_vehicles(clock.now()) == [(3, b"1"), (4, b"3"), (4, b"4")]


# --- the batched hop cycle of a node's modules (radio.HopCycles) ----------------------------

class RecordingBatchLink(RecordingLink):
    """A link that sends batches (as UdpLink.send_batch): keeps (channel, bytes) per item."""

    def send_batch(self, channels, data, off, length):
        self.sent += [(int(c), bytes(data[o:o + n]), None) for c, o, n in zip(channels, off, length)]

    def cork(self):
        pass

    def flush(self):
        pass


def test_the_hop_cycles_send_and_count_what_each_modules_run_frame_does():
    """GIVEN two modules, A (channels 3, 8, 2) on a link that sends batches and B (channels 6, 1)
    on one that does not, a command frame queued on A's channel 8 and an older setpoint offered
    to B's channel 1 through the module; and a twin pair of modules given the same through
    submit_setpoint and run_frame (the reference)
    WHEN the hop cycles take the setpoints of all five vehicles as one buffer and run one frame
    THEN A's datagrams went by send_batch (channel 8's: the command, then the setpoint), B's by
    send with its slots; every channel's slot start, setpoint age, count of setpoints, commands
    and superseded setpoints are the twin's; and the run says which rows the batch sent."""
    timing = RadioTiming()
    chans = {"A": [3, 8, 2], "B": [6, 1]}
    rows = {("A", 3): 0, ("A", 8): 1, ("A", 2): 2, ("B", 6): 3, ("B", 1): 4}
    mods = {"A": RadioModule("A", RecordingBatchLink(), chans["A"], timing),
            "B": RadioModule("B", RecordingLink(), chans["B"], timing)}
    twin = {name: RadioModule(name, RecordingLink(), c, timing) for name, c in chans.items()}
    hops = HopCycles(mods.values(), rows)
    frames = [b"sp-%d" % i + bytes(i) for i in range(5)]
    for m in (mods, twin):
        m["A"].queue(8, b"arm")
        m["B"].submit_setpoint(1, b"old", 0.001)
    data = b"".join(frames)
    length = np.array([len(f) for f in frames])
    off = np.concatenate([[0], np.cumsum(length)[:-1]])
    batched = hops.submit(np.arange(5), 0.004, data, off, length)
    assert batched.tolist() == [True, True, True, False, False]
    got_rows, slots, commands, sent = hops.run(0.010)
    hops.account()                         # the batch's statistics, as the node counts them once flushed
    for (name, ch), i in rows.items():
        twin[name].submit_setpoint(ch, frames[i], 0.004)
    ref = {name: m.run_frame(0.010) for name, m in twin.items()}
    assert sorted(mods["A"].link.sent) == [(2, frames[2], None), (3, frames[0], None), (8, b"arm" + frames[1], None)]
    assert mods["B"].link.sent == twin["B"].link.sent
    assert got_rows.tolist() == [0, 1, 2] and commands == {1: [b"arm"]} and [m for m, _ in sent] == ["B"]
    ref_slot = {ch: t for ch, _, t, _ in ref["A"]}
    assert slots.tolist() == [ref_slot[3], ref_slot[8], ref_slot[2]]
    for name, m in mods.items():
        for ch in m.channels:
            a, b = m.stats[ch], twin[name].stats[ch]
            assert (a.sent, a.superseded, a.commands_sent, a.last_age, a.ages, a.sent_times) == \
                   (b.sent, b.superseded, b.commands_sent, b.last_age, b.ages, b.sent_times), (name, ch)
    assert mods["B"].stats[1].superseded == 1 and mods["A"].stats[8].commands_sent == 1
