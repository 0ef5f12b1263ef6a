"""MAVProxy (the ArduPilot project's ground station, headless) as a real client of a
`microswarm sim` vehicle over UDP: what its users see of our vehicles, from its own output."""
import os
import queue
import re
import socket
import subprocess
import sys
import threading
import time

import pytest

EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")
MAVPROXY = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MavProxy:
    """mavproxy.py --daemon on one vehicle; every line it prints, with the time it came."""

    def __init__(self, master: str, cwd):
        self.proc = subprocess.Popen([sys.executable, MAVPROXY, f"--master={master}", "--daemon",
                                      "--non-interactive"], cwd=cwd, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines: list[tuple[float, str]] = []
        self._q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self._q.put((time.monotonic(), line.rstrip("\n")))

    def wait_for(self, text: str, timeout: float) -> float:
        """Time of the first line containing ``text``; fails after ``timeout`` s."""
        end = time.monotonic() + timeout
        while True:
            hit = next((t for t, line in self.lines if text in line), None)
            if hit is not None:
                return hit
            try:
                self.lines.append(self._q.get(timeout=max(0.0, end - time.monotonic())))
            except queue.Empty:
                pytest.fail(f"MAVProxy did not print {text!r} in {timeout} s: {self.lines[-20:]}")

    def collect(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                self.lines.append(self._q.get(timeout=left))
            except queue.Empty:
                break

    def said(self, text: str, since: float = 0.0) -> list[float]:
        return [t for t, line in self.lines if t >= since and line.strip() == text]

    def close(self):
        self.proc.kill()
        self.proc.wait()


@pytest.mark.realtime
def test_mavproxy_is_quiet_about_the_fence_on_a_clean_connect_and_announces_a_breach(tmp_path):
    """GIVEN one `microswarm sim` vehicle on UDP and MAVProxy attached to it (udpout, headless)
    WHEN MAVProxy connects and downloads the parameters; then another peer enables the
    vehicle's geofence (PARAM_SET GF_*: x, y in [-1, 1] m) and sends it mocap positions
    (ATT_POS_MOCAP) inside, 1 m beyond the +x wall, and inside again, 1.5 s each
    THEN on connect MAVProxy says "fence present" and never "fence breach" (it said it on
    every connect while SYS_STATUS did not declare the fence); it shows the state as
    Mode(0x...), never an ArduCopter mode name; once enabled it says "fence enabled", and
    "fence breach" only after the outside position was sent, then "fence OK" once back inside.
    The vehicle's own SYS_STATUS is the only source: nothing else tells MAVProxy of a fence."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mavlink
    base = _free_port()
    sim = subprocess.Popen([EXE, "sim", "--vehicles", "1", "--udp-base", str(base), "--natnet-port",
                            str(_free_port()), "--duration", "60"], stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    mp = None
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert "vehicles on UDP" in sim.stdout.readline()
        mp = MavProxy(f"udpout:127.0.0.1:{base}", tmp_path)
        mp.wait_for("online system 1", 20)
        mp.wait_for("Received 32 parameters", 20)
        mp.collect(2.0)                                   # four SYS_STATUS at 2 Hz
        quiet = list(mp.lines)
        mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)

        def send(msg):
            peer.sendto(msg.pack(mav), ("127.0.0.1", base))

        for name, value in (("GF_X_MIN", -1.0), ("GF_X_MAX", 1.0), ("GF_Y_MIN", -1.0), ("GF_Y_MAX", 1.0),
                            ("GF_ENABLE", 1.0)):
            send(mav.param_set_encode(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32))
        phases = {}
        for phase, y_ned in (("inside", 0.0), ("outside", 2.0), ("back", 0.0)):   # NED y is ENU x
            phases[phase] = time.monotonic()
            for _ in range(15):                           # 10 Hz for 1.5 s
                send(mav.att_pos_mocap_encode(0, [1, 0, 0, 0], 0.0, y_ned, -0.03))
                mp.collect(0.1)
        mp.collect(0.5)
    finally:
        peer.close()
        if mp is not None:
            mp.close()
        sim.kill()
        sim.wait()
    text = "\n".join(line for _, line in quiet)
    assert "fence present" in text and "fence breach" not in text, text
    modes = re.findall(r"\bMode (\S+)$", text, re.MULTILINE)     # MAVProxy's "Mode X" on each change
    assert modes and all(m.startswith("Mode(") for m in modes), modes
    assert not set(modes) & set(mavutil.mode_mapping_acm.values())
    assert mp.said("fence enabled", phases["inside"])
    (breach,) = mp.said("fence breach")
    assert phases["outside"] < breach < phases["back"]
    ok = mp.said("fence OK", phases["back"])
    assert ok and ok[0] < phases["back"] + 1.5
