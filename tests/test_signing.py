"""MAVLink 2 signing end to end (DESIGN.md "Signing"): key files, the bridge and the loopback
firmware signing every frame of the link, and what a vehicle or the bridge does with frames
that are not signed with the key.  Checked with pymavlink's own signature verification."""
import os

import pytest
from pymavlink import mavutil

from microswarm.cli import main
from microswarm.errors import ConfigError
from microswarm.signing import load_key, write_key


def _verified(path, key: bytes) -> dict:
    """(system, component, signed and verified) -> frames, read by pymavlink with the key."""
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    conn.mav.signing.secret_key = key
    conn.mav.signing.allow_unsigned_callback = lambda mav, msgid: True   # count them, do not drop them
    out: dict = {}
    try:
        while (m := conn.recv_match()) is not None:
            if m.get_type() == "BAD_DATA":
                continue
            k = (m.get_srcSystem(), m.get_srcComponent(), bool(m.get_signed()))
            out[k] = out.get(k, 0) + 1
    finally:
        conn.close()
    return out


@pytest.mark.flight
def test_a_signed_loopback_flight_signs_every_frame_of_the_link(tmp_path):
    """GIVEN a key file (mode 0600) named by [signing] key_file, and 2 loopback vehicles
    whose firmware holds the same key
    WHEN they fly the hover (virtual time)
    THEN both take off and land disarmed (the vehicles accepted the bridge's signed frames),
    and in each tlog every frame of the link, the bridge's (255/190) and the vehicle's, is
    signed with a signature pymavlink verifies with the key, while the frames that only go
    to the log (component 155) are not signed."""
    key = write_key(tmp_path / "key")
    cfg = tmp_path / "c.toml"
    cfg.write_text('[signing]\nkey_file = "key"\n')
    log = tmp_path / "log"
    assert main(["fly", str(cfg), "--sim", "2", "--duration", "3", "--headless", "--fast", "--log", str(log)]) == 0
    for sysid in (1, 2):
        got = _verified(log / f"vehicle-{sysid}.tlog", key)
        link = {k: v for k, v in got.items() if k[:2] in ((255, 190), (sysid, 1))}
        assert link and all(signed for (_, _, signed) in link), got
        assert sum(v for (s, c, _), v in link.items() if s == sysid) > 100       # the vehicle's telemetry
        assert got.get((255, 155, False), 0) > 100 and (255, 155, True) not in got


@pytest.mark.flight
def test_vehicles_with_a_key_ignore_a_bridge_without_it(tmp_path, capsys, monkeypatch):
    """GIVEN 2 loopback vehicles with a signing key and a bridge that has none (a config
    without [signing], flown through the same loopback code with the key given to the
    vehicles only)
    WHEN the hover is flown
    THEN no vehicle arms: the arm commands, unsigned, are refused by every vehicle, the
    bridge says it had no acknowledgement, and the exit status is 1."""
    from microswarm.bridge.daemon import flight
    from microswarm.bridge.loopback import build
    key = os.urandom(32)
    real = build.loopback_fleet

    def vehicles_signed(cfg, airframe, rng, signing_key=None):
        return real(cfg, airframe, rng, signing_key=key)

    monkeypatch.setattr(build, "loopback_fleet", vehicles_signed)
    monkeypatch.setattr(flight, "loopback_fleet", vehicles_signed)
    rc = main(["fly", "--sim", "2", "--duration", "2", "--headless", "--fast"])
    out = capsys.readouterr().out
    assert rc == 1 and "no acknowledgement" in out and "flying" not in out.split("vehicle   1")[1].split("\n")[0]


@pytest.mark.parametrize("text, mode, problem", [
    ("00" * 32, 0o644, "group or others may read"),
    ("00" * 31, 0o600, "64 hexadecimal characters"),
    ("zz" * 32, 0o600, "64 hexadecimal characters"),
])
def test_a_key_file_that_others_can_read_or_that_is_not_64_hex_digits_is_refused(tmp_path, text, mode, problem):
    """GIVEN a key file readable by others, one of 62 hex digits, and one of 64 non-hex ones
    WHEN it is loaded
    THEN each is a ConfigError naming the file: a key others could read is no secret, and a
    short one would be padded into a key nobody meant."""
    p = tmp_path / "key"
    p.write_text(text + "\n")
    p.chmod(mode)
    with pytest.raises(ConfigError, match=problem) as e:
        load_key(p)
    assert e.value.file == str(p)


@pytest.mark.realtime
def test_a_signed_sim_vehicle_refuses_a_spoofed_arm_and_a_replayed_command(tmp_path):
    """GIVEN `microswarm sim --signing-key` serving one vehicle on UDP, a spoofer without the
    key, and the operator's station with it (pymavlink's signing)
    WHEN the spoofer sends an unsigned arm; the station a signed arm and then a signed
    disarm, which the spoofer records; the station arms again; and the spoofer replays the
    recorded disarm
    THEN the spoofed arm gets no acknowledgement and the vehicle stays disarmed; the station's
    commands are acknowledged (signed replies, verified with the key); the replayed disarm is
    ignored: no acknowledgement.  (The firmware's counters of these refusals are checked
    in tests/test_firmware_mavlink.py.)"""
    import random
    import socket
    import subprocess
    import sys
    import time
    from pymavlink.dialects.v20 import common as mavlink
    from microswarm.signing import timestamp_now
    exe = os.path.join(os.path.dirname(sys.executable), "microswarm")
    key = write_key(tmp_path / "key")
    udp, natnet = random.randrange(20000, 40000, 100), random.randrange(40000, 60000, 2)
    sim = subprocess.Popen([exe, "sim", "--vehicles", "1", "--udp-base", str(udp), "--natnet-port", str(natnet),
                            "--signing-key", str(tmp_path / "key"), "--duration", "60"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.1)
    rx = mavlink.MAVLink(None)
    rx.signing.secret_key = key
    rx.signing.allow_unsigned_callback = lambda mav, msgid: True

    def listen(seconds):
        """The vehicle's frames for a while: (acks, last heartbeat's armed flag, all signed)."""
        acks, armed, signed = [], None, True
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data = sock.recv(4096)
            except socket.timeout:
                continue
            for m in rx.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                signed &= bool(m.get_signed())
                if m.get_type() == "COMMAND_ACK":
                    acks.append(m.result)
                elif m.get_type() == "HEARTBEAT":
                    armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        return acks, armed, signed

    def arm(mav, on):
        return mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1 if on else 0,
                                       0, 0, 0, 0, 0, 0).pack(mav)

    try:
        assert "NatNet" in sim.stdout.readline()          # serving
        spoofer = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        station = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        station.signing.secret_key, station.signing.sign_outgoing = key, True
        station.signing.link_id, station.signing.timestamp = 0, timestamp_now()
        to = ("127.0.0.1", udp)
        sock.sendto(station.heartbeat_encode(6, 8, 0, 0, 4).pack(station), to)   # the vehicle answers us
        listen(0.5)
        sock.sendto(arm(spoofer, True), to)
        acks, armed, signed = listen(1.0)
        assert acks == [] and armed is False and signed
        sock.sendto(arm(station, True), to)
        acks, armed, _ = listen(0.5)
        assert acks == [mavlink.MAV_RESULT_ACCEPTED] and armed
        disarm = arm(station, False)                        # recorded by the spoofer on the air
        sock.sendto(disarm, to)
        acks, armed, _ = listen(0.5)
        assert acks == [mavlink.MAV_RESULT_ACCEPTED] and armed is False
        sock.sendto(arm(station, True), to)
        acks, _, _ = listen(0.3)
        assert acks == [mavlink.MAV_RESULT_ACCEPTED]
        sock.sendto(disarm, to)                             # the replay
        acks, _, _ = listen(0.5)
        # a disarm it took would be acknowledged (as above); the heartbeat's armed flag is not
        # asserted here: without setpoints the vehicle disarms by itself after 1 s, which a
        # loaded machine may reach
        assert acks == []
    finally:
        sock.close()
        sim.terminate()
        sim.wait(timeout=10)
