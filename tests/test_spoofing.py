"""Spoofed telemetry without a key (issue 23, item 4): a state that would stop a vehicle's
setpoints (terminated, failsafe, disarmed in flight) is believed only when confirmed.

Without signing, anyone who can send datagrams from a vehicle's address can write its
HEARTBEATs.  What they cannot do is silence the vehicle: its own frames keep arriving in
its own sequence, so two talkers show as frames out of one another's sequence
(bridge/mavlink/telemetry.py: STREAM_SILENCE, CONFIRM_WINDOW).  A real reboot silences the
old stream, and is still noticed.

The in-process flights inject the spoofer's bytes on the loopback air exactly where the
vehicle's own come in (``medium.from_vehicle``), in virtual time; the UDP flight spoofs a
`microswarm sim` vehicle with forged source addresses (raw sockets), in real time.
"""
import os
import random
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.mavlink.telemetry import CONFIRM_WINDOW, FW_STATES, STREAM_SILENCE

from flights import FAULT_AT, fly

SPOOFED = 1                     # the vehicle whose address the spoofer sends from
EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")


def _terminated(spoofer: mavlink.MAVLink, seq: int) -> bytes:
    """A HEARTBEAT of system 1 component 1 saying terminated (disarmed), with sequence ``seq``."""
    spoofer.seq = seq % 256
    return spoofer.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0,
                                    FW_STATES.index("terminated"),
                                    mavlink.MAV_STATE_FLIGHT_TERMINATION).pack(spoofer)


@pytest.fixture(scope="module")
def spoofed(tmp_path_factory):
    """2 vehicles hover for 8 s; from FAULT_AT the spoofer, on vehicle 1's channel, sends (a)
    a burst of 40 terminated HEARTBEATs with consecutive sequence numbers far from the
    vehicle's, (b) 0.5 s later the same burst starting at the vehicle's next sequence number
    (a spoofer that sniffs the air: every frame of it lands in sequence), then (c) for 1 s a
    terminated HEARTBEAT every 10 ms, continuing its own stream, interleaved with the vehicle."""
    from flights import build_flight
    holder, seen = {}, {"seq": None}
    spoofer = mavlink.MAVLink(None, srcSystem=SPOOFED, srcComponent=1)

    def sniff(t):
        medium = holder["f"].medium
        holder["ch"] = next(v.channel for v in holder["f"].cfg.vehicles if v.sysid == SPOOFED)
        send = medium.from_vehicle

        def from_vehicle(channel, data, now):      # the spoofer reads the vehicle's sequence off the air
            if channel == holder["ch"] and len(data) > 4 and data[0] == 0xFD:
                seen["seq"] = data[4]
            send(channel, data, now)
        medium.from_vehicle = from_vehicle
        holder["send"] = send

    def burst(start):
        def act(t):
            first = (seen["seq"] + 1) if start is None else start
            holder["send"](holder["ch"], b"".join(_terminated(spoofer, first + k) for k in range(40)), t)
        return act

    def steady(t):
        holder["send"](holder["ch"], _terminated(spoofer, spoofer.seq + 1), t)

    actions = [(1.0, sniff), (FAULT_AT, lambda t: burst((seen["seq"] + 128) % 256)(t)),
               (FAULT_AT + 0.5, burst(None))]
    actions += [(FAULT_AT + 1.0 + 0.01 * k, steady) for k in range(100)]
    f = build_flight(tmp_path_factory.mktemp("spoof") / "log", 2, duration=8.0, actions=actions)
    holder["f"] = f
    tm = f.sup.host.nodes[0].telemetry.vehicles
    fly(f)
    f.telemetry = {t.sysid: t for t in tm}
    return f


@pytest.mark.flight
def test_a_spoofer_without_the_key_cannot_stop_a_flying_vehicles_setpoints(spoofed):
    """GIVEN the spoofed flight (a blind burst, a sniffed burst in the vehicle's own sequence,
    1 s of interleaved spoofing, every frame saying terminated)
    WHEN the daemon reads the vehicle's telemetry
    THEN vehicle 1 flies its hover and lands like vehicle 2: no "vehicle reports" event, its
    setpoints never stop (largest gap under 30 ms), both end disarmed after a normal landing;
    the spoofed reports were seen (out of sequence, or withdrawn when the vehicle's own frames
    came between), and never believed."""
    f = spoofed
    assert not f.events(SPOOFED, "vehicle reports"), f.events(SPOOFED)
    assert not f.events(SPOOFED, "disarmed itself"), f.events(SPOOFED)
    for s in (1, 2):
        v = f.summary["vehicles"][str(s)]
        assert v["state"] == "disarmed" and v["max_setpoint_gap_s"] < 0.03, v
    assert f.summary["vehicles"]["1"]["setpoints"] > 0.9 * f.summary["vehicles"]["2"]["setpoints"]
    tm = f.telemetry[SPOOFED]
    assert tm.unconfirmed >= 40 and tm.refuted >= 1, (tm.unconfirmed, tm.refuted)
    assert f.telemetry[2].unconfirmed == 0 and f.telemetry[2].refuted == 0


@pytest.mark.flight
def test_a_real_reboot_of_a_flying_vehicle_is_still_noticed(loopback_flight):
    """GIVEN 2 vehicles hovering, and at 4.5 s vehicle 1's firmware re-initialised (fw_reset:
    a reboot; its sequence numbers start over, it is disarmed and its rotors stop)
    WHEN its new stream arrives while the old one is silent
    THEN the daemon takes the new stream and believes it disarmed: the event "the vehicle
    disarmed itself while flying" comes within STREAM_SILENCE + CONFIRM_WINDOW + 0.2 s of the
    reboot, its setpoints stop; vehicle 2 flies on and lands."""
    holder = {}

    def reboot(t):
        holder["f"].fleet.firmware.reset(0)
    f = loopback_flight(n=2, duration=6.0, actions=[(FAULT_AT, reboot)])
    holder["f"] = f
    fly(f)
    ev = f.events(1, "the vehicle disarmed itself while flying")
    assert len(ev) == 1, f.events(1)
    assert FAULT_AT < ev[0]["t"] < FAULT_AT + STREAM_SILENCE + CONFIRM_WINDOW + 0.2
    assert f.summary["vehicles"]["1"]["state"] == "disarmed"
    assert f.summary["vehicles"]["2"]["state"] == "disarmed" and not f.events(2, "disarmed itself")


# --- real UDP: `microswarm sim` and `microswarm fly`, a spoofer forging the vehicle's address ---

def _raw_udp(src: tuple, dst: tuple, payload: bytes) -> bytes:
    """An IPv4 + UDP datagram from ``src`` to ``dst`` (checksum 0: none, allowed for IPv4 UDP)."""
    udp = struct.pack("!HHHH", src[1], dst[1], 8 + len(payload), 0) + payload
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 0, 0, 64, socket.IPPROTO_UDP, 0,
                     socket.inet_aton(src[0]), socket.inet_aton(dst[0]))
    return ip + udp


class _Spoofer(threading.Thread):
    """Sniffs the loopback interface for vehicle 1's frames (its address, the daemon's and its
    sequence number) and, once the vehicle has flown a while, sends what ``plan`` says from the
    vehicle's own address (forged with a raw socket)."""

    def __init__(self, vehicle_port: int, start_after: float):
        super().__init__(daemon=True)
        self.port, self.start_after = vehicle_port, start_after
        self.sniff = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(0x0800))
        self.sniff.bind(("lo", 0))
        self.sniff.settimeout(0.2)
        self.raw = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
        self.dst, self.seq, self.frames, self.sent = None, None, 0, 0
        self.stop = threading.Event()

    def run(self):
        spoofer = mavlink.MAVLink(None, srcSystem=SPOOFED, srcComponent=1)
        first = None
        while not self.stop.is_set():
            try:
                pkt = self.sniff.recv(65535)
            except socket.timeout:
                continue
            ip = pkt[14:]
            if len(ip) < 28 or ip[9] != socket.IPPROTO_UDP:
                continue
            ihl = (ip[0] & 15) * 4
            sport, dport = struct.unpack("!HH", ip[ihl:ihl + 4])
            data = ip[ihl + 8:]
            if sport != self.port or not data or data[0] != 0xFD:
                continue
            self.dst, self.seq = (socket.inet_ntoa(ip[16:20]), dport), data[4]
            self.frames += 1
            if first is None:
                first = time.monotonic()
            if time.monotonic() - first < self.start_after or self.sent >= 3:
                continue
            src = ("127.0.0.1", self.port)
            # a burst far from its sequence, one right after it, then one more blind burst
            start = (self.seq + 1) if self.sent == 1 else (self.seq + 100)
            burst = b"".join(_terminated(spoofer, start + k) for k in range(40))
            self.raw.sendto(_raw_udp(src, self.dst, burst), self.dst)
            self.sent += 1
            time.sleep(0.3)


@pytest.mark.realtime
def test_spoofed_bursts_over_udp_leave_a_sim_vehicle_flying(tmp_path):
    """GIVEN `microswarm sim` with 1 vehicle on UDP and `microswarm fly CONFIG` hovering it
    without signing (real time, real sockets), and a spoofer on the same host that sniffs the
    loopback interface and forges datagrams from the vehicle's address
    WHEN, 3 s into the vehicle's telemetry, it sends three bursts of 40 terminated HEARTBEATs
    with consecutive sequence numbers (the issue's attack; one of them continuing the
    vehicle's sniffed sequence), 0.3 s apart
    THEN the bursts reached the daemon (its tlog holds them) and the flight ends with exit 0:
    the vehicle landed and disarmed, no "vehicle reports terminated" event, and `fly` warned at start that telemetry and commands are not
    authenticated."""
    try:
        probe = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
        probe.close()
    except PermissionError:
        pytest.skip("forging a source address needs raw sockets (CAP_NET_RAW)")
    udp, natnet = random.randrange(20000, 40000, 100), random.randrange(40000, 60000, 2)
    cfg = tmp_path / "flight.toml"
    cfg.write_text(f"[layout]\nvehicles = 1\n[daemon]\nudp_base = {udp}\n"
                   f"[mocap]\nsystem = \"optitrack\"\nhostname = \"127.0.0.1\"\nport = {natnet}\n")
    sim = subprocess.Popen([EXE, "sim", "--vehicles", "1", "--udp-base", str(udp), "--natnet-port", str(natnet)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    spoofer = _Spoofer(udp, start_after=3.0)
    spoofer.start()
    try:
        assert "NatNet" in sim.stdout.readline()
        fly = subprocess.run([EXE, "fly", str(cfg), "--duration", "5", "--headless", "--log", str(tmp_path / "log"),
                              "--socket", str(tmp_path / "ctl.sock")], capture_output=True, text=True, timeout=120)
    finally:
        spoofer.stop.set()
        spoofer.join(timeout=5)
        sim.terminate()
        sim.wait(timeout=10)
    out = fly.stdout + fly.stderr
    assert spoofer.sent == 3, (spoofer.sent, spoofer.frames)
    assert fly.returncode == 0, out[-3000:]
    assert "vehicle reports terminated" not in out and "disarmed itself" not in out, out[-3000:]
    from pymavlink import mavutil
    tlog = mavutil.mavlink_connection(str(tmp_path / "log" / "vehicle-1.tlog"), dialect="common")
    spoofs = 0
    while (m := tlog.recv_match(type="HEARTBEAT")) is not None:
        spoofs += m.get_srcSystem() == SPOOFED and m.custom_mode == FW_STATES.index("terminated")
    tlog.close()
    assert spoofs >= 100, spoofs             # the forged bursts reached the daemon (it logs what it receives)
    warnings = [line for line in fly.stderr.splitlines() if "not authenticated" in line]
    assert len(warnings) == 1, fly.stderr[-2000:]
