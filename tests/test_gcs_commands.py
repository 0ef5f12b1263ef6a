"""Who commands through a ground-station endpoint (`[gcs] commands`, docs/trust.md): signed
frames only, with the fleet's key, from pymavlink's own signing (mavutil setup_signing) and
from MAVProxy (`signing key`), against `microswarm fly --sim` in real time."""
import hashlib
import json
import os
import socket
import subprocess
import sys
import time

import pytest

os.environ["MAVLINK20"] = "1"                 # pymavlink's mavutil speaks MAVLink 1 unless told (signing is MAVLink 2)
EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")
PASSPHRASE = b"microswarm test fleet"
KEY = hashlib.sha256(PASSPHRASE).digest()     # MAVProxy's `signing key PASSPHRASE` makes this key


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(tmp_path, commands: str | None = None, key: bytes = KEY) -> str:
    kf = tmp_path / "fleet.key"
    fd = os.open(kf, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.write(fd, key.hex().encode() + b"\n")
    os.close(fd)
    cfg = tmp_path / "flight.toml"
    cfg.write_text(f'[signing]\nkey_file = "{kf}"\n' + (f'[gcs]\ncommands = "{commands}"\n' if commands else ""))
    return str(cfg)


def _fly(tmp_path, cfg: str, port: int, duration: float = 40.0, name: str = "log") -> subprocess.Popen:
    return subprocess.Popen([EXE, "fly", cfg, "--sim", "2", "--scenario", "idle", "--duration", str(duration),
                             "--headless", "--log", str(tmp_path / name), "--socket", str(tmp_path / f"{name}.sock"),
                             "--gcs", f"udpin:127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


class Station:
    """A pymavlink ground station (254/190) on udpout to the daemon's endpoint, signing with
    ``key`` (None: unsigned)."""

    def __init__(self, port: int, key: bytes | None):
        from pymavlink import mavutil
        self.mavutil = mavutil
        self.m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=254, source_component=190,
                                            dialect="common")
        if key is not None:
            self.m.setup_signing(key, sign_outgoing=True)
        self.msgs: list = []

    def pump(self, seconds: float, until=None):
        end = time.monotonic() + seconds
        last_hb = 0.0
        while time.monotonic() < end:
            if time.monotonic() - last_hb > 0.5:
                self.m.mav.heartbeat_send(6, 8, 0, 0, 0)        # GCS, invalid autopilot: "I am here"
                last_hb = time.monotonic()
            msg = self.m.recv_match(blocking=True, timeout=0.05)
            if msg is not None and msg.get_type() != "BAD_DATA":
                self.msgs.append(msg)
                if until is not None and until(msg):
                    return msg
        return None

    def command(self, sysid: int, command: int, *params, wait: float = 5.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(sysid, 1, command, 0, *p)
        return self.pump(wait, lambda m: m.get_type() == "COMMAND_ACK" and m.command == command
                         and m.get_srcSystem() == sysid and m.target_system == 254)

    def z(self, sysid: int) -> float | None:
        pos = [m for m in self.msgs if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == sysid]
        return -pos[-1].z if pos else None


@pytest.mark.realtime
def test_signed_commands_fly_and_unsigned_or_wrongly_signed_ones_are_dropped(tmp_path):
    """GIVEN `fly --sim 2 --scenario idle` with a [signing] key (so `[gcs] commands` defaults to
    "signed") and a `--gcs udpin` endpoint; three pymavlink ground stations: one signing with
    the fleet's key (mavutil's setup_signing), one unsigned, one signing with another key
    WHEN the unsigned and the wrongly signed ones send vehicle 2 an arm and a take-off, and the
    signed one arms vehicle 1, takes it off to 1 m, lets it hover and lands it
    THEN the strangers get no answer and vehicle 2 never arms; the signed station's arm, take-off
    and land are each ACCEPTED, vehicle 1 climbs to about 1 m (its LOCAL_POSITION_NED, signed)
    and comes back down; the summary counts the dropped commands and the audit trail names the
    signed station's requests."""
    port = _free_port()
    fly = _fly(tmp_path, _config(tmp_path), port)
    good, stranger, forger = Station(port, KEY), Station(port, None), Station(port, hashlib.sha256(b"other").digest())
    mav = good.mavutil.mavlink
    try:
        assert good.pump(60, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1), "no vehicle heartbeat"
        for s in (stranger, forger):
            assert s.command(2, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, wait=1.0) is None
            assert s.command(2, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0, wait=1.0) is None
        ack = good.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED, ack
        ack = good.command(1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0)
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED, ack
        good.pump(5.0)
        hover = good.z(1)
        ack = good.command(1, mav.MAV_CMD_NAV_LAND)
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED, ack
        good.pump(4.0)
        landed = good.z(1)
        assert not [m for m in stranger.msgs + forger.msgs if m.get_type() == "COMMAND_ACK" and m.target_system == 254
                    and m.get_srcSystem() == 2]
        ended = subprocess.run([EXE, "ctl", "shutdown", "--socket", str(tmp_path / "log.sock")],
                               capture_output=True, text=True, timeout=10)
        assert ended.returncode == 0, ended.stdout + ended.stderr
        out = fly.communicate(timeout=60)[0]
    finally:
        if fly.poll() is None:
            fly.kill()
    assert hover is not None and abs(hover - 1.0) < 0.15, hover
    assert landed is not None and landed < 0.2, landed
    summary = json.loads((tmp_path / "log" / "manifest.json").read_text())["summary"]
    assert summary["gcs"]["unsigned_commands"] >= 4, summary["gcs"]
    assert summary["gcs"]["signature_refusals"]["unsigned"] >= 2
    assert summary["gcs"]["signature_refusals"]["bad signature"] >= 2
    assert summary["vehicles"]["2"]["state"] == "disarmed"
    audit = [e["text"] for e in summary["events"] if e["source"].startswith("operator (ground station")]
    assert [t.split(":")[0] for t in audit][:3] == ["arm", "takeoff", "land"], audit
    assert all(t.endswith(": ok") for t in audit[:3]), audit
    assert "Traceback" not in out


@pytest.mark.realtime
def test_commands_any_warns_and_off_is_read_only(tmp_path):
    """GIVEN `[gcs] commands = "any"`, then a flight with no key and no `[gcs] commands` (off)
    WHEN an unsigned ground station arms vehicle 1 in each
    THEN with "any" `fly` prints one warning line at start and the arm is ACCEPTED; with "off"
    it is DENIED with a STATUSTEXT from vehicle 1 saying how to enable commands."""
    from pymavlink import mavutil
    mav = mavutil.mavlink
    port = _free_port()
    cfg = tmp_path / "any.toml"
    cfg.write_text('[gcs]\ncommands = "any"\n')
    fly = _fly(tmp_path, str(cfg), port, duration=8.0, name="any")
    st = Station(port, None)
    try:
        assert st.pump(60, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1)
        ack = st.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        out = fly.communicate(timeout=60)[0]
    finally:
        if fly.poll() is None:
            fly.kill()
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    warnings = [line for line in out.splitlines() if "commands = \"any\"" in line]
    assert len(warnings) == 1 and warnings[0].startswith("microswarm fly: warning:"), out[-2000:]

    port = _free_port()
    (tmp_path / "none.toml").write_text("")
    fly = _fly(tmp_path, str(tmp_path / "none.toml"), port, duration=8.0, name="off")
    st = Station(port, None)
    try:
        assert st.pump(60, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1)
        ack = st.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        st.pump(2.0)                       # the text may come before the ACK (which waits for a frame to replace)
        text = next((m for m in st.msgs if m.get_type() == "STATUSTEXT" and m.get_srcSystem() == 1
                     and "are off" in m.text), None)
        fly.communicate(timeout=60)
    finally:
        if fly.poll() is None:
            fly.kill()
    assert ack is not None and ack.result == mav.MAV_RESULT_DENIED
    assert text is not None and text.get_srcComponent() == 197
