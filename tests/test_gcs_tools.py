"""Ground stations as their users run them, with signing on, against `microswarm fly --sim 2
--scenario idle --gcs udpin:...` in real time: MAVSDK (the mavsdk package, native; its own
frames signed on the way by a pymavlink relay, since MAVSDK cannot sign) and MAVProxy
(`signing key`), each arming a vehicle, taking it off and landing it; and the STATUSTEXT
chunks of a long event as MAVLink 2 says.

    python tests/test_gcs_tools.py PORT KEYHEX     # the MAVSDK client (prints one JSON object)
"""
import hashlib
import json
import os
import queue
import re
import socket
import subprocess
import sys
import threading
import time

import pytest

os.environ["MAVLINK20"] = "1"                 # pymavlink's mavutil speaks MAVLink 1 unless told (signing is MAVLink 2)
EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")
MAVPROXY = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
PASSPHRASE = "microswarm-fleet"               # MAVProxy's `signing key` takes one word
KEY = hashlib.sha256(PASSPHRASE.encode()).digest()
AUDIT = "operator (ground station"            # the source of a ground station's requests in the audit trail


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _fly(tmp_path, port: int) -> subprocess.Popen:
    """`fly` with the fleet's key ([gcs] commands defaults to "signed")."""
    kf = tmp_path / "fleet.key"
    fd = os.open(kf, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.write(fd, KEY.hex().encode() + b"\n")
    os.close(fd)
    (tmp_path / "flight.toml").write_text(f'[signing]\nkey_file = "{kf}"\n')
    return subprocess.Popen([EXE, "fly", str(tmp_path / "flight.toml"), "--sim", "2", "--scenario", "idle",
                             "--duration", "40", "--headless", "--log", str(tmp_path / "log"),
                             "--socket", str(tmp_path / "ctl.sock"), "--gcs", f"udpin:127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _shutdown(tmp_path, fly) -> str:
    ctl = subprocess.run([EXE, "ctl", "shutdown", "--socket", str(tmp_path / "ctl.sock")], capture_output=True,
                         text=True, timeout=10)
    assert ctl.returncode == 0, ctl.stdout + ctl.stderr
    out = fly.communicate(timeout=30)[0]
    assert fly.returncode == 0, out[-3000:]
    return out


def _audit(tmp_path) -> list[str]:
    summary = json.loads((tmp_path / "log" / "manifest.json").read_text())["summary"]
    return [e["text"] for e in summary["events"] if e["source"].startswith(AUDIT)]


# --- MAVSDK ----------------------------------------------------------------------------------
def _mavsdk_client(port: int, key: bytes) -> dict:
    """MAVSDK on a raw connection: what it sends is signed with ``key`` by pymavlink (each
    (system, component) stream its own signer, MAVSDK's sequence numbers kept) and sent to the
    daemon's port; what comes back is passed in as received.  Arms vehicle 1, takes off,
    hovers 6 s, lands; records each call's result, MAVSDK's position, armed state and texts."""
    import mavsdk
    from mavsdk.component_type import ComponentType
    from mavsdk.mavsdk import Configuration, Mavsdk
    from mavsdk.plugins.action.action import Action
    from mavsdk.plugins.telemetry.telemetry import Telemetry
    from pymavlink.dialects.v20 import common as mavlink
    mavsdk.log_subscribe(lambda *a: True)          # quiet
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    parser, signers, lock = mavlink.MAVLink(None), {}, threading.Lock()
    t0 = time.monotonic()
    out: dict = {"calls": {}, "z": [], "texts": [], "armed": []}

    def sign_and_send(data: bytes):
        with lock:
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    continue
                src = (msg.get_srcSystem(), msg.get_srcComponent())
                if src not in signers:
                    s = signers[src] = mavlink.MAVLink(None, *src)
                    s.signing.secret_key, s.signing.sign_outgoing, s.signing.link_id = key, True, 0
                    s.signing.timestamp = int((time.time() - 1420070400) * 1e5)   # 10 us since 2015 (MAVLink)
                signers[src].seq = msg.get_seq()
                try:
                    sock.sendto(msg.pack(signers[src]), ("127.0.0.1", port))
                except OSError:                    # the daemon is not listening yet
                    pass

    def receive():
        while True:
            try:
                sdk.pass_received_raw_bytes(sock.recv(65536))
            except OSError:
                time.sleep(0.05)

    sdk.subscribe_raw_bytes_to_be_sent(sign_and_send)
    sdk.add_any_connection("raw://")
    threading.Thread(target=receive, daemon=True).start()
    system = sdk.first_autopilot(timeout_s=60)
    if system is None:
        return out
    tel, action = Telemetry(system), Action(system)
    tel.subscribe_status_text(lambda st, _: out["texts"].append(st.text))
    tel.subscribe_position_velocity_ned(lambda p, _: out["z"].append([time.monotonic() - t0, -p.position.down_m]))
    tel.subscribe_armed(lambda a, _: out["armed"].append(a))

    def call(name, fn):
        t = time.monotonic()
        try:
            value, result = fn(), "SUCCESS"
        except Exception as exc:                   # MAVSDK raises ActionError with its result
            value, result = None, getattr(getattr(exc, "result", None), "name", None) or str(exc)[:200]
        out["calls"][name] = [t - t0, time.monotonic() - t0, result, value if isinstance(value, float) else None]

    call("takeoff altitude", action.get_takeoff_altitude)
    call("arm", action.arm)
    call("takeoff", action.takeoff)
    time.sleep(6.0)
    call("land", action.land)
    time.sleep(5.0)
    return out


@pytest.mark.realtime
def test_mavsdk_arms_takes_off_and_lands_a_vehicle_with_signing_on(tmp_path):
    """GIVEN `fly --sim 2 --scenario idle --gcs udpin` with a [signing] key (commands "signed")
    and MAVSDK (native, no mavsdk_server) whose frames a pymavlink relay signs with that key
    (MAVSDK has no signing of its own)
    WHEN MAVSDK calls action.arm(), action.takeoff(), waits 6 s and calls action.land()
    THEN each call succeeds (its COMMAND_ACK ACCEPTED, from the component it commanded: MAVSDK
    takes no other), the audit trail has arm, takeoff, land ok for this station and nothing
    else (a retry refused would show); MAVSDK's position shows the vehicle at MAVSDK's own
    takeoff altitude and back on the floor; MAVSDK's status_text stream has the audit texts
    whole (longer than a STATUSTEXT: MAVSDK joined the chunks); fly exits 0."""
    port = _free_port()
    fly = _fly(tmp_path, port)
    try:
        client = subprocess.run([sys.executable, __file__, str(port), KEY.hex()], capture_output=True, text=True,
                                timeout=90)
        out = json.loads(client.stdout or "{}")
        _shutdown(tmp_path, fly)
    finally:
        if fly.poll() is None:
            fly.kill()
            fly.wait()
    calls = out.get("calls", {})
    assert [calls.get(k, [0, 0, None])[2] for k in ("takeoff altitude", "arm", "takeoff", "land")] == \
        ["SUCCESS"] * 4, (calls, client.stderr[-2000:])
    altitude = calls["takeoff altitude"][3]
    hover = [z for t, z in out["z"] if calls["takeoff"][1] + 3.0 < t < calls["land"][0]]
    after = [z for t, z in out["z"] if t > calls["land"][1] + 4.0]
    assert hover and all(abs(z - altitude) < 0.15 for z in hover), (altitude, hover[::10])
    assert after and all(abs(z) < 0.1 for z in after), after
    assert True in out["armed"] and out["armed"][-1] is False      # disarmed on the floor after landing
    audit = _audit(tmp_path)
    assert audit == ["arm: ok", "takeoff: ok", "land: ok"], audit
    texts = [t for t in out["texts"] if t.startswith(AUDIT)]
    assert [t.rsplit(": ", 2)[-2:] for t in texts] == [["arm", "ok"], ["takeoff", "ok"], ["land", "ok"]], texts
    assert all(len(t.encode()) > 50 for t in texts)


# --- MAVProxy --------------------------------------------------------------------------------
class MavProxy:
    """mavproxy.py on a pipe: commands written to its stdin, every line it prints kept."""

    def __init__(self, port: int, cwd):
        self.proc = subprocess.Popen([sys.executable, MAVPROXY, f"--master=udpout:127.0.0.1:{port}",
                                      "--target-system=1", "--source-system=254", "--nowait"],
                                     cwd=cwd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines: list[tuple[float, str]] = []
        self._q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self._q.put((time.monotonic(), line.rstrip("\n")))

    def do(self, command: str) -> float:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return time.monotonic()

    def when(self, match: re.Match) -> float:
        return next(t for t, line in self.lines if line is match.string)

    def wait_for(self, pattern: str, timeout: float, since: float = 0.0) -> re.Match:
        end = time.monotonic() + timeout
        while True:
            for t, line in self.lines:
                if t >= since and (m := re.search(pattern, line)):
                    return m
            try:
                self.lines.append(self._q.get(timeout=max(0.0, end - time.monotonic())))
            except queue.Empty:
                pytest.fail(f"MAVProxy did not print {pattern!r} in {timeout} s: {[x for _, x in self.lines[-15:]]}")

    def close(self):
        self.proc.kill()
        self.proc.wait()


def _tlog_heights(path, sysid: int) -> list[tuple[float, float]]:
    """(time, height up) of vehicle ``sysid``'s LOCAL_POSITION_NED in MAVProxy's own tlog."""
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while (m := log.recv_match(type="LOCAL_POSITION_NED")) is not None:
        if m.get_srcSystem() == sysid:
            out.append((m._timestamp, -m.z))
    return out


@pytest.mark.realtime
def test_mavproxy_with_the_fleets_key_arms_takes_off_lands_and_counts_no_loss(tmp_path):
    """GIVEN `fly --sim 2 --scenario idle --gcs udpin` with a [signing] key and MAVProxy
    (udpout, target system 1) given the key by `signing key PASSPHRASE`
    WHEN it sends `arm throttle`, `takeoff 1`, after 6 s `land` (MAVProxy sends
    DO_LAND_START), then `param fetch` (the daemon repeats the vehicle's parameters) and `link`
    THEN MAVProxy prints each as ACCEPTED; its tlog shows vehicle 1 at 1 m and back on the floor;
    it receives the 32 parameters again and `link` counts 0 frames lost (a frame repeated with
    its old sequence number counts 255, and, signed, is dropped as a replay); the audit trail
    has arm, takeoff, land ok; fly exits 0."""
    port = _free_port()
    fly = _fly(tmp_path, port)
    mp = MavProxy(port, tmp_path)
    try:
        mp.do(f"signing key {PASSPHRASE}")
        mp.wait_for(r"Detected vehicle 1:1", 60)
        time.sleep(1.0)
        t = mp.do("arm throttle")
        first = mp.wait_for(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: (\w+)", 10, t)
        # MAVProxy prints every ACK it sees: the vehicle's to the daemon (255/190) comes first, ours once armed
        mp.wait_for(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: (\w+)", 10, mp.when(first) + 1e-6)
        t = mp.do("takeoff 1")
        mp.wait_for(r"Got COMMAND_ACK: NAV_TAKEOFF: (\w+)", 10, t)
        time.sleep(6.0)
        t_land = mp.do("land")
        mp.wait_for(r"Got COMMAND_ACK: DO_LAND_START: (\w+)", 10, t_land)
        time.sleep(5.0)
        t = mp.do("param fetch")
        mp.wait_for(r"Received (\d+) parameters", 10, t)
        t = mp.do("link")
        link = mp.wait_for(r"link 1 OK \((\d+) packets, .* (\d+) lost, ([\d.]+)% loss", 10, t)
        _shutdown(tmp_path, fly)
    finally:
        mp.close()
        if fly.poll() is None:
            fly.kill()
            fly.wait()
    acks = [re.search(r"Got COMMAND_ACK: (\w+): (\w+)", line).groups() for _, line in mp.lines
            if "Got COMMAND_ACK" in line and "GET_HOME_POSITION" not in line]
    assert ("COMPONENT_ARM_DISARM", "ACCEPTED") in acks and ("NAV_TAKEOFF", "ACCEPTED") in acks \
        and ("DO_LAND_START", "ACCEPTED") in acks, acks
    assert not [a for a in acks if a[1] != "ACCEPTED"], acks
    assert mp.wait_for(r"Received (\d+) parameters", 0, t_land).group(1) == "32"
    packets, lost = int(link.group(1)), int(link.group(2))
    assert packets > 1000 and lost == 0, link.group(0)
    heights = _tlog_heights(tmp_path / "mav.tlog", 1)
    top = max(z for _, z in heights)
    assert abs(top - 1.0) < 0.15 and abs(heights[-1][1]) < 0.1, (top, heights[-1])
    assert _audit(tmp_path) == ["arm: ok", "takeoff: ok", "land: ok"]


# --- STATUSTEXT chunks -----------------------------------------------------------------------
@pytest.mark.parametrize("length", [49, 50, 51, 100, 137])
def test_a_long_event_goes_as_statustext_chunks_of_one_id_as_mavlink_2_says(length):
    """GIVEN the daemon's codec for vehicles 1 and 2 with a signing key
    WHEN it makes the STATUSTEXT of an event ``length`` bytes long (49 to 137)
    THEN pymavlink (signing with the key, so each signature is checked) parses every frame; up
    to 50 bytes it is one frame with id 0; longer, it is chunks of one id (not 0) with
    chunk_seq 0, 1, ..., each of 50 bytes but the last, which is shorter: empty when the text
    is a multiple of 50 (MAVLink 2: a receiver knows the text ended by a short chunk); joined
    in chunk_seq order they are the text (pymavlink's mavutil does not join them: done here)."""
    from pymavlink.dialects.v20 import common as mavlink

    from microswarm.bridge.mavlink.gcs import GcsCodec
    text = ("vehicle 2: " + "geofence x [-1.00, 1.00] m crossed at 1.27 m; " * 4)[:length]
    frames = GcsCodec([1, 2], KEY).statustext(2, text)
    rx = mavlink.MAVLink(None)
    rx.signing.secret_key = KEY
    msgs = rx.parse_buffer(frames)
    assert all(m.get_type() == "STATUSTEXT" and m.get_signed() for m in msgs)
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in msgs} == {(2, 197)}
    if length <= 50:
        assert len(msgs) == 1 and msgs[0].id == 0 and msgs[0].text == text
        return
    assert len({m.id for m in msgs}) == 1 and msgs[0].id != 0
    assert [m.chunk_seq for m in msgs] == list(range(len(msgs)))
    sizes = [len(m.text.encode()) for m in msgs]
    assert all(s == 50 for s in sizes[:-1]) and sizes[-1] < 50, sizes
    assert len(msgs) == length // 50 + 1
    assert "".join(m.text for m in sorted(msgs, key=lambda m: m.chunk_seq)) == text


if __name__ == "__main__":
    result = _mavsdk_client(int(sys.argv[1]), bytes.fromhex(sys.argv[2]))
    print(json.dumps(result), flush=True)
    os._exit(0)                                   # MAVSDK's threads may still be blocked in a call
