"""MAVLink tools against microswarm vehicles: MAVSDK (the mavsdk package, a native binding of
the C++ library ground stations and companion computers use) as a real client of a
`microswarm sim` vehicle, over UDP, as it would reach a SITL vehicle."""
import json
import os
import socket
import subprocess
import sys

import pytest

EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")
CLIENT = os.path.join(os.path.dirname(__file__), "mavsdk_client.py")


def _free_udp_base(n: int = 1) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.realtime
def test_mavsdk_reads_a_sim_vehicle_and_every_request_is_answered_or_refused_fast():
    """GIVEN one `microswarm sim` vehicle on UDP and MAVSDK connected to it (udpout://)
    WHEN MAVSDK asks what its plugins ask: version, parameters (get, set, an out-of-range set,
    an unknown name, all of them), armed, health, landed state, arm, take-off (which the
    vehicle does not do), a mission download and an FTP listing (protocols it does not speak)
    THEN everything answers: version 0.1.0 (dev); EST_KP read, set to 0.5 and read back 0.5;
    the 1e9 set refused as VALUE_OUT_OF_RANGE and the unknown name as DOES_NOT_EXIST (it was
    a 3 s timeout); 32 parameters; not armed, armable, gyro and accelerometer fine, on the
    ground; arm succeeds and the vehicle reports armed; take-off refused as UNSUPPORTED; the
    mission and FTP calls fail (with a refusal, not a timeout) in under 1 s each, where they
    took 2.5 s and 32 s. Nothing waited for a timeout: each call but the telemetry streams'
    first values took under 1 s."""
    base = _free_udp_base()
    sim = subprocess.Popen([EXE, "sim", "--vehicles", "1", "--udp-base", str(base), "--natnet-port",
                            str(_free_udp_base()), "--duration", "120"], stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    try:
        assert "vehicles on UDP" in sim.stdout.readline()
        r = subprocess.run([sys.executable, CLIENT, f"udpout://127.0.0.1:{base}"], capture_output=True,
                           text=True, timeout=180)
    finally:
        sim.kill()
        sim.wait()
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    print(json.dumps(out))
    assert out["discovery"][1] == "ok"
    version = out["info.version"][2]
    assert (version["flight_sw_major"], version["flight_sw_minor"], version["flight_sw_patch"]) == (0, 1, 0)
    assert abs(out["param.get EST_KP"][2] - 0.3) < 1e-6 and out["param.set EST_KP 0.5"][2] == "SUCCESS"
    assert out["param.get EST_KP again"][2] == 0.5
    assert out["param.set EST_KP 1e9"][1:] == ["error", "VALUE_OUT_OF_RANGE"]
    assert out["param.get NO_SUCH"][1:] == ["error", "DOES_NOT_EXIST"]
    assert out["param.all"][2] == 32
    assert out["telemetry.armed"][2] is False
    health = out["telemetry.health"][2]
    assert health["is_armable"] and health["is_gyrometer_calibration_ok"] and health["is_accelerometer_calibration_ok"]
    assert out["telemetry.landed_state"][2] == "ON_GROUND"
    assert out["action.arm"][2] == "SUCCESS" and out["telemetry.armed after arm"][2] is True
    assert out["action.takeoff"][1:] == ["error", "UNSUPPORTED"]
    for call in ("mission.download", "ftp.list_directory"):
        seconds, kind, _ = out[call]
        assert kind == "error" and seconds < 1.0, (call, out[call])
    streams = {"discovery", "telemetry.armed", "telemetry.health", "telemetry.landed_state", "telemetry.armed after arm"}
    slow = {k: v for k, v in out.items() if k not in streams and v[0] >= 1.0}
    assert not slow, slow


class GroundStation:
    """A pymavlink ground station (system 254, component 190) on a UDP socket that talks to
    the daemon's udpin endpoint: it says hello every 0.2 s and collects what comes back."""

    def __init__(self, port: int):
        from pymavlink.dialects.v20 import common as mavlink
        self.mavlink = mavlink
        self.mav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.05)
        self.addr = ("127.0.0.1", port)
        self.msgs = []
        self._hello = 0.0

    def pump(self, seconds: float) -> None:
        import time
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if time.monotonic() >= self._hello:
                self.send(self.mav.heartbeat_encode(self.mavlink.MAV_TYPE_GCS, self.mavlink.MAV_AUTOPILOT_INVALID,
                                                    0, 0, 0))
                self._hello = time.monotonic() + 0.2
            try:
                data = self.sock.recv(1 << 17)
            except (socket.timeout, BlockingIOError):
                continue
            except ConnectionRefusedError:       # the daemon's endpoint is not up yet
                continue
            self.msgs += [(time.monotonic(), m) for m in self.rx.parse_buffer(data) or []
                          if not isinstance(m, self.mavlink.MAVLink_bad_data)]

    def send(self, msg) -> None:
        try:
            self.sock.sendto(msg.pack(self.mav), self.addr)
        except ConnectionRefusedError:
            pass

    def of(self, kind, sysid=None, since=0.0):
        return [m for t, m in self.msgs if t >= since and m.get_type() == kind
                and (sysid is None or m.get_srcSystem() == sysid)]


@pytest.mark.realtime
def test_a_ground_station_on_the_daemon_sees_every_vehicle_and_cannot_take_over(tmp_path):
    """GIVEN `microswarm fly --sim 4 --duration 6 --gcs udpin:127.0.0.1:PORT` in real time (the
    simulator process, worker processes) and a pymavlink ground station (254/190) on that port
    WHEN it listens through the flight, asks for vehicle 2's parameter list and EST_KP, tries to
    set a parameter and to open a file over MAVLink FTP (what MAVProxy tries first), sends
    vehicle 2 an arm while it flies and a take-off to 50 m (commands are off: no [signing] key,
    no `[gcs] commands`), and 50 attitude setpoints of full thrust for vehicle 3
    THEN it receives every vehicle's HEARTBEAT and ATTITUDE_QUATERNION, each vehicle's
    LOCAL_POSITION_NED (component 197) at about 1 m up, NED (z about -1) while hovering, and the
    daemon's HEARTBEAT (255/190, MAV_TYPE_GCS); vehicle 2's 32 parameters and EST_KP come back;
    the PARAM_SET is refused (PARAM_ERROR permission denied) and the FTP request NAKed, each
    from vehicle 2's daemon component (197); the arm and the take-off are denied, both from 2/1
    (the commanded component: MAVSDK takes no other ACK) to the ground station, with a
    STATUSTEXT from 2/197 saying how to enable commands; the daemon's streams (255/190 and each
    x/197) and the vehicles' own (x/1, parameters and ACKs in them) count no loss by their
    sequence numbers; the setpoints change nothing: the flight ends by itself with
    exit 0, every vehicle disarmed, no failsafe event; the summary counts the refusals and the
    dropped setpoints."""
    import time
    port = _free_udp_base()
    log = tmp_path / "log"
    fly = subprocess.Popen([EXE, "fly", "--sim", "4", "--duration", "6", "--headless", "--log", str(log),
                            "--socket", str(tmp_path / "ctl.sock"), "--gcs", f"udpin:127.0.0.1:{port}"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    gs = GroundStation(port)
    mav = gs.mavlink
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and len({m.get_srcSystem() for m in gs.of("LOCAL_POSITION_NED")
                                                     if abs(m.z + 1.0) < 0.1}) < 4:
            gs.pump(0.2)
        gs.send(gs.mav.param_request_list_encode(2, 1))
        gs.send(gs.mav.param_request_read_encode(2, 1, b"EST_KP", -1))
        gs.send(gs.mav.param_set_encode(2, 1, b"EST_KP", 9.0, mav.MAV_PARAM_TYPE_REAL32))
        ftp = bytearray(251)
        ftp[3], ftp[4], ftp[12:28] = 4, 16, b"@PARAM/param.pck"
        gs.send(gs.mav.file_transfer_protocol_encode(0, 2, 1, list(ftp)))
        t_cmd = time.monotonic()
        gs.send(gs.mav.command_long_encode(2, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        gs.pump(0.3)
        gs.send(gs.mav.command_long_encode(2, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 50.0))
        for _ in range(50):
            gs.send(gs.mav.set_attitude_target_encode(0, 3, 1, 0, [1, 0, 0, 0], 0, 0, 0, 1.0))
        gs.pump(1.0)
        out = fly.communicate(timeout=120)[0]
    finally:
        if fly.poll() is None:
            fly.kill()
        gs.sock.close()
    assert fly.returncode == 0, out[-3000:]
    for sysid in (1, 2, 3, 4):
        assert gs.of("HEARTBEAT", sysid) and gs.of("ATTITUDE_QUATERNION", sysid), sysid
        pos = gs.of("LOCAL_POSITION_NED", sysid)
        assert pos and {m.get_srcComponent() for m in pos} == {197}
    daemon = [m for m in gs.of("HEARTBEAT", 255) if m.get_srcComponent() == 190]
    assert daemon and daemon[0].type == mav.MAV_TYPE_GCS
    params = {m.param_id for m in gs.of("PARAM_VALUE", 2, since=t_cmd - 1)}
    assert len(params) == 32 and "EST_KP" in params
    assert [m.error for m in gs.of("PARAM_ERROR", 2)] == [mav.MAV_PARAM_ERROR_PERMISSION_DENIED]
    acks = [(a.command, a.result) for a in gs.of("COMMAND_ACK", 2, since=t_cmd) if a.target_system == 254]
    assert acks == [(mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_RESULT_DENIED),
                    (mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_RESULT_DENIED)], acks
    made_up = [m for kind in ("PARAM_ERROR", "FILE_TRANSFER_PROTOCOL") for m in gs.of(kind, 2)
               if m.target_system == 254]
    assert made_up and {m.get_srcComponent() for m in made_up} == {197}
    assert {a.get_srcComponent() for a in gs.of("COMMAND_ACK", 2) if a.target_system == 254} == {1}
    chunks: dict = {}
    for m in gs.of("STATUSTEXT", 2):
        if m.get_srcComponent() == 197:
            chunks.setdefault(m.id or id(m), []).append(m.text)
    texts = ["".join(c) for c in chunks.values()]
    assert 'commands from ground stations are off: set [gcs] commands = "signed" and a [signing] key_file ' \
           '(docs/trust.md)' in texts, texts
    naks = [bytes(m.payload) for m in gs.of("FILE_TRANSFER_PROTOCOL", 2)]
    assert naks and naks[0][3] == 129
    for sysid, comp in [(255, 190)] + [(s, c) for s in (1, 2, 3, 4) for c in (197, 1)]:
        seqs = [m.get_seq() for t, m in gs.msgs if (m.get_srcSystem(), m.get_srcComponent()) == (sysid, comp)]
        gaps = sum((b - a - 1) % 256 for a, b in zip(seqs, seqs[1:]))
        assert len(seqs) >= (2 if comp == 190 else 5) and gaps == 0, (sysid, comp, len(seqs), gaps)   # 1 Hz, 10 Hz
    manifest = json.loads((log / "manifest.json").read_text())
    summary = manifest["summary"]
    assert all(v["state"] == "disarmed" for v in summary["vehicles"].values())
    words = ("unseen by mocap", "link lost", "left the room", "disarming", "died", "idling", "failsafe")
    assert not [e for e in summary["events"] if any(w in e["text"] for w in words)], \
        [(round(e["t"], 2), e["source"], e["text"][:60]) for e in summary["events"]]
    assert summary["gcs"]["commands_refused_off"] == 2 and summary["gcs"]["setpoints_dropped"] == 50


@pytest.mark.parametrize("kind", ["udpout", "udpin", "tcpin"])
def test_each_endpoint_kind_reaches_its_ground_stations_both_ways(kind):
    """GIVEN a ground-station endpoint of each kind on 127.0.0.1 and a ground station the way
    each is reached (a UDP listener for udpout, as QGroundControl listens on 14550; a UDP
    sender for udpin; two TCP clients for tcpin, as MAVProxy's tcp: master)
    WHEN the endpoint sends, the ground station answers, and (tcpin) one client stops reading
    THEN the bytes arrive on both sides, each from the right peer; the endpoint counts its
    clients; a client that stops reading costs counted drops, never a blocked send."""
    import time
    from microswarm.bridge.links.gcs_endpoint import GcsEndpoint
    port = _free_udp_base()
    if kind == "udpout":
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.bind(("127.0.0.1", port))
        gcs.settimeout(1.0)
        ep = GcsEndpoint(f"udpout:127.0.0.1:{port}")
        ep.send(b"telemetry")
        data, addr = gcs.recvfrom(100)
        assert data == b"telemetry"
        gcs.sendto(b"command", addr)
        time.sleep(0.05)
        got = [d for s in ep.sockets() for _, d in ep.readable(s)]
        assert got == [b"command"]
        gcs.close()
    elif kind == "udpin":
        ep = GcsEndpoint(f"udpin:127.0.0.1:{port}")
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.settimeout(1.0)
        gcs.sendto(b"hello", ("127.0.0.1", port))
        time.sleep(0.05)
        assert [d for s in ep.sockets() for _, d in ep.readable(s)] == [b"hello"] and ep.clients == 1
        ep.send(b"telemetry")
        assert gcs.recv(100) == b"telemetry"
        gcs.close()
    else:
        ep = GcsEndpoint(f"tcpin:127.0.0.1:{port}")
        clients = [socket.create_connection(("127.0.0.1", port), timeout=1.0) for _ in range(2)]
        time.sleep(0.05)
        for s in ep.sockets():
            ep.readable(s)                       # accepts
        assert ep.clients == 2
        ep.send(b"telemetry")
        assert all(c.recv(100) == b"telemetry" for c in clients)
        clients[0].sendall(b"command")
        time.sleep(0.05)
        got = [d for s in ep.sockets() for _, d in ep.readable(s)]
        assert got == [b"command"]
        t0 = time.monotonic()
        for _ in range(2000):                    # client 1 stops reading: 16 MB offered
            ep.send(b"x" * 8192)
        assert time.monotonic() - t0 < 5.0 and ep.dropped_tx > 0
        for c in clients:
            c.close()
    ep.close()
