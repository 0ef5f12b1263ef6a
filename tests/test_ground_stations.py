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
