"""The batched UDP calls (bridge/links/batch_io) against the kernel through Python's own sockets.

The reference is the socket module: what a peer reads with ``recvfrom`` after ``SocketBatch.send``,
and what ``SocketBatch.recv`` returns after peers ``sendto``.  Payloads differ per socket and in
length, so a batch that mixes up offsets, lengths, sockets or addresses fails; nothing waits.
"""
from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from microswarm.bridge.links.batch_io import SocketBatch, host_address, network_address
from microswarm.bridge.links.udp import UdpLink, UdpVehicleEndpoint
from microswarm.clock import RealClock

from support.udp import local_sockets


def _read_all(sock, wait=1.0):
    got, end = [], time.monotonic() + wait
    sock.settimeout(0.05)
    while time.monotonic() < end:
        try:
            got.append(sock.recvfrom(70000))
        except (socket.timeout, BlockingIOError):
            if got:
                break
    return got


def test_addresses_round_trip_in_the_kernels_byte_order():
    """GIVEN addresses and ports with distinct bytes
    WHEN they are put in network order and back
    THEN they are unchanged, and the port's memory is big-endian as sockaddr_in holds it."""
    for addr in [("127.0.0.1", 14560), ("10.1.2.3", 1), ("192.168.200.17", 65535)]:
        ip, port = network_address(addr)
        assert host_address(ip, port) == addr
        assert int(port).to_bytes(2, "little") == addr[1].to_bytes(2, "big")
        assert int(ip).to_bytes(4, "little") == socket.inet_aton(addr[0])


def test_a_batch_sends_each_datagram_from_its_socket_to_its_peer():
    """GIVEN 7 local sockets and 7 peers
    WHEN one call sends payload k (k + 1 distinct bytes... up to a maximal datagram) from socket
         k % 7 to peer (3 k) % 7, 10 datagrams in all
    THEN each peer reads exactly its datagrams, whole, in order, each from the right local socket,
         and every send reports errno 0."""
    local, peers = local_sockets(7), local_sockets(7)
    batch = SocketBatch(local)
    payloads = [bytes([k]) * (k * 97 + 1) for k in range(9)] + [b"\xaa" * 65507]
    index = np.array([k % 7 for k in range(10)])
    dest = [network_address(peers[(3 * k) % 7].getsockname()) for k in range(10)]
    err = batch.send(index, np.array([a for a, _ in dest], np.uint32), np.array([p for _, p in dest], np.uint16),
                     payloads)
    assert err.tolist() == [0] * 10
    for j, peer in enumerate(peers):
        want = [(payloads[k], local[k % 7].getsockname()) for k in range(10) if (3 * k) % 7 == j]
        assert [(d, src) for d, src in _read_all(peer)] == want


def test_a_run_from_one_socket_goes_out_whole_and_a_refused_datagram_has_its_errno():
    """GIVEN one local socket and 5 peers, 150 datagrams from that socket (runs longer than a
          sendmmsg batch), two of them one byte over UDP's maximum (positions 10 and 100)
    WHEN one call sends them
    THEN those two report the errno Python's own sendto raises for the same datagram and the
         other 148 report 0; each peer reads exactly its datagrams, whole and in order."""
    (local,), peers = local_sockets(1), local_sockets(5)
    for p in peers:
        p.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    too_big = b"\x55" * 65508
    with pytest.raises(OSError) as refused:
        local.sendto(too_big, peers[0].getsockname())
    payloads = [too_big if k in (10, 100) else bytes([k % 256]) * (k + 1) for k in range(150)]
    dest = [network_address(peers[k % 5].getsockname()) for k in range(150)]
    err = SocketBatch([local]).send(np.zeros(150, np.intp), np.array([a for a, _ in dest], np.uint32),
                                    np.array([p for _, p in dest], np.uint16), payloads)
    assert err.tolist() == [refused.value.errno if k in (10, 100) else 0 for k in range(150)]
    for j, peer in enumerate(peers):
        want = [payloads[k] for k in range(150) if k % 5 == j and k not in (10, 100)]
        assert [d for d, _ in _read_all(peer)] == want


def test_each_datagram_is_stamped_when_the_kernel_took_it_on_pythons_monotonic_clock():
    """GIVEN 40 sockets each sending one datagram (a socket per vehicle: sendto each) and one
          socket sending a run of 100 (sendmmsg), every datagram 1 kB
    WHEN one call sends them all, keeping each datagram's time
    THEN every time lies between time.monotonic() before and after the call (the same clock),
         the times never go back along the items, and the first 40 are apart from each other (one
         per sendto: stamped after each send, not once for the call)."""
    local, peers = local_sockets(41), local_sockets(1)
    peers[0].setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    ip, port = network_address(peers[0].getsockname())
    n = 140
    index = np.array(list(range(40)) + [40] * 100)
    data = bytes(range(256)) * 4 * n
    times = np.full(n, np.nan)
    before = time.monotonic()
    err = SocketBatch(local).send_arrays(index, np.full(n, ip, np.uint32), np.full(n, port, np.uint16), data,
                                          np.arange(n) * 1024, np.full(n, 1024), times)
    after = time.monotonic()
    assert err.tolist() == [0] * n
    assert (times >= before).all() and (times <= after).all()
    assert (np.diff(times) >= 0).all()
    assert len(np.unique(times[:40])) > 20
    with pytest.raises(ValueError):
        SocketBatch(local).send_arrays(index, np.full(n, ip, np.uint32), np.full(n, port, np.uint16), data,
                                       np.arange(n) * 1024, np.full(n, 1024), np.zeros(n, np.float32))


def test_a_batch_reads_what_waits_with_its_source_and_a_flood_is_bounded_per_call():
    """GIVEN 5 local sockets; peer j sends 2 datagrams of distinct lengths to socket j, and one
          peer floods socket 4 with 100 more
    WHEN the batch reads with 8 rounds
    THEN it returns every datagram of sockets 0-3 whole with its source, and at most 8 of
         socket 4 (a flood cannot hold the call); the next call returns the rest of the flood."""
    local, peers = local_sockets(5), local_sockets(5)
    for j in range(5):
        for r in range(2):
            peers[j].sendto(bytes([j, r]) * (j + 3 * r + 1), local[j].getsockname())
    for r in range(100):
        peers[4].sendto(b"flood%03d" % r, local[4].getsockname())
    time.sleep(0.1)
    batch = SocketBatch(local)
    who, ip, port, data = batch.recv(rounds=8)
    got = {}
    for w, a, p, d in zip(who.tolist(), ip.tolist(), port.tolist(), data):
        got.setdefault(w, []).append((d, host_address(a, p)))
    for j in range(4):
        assert got[j] == [(bytes([j, r]) * (j + 3 * r + 1), peers[j].getsockname()) for r in range(2)]
    assert len(got[4]) == 8
    total = len(got[4])
    for _ in range(30):
        who, _, _, data = batch.recv(rounds=8)
        total += len(data)
        if not data:
            break
    assert total == 102


def test_a_refused_earlier_send_is_not_an_error_of_the_read():
    """GIVEN a local socket that sent to a port nobody listens on (the kernel queues ECONNREFUSED)
    WHEN the batch reads
    THEN it returns nothing and raises nothing; a datagram sent after that is read."""
    (local,) = local_sockets(1)
    dead = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dead.bind(("127.0.0.1", 0))
    gone = dead.getsockname()
    dead.close()
    batch = SocketBatch([local])
    ip, port = network_address(gone)
    batch.send(np.array([0]), np.array([ip], np.uint32), np.array([port], np.uint16), [b"x"])
    time.sleep(0.05)
    assert batch.recv(rounds=4)[3] == []
    (peer,) = local_sockets(1)
    peer.sendto(b"late", local.getsockname())
    time.sleep(0.05)
    assert batch.recv(rounds=4)[3] == [b"late"]


def test_a_corked_udp_link_sends_at_flush_and_counts_foreign_datagrams():
    """GIVEN a UdpLink to 3 vehicle endpoints, corked
    WHEN a frame is sent on each channel
    THEN nothing has left before flush and each endpoint has exactly its frame after; the
         vehicles' replies come back on their channels, and a datagram from a stranger to a
         channel's socket is counted as foreign and dropped."""
    eps = [UdpVehicleEndpoint(0) for _ in range(3)]
    link = UdpLink(RealClock(), {10 + k: ep.address for k, ep in enumerate(eps)})
    try:
        link.cork()
        for k in range(3):
            link.send(10 + k, b"frame%d" % k)
        time.sleep(0.05)
        assert [ep.recv(0.0) for ep in eps] == [None] * 3
        link.flush()
        assert [ep.recv(0.5) for ep in eps] == [b"frame%d" % k for k in range(3)]
        for k, ep in enumerate(eps):
            assert ep.send(b"reply%d" % k)
        stranger = local_sockets(1)[0]
        stranger.sendto(b"spoof", link.local_addresses[11])
        time.sleep(0.1)
        assert sorted(link.recv_all()) == [(10 + k, b"reply%d" % k) for k in range(3)]
        assert link.stats.foreign == 1
    finally:
        link.close()
        for ep in eps:
            ep.close()


def test_a_send_the_kernel_refuses_outright_is_an_error_after_the_rest_went():
    """GIVEN a corked UdpLink to two vehicles, one of them at a broadcast address (EACCES
          without SO_BROADCAST)
    WHEN both are flushed
    THEN the good vehicle still gets its frame and the flush raises a LinkError naming the channel."""
    from microswarm.errors import LinkError
    ep = UdpVehicleEndpoint(0)
    link = UdpLink(RealClock(), {1: ep.address, 2: ("255.255.255.255", 9)})
    try:
        link.cork()
        link.send(2, b"nope")
        link.send(1, b"yes")
        with pytest.raises(LinkError, match="channel 2"):
            link.flush()
        assert ep.recv(0.5) == b"yes"
    finally:
        link.close()
        ep.close()
