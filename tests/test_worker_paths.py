"""A worker's batched paths (issue 24): the telemetry of every radio module in one read per link,
the flight log's buffers in one write call per flush, the status as numpy columns.

References are independent of the code under test: what the vehicles' sockets sent (read back
per channel with the socket module), tlog bytes built here with ``struct`` and read back with
pymavlink, and eq. 10 by ``control.formation.formation_errors`` group by group.
"""
from __future__ import annotations

import os
import struct
import types

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from microswarm.airframe import load_airframe
from microswarm.bridge.control.formation import formation_errors
from microswarm.bridge.daemon import workers
from microswarm.bridge.daemon.group_node import GroupNode
from microswarm.bridge.daemon.radio import RadioModule, Reception
from microswarm.bridge.daemon.supervisor import node_settings, radio_timing
from microswarm.bridge.links.batch_io import write_many
from microswarm.bridge.links.loopback import LoopbackLink, RadioMedium
from microswarm.bridge.logs.writer import FlightLog
from microswarm.bridge.mavlink.telemetry import GroupTelemetry
from microswarm.bridge.phases import FLYING, Phase
from microswarm.clock import RealClock, VirtualClock
from microswarm.config import load_config
from microswarm.mocap.pose_bus import PoseBus

from support.udp import local_sockets
from tlogs import assert_written


def test_every_module_of_a_shared_udp_link_is_read_in_one_call_and_handed_out_by_row():
    """GIVEN two radio modules of 3 vehicles each on one shared UdpLink (a worker's views), real
    sockets on both sides, and a stranger's socket
    WHEN each vehicle sends 1 to 3 datagrams of its own bytes and the stranger sends to one
    channel's socket
    THEN one Reception.receive reads the shared link once and gives each datagram's bytes under
    the row of its vehicle, in the vehicle's order; each channel's telemetry count is its
    datagrams, the stranger's datagram is counted as foreign and handed to no row."""
    clock = RealClock()
    veh = local_sockets(6)
    eps = {10 + k: s.getsockname() for k, s in enumerate(veh)}
    spec = types.SimpleNamespace(udp={"m1": {c: eps[c] for c in (10, 11, 12)},
                                      "m2": {c: eps[c] for c in (13, 14, 15)}}, name="w1")
    links = workers._udp_links(clock, spec)
    shared = links["m1"].shared
    assert links["m2"].shared is shared
    modules = [RadioModule(name, links[name], list(spec.udp[name])) for name in ("m1", "m2")]
    rows = {("m1", 10): 0, ("m1", 11): 1, ("m1", 12): 2, ("m2", 13): 3, ("m2", 14): 4, ("m2", 15): 5}
    reception = Reception(modules, rows)
    local = shared.local_addresses
    sent = {row: [] for row in range(6)}
    for k, s in enumerate(veh):
        for j in range(1 + k % 3):
            data = bytes([k]) * (5 + 7 * j + k)
            s.sendto(data, local[10 + k])
            sent[k].append(data)
    stranger = local_sockets(1)[0]
    stranger.sendto(b"not the vehicle", local[12])
    reads = []
    recv_batch = shared.recv_batch
    shared.recv_batch = lambda: reads.append(1) or recv_batch()
    got = {row: [] for row in range(6)}
    deadline, calls = clock.now() + 2.0, 0
    while sum(map(len, got.values())) < sum(map(len, sent.values())) and clock.now() < deadline:
        calls += 1
        for datagrams, r, off, length, data in reception.receive(clock.now()):
            assert datagrams
            for row, o, n in zip(r.tolist(), off.tolist(), length.tolist()):
                got[row].append(data[o:o + n])
    assert got == sent
    assert len(reads) == calls               # one read of the shared link a call, for both modules
    counts = {c: m.stats[c].telemetry for m in modules for c in m.channels}
    assert counts == {10 + k: len(sent[k]) for k in range(6)}
    assert shared.stats.foreign == 1
    shared.close()
    for s in veh + [stranger]:
        s.close()


def test_the_telemetry_of_arrays_equals_that_of_chunks():
    """GIVEN pymavlink-packed telemetry of 4 vehicles (ATTITUDE_QUATERNION, a HEARTBEAT saying
    armed and flying, SYS_STATUS) with a gap of 3 lost frames in one stream and a frame of a
    stranger's system on another's channel
    WHEN the same datagrams go to one GroupTelemetry as (row, bytes) chunks and to another as
    arrays over one buffer (feed_arrays)
    THEN both return the same frames in the same order, and every vehicle's frames, loss, state,
    battery and bad count are the same, as pymavlink's own sequence numbers say."""
    mavs = [mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 2, 3, 4)]
    stranger = mavlink.MAVLink(None, srcSystem=99, srcComponent=1)
    chunks = []
    for k in range(20):
        for row, mav in enumerate(mavs):
            if row == 1 and k == 7:
                mav.seq = (mav.seq + 3) % 256                 # three frames lost
            chunks.append((row, mav.attitude_quaternion_encode(k, 1, 0, 0, 0, 0, 0, 0).pack(mav)))
            mav.seq = (mav.seq + 1) % 256
            if k % 10 == 0:
                chunks.append((row, mav.heartbeat_encode(2, 0, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 2, 4).pack(mav)))
                mav.seq = (mav.seq + 1) % 256
                chunks.append((row, mav.sys_status_encode(0, 0, 0, 0, 12000, -1, 70 + row, 0, 0, 0, 0, 0, 0).pack(mav)))
                mav.seq = (mav.seq + 1) % 256
        if k == 5:
            chunks.append((2, stranger.heartbeat_encode(2, 0, 0, 0, 4).pack(stranger)))
    a, b = GroupTelemetry([1, 2, 3, 4]), GroupTelemetry([1, 2, 3, 4])
    lens = np.array([len(d) for _, d in chunks], np.uint32)
    offs = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.uint32)
    rows = np.array([r for r, _ in chunks], np.int32)
    out_a, out_b = [], []
    for lo in range(0, len(chunks), 9):                      # a tick's worth at a time
        hi = min(lo + 9, len(chunks))
        out_a += a.feed(chunks[lo:hi], 0.01 * lo, True)
        base = int(offs[lo])
        out_b += b.feed_arrays(rows[lo:hi], offs[lo:hi] - base, lens[lo:hi],
                               b"".join(d for _, d in chunks[lo:hi]), 0.01 * lo, True)
    assert out_a == out_b and len(out_a) == len(chunks) - 1
    for ta, tb in zip(a.vehicles, b.vehicles):
        assert (ta.frames, ta.lost, ta.fw_state, ta.armed, ta.battery_remaining, ta.bad) == \
               (tb.frames, tb.lost, tb.fw_state, tb.armed, tb.battery_remaining, tb.bad)
    assert [t.lost for t in b.vehicles] == [0, 3, 0, 0] and b.vehicles[2].bad == 1
    assert all(t.armed and t.fw_state == "flying" for t in b.vehicles)
    assert [t.battery_remaining for t in b.vehicles] == [70, 71, 72, 73]


def _records(rng, n):
    """n (usec, frame) of pymavlink-packed frames of varied lengths."""
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    out = []
    for k in range(n):
        msg = (mav.attitude_quaternion_encode(k, 1, 0, 0, 0, 0, 0, 0) if k % 3 else
               mav.statustext_encode(6, b"x" * int(rng.integers(1, 50))))
        out.append((1_700_000_000_000_000 + 1000 * k, msg.pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    return out


def test_the_log_writes_each_flush_in_one_call_and_the_tlogs_are_the_records_as_given(tmp_path):
    """GIVEN a worker's flight log of 3 vehicles, written behind by its thread, and one written
    in the caller
    WHEN records go in by record() and by the tick buffer (stamp + frame), flushed every few
    records, then the log is closed
    THEN each tlog's bytes are exactly its records (an 8-byte big-endian microsecond stamp, then
    the frame, built here with struct), pymavlink reads every frame back in order, and the
    bytes written are counted."""
    rng = np.random.default_rng(3)
    for background in (True, False):
        d = tmp_path / ("behind" if background else "inline")
        log = FlightLog(d, None, [1, 2, 3], background=background)
        want = {s: b"" for s in (1, 2, 3)}
        for k, (usec, frame) in enumerate(_records(rng, 60)):
            sysid = 1 + k % 3
            if k % 2:
                log.record(sysid, usec / 1e6, frame)
            else:
                buf = log.buffer(sysid)
                buf += log.stamp(usec / 1e6)
                buf += frame
            want[sysid] += struct.pack(">Q", int(usec / 1e6 * 1e6)) + frame
            if k % 7 == 6:
                log.flush()
        log.close()
        assert_written(d, log, want, {sysid: 20 for sysid in want})


def test_one_write_call_stops_at_the_first_file_that_fails(tmp_path):
    """GIVEN three files, the second opened read-only
    WHEN write_many writes one item to each
    THEN the first file holds its bytes, the call reports 1 item written and EBADF, and the
    third file is not written."""
    fds = [os.open(tmp_path / "a", os.O_WRONLY | os.O_CREAT, 0o644),
           os.open(tmp_path / "b", os.O_RDONLY | os.O_CREAT, 0o644),
           os.open(tmp_path / "c", os.O_WRONLY | os.O_CREAT, 0o644)]
    data = b"aaaabbbbbcc"
    written, err = write_many(fds, data, np.array([0, 4, 9]), np.array([4, 5, 2]))
    for fd in fds:
        os.close(fd)
    assert (written, err) == (1, 9)                   # EBADF
    assert (tmp_path / "a").read_bytes() == b"aaaa" and (tmp_path / "c").read_bytes() == b""


def _node(n=10, group=5):
    cfg = load_config(None, n_sim=n)
    specs = list(cfg.vehicles)
    clock = VirtualClock()
    medium = RadioMedium(clock, 0.0, 0.0)
    modules = {}
    for s in specs:
        if s.radio_module not in modules:
            chans = [x.channel for x in specs if x.radio_module == s.radio_module]
            modules[s.radio_module] = RadioModule(s.radio_module, LoopbackLink(medium, chans, name=s.radio_module),
                                                  chans, radio_timing(cfg))
    bus = PoseBus(n)
    node = GroupNode("w1", specs, node_settings(cfg), load_airframe(), clock, bus, list(range(n)), modules)
    return node, bus


def test_the_status_columns_are_the_group_status_and_carry_only_changed_references():
    """GIVEN a node of 10 vehicles in 2 groups, 6 of them flying, all seen by mocap but one, with
    position errors
    WHEN it makes its status, and a worker sends it twice over a Channel to a NodeHandle's side,
    the second time after one vehicle's reference changed
    THEN each group's formation and local errors are eq. 10 of its flying vehicles
    (formation_errors), the unseen vehicle has no position, the second message carries only the
    changed reference, the supervisor's side still has every vehicle's reference and its states
    are the node's phases (the same dict until the next status arrives)."""
    node, bus = _node()
    try:
        rng = np.random.default_rng(5)
        node.take_over(0.0, {v.sysid: Phase.DISARMED if k % 3 == 0 else Phase.FLYING
                             for k, v in enumerate(node.vehicles)})
        assert sum(v.state in FLYING for v in node.vehicles) == 6
        node.seen[:] = 0.99
        node.seen[4] = np.nan
        node.pos += rng.normal(0, 0.2, node.pos.shape)
        node.t, node.ref_now = 1.0, node.references.sample(1.0)
        groups = node.status()
        err = node.pos - node.ref_now.pos
        for g in groups:
            rows = [node.by_sysid[v.sysid].index for v in g.vehicles]
            fly = [i for i in rows if node.vehicles[i].state in FLYING]
            e_f, e_lq = formation_errors(err[fly])
            assert np.isclose(g.formation_error_m, np.linalg.norm(e_f), rtol=0, atol=1e-12)
            assert np.isclose(g.local_error_m, np.linalg.norm(e_lq, axis=1).max(), rtol=0, atol=1e-12)
        by_sysid = {v.sysid: v for g in groups for v in g.vehicles}
        assert by_sysid[node.vehicles[4].sysid].pos is None and by_sysid[node.vehicles[4].sysid].error_m is None
        assert by_sysid[node.vehicles[1].sysid].pos == tuple(node.pos[1])

        ch = workers.Channel()
        handle = workers.NodeHandle.__new__(workers.NodeHandle)
        handle.status, handle.events, handle.final, handle.scheduling = ch, [], None, None
        handle.columns, handle._references, handle._latest, handle._states, handle.arrivals = None, None, None, None, 0
        ov = workers.Overruns(0.01)
        msg, sent = workers.status_message(node, ov, [], None)
        assert ch.put(msg)
        handle.drain_status()
        assert len(msg[1][0].references) == 10
        states = handle.states()
        assert states == {v.sysid: v.state for v in node.vehicles} and handle.states() is states
        node.vehicles[2].ref_status = {"t_set": 1.0, "breaks": [0.0, 1.0], "coeffs": [[[1.0, 2.0, 3.0, 0.0]]]}
        msg, sent = workers.status_message(node, ov, [], sent)
        assert ch.put(msg)
        handle.drain_status()
        assert list(msg[1][0].references.values()) == [node.vehicles[2].ref_status]
        assert handle.states() is not states
        refs = {v.sysid: v.reference for g in handle.latest for v in g.vehicles}
        assert refs == {v.sysid: v.ref_status for v in node.vehicles}
        assert [(g.name, g.vehicles, g.formation_error_m, g.local_error_m) for g in handle.latest] == \
               [(g.name, g.vehicles, g.formation_error_m, g.local_error_m) for g in node.status()]
        ch.close()
    finally:
        bus.close()
