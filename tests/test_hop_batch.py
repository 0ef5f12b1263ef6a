"""The batched hop cycle (bridge/daemon/radio.py HopCycles, issue 24): a tick's setpoints from the
codec's buffer to the UDP sockets in one call, their statistics as numpy columns, their log
records built in one call.

The reference is the per-module path, the code as it was: the same node over links that send one
datagram a call (``Link.send``, what the loopback air, serial and CAN links do), so every row goes
through ``RadioModule.run_frame``.  What the vehicles' sockets received is read back with the
socket module, the tlogs compared byte for byte.
"""
from __future__ import annotations

import dataclasses
import time
import types

import numpy as np
import pytest

from microswarm.airframe import load_airframe
from microswarm.bridge.commands import EStop, GoTo
from microswarm.bridge.daemon import workers
from microswarm.bridge.daemon.group_node import GroupNode
from microswarm.bridge.daemon.radio import Arrivals, ChannelStats, RadioModule, Rings
from microswarm.bridge.daemon.supervisor import node_settings, radio_timing
from microswarm.bridge.links.base import Link
from microswarm.bridge.links.batch_io import records
from microswarm.bridge.links.udp import LISTEN, PayloadSizeError, UdpLink
from microswarm.bridge.logs.writer import FlightLog
from microswarm.bridge.phases import Phase
from microswarm.clock import RealClock, VirtualClock
from microswarm.config import load_config
from microswarm.errors import LinkError
from microswarm.mocap.pose_bus import PoseBus

from support.udp import local_sockets


class OneByOne(Link):
    """A module's link sent one datagram a call (no send_batch): the per-module path."""

    datagrams = True

    def __init__(self, inner: Link):
        super().__init__(inner.clock, inner.name)
        self.inner = inner

    def _send_internal(self, channel, data, slot=None):
        self.inner.send(channel, data, slot)

    def _recv_internal(self, timeout):
        return self.inner.recv(0.0)

    def _recv_ready(self):
        return self.inner.recv_all()

    def cork(self):
        self.inner.cork()

    def flush(self):
        self.inner.flush()


def _fly(tmp_path, name: str, n: int, batched: bool, key: bytes | None, ticks: int = 120):
    """A worker's node of n vehicles over UDP (one shared link, a view per module), every
    vehicle flying from t = 0, poses moving on the bus, a go-to and an e-stop given; returns
    (datagrams each vehicle socket got, tlog bytes by sysid, summary, status columns, node)."""
    cfg = load_config(None, n_sim=n)
    specs = list(cfg.vehicles)
    settings = dataclasses.replace(node_settings(cfg), signing_key=key)
    clock = VirtualClock()
    clock.wall_epoch = 1_800_000_000.0
    veh = {s.channel: sock for s, sock in zip(specs, local_sockets(n))}
    udp = {}
    for s in specs:
        udp.setdefault(s.radio_module, {})[s.channel] = veh[s.channel].getsockname()
    links = workers._udp_links(clock, types.SimpleNamespace(udp=udp, name="w1"))
    shared = next(iter(links.values())).shared
    if not batched:
        links = {m: OneByOne(link) for m, link in links.items()}
    modules = {m: RadioModule(m, links[m], list(udp[m]), radio_timing(cfg)) for m in udp}
    log = FlightLog(tmp_path / name, None, [s.sysid for s in specs], background=False)
    got = {ch: [] for ch in veh}
    with PoseBus(n) as bus:
        node = GroupNode("w1", specs, settings, load_airframe(), clock, bus, list(range(n)), modules, log=log)
        node.take_over(0.0, {s.sysid: Phase.FLYING for s in specs})
        start = np.array([s.start for s in specs], float)
        quat = np.tile([1.0, 0, 0, 0], (n, 1))
        commands = {20: [GoTo(target={"vehicles": [specs[1].sysid]}, position=(0.5, 0.5, 1.0), duration=0.3)],
                    60: [EStop(target={"vehicles": [specs[2].sysid]})]}
        for k in range(ticks):
            t = 0.01 * (k + 1)
            clock.sleep_until(t)
            pos = start + [0.0, 0.0, 0.5 + 0.002 * k]
            seen = np.arange(n) if k % 7 else np.arange(n)[1:]          # vehicle 1 unseen now and then
            bus.publish(seen, t - 0.004, pos[seen], quat[seen], pos[seen], np.zeros((len(seen), 3)))
            node.tick(t, commands.get(k, ()))
            log.tick(t)
            for ch, sock in veh.items():
                while True:
                    try:
                        got[ch].append(sock.recv(65535))
                    except BlockingIOError:
                        break
        summary, cols = node.summary(), node.status(columns=True)
    log.close()
    tlogs = {s.sysid: (tmp_path / name / f"vehicle-{s.sysid}.tlog").read_bytes() for s in specs}
    shared.close()
    for sock in veh.values():
        sock.close()
    return got, tlogs, summary, cols, node


@pytest.mark.parametrize("key", [None, bytes(range(32))], ids=["unsigned", "signed"])
def test_the_batched_hop_cycle_sends_and_logs_what_the_per_module_path_does(tmp_path, key):
    """GIVEN the same flight twice, 12 vehicles on 3 modules (5, 5, 2) of one shared UDP link:
    every vehicle flying, poses on the bus, one vehicle unseen every 7th tick, mocap forwarded a
    few times a second (command frames queued: those rows leave the batch), a go-to and an
    e-stop (a termination queued, events logged); once batched, once over links that send one
    datagram a call (the per-module path, the reference)
    WHEN both fly 120 ticks
    THEN every vehicle's socket received the same datagrams in the same order, the tlogs are
    byte-identical, the summaries equal and the status's radio columns (setpoint rate, last
    age, telemetry rate) equal; and the batch did carry most setpoints (fewer run_frame slots)."""
    got_b, logs_b, sum_b, cols_b, node_b = _fly(tmp_path, "batched", 12, True, key)
    got_r, logs_r, sum_r, cols_r, node_r = _fly(tmp_path, "reference", 12, False, key)
    assert sum(map(len, got_r.values())) >= 12 * 110
    assert got_b == got_r
    for sysid in logs_r:
        assert len(logs_r[sysid]) > 120 * 2 * 60
        assert logs_b[sysid] == logs_r[sysid], f"vehicle {sysid}'s tlog differs"
    assert sum_b == sum_r
    assert any(v["setpoints_superseded"] == 0 for v in sum_b.values())
    for field in ("setpoint_hz", "telemetry_hz", "setpoint_age_ms"):
        a, b = getattr(cols_b, field), getattr(cols_r, field)
        assert np.array_equal(a, b, equal_nan=True), field
    assert node_b._hops.batch_links and not node_r._hops.batch_links
    assert node_b._hops.table.sent.sum() == node_r._hops.table.sent.sum() > 12 * 100
    assert node_b._hops.table.commands_sent.sum() == node_r._hops.table.commands_sent.sum() > 0


def _drain(sock) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(65535))
        except BlockingIOError:
            return out


def test_send_batch_sends_each_item_from_its_channels_socket_and_counts_as_send_does():
    """GIVEN a UDP link of three channels, 5 and 6 to vehicles' sockets and 8 listening (udpin) for
    a vehicle that has not called in yet, corked
    WHEN one datagram goes by send and three items of one buffer by send_batch (channels 6, 5, 8),
    then the link is flushed; and send_batch is given an unknown channel, an empty item and one
    over UDP's maximum
    THEN each vehicle socket got its bytes (from its channel's socket: the address send uses), in
    order, only after the flush; the listening channel's item is counted dropped; frames and
    bytes are counted as send counts them; and the bad batches raise LinkError /
    PayloadSizeError, sending nothing."""
    a, b, listener = local_sockets(3)
    port = listener.getsockname()[1]
    listener.close()
    link = UdpLink(RealClock(), {5: a.getsockname(), 6: b.getsockname(), 8: ("127.0.0.1", port, LISTEN)})
    try:
        link.cork()
        link.send(5, b"first")
        data = b"..six..five..eight.."
        link.send_batch(np.array([6, 5, 8]), data, np.array([2, 7, 13]), np.array([3, 4, 5]))
        assert _drain(a) == [] and _drain(b) == []
        link.flush()
        deadline = time.monotonic() + 2.0
        got_a, got_b = [], []
        while (len(got_a) < 2 or not got_b) and time.monotonic() < deadline:
            got_a += _drain(a)
            got_b += _drain(b)
        assert got_a == [b"first", b"five"] and got_b == [b"six"]
        local = link.local_addresses
        a.sendto(b"x", local[5])
        time.sleep(0.05)
        assert link.recv_all() == [(5, b"x")]                  # the reply came to channel 5's socket
        assert link.stats.dropped_tx == 1
        assert (link.stats.frames_sent, link.stats.bytes_sent) == (4, 5 + 3 + 4 + 5)
        with pytest.raises(LinkError, match="channel 7"):
            link.send_batch(np.array([5, 7]), data, np.array([0, 0]), np.array([1, 1]))
        with pytest.raises(PayloadSizeError):
            link.send_batch(np.array([5]), data, np.array([0]), np.array([0]))
        big = bytes(70000)
        with pytest.raises(PayloadSizeError):
            link.send_batch(np.array([5]), big, np.array([0]), np.array([len(big)]))
        time.sleep(0.05)
        assert _drain(a) == [] and link.stats.frames_sent == 4
    finally:
        link.close()
        a.close()
        b.close()


def test_the_rings_rate_is_the_per_channel_deques_bisection():
    """GIVEN three channels' send times as the old per-channel deques held them (the latest 200,
    in order, one channel with none) and the same pushed into the rings, more than a ring holds
    WHEN the rate over 1 s is asked at several instants (before, at and after the last event)
    THEN each is the bisection of the deque (ChannelStats.rate), and a ring's values are the
    deque's, oldest first."""
    rng = np.random.default_rng(1)
    times = [np.cumsum(rng.uniform(0.002, 0.02, 700)), np.cumsum(rng.uniform(0.005, 0.03, 150)), np.zeros(0)]
    ring = Rings(3, 200)
    for k in range(700):
        rows = [r for r in range(3) if k < len(times[r])]
        ring.push(np.array(rows), np.array([times[r][k] for r in rows]))
    for now in (1.0, float(times[0][-1]), float(times[1][-1]) + 0.3, 50.0):
        want = [ChannelStats.rate(list(t[-200:]), now) for t in times]
        assert ring.rate(np.arange(3), now).tolist() == want
    assert ring.values(0) == times[0][-200:].tolist() and ring.values(2) == []


def test_records_are_each_vehicles_stamped_frames_in_order():
    """GIVEN three vehicles' setpoint and log frames in one buffer (as the codec packs them:
    setpoint, log frame), a tick's 8-byte stamp, and two command frames for the second vehicle only
    WHEN the tick's records are built in one call
    THEN vehicle j's bytes are stamp + log frame + (stamp + command) each + stamp + setpoint, each
    vehicle's ending where ``end`` says (the reference: Python's slicing and joining)."""
    data = b"SP0....LOG0......SP1..LOG1.SP2LOG2--"
    off = np.array([[0, 7], [17, 22], [27, 30]])
    length = np.array([[7, 10], [5, 5], [3, 4]])
    stamp = bytes(range(1, 9))
    out, end = records(stamp, data, off, length, {1: [b"ARM", b"MOCAP"]})
    extra = stamp + b"ARM" + stamp + b"MOCAP"
    want = [stamp + data[o1:o1 + n1] + (extra if j == 1 else b"") + stamp + data[o0:o0 + n0]
            for j, ((o0, o1), (n0, n1)) in enumerate(zip(off.tolist(), length.tolist()))]
    assert bytes(out) == b"".join(want)
    assert end == np.cumsum([len(w) for w in want]).tolist()
    with pytest.raises(ValueError):
        records(stamp, data, off + 10, length)


def test_the_arrivals_rate_is_the_per_channel_deques_bisection():
    """GIVEN telemetry reads of 4 channels over 3 s, each read at one instant with 0 to 3 items a
    channel (some reads twice at one instant, as several links are read in one tick), the old
    per-channel deques (every item's time, the latest 400) filled with the same
    WHEN the rate over 1 s is asked at several instants, and a channel's arrival times listed
    THEN each rate is the deque's bisection (ChannelStats.rate) and the times are the deque's."""
    rng = np.random.default_rng(2)
    arrivals = Arrivals(4)
    deques = [[] for _ in range(4)]
    t = 0.0
    for k in range(300):
        t += 0.01
        for _ in range(1 + (k % 5 == 0)):
            counts = rng.integers(0, 4, 4) * (np.arange(4) != 3)          # channel 3: nothing ever
            arrivals.add(counts.astype(np.int32), t)
            for row, c in enumerate(counts.tolist()):
                deques[row] += [t] * c
    for now in (0.5, t, t + 0.4, t + 2.0):
        want = [ChannelStats.rate(d[-400:], now) for d in deques]
        assert arrivals.rate(np.arange(4), now).tolist() == pytest.approx(want, abs=1e-12)
    assert arrivals.values(1)[-50:] == deques[1][-50:] and arrivals.values(3) == []
