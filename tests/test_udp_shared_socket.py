"""One local UDP socket for all of a link's vehicles that listen (bridge/links/udp.py, issue 24).

The vehicles are real ``UdpVehicleEndpoint`` sockets (the ``microswarm sim`` side, which answers
whoever sent to it last) and the strangers plain sockets; frames are real MAVLink from pymavlink.
Each vehicle's payload names its channel, so a reply mapped to the wrong channel fails.  The
reference for "which vehicle sent it" is the vehicle's own socket address, read back with
``getsockname``.
"""
from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from microswarm.bridge.links.batch_io import SocketBatch, host_address
from microswarm.bridge.links.udp import (
    LISTEN, SHARED_QUOTA_PER_VEHICLE, UdpLink, UdpVehicleEndpoint, _PER_SOCKET)
from microswarm.clock import RealClock

from support.udp import local_sockets


def _heartbeat(sysid: int, custom_mode: int = 0) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC, 0, custom_mode,
                                0).pack(mav)


def _decode(data: bytes):
    mav = mavlink2.MAVLink(None)
    return mav.parse_buffer(data) or []


def _wait_for(link: UdpLink, count: int, timeout: float = 2.0) -> list[tuple[int, bytes]]:
    got, end = [], time.monotonic() + timeout
    while len(got) < count and time.monotonic() < end:
        got += link.recv_batch().items()
        time.sleep(0.005)
    return got


def test_a_shared_socket_is_read_whole_by_recvmmsg_within_its_quota_beside_polled_sockets():
    """GIVEN 3 local sockets, socket 1 shared (quota 100 a read), 3 peers sending it 150 datagrams
         in turn, of lengths 1..1400 bytes and one of 65507 (the largest), and a peer sending 2
         datagrams to each of sockets 0 and 2
    WHEN the batch reads twice
    THEN the first read has the first 100 datagrams of socket 1 and the 4 of the others, the
         second the last 50; each datagram whole, byte for byte, with its sender's address, each
         socket's in the order sent; a third read has nothing."""
    local, peers = local_sockets(3), local_sockets(3)
    local[1].setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sent = []
    for k in range(150):
        data = bytes([k % 256]) * (65507 if k == 77 else (k * 37) % 1400 + 1)
        peers[k % 3].sendto(data, local[1].getsockname())
        sent.append((1, data, peers[k % 3].getsockname()))
    for j in (0, 2):
        for r in range(2):
            data = b"polled%d.%d" % (j, r)
            peers[j].sendto(data, local[j].getsockname())
            sent.append((j, data, peers[j].getsockname()))
    time.sleep(0.1)
    batch = SocketBatch(local, shared={1: 100})
    try:
        reads = []
        for _ in range(3):
            who, ip, port, data = batch.recv(rounds=8)
            reads.append([(w, d, host_address(a, p)) for w, a, p, d in zip(who.tolist(), ip.tolist(),
                                                                         port.tolist(), data)])
        first = [x for x in sent if x[0] != 1] + [x for x in sent if x[0] == 1][:100]
        assert sorted(reads[0]) == sorted(first)
        assert [x for x in reads[0] if x[0] == 1] == [x for x in sent if x[0] == 1][:100]   # in order
        assert reads[1] == [x for x in sent if x[0] == 1][100:]
        assert reads[2] == []
    finally:
        batch.close()
        for s in local + peers:
            s.close()


@pytest.fixture
def fleet():
    """GIVEN 60 vehicles on channels 101..160 (channel c has sysid c - 100), a link to them."""
    vehicles = {100 + k: UdpVehicleEndpoint(0) for k in range(1, 61)}
    link = UdpLink(RealClock(), {ch: v.address for ch, v in vehicles.items()})
    yield link, vehicles
    link.close()
    for v in vehicles.values():
        v.close()


def _introduce(link: UdpLink, vehicles: dict) -> None:
    """Each vehicle hears one frame from the link (so it knows where to answer)."""
    for ch in vehicles:
        link.send(ch, _heartbeat(255, ch))
    for ch, v in vehicles.items():
        assert v.recv(1.0) is not None, f"vehicle of channel {ch} heard nothing"


def test_many_vehicles_reply_through_one_socket_each_on_its_own_channel(fleet):
    """GIVEN the 60 vehicles, each having heard one frame of the link
    WHEN each answers with two heartbeats naming its channel (custom_mode), in reverse order of
         channels, and the link reads them in batches and then (a second round) one by one
    THEN the link has one local address for all of them and it is each vehicle's peer; every
         heartbeat comes back on the channel of the vehicle that sent it, each channel's two in
         order, none foreign, in both the batch and the one-by-one read."""
    link, vehicles = fleet
    assert len(set(link.local_addresses.values())) == 1
    _introduce(link, vehicles)
    shared = link.local_addresses[101]
    assert all(v.peer == shared for v in vehicles.values())
    for read in ("batch", "one by one"):
        for ch in reversed(list(vehicles)):
            for r in range(2):
                assert vehicles[ch].send(_heartbeat(ch - 100, 1000 * ch + r))
        if read == "batch":
            got = _wait_for(link, 120)
        else:
            got = [item for item in iter(lambda: link.recv(0.5), None)]
        per_channel: dict[int, list] = {}
        for ch, data in got:
            [msg] = _decode(data)
            per_channel.setdefault(ch, []).append((msg.get_srcSystem(), msg.custom_mode))
        assert per_channel == {ch: [(ch - 100, 1000 * ch), (ch - 100, 1000 * ch + 1)] for ch in vehicles}, read
    assert link.stats.foreign == 0


def test_a_stranger_on_the_shared_socket_is_foreign_even_with_a_vehicles_sysid(fleet):
    """GIVEN the 60 vehicles, introduced, and a stranger: another local socket that knows the
         link's shared address
    WHEN the stranger sends heartbeats that claim the sysids of vehicles 1 and 7 around a real
         heartbeat of vehicle 7, first read as a batch, then again one by one
    THEN each time only vehicle 7's own heartbeat comes back (on channel 107), and the stranger's
         two datagrams are counted in stats.foreign and dropped (4 in all)."""
    link, vehicles = fleet
    _introduce(link, vehicles)
    (stranger,) = local_sockets(1)
    try:
        for read in ("batch", "one by one"):
            stranger.sendto(_heartbeat(1, 666), link.local_addresses[101])
            vehicles[107].send(_heartbeat(7, 7))
            stranger.sendto(_heartbeat(7, 666), link.local_addresses[107])
            time.sleep(0.05)
            got = link.recv_batch().items() if read == "batch" else list(iter(lambda: link.recv(0.2), None))
            assert [(ch, _decode(d)[0].custom_mode) for ch, d in got] == [(107, 7)], read
        assert link.stats.foreign == 4
    finally:
        stranger.close()


def test_a_flood_on_the_shared_socket_is_bounded_per_read_and_the_vehicles_get_through():
    """GIVEN a link to 4 vehicles (one shared socket, quota max(64, 8 x 4) = 64 datagrams a read),
         each introduced; then, queued before any read, a stranger's 200 datagrams, 3 heartbeats
         of each vehicle, and 200 more of the stranger (the kernel buffer holds all 412)
    WHEN the link reads, batch after batch, until nothing is left
    THEN no read takes more than 64 datagrams of the socket (the flood cannot hold a tick); all
         12 heartbeats arrive, each vehicle's 3 on its channel and in order; the 400 are counted
         foreign; nothing was dropped by the kernel; and a heartbeat sent after the flood comes
         in the next read."""
    quota = max(_PER_SOCKET, SHARED_QUOTA_PER_VEHICLE * 4)
    assert quota == 64
    vehicles = {ch: UdpVehicleEndpoint(0) for ch in (1, 2, 3, 4)}
    link = UdpLink(RealClock(), {ch: v.address for ch, v in vehicles.items()}, rcvbuf=1 << 20)
    (stranger,) = local_sockets(1)
    try:
        _introduce(link, vehicles)
        to = link.local_addresses[1]
        for r in range(200):
            stranger.sendto(b"flood%03d" % r, to)
        for r in range(3):
            for ch, v in vehicles.items():
                v.send(_heartbeat(ch, 10 * ch + r))
        for r in range(200):
            stranger.sendto(b"flood%03d" % r, to)
        time.sleep(0.1)
        got, reads = [], 0
        while True:
            before = link.stats.foreign
            items = link.recv_batch().items()
            taken = len(items) + link.stats.foreign - before
            assert taken <= quota
            reads += 1
            got += items
            if taken == 0:
                break
        assert reads >= 412 // quota
        modes = {}
        for ch, data in got:
            modes.setdefault(ch, []).append(_decode(data)[0].custom_mode)
        assert modes == {ch: [10 * ch + r for r in range(3)] for ch in vehicles}
        assert link.stats.foreign == 400 and link.stats.dropped_rx == 0
        vehicles[3].send(_heartbeat(3, 99))
        time.sleep(0.05)
        assert [(ch, _decode(d)[0].custom_mode) for ch, d in link.recv_batch().items()] == [(3, 99)]
    finally:
        stranger.close()
        link.close()
        for v in vehicles.values():
            v.close()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_udpin_channels_keep_their_own_socket_beside_the_shared_one():
    """GIVEN a link to 3 vehicles that listen (channels 1-3) and 2 vehicles that send first (udpin
         channels 8 and 9, each a plain client socket)
    WHEN the clients call in, the link sends to all five, everyone answers, and a stranger sends
         to the shared socket
    THEN the udpin channels are bound to their own addresses and the three others share one
         address unlike both; each client gets its frame from its udpin address and each reply
         comes back on its channel; only the stranger's datagram is foreign."""
    vehicles = {ch: UdpVehicleEndpoint(0) for ch in (1, 2, 3)}
    ports = {8: _free_port(), 9: _free_port()}
    clients = {ch: local_sockets(1)[0] for ch in ports}
    endpoints = {ch: v.address for ch, v in vehicles.items()}
    endpoints.update({ch: ("127.0.0.1", p, LISTEN) for ch, p in ports.items()})
    link = UdpLink(RealClock(), endpoints)
    (stranger,) = local_sockets(1)
    try:
        local = link.local_addresses
        assert {local[8], local[9]} == {("127.0.0.1", ports[8]), ("127.0.0.1", ports[9])}
        assert local[1] == local[2] == local[3] and local[1] not in (local[8], local[9])
        for ch, c in clients.items():
            c.sendto(_heartbeat(ch, ch), local[ch])
        assert sorted((ch, _decode(d)[0].custom_mode) for ch, d in _wait_for(link, 2)) == [(8, 8), (9, 9)]
        for ch in endpoints:
            link.send(ch, _heartbeat(255, 100 + ch))
        for ch, c in clients.items():
            c.settimeout(1.0)
            data, src = c.recvfrom(4096)
            assert src == local[ch] and _decode(data)[0].custom_mode == 100 + ch
            c.sendto(_heartbeat(ch, 200 + ch), local[ch])
        for ch, v in vehicles.items():
            assert _decode(v.recv(1.0))[0].custom_mode == 100 + ch
            v.send(_heartbeat(ch, 200 + ch))
        stranger.sendto(_heartbeat(2, 666), local[2])
        got = _wait_for(link, 5)
        assert sorted((ch, _decode(d)[0].custom_mode) for ch, d in got) == [(ch, 200 + ch) for ch in sorted(endpoints)]
        time.sleep(0.05)
        assert link.recv_batch().items() == [] and link.stats.foreign == 1
    finally:
        stranger.close()
        link.close()
        for s in (*clients.values(), *vehicles.values()):
            s.close()


def test_a_flush_sends_the_shared_sockets_datagrams_in_one_call_each_channel_in_order():
    """GIVEN a corked link to 5 vehicles that listen and 1 udpin client (called in), and each of
         the 6 channels sending 3 datagrams, the channels interleaved (a, b, c, ... a, b, c ...)
    WHEN the link flushes
    THEN each vehicle receives exactly its 3 datagrams, in the order sent; every channel's send
         time lies within the flush on time.monotonic(); and the 5 vehicles' times are
         one (their 15 datagrams were one sendmmsg, MSIO_SEND_BATCH = 32 a call: the shared socket's
         rows one run despite the udpin channel's between them)."""
    vehicles = {ch: UdpVehicleEndpoint(0) for ch in (11, 12, 13, 14, 15)}
    port = _free_port()
    endpoints = {ch: v.address for ch, v in vehicles.items()}
    endpoints[20] = ("127.0.0.1", port, LISTEN)
    (client,) = local_sockets(1)
    link = UdpLink(RealClock(), endpoints)
    try:
        client.sendto(b"hello", ("127.0.0.1", port))
        assert _wait_for(link, 1) == [(20, b"hello")]
        order = [11, 20, 12, 13, 14, 15]
        link.cork()
        for r in range(3):
            for ch in order:
                link.send(ch, b"%d:%d" % (ch, r))
        t0 = time.monotonic()
        link.flush()
        t1 = time.monotonic()
        for ch, v in vehicles.items():
            assert [v.recv(1.0) for _ in range(3)] == [b"%d:%d" % (ch, r) for r in range(3)]
            assert v.recv(0.0) is None
        client.settimeout(1.0)
        assert [client.recv(100) for _ in range(3)] == [b"20:%d" % r for r in range(3)]
        times = link.sent_times(order)
        assert np.all((times >= t0) & (times <= t1))
        assert len(set(link.sent_times(list(vehicles)).tolist())) == 1
    finally:
        link.close()
        client.close()
        for v in vehicles.values():
            v.close()


def test_two_channels_given_one_vehicle_address_keep_a_socket_each():
    """GIVEN a link where channels 5 and 6 are both given vehicle A's address (a misconfiguration)
         and channels 1 and 2 vehicles B and C
    WHEN the link sends on 5, 6, 1 and 2 and every vehicle answers (A answers both of its peers,
         as a SITL vehicle does)
    THEN 5 and 6 have local addresses of their own, unlike 1 and 2's shared one; A's reply comes
         back once on each of 5 and 6 (no reply is mapped to the wrong channel), B's and C's on
         1 and 2; nothing is foreign."""
    a, b, c = (UdpVehicleEndpoint(0) for _ in range(3))
    link = UdpLink(RealClock(), {5: a.address, 6: a.address, 1: b.address, 2: c.address})
    try:
        local = link.local_addresses
        assert local[1] == local[2] and len({local[5], local[6], local[1]}) == 3
        for ch in (5, 6, 1, 2):
            link.send(ch, b"to%d" % ch)
        assert sorted(a.recv(1.0) for _ in range(2)) == [b"to5", b"to6"]
        assert b.recv(1.0) == b"to1" and c.recv(1.0) == b"to2"
        for v, name in ((a, b"A"), (b, b"B"), (c, b"C")):
            v.send(name)
        got = _wait_for(link, 4)
        assert sorted(got) == [(1, b"B"), (2, b"C"), (5, b"A"), (6, b"A")]
        assert link.stats.foreign == 0
    finally:
        link.close()
        for v in (a, b, c):
            v.close()


def test_a_flush_of_100_vehicles_is_stamped_per_sendmmsg_of_32_in_the_order_sent():
    """GIVEN a link to 100 vehicles that listen (local sockets), corked, one datagram each
    WHEN the link flushes
    THEN every vehicle gets its datagram; the send times, in the order sent, never go back, lie
         within the flush, and take 4 values, one a sendmmsg of 32 (a datagram's stamp is its
         call's return, so at most 32 datagrams late, not the end of all 100)."""
    peers = local_sockets(100)
    chs = list(range(1, 101))
    link = UdpLink(RealClock(), {ch: p.getsockname() for ch, p in zip(chs, peers)})
    try:
        link.cork()
        for ch in chs:
            link.send(ch, b"sp%03d" % ch)
        t0 = time.monotonic()
        link.flush()
        t1 = time.monotonic()
        for ch, p in zip(chs, peers):
            p.settimeout(1.0)
            assert p.recvfrom(100) == (b"sp%03d" % ch, link.local_addresses[ch])
        times = link.sent_times(chs)
        assert np.all(np.diff(times) >= 0) and times[0] >= t0 and times[-1] <= t1
        assert [len(set(times[k:k + 32].tolist())) for k in range(0, 100, 32)] == [1, 1, 1, 1]
        assert len(set(times.tolist())) == 4
    finally:
        link.close()
        for p in peers:
            p.close()
