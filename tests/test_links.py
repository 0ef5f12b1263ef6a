"""UDP, serial and CAN links on real sockets, a pseudo-terminal pair and python-can's virtual bus.

Every frame here is real MAVLink v2 made by pymavlink (base station 255/190, vehicle k
as system k) and decoded by pymavlink on the other side.  The far end of each link
is a small stand-in "module"/"vehicle" written against the documented protocol, and
the serial and CAN wire formats are pinned by the example frames of the docs.
Channel numbers are deliberately not 0, 1, 2 and not equal to the vehicles' system
ids in order, so that a link that mixes up channels, indices and ids fails.
Every wait has a timeout; nothing here can hang.
"""
from __future__ import annotations

import os
import select
import socket
import struct
import time
import tty

import can
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc_slow

from microswarm.bridge.links.can_link import (DOWN, UP, CanLink, Reassembler, CanLinkStats,
                                              SegmentId, segment)
from microswarm.bridge.links.serial_link import (MAX_PAYLOAD, TYPE_DATA, TYPE_STATUS, FrameDecoder,
                                                 SerialLink, cobs_decode, cobs_encode, crc16_mcrf4xx,
                                                 encode_frame)
from microswarm.bridge.links.udp import PayloadSizeError, UdpLink, UdpVehicleEndpoint
from microswarm.clock import RealClock, VirtualClock
from microswarm.errors import LinkError

LOCALHOST = "127.0.0.1"


# --- MAVLink helpers -------------------------------------------------------------------
def gcs() -> mavlink2.MAVLink:
    return mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)


def setpoint(mav: mavlink2.MAVLink, sysid: int, thrust: float = 0.5) -> bytes:
    """A SET_ATTITUDE_TARGET frame for vehicle ``sysid``."""
    return mav.set_attitude_target_encode(1234, sysid, 1, 0b111, [1.0, 0.0, 0.0, 0.0],
                                          0.0, 0.0, 0.0, thrust).pack(mav)


def heartbeat(sysid: int) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC,
                                0, 0, mavlink2.MAV_STATE_ACTIVE).pack(mav)


def decode(data: bytes) -> list:
    """Every MAVLink message in ``data`` (a fresh parser, so no state leaks between calls)."""
    return mavlink2.MAVLink(None).parse_buffer(data) or []


def max_size_frame() -> bytes:
    """A 280-byte MAVLink v2 frame: LOGGING_DATA (255-byte payload) signed (13 bytes).

    The last data byte is non-zero, so v2 payload truncation cannot shorten it.
    """
    mav = gcs()
    mav.signing.secret_key, mav.signing.sign_outgoing = bytes(range(32)), True
    mav.signing.link_id, mav.signing.timestamp = 1, 1
    frame = mav.logging_data_encode(3, 1, 77, 249, 0, [(i % 250) + 1 for i in range(249)]).pack(mav)
    assert len(frame) == 280
    return frame


# --- UDP ---------------------------------------------------------------------------------
@pytest.fixture
def udp_pair():
    """GIVEN vehicles 5 and 2 on channels 3 and 8 (the sim contract: each binds its own port)."""
    vehicles = {3: UdpVehicleEndpoint(0), 8: UdpVehicleEndpoint(0)}
    link = UdpLink(RealClock(), {ch: v.address for ch, v in vehicles.items()})
    yield link, vehicles
    link.close()
    for v in vehicles.values():
        v.close()


def test_udp_round_trip_reaches_the_right_vehicle_and_returns_on_its_channel(udp_pair):
    """GIVEN vehicles 5 and 2 on UDP channels 3 and 8 (neither 0/1 nor equal to the system ids,
    so a link that mixes channels, indices and ids fails)
    WHEN a setpoint is sent on each channel (in reverse order) and each vehicle answers with
    a heartbeat
    THEN each vehicle decodes the setpoint addressed to its own system id, sees the channel's
    socket as its peer, and the link returns each heartbeat on that vehicle's channel; two
    frames are counted each way."""
    link, vehicles = udp_pair
    mav, sysid = gcs(), {3: 5, 8: 2}
    for ch in (8, 3):
        link.send(ch, setpoint(mav, sysid[ch]))
    for ch, vehicle in vehicles.items():
        [msg] = decode(vehicle.recv(1.0))
        assert msg.get_type() == "SET_ATTITUDE_TARGET" and msg.target_system == sysid[ch]
        assert vehicle.peer == link.local_addresses[ch]     # replies go to the channel's socket
        assert vehicle.send(heartbeat(sysid[ch]))
    got = {}
    for _ in range(2):
        ch, data = link.recv(1.0)
        got[ch] = decode(data)[0].get_srcSystem()
    assert got == sysid
    assert link.stats.frames_sent == 2 and link.stats.frames_received == 2


def test_udp_datagram_from_unexpected_source_is_counted_and_dropped(udp_pair):
    """GIVEN the UDP pair and a stranger socket that sends a heartbeat to channel 3's socket
    before the vehicle's own reply arrives
    WHEN the link receives
    THEN it skips the stranger's datagram and returns vehicle 5's heartbeat on channel 3; the
    stranger is counted once in ``stats.foreign`` and nothing else is left to read."""
    link, vehicles = udp_pair
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.bind((LOCALHOST, 0))
        stranger.sendto(heartbeat(66), link.local_addresses[3])
        link.send(3, setpoint(gcs(), 5))
        vehicles[3].recv(1.0)
        vehicles[3].send(heartbeat(5))
        ch, data = link.recv(1.0)    # the stranger's datagram came first and is skipped
    assert ch == 3 and decode(data)[0].get_srcSystem() == 5
    assert link.stats.foreign == 1 and link.recv(0.0) is None


def test_udp_timeouts_are_honoured(udp_pair):
    """GIVEN the UDP pair with nothing in flight
    WHEN the link polls (timeout 0) and waits 0.1 s, and the vehicle endpoint waits 0.1 s
    THEN every call returns None, and no 0.1 s wait returns before its deadline (nor hangs:
    the upper bound is 50x the timeout)."""
    link, vehicles = udp_pair
    assert link.recv(0.0) is None
    # A timeout never returns before its deadline: a lower bound holds on any machine.  The
    # upper bound is 50x the timeout, only to catch a wait that ignores it (a loaded machine
    # adds tens of milliseconds, not seconds).
    t0 = time.monotonic()
    assert link.recv(0.1) is None
    assert 0.1 <= time.monotonic() - t0 < 5.0
    t0 = time.monotonic()
    assert vehicles[3].recv(0.1) is None
    assert 0.1 <= time.monotonic() - t0 < 5.0


def test_udp_burst_arrives_in_order():
    """GIVEN a link with a 1 MiB receive buffer (500 ATTITUDE datagrams overflow the 208 KiB
    default)
    WHEN the vehicle sends the 500 datagrams back to back before the link reads any
    THEN the link returns all of them, in sending order (time_boot_ms 0..499), none dropped."""
    with UdpVehicleEndpoint(0) as vehicle, \
            UdpLink(RealClock(), {8: vehicle.address}, rcvbuf=1 << 20) as link:
        link.send(8, setpoint(gcs(), 2))
        vehicle.recv(1.0)
        mav = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
        for i in range(500):
            vehicle.send(mav.attitude_encode(i, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(mav))
        times = [decode(item[1])[0].time_boot_ms for item in iter(lambda: link.recv(0.5), None)]
    assert times == list(range(500)) and link.stats.dropped_rx == 0


def test_udp_receive_queue_is_bounded_and_its_drops_are_counted():
    """GIVEN a link with a 4 KiB receive buffer, too small for 2000 heartbeats
    WHEN the vehicle sends 2000 heartbeats before the link reads
    THEN some are dropped (the bound is real) and every one of the 2000 is either received or
    counted in ``stats.dropped_rx`` (nothing vanishes uncounted)."""
    with UdpVehicleEndpoint(0) as vehicle, \
            UdpLink(RealClock(), {1: vehicle.address}, rcvbuf=4096) as link:
        link.send(1, setpoint(gcs(), 1))
        vehicle.recv(1.0)
        for _ in range(2000):
            vehicle.send(heartbeat(1))
        received = len([item for item in iter(lambda: link.recv(0.2), None)])
    assert link.stats.dropped_rx > 0                     # the bound is real ...
    assert received + link.stats.dropped_rx == 2000      # ... and nothing vanishes uncounted


def test_a_vehicle_endpoint_serves_every_recent_peer_not_just_the_last(monkeypatch):
    """GIVEN a vehicle endpoint heard from by the daemon's link and then by a ground station
    (two sockets, the ground station last), as a SITL vehicle is
    WHEN the vehicle sends; then, PEER_TIMEOUT later, only the ground station has spoken
    again and the vehicle sends; then 12 more peers speak
    THEN both the daemon and the ground station get the first datagram (a vehicle that
    answered only its last sender took the daemon's replies away: "link lost" six times in
    6 s); after the timeout only the ground station gets it; with 12 more the vehicle answers
    at most MAX_PEERS at once, the most recent."""
    import socket as socket_mod
    from microswarm.bridge.links import udp as udp_mod
    clock = {"t": 1000.0}
    monkeypatch.setattr(udp_mod.time, "monotonic", lambda: clock["t"])
    with UdpVehicleEndpoint(0) as vehicle:
        peers = [socket_mod.socket(socket_mod.AF_INET, socket_mod.SOCK_DGRAM) for _ in range(14)]
        try:
            for p in peers:
                p.bind(("127.0.0.1", 0))
                p.settimeout(1.0)
            daemon, gcs_sock = peers[0], peers[1]
            daemon.sendto(b"from daemon", vehicle.address)
            assert vehicle.recv(1.0) == b"from daemon"
            gcs_sock.sendto(b"from gcs", vehicle.address)
            assert vehicle.recv(1.0) == b"from gcs"
            assert vehicle.send(b"telemetry 1")
            assert daemon.recv(100) == b"telemetry 1" and gcs_sock.recv(100) == b"telemetry 1"
            clock["t"] += udp_mod.PEER_TIMEOUT + 0.1
            gcs_sock.sendto(b"again", vehicle.address)
            assert vehicle.recv(1.0) == b"again"
            vehicle.send(b"telemetry 2")
            assert gcs_sock.recv(100) == b"telemetry 2"
            daemon.settimeout(0.2)
            with pytest.raises(socket_mod.timeout):
                daemon.recv(100)
            for p in peers[2:]:
                p.sendto(b"hello", vehicle.address)
                assert vehicle.recv(1.0) == b"hello"
            assert len(vehicle.peers) == udp_mod.MAX_PEERS and vehicle.peer == peers[-1].getsockname()
            assert set(vehicle.peers) == {p.getsockname() for p in peers[-udp_mod.MAX_PEERS:]}
        finally:
            for p in peers:
                p.close()


def test_udp_errors_are_typed():
    """GIVEN a vehicle endpoint with no peer yet and a link to it on channel 1
    WHEN the endpoint sends, and the link sends on an unknown channel, sends empty data, is
    closed and then used, and a second endpoint binds the taken port
    THEN the endpoint's send returns False and counts one ``dropped_tx``; the link raises
    LinkError for the unknown channel, for use after close and for the taken port, and
    PayloadSizeError for empty data."""
    with UdpVehicleEndpoint(0) as vehicle:
        assert vehicle.send(b"x") is False and vehicle.stats.dropped_tx == 1   # nobody to answer yet
        link = UdpLink(RealClock(), {1: vehicle.address})
        with pytest.raises(LinkError):
            link.send(2, b"x")                   # no such channel
        with pytest.raises(PayloadSizeError):
            link.send(1, b"")
        with link:
            pass
        with pytest.raises(LinkError):
            link.recv(0.0)
        with pytest.raises(LinkError):
            link.send(1, b"x")
        with pytest.raises(LinkError):
            UdpVehicleEndpoint(vehicle.address[1])    # the port is taken


def test_udp_in_virtual_time_polls_instead_of_blocking():
    """GIVEN a UDP link on a VirtualClock (no thread may block on a clock that only moves when
    advanced)
    WHEN it is asked to receive with a 30 s timeout and nothing in flight
    THEN it returns None at once: well before 30 s of wall time (a blocking wait would take
    all of them)."""
    with UdpVehicleEndpoint(0) as vehicle, UdpLink(VirtualClock(), {1: vehicle.address}) as link:
        t0 = time.monotonic()
        assert link.recv(30.0) is None
        # a blocking recv would take the 30 s; a poll takes microseconds, so half of it
        # cannot flake on a loaded machine
        assert time.monotonic() - t0 < 15.0


# --- serial over a pseudo-terminal pair --------------------------------------------------
class PtyModule:
    """The radio module's side of the serial protocol, on the master end of a pty."""

    def __init__(self) -> None:
        self.fd, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave            # kept open so the pty survives until the link opens it
        self.decoder = FrameDecoder()
        self.seq = 0

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            select.select([], [self.fd], [], 1.0)
            view = view[os.write(self.fd, view):]

    def send(self, channel: int, payload: bytes, frame_type: int = TYPE_DATA) -> bytes:
        wire = encode_frame(frame_type, channel, self.seq, payload)
        self.seq = (self.seq + 1) & 0xFF
        self.write(wire)
        return wire

    def frames(self, count: int, timeout: float = 1.0) -> list:
        """The next ``count`` valid frames from the bridge (fewer if ``timeout`` [s] runs out)."""
        deadline, out = time.monotonic() + timeout, []
        while len(out) < count and (left := deadline - time.monotonic()) > 0:
            if select.select([self.fd], [], [], left)[0]:
                out += self.decoder.feed(os.read(self.fd, 4096))
        return out

    def close(self) -> None:
        for fd in (self.fd, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture
def serial_pair():
    module = PtyModule()
    link = SerialLink(RealClock(), module.path, baudrate=921600)
    yield link, module
    link.close()
    module.close()


def test_serial_wire_format_matches_the_documented_example():
    """GIVEN docs/radio-serial.md's example: heartbeat(3) as data on channel 3 with sequence 0x2A
    WHEN the frame is encoded
    THEN the heartbeat bytes equal pymavlink's, the wire frame matches the documented bytes
    exactly, its CRC equals pymavlink's x25 CRC of the body, and the CRC-16/MCRF4XX check value
    of "123456789" is 0x6F91."""
    hb = bytes.fromhex("fd090000000301000000000000000200000403d25a")   # heartbeat(3)
    assert hb == heartbeat(3)
    assert decode(hb)[0].get_type() == "HEARTBEAT"
    wire = encode_frame(TYPE_DATA, 3, 0x2A, hb)
    assert wire.hex(" ") == ("00 06 01 03 2a fd 09 01 01 03 03 01 01 01 01 01 01 01 02 02 "
                             "01 07 04 03 d2 5a 28 e8 00")
    body = cobs_decode(wire[1:-1])
    assert x25crc_slow(body[:-2]).crc == struct.unpack("<H", body[-2:])[0]
    assert crc16_mcrf4xx(b"123456789") == 0x6F91 == x25crc_slow(b"123456789").crc


def test_cobs_edge_cases_round_trip():
    # 254 non-zero bytes fill one block exactly; 255 need a second; zeros at both ends
    """GIVEN inputs at COBS's edges: single and double zeros, 254 non-zero bytes (one block
    exactly), 255 (a second block), zeros at both ends of a long zero run, and random bytes
    WHEN each is encoded and decoded
    THEN the encoding contains no zero and decodes to the input, and 254 non-zero bytes encode
    to 255 bytes (canonical: no spare trailing block)."""
    for data in (b"\0", b"\0\0", bytes(range(1, 255)), bytes(range(1, 256)),
                 b"\0" + bytes(600) + b"\1", os.urandom(517)):
        enc = cobs_encode(data)
        assert 0 not in enc and cobs_decode(enc) == data
    assert len(cobs_encode(bytes(range(1, 255)))) == 255      # canonical: no spare trailing block


def test_serial_round_trip_of_real_mavlink(serial_pair):
    """GIVEN a serial link at 921600 baud on a pseudo-terminal and a module on its master end
    WHEN the link sends setpoints for vehicles 7 and 2 on channels 4 and 9, and the module
    answers with two heartbeats in one frame on channel 9 and one on channel 4
    THEN the module reads data frames on channels 4 and 9 with sequence numbers 0 and 1 and
    the right target and thrust, and the link returns both heartbeats of channel 9 in one
    item, then channel 4's; no frame is malformed and no sequence gap is counted."""
    link, module = serial_pair
    mav = gcs()
    link.send(4, setpoint(mav, 7, thrust=0.25))
    link.send(9, setpoint(mav, 2, thrust=0.75))
    frames = module.frames(2)
    assert [(f.type, f.channel, f.seq) for f in frames] == [(TYPE_DATA, 4, 0), (TYPE_DATA, 9, 1)]
    msgs = [decode(f.payload)[0] for f in frames]
    assert [(m.target_system, m.thrust) for m in msgs] == [(7, 0.25), (2, 0.75)]
    module.send(9, heartbeat(2) + heartbeat(2))       # two telemetry frames in one slot
    module.send(4, heartbeat(7))
    ch, data = link.recv(1.0)
    assert ch == 9 and [m.get_srcSystem() for m in decode(data)] == [2, 2]
    ch, data = link.recv(1.0)
    assert ch == 4 and decode(data)[0].get_type() == "HEARTBEAT"
    assert link.stats.malformed == 0 and link.stats.seq_gaps == 0


def test_serial_survives_garbage_split_writes_and_a_bad_crc(serial_pair):
    """GIVEN line noise without a zero (one malformed chunk), noise with zeros in it (two), a
    zero-free run longer than any frame (one), a frame with a flipped CRC bit (one), among
    three valid heartbeats of which the last is written one byte at a time
    WHEN the link receives between the writes (polling while the last frame is partial)
    THEN it returns exactly the two frames with good CRCs, in order, counts five malformed
    (and dropped) chunks, and one sequence gap: the bad-CRC frame's sequence number 1."""
    link, module = serial_pair
    good = [heartbeat(k) for k in (1, 2, 3)]
    module.write(b"\x55\xaa\x13\x37")                  # noise without a zero: one malformed
    module.send(1, good[0])
    module.write(b"\x13\x37\x00\xff\x00" + bytes(range(1, 256)) * 3)   # two, and a long run: one
    # a frame whose CRC is wrong (one), and a valid frame written one byte at a time
    body = bytes((TYPE_DATA, 2, module.seq)) + good[1]
    module.write(b"\0" + cobs_encode(body + struct.pack("<H", crc16_mcrf4xx(body) ^ 0x0100)) + b"\0")
    module.seq += 1
    wire = encode_frame(TYPE_DATA, 3, module.seq, good[2])
    got = [link.recv(1.0)]
    for i in range(len(wire)):
        module.write(wire[i:i + 1])
        item = link.recv(0.01)        # partial reads in between
        if item is not None:
            got.append(item)
    assert got == [(1, good[0]), (3, good[2])]
    assert link.stats.malformed == 5 and link.stats.dropped_rx == 5
    assert link.stats.seq_gaps == 1   # the frame with the bad CRC used sequence number 1


def test_serial_counts_unknown_types_seq_gaps_and_reads_module_status(serial_pair):
    """GIVEN a module that sends a status frame (rx_errors 2, superseded 3), a frame of unknown
    type 0x7E, then a heartbeat with sequence 10 after 0 and 1
    WHEN the link receives
    THEN it returns only the heartbeat, takes the module status from the status frame,
    counts one unknown type (dropped) and 8 sequence gaps (2..9 never arrived)."""
    link, module = serial_pair
    module.send(0, struct.pack("<5I", 1000, 50, 2, 3, 1), frame_type=TYPE_STATUS)
    module.send(1, b"\x99", frame_type=0x7E)
    module.seq = 10
    module.send(5, heartbeat(5))
    assert link.recv(1.0) == (5, heartbeat(5))
    assert link.module_status.rx_errors == 2 and link.module_status.superseded == 3
    assert link.stats.unknown_type == 1 and link.stats.dropped_rx == 1
    assert link.stats.seq_gaps == 8   # 2..9 never arrived


def test_serial_timeouts_are_honoured_even_with_a_partial_frame_pending(serial_pair):
    """GIVEN a serial link with nothing in flight, then with a frame missing its last 5 bytes
    WHEN the link polls, then waits 0.1 s with the partial frame pending
    THEN both return None, and the wait does not return before its deadline (nor hang: 50x)."""
    link, module = serial_pair
    assert link.recv(0.0) is None
    module.write(encode_frame(TYPE_DATA, 1, 0, heartbeat(1))[:-5])
    t0 = time.monotonic()
    assert link.recv(0.1) is None
    assert 0.1 <= time.monotonic() - t0 < 5.0    # never early; 50x: only a wait that ignores it


def test_serial_burst_and_bounded_queue():
    """GIVEN a serial link with a queue limit of 8 frames and 40 heartbeats written at once
    WHEN the link is read after the burst has arrived, and then the same 40 are sent again
    and read four at a time as they come
    THEN the burst overflows the queue: every frame is either received or counted in
    ``dropped_rx`` and the received ones are the oldest, in order; read as they come, all 40
    arrive in order with nothing dropped."""
    module = PtyModule()
    with SerialLink(RealClock(), module.path, queue_limit=8) as link:
        frames = [heartbeat(1 + i % 5) for i in range(40)]
        module.write(b"".join(encode_frame(TYPE_DATA, 6, i, f) for i, f in enumerate(frames)))
        time.sleep(0.05)
        got = [item for item in iter(lambda: link.recv(0.2), None)]
        assert link.stats.dropped_rx > 0 and len(got) + link.stats.dropped_rx == 40
        assert got == [(6, f) for f in frames[:len(got)]]    # oldest kept, in order
        # the same burst, read as it comes, loses nothing
        link.stats.dropped_rx = 0
        for i, f in enumerate(frames):
            module.send(6, f)
            if i % 4 == 3:
                got = [link.recv(0.5) for _ in range(4)]
                assert got == [(6, g) for g in frames[i - 3:i + 1]]
        assert link.stats.dropped_rx == 0
    module.close()


def test_serial_errors_are_typed(serial_pair):
    """GIVEN a serial link on a pseudo-terminal
    WHEN it sends one byte more than MAX_PAYLOAD and exactly MAX_PAYLOAD, then the module is
    unplugged, the link is closed, and a link is opened on a missing device
    THEN the oversized payload raises PayloadSizeError and the largest one arrives whole; a
    receive after the unplug, a send after close and the missing device raise LinkError."""
    link, module = serial_pair
    with pytest.raises(PayloadSizeError):
        link.send(1, bytes(MAX_PAYLOAD + 1))
    link.send(1, bytes(MAX_PAYLOAD))              # the largest frame goes
    assert len(module.frames(1)[0].payload) == MAX_PAYLOAD
    module.close()                                # the module is unplugged
    with pytest.raises(LinkError):
        link.recv(0.5)
    link.close()
    with pytest.raises(LinkError):
        link.send(1, b"x")
    with pytest.raises(LinkError):
        SerialLink(RealClock(), "/dev/no-such-tty")


# --- CAN on python-can's virtual bus -----------------------------------------------------
class CanModule:
    """Radio module ``module`` on the bus: reassembles downlink, segments telemetry."""

    def __init__(self, channel: str, module: int) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.module, self.seq = module, {}
        self.stats = CanLinkStats()
        self.reasm = Reassembler(RealClock(), self.stats)

    def frames_for(self, channel: int, data: bytes) -> list[can.Message]:
        seq = self.seq.get(channel, 0)
        self.seq[channel] = (seq + 1) & 0x3F
        return segment(UP, self.module, channel, seq, data)

    def send(self, channel: int, data: bytes) -> None:
        for msg in self.frames_for(channel, data):
            self.bus.send(msg)

    def recv(self, timeout: float = 1.0) -> tuple[int, bytes] | None:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is None:
                return None
            sid = SegmentId.unpack(msg.arbitration_id)
            if sid.direction == DOWN and sid.module == self.module:
                item = self.reasm.feed(msg)
                if item is not None:
                    return item
        return None


@pytest.fixture
def can_pair(request):
    channel = f"test-{request.node.name}"
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    module = CanModule(channel, module=5)
    link = CanLink(RealClock(), bus, module_id=5)
    yield link, module, channel
    link.close()
    bus.shutdown()
    module.bus.shutdown()


def test_can_identifier_layout_matches_the_documented_example():
    """GIVEN docs/radio-can.md's example: module 5, channel 3, MSGSEQ 9, segment 2 of 3 (last),
    uplink, and heartbeat(3) (21 bytes) segmented with the same fields
    WHEN the identifier is packed and unpacked and the heartbeat segmented up and down
    THEN the identifier is 0x12819212 with the documented bit fields and unpacks to the same
    fields; the three segments (8 + 8 + 5 bytes) have the documented extended identifiers and
    bytes, and the same first segment downlink differs only in the direction bit."""
    sid = SegmentId(UP, 5, 3, 9, 2, False, True)
    assert sid.pack() == 0x12819212 and SegmentId.unpack(0x12819212) == sid
    assert f"{sid.pack():029b}" == "1" "00101" "00000011" "001001" "000010" "0" "1" "0"
    frames = segment(UP, 5, 3, 9, heartbeat(3))     # 21 bytes: 8 + 8 + 5
    assert [f"{m.arbitration_id:08x}" for m in frames] == ["12819204", "12819208", "12819212"]
    assert [m.data.hex(" ") for m in frames] == ["fd 09 00 00 00 03 01 00", "00 00 00 00 00 00 02 00",
                                                 "00 04 03 d2 5a"]
    assert all(m.is_extended_id for m in frames)
    down = segment(DOWN, 5, 3, 9, heartbeat(3))[0]   # the same segment bridge -> module
    assert down.arbitration_id == 0x02819204


def test_can_round_trip_of_a_max_size_frame(can_pair):
    """GIVEN a 280-byte signed MAVLink frame: exactly 35 full segments, so a length derived
    wrongly from the last DLC would show
    WHEN the link sends it (watched by a sniffer on the bus) and the module sends it back
    THEN the bus carries exactly 35 segments of DLC 8, indices 0..34, FIRST only on the first
    and LAST only on the last; the module reassembles the frame, whose signature checks; and
    the link returns the module's copy on channel 2."""
    link, module, channel = can_pair
    frame = max_size_frame()
    with can.Bus(interface="virtual", channel=channel) as sniffer:
        link.send(2, frame)
        raw = [sniffer.recv(1.0) for _ in range(35)]
        assert sniffer.recv(0.0) is None
    sids = [SegmentId.unpack(m.arbitration_id) for m in raw]
    assert [s.index for s in sids] == list(range(35)) and [m.dlc for m in raw] == [8] * 35
    assert [s.first for s in sids] == [True] + [False] * 34
    assert [s.last for s in sids] == [False] * 34 + [True]
    ch, data = module.recv()
    assert ch == 2 and data == frame
    rx = mavlink2.MAVLink(None)
    rx.signing.secret_key = bytes(range(32))           # the signature is checked, too
    [msg] = rx.parse_buffer(data)
    assert msg.get_type() == "LOGGING_DATA" and list(msg.data)[-1] == 249
    module.send(2, frame)
    assert link.recv(1.0) == (2, frame)


def test_can_interleaved_channels_reassemble_separately(can_pair):
    """GIVEN a module that interleaves the segments of a message on channel 1 and of a 280-byte
    message on channel 2 (reassembly keyed by module only would break both)
    WHEN the link receives
    THEN both messages arrive whole on their channels, with nothing out of order or lost."""
    link, module, _ = can_pair
    a, b = heartbeat(1) + setpoint(gcs(), 1), max_size_frame()
    fa, fb = module.frames_for(1, a), module.frames_for(2, b)
    for i in range(max(len(fa), len(fb))):
        for frames in (fb, fa):
            if i < len(frames):
                module.bus.send(frames[i])
    got = [link.recv(1.0), link.recv(1.0)]
    assert sorted(got) == [(1, a), (2, b)]
    assert link.stats.out_of_order == 0 and link.stats.lost_messages == 0


def test_can_several_modules_on_one_bus(can_pair):
    """GIVEN modules 5 and 9 and their links on one bus, both using channel 1
    WHEN each link sends a setpoint and each module a heartbeat
    THEN each module receives only its link's setpoint (target 11 or 12), each link only its
    module's heartbeat, and nothing else is left for either link."""
    link5, module5, channel = can_pair
    module9 = CanModule(channel, module=9)
    with can.Bus(interface="virtual", channel=channel) as bus9:
        link9 = CanLink(RealClock(), bus9, module_id=9)
        link5.send(1, setpoint(gcs(), 11))
        link9.send(1, setpoint(gcs(), 12))            # same channel number, other module
        assert decode(module5.recv()[1])[0].target_system == 11
        assert decode(module9.recv()[1])[0].target_system == 12
        module9.send(1, heartbeat(12))
        module5.send(1, heartbeat(11))
        assert decode(link5.recv(1.0)[1])[0].get_srcSystem() == 11
        assert decode(link9.recv(1.0)[1])[0].get_srcSystem() == 12
        assert link5.recv(0.05) is None and link9.recv(0.05) is None
        module9.bus.shutdown()


def test_can_lost_reordered_duplicated_and_malformed_segments():
    """GIVEN a reassembler on a VirtualClock with a 20 ms timeout and 3-segment messages (8 + 8 +
    4 bytes), one fault per message: a lost middle segment, a duplicate, a reorder, a missing
    LAST, a pause of 30 ms, a MSGSEQ jump from 5 to 9, and four malformed frames (reserved bit,
    short non-last segment, FIRST with index 1, remote frame)
    WHEN the segments are fed one by one
    THEN only the whole messages (and the duplicated one, once) are delivered, and each fault
    is counted exactly where docs/radio-can.md puts it (out_of_order, duplicates,
    lost_messages, timeouts, seq_gaps 3, malformed 4), with dropped_rx = lost + malformed."""
    clock, stats = VirtualClock(), CanLinkStats()
    reasm = Reassembler(clock, stats, timeout=0.02)
    msg = bytes(range(1, 21))                              # 3 segments: 8 + 8 + 4

    def frames(seq):
        return segment(UP, 5, 3, seq, msg)

    def feed(seq_frames):
        return [r for f in seq_frames if (r := reasm.feed(f)) is not None]

    f = frames(0)
    assert feed([f[0], f[2]]) == [] and stats.out_of_order == 1 and stats.lost_messages == 1
    f = frames(1)
    assert feed([f[0], f[1], f[1], f[2]]) == [(3, msg)] and stats.duplicates == 1
    f = frames(2)
    assert feed([f[1], f[0], f[1], f[2]]) == [(3, msg)] and stats.out_of_order == 2
    f, g = frames(3), frames(4)
    assert feed([f[0], f[1], g[0], g[1], g[2]]) == [(3, msg)]   # 3 lost its LAST
    assert stats.lost_messages == 2
    f = frames(5)
    feed(f[:2])
    clock.advance(0.03)                                    # a pause longer than the timeout
    assert feed(f[2:]) == [] and stats.timeouts == 1 and stats.lost_messages == 3
    assert feed(frames(9)) == [(3, msg)] and stats.seq_gaps == 3   # 6, 7, 8 never seen
    bad = [can.Message(arbitration_id=frames(10)[0].arbitration_id | 1, data=msg[:8]),   # reserved
           can.Message(arbitration_id=frames(10)[0].arbitration_id, data=msg[:5]),       # short
           can.Message(arbitration_id=SegmentId(UP, 5, 3, 10, 1, True, False).pack(),    # FIRST on 1
                       data=msg[:8]),
           can.Message(arbitration_id=frames(10)[0].arbitration_id, is_remote_frame=True)]
    assert feed(bad) == [] and stats.malformed == 4
    assert stats.dropped_rx == stats.lost_messages + stats.malformed


def test_can_pauses_are_measured_on_arrival_stamps_not_on_the_readers_clock():
    """GIVEN a reassembler with a 20 ms timeout on a VirtualClock, and 3-segment messages whose
    frames carry arrival stamps (as SocketCAN's and the virtual bus's do)
    WHEN message A's segments arrived 1 ms apart but are read with the reader's clock jumping
    50 ms between them (a descheduled reader), and message B's segments arrived 30 ms apart
    but are read with no time passing on the reader's clock
    THEN A is delivered whole with no timeout, and B is abandoned as a timeout (its last
    segment dropped quietly as the rest of a message given up)."""
    clock, stats = VirtualClock(), CanLinkStats()
    reasm = Reassembler(clock, stats, timeout=0.02)
    msg = bytes(range(1, 21))
    a = segment(UP, 5, 3, 0, msg)
    for i, f in enumerate(a):
        f.timestamp = 100.0 + 0.001 * i
    out = []
    for f in a:
        out.append(reasm.feed(f))
        clock.advance(0.05)
    assert out[-1] == (3, msg) and stats.timeouts == 0 and stats.lost_messages == 0
    b = segment(UP, 5, 3, 1, msg)
    for i, f in enumerate(b):
        f.timestamp = 101.0 + 0.03 * i
    assert [reasm.feed(f) for f in b] == [None, None, None]
    assert stats.timeouts == 1 and stats.lost_messages == 1


def test_can_link_counts_faults_from_the_bus_and_keeps_going(can_pair):
    """GIVEN a module that sends a 280-byte message with segment 10 missing, then a standard-id
    frame, then a heartbeat
    WHEN the link receives
    THEN it returns the heartbeat, having counted one out-of-order segment and one lost
    message (dropped once); the standard-id frame is not a message."""
    link, module, _ = can_pair
    f = module.frames_for(4, max_size_frame())
    for m in f[:10] + f[11:]:                             # segment 10 lost
        module.bus.send(m)
    module.bus.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\1"))
    module.send(4, heartbeat(4))
    assert link.recv(1.0) == (4, heartbeat(4))
    assert link.stats.out_of_order == 1 and link.stats.lost_messages == 1
    assert link.stats.dropped_rx == 1


def test_can_burst_and_timeouts(can_pair):
    """GIVEN the CAN pair with nothing in flight, then a burst of 300 ATTITUDE messages (1500
    segments) queued on the virtual bus before the first read
    WHEN the link waits 0.1 s, then a link of the same module reads the burst until a 0.2 s
    wait finds nothing
    THEN the wait returns None and not before its deadline; the burst arrives whole and in
    order (time_boot_ms 0..299), with no sequence gap and no lost message."""
    link, module, channel = can_pair
    t0 = time.monotonic()
    assert link.recv(0.1) is None
    assert 0.1 <= time.monotonic() - t0 < 5.0    # never early; 50x: only a wait that ignores it
    # The burst is read by a link of its own with the default 20 ms reassembly timeout: it
    # runs on the frames' arrival stamps (docs/radio-can.md, rule 2), so a reader descheduled
    # in the middle of a message whose segments are all queued loses nothing (on the
    # reader's clock, a loaded run lost frame 254).
    with can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as bus:
        burst = CanLink(RealClock(), bus, module_id=5)
        vehicle = mavlink2.MAVLink(None, srcSystem=6, srcComponent=1)
        for i in range(300):     # 5 segments each, all queued (unbounded) before the first read
            module.send(6, vehicle.attitude_encode(i, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(vehicle))
        times = [decode(item[1])[0].time_boot_ms for item in iter(lambda: burst.recv(0.2), None)]
        burst.close()
    assert times == list(range(300)) and burst.stats.seq_gaps == 0
    assert burst.stats.lost_messages == 0 and burst.stats.timeouts == 0


def test_can_errors_are_typed(can_pair):
    """GIVEN the CAN pair
    WHEN the link sends 513 bytes, a link is made for module 32, a link's bus is shut down
    under it, and the link is used after close
    THEN the oversized payload raises PayloadSizeError, module 32 ValueError, and receiving
    or sending on the dead bus and receiving after close raise LinkError."""
    link, module, channel = can_pair
    with pytest.raises(PayloadSizeError):
        link.send(1, bytes(513))
    with pytest.raises(ValueError):
        CanLink(RealClock(), module.bus, module_id=32)
    with can.Bus(interface="virtual", channel=channel) as bus:
        dead = CanLink(RealClock(), bus, module_id=1)
    with pytest.raises(LinkError):                        # the bus was shut down under it
        dead.recv(0.0)
    with pytest.raises(LinkError):
        dead.send(1, b"x")
    link.close()
    with pytest.raises(LinkError):
        link.recv(0.0)


def _vcan_bus():
    try:
        return can.Bus(interface="socketcan", channel="vcan0", receive_own_messages=False)
    except (can.CanError, OSError, ImportError) as e:
        pytest.skip(f"no vcan0 interface (needs the vcan kernel module: "
                    f"ip link add dev vcan0 type vcan): {e}")


def test_can_round_trip_on_linux_vcan():
    """GIVEN two sockets on Linux's vcan0 (skipped where the vcan module is absent)
    WHEN the link sends a 280-byte frame on channel 7 and the module's side sends a heartbeat
    THEN a reassembler on the module's socket rebuilds the frame on channel 7 and the link
    returns the heartbeat on channel 7."""
    bus_bridge = _vcan_bus()
    bus_module = _vcan_bus()
    try:
        link = CanLink(RealClock(), bus_bridge, module_id=3)
        frame = max_size_frame()
        link.send(7, frame)
        reasm = Reassembler(RealClock(), CanLinkStats())
        got, deadline = None, time.monotonic() + 2.0
        while got is None and time.monotonic() < deadline:
            msg = bus_module.recv(0.5)
            got = msg and reasm.feed(msg)
        assert got == (7, frame)
        for m in segment(UP, 3, 7, 0, heartbeat(7)):
            bus_module.send(m)
        assert link.recv(1.0) == (7, heartbeat(7))
    finally:
        bus_bridge.shutdown()
        bus_module.shutdown()
