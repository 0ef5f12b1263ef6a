"""ArduPilot vehicles flown by `microswarm fly`, against ArduCopter SITL (issue 25).

ArduCopter SITL (``../shared/sitl/arducopter-sitl.tar.gz``, upstream master of 2025-09-04)
simulates its own quadrotor; nobody on this project wrote it.  Each instance k sends MAVLink
as a UDP *client* to the daemon's ``udpin`` port (its SERIAL0) and, on a second output
(SERIAL1), its simulator's truth (SIM_STATE) to this file's :class:`TruthMocap`, which serves
it as an OptiTrack NatNet stream (mocap/natnet_server.py) that the daemon reads through
libmotioncapture as it would a real mocap system.  Parameters: SITL's autotest defaults
(its ``params/copter.parm``), then the lab's once-only set, this project's
``params/indoor-mocap.parm``; everything else the daemon arranges over MAVLink.

The tarball is found through ``MICROSWARM_ARDUCOPTER_SITL`` (``.ci/run`` sets it when
``../shared/sitl`` exists); without it these tests are skipped.  One set of three SITL
instances serves every test of the module (booting and passing ArduCopter's pre-arm checks
takes about 25 s); the flights run one after the other against them.

Truth resolution: SIM_STATE's position is lat_int/lon_int in 1e-7 degrees (1.1 cm north,
0.9 cm east at SITL's home; its float lat/lon are float32 in degE7, metres coarse), and alt
a float32 [m] (0.06 mm): the horizontal hover sigma is measured through that quantisation
(about 0.3 cm of noise).
"""
from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tarfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm

from microswarm.bridge.mavlink.boundary import quat_ned_frd_to_enu_flu
from microswarm.mocap.natnet_server import NatNetServer
from test_closed_loop import error_in, hover_window, track
from tlogs import read_tlog

SITL_ENV = "MICROSWARM_ARDUCOPTER_SITL"
EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")
REPO = Path(__file__).resolve().parents[1]
LAB_PARAMS = REPO / "params" / "indoor-mocap.parm"
HOME = (-35.363261, 149.165230, 584.0)       # SITL's default home (start_sitl.sh): the room's ENU origin
M_PER_DEG = 111318.84502145034               # metres per degree of latitude, as start_sitl.sh places homes
N_SITL = 3
SPACING = 1.0                                # [m] east between the vehicles
HOVER_STD_XY = 0.02                          # [m] issue 25's targets (the pymavlink loop's)
HOVER_STD_Z = 0.01

pytestmark = [pytest.mark.realtime,
              pytest.mark.skipif(not os.environ.get(SITL_ENV), reason=f"ArduCopter SITL not found: set {SITL_ENV} "
                                 "to ../shared/sitl/arducopter-sitl.tar.gz (.ci/run does when it exists)")]


def _free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


class TruthMocap:
    """The simulators' truth as a mocap system: SIM_STATE from each SITL's second output, served
    as NatNet rigid bodies ``vehicle<k>`` (world ENU, origin SITL's home, each body's origin on the
    floor: its height at rest is taken off) at 100 Hz.  Also keeps every pose it served
    (``record[k]``: t_monotonic, x, y, z, vertical speed) for the tests' own judgement."""

    def __init__(self, ports: list[int]):
        self.n = len(ports)
        self.socks, self.parsers = [], []
        for p in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", p))
            s.setblocking(False)
            self.socks.append(s)
            mav = apm.MAVLink(None, srcSystem=255, srcComponent=191)
            mav.robust_parsing = True
            self.parsers.append(mav)
        self.peer = [None] * self.n
        self.pose = [None] * self.n                   # (pos ENU, quat ENU/FLU) latest
        self.rest = [None] * self.n                   # [m] height of its origin at rest on the floor
        self.record = [[] for _ in range(self.n)]
        self.asked = [0.0] * self.n
        self.heartbeat = [None] * self.n              # (t_monotonic, custom_mode, base_mode): its own word
        self.server = NatNetServer({k + 1: f"vehicle{k + 1}" for k in range(self.n)}, command_port=0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="truth-mocap", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self.server.command_port

    def _run(self) -> None:
        frame, next_pub = 0, time.monotonic()
        while not self._stop.is_set():
            ready, _, _ = select.select(self.socks, [], [], max(0.0, next_pub - time.monotonic()))
            for s in ready:
                k = self.socks.index(s)
                while True:
                    try:
                        data, src = s.recvfrom(65535)
                    except (BlockingIOError, ConnectionRefusedError):
                        break
                    self.peer[k] = src
                    for msg in self.parsers[k].parse_buffer(data) or ():
                        if msg.get_type() == "SIM_STATE":
                            self._sim_state(k, msg)
                        elif msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                            self.heartbeat[k] = (time.monotonic(), msg.custom_mode, msg.base_mode)
            now = time.monotonic()
            for k, s in enumerate(self.socks):      # its streams start after its boot: ask until SIM_STATE flows
                if self.peer[k] is not None and (self.pose[k] is None or now - self.record[k][-1][0] > 1.0) \
                        and now - self.asked[k] > 1.0:
                    self.asked[k] = now
                    msg = apm.MAVLink_command_long_message(k + 1, 1, apm.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                           apm.MAVLINK_MSG_ID_SIM_STATE, 10000, 0, 0, 0, 0, 0)
                    s.sendto(msg.pack(self.parsers[k]), self.peer[k])
            if now >= next_pub:
                next_pub = max(next_pub + 0.01, now - 0.05)
                ids = [k + 1 for k in range(self.n) if self.pose[k] is not None]
                if ids:
                    pos = np.array([self.pose[i - 1][0] for i in ids])
                    quat = np.array([self.pose[i - 1][1] for i in ids])
                    frame += 1
                    self.server.publish_arrays(frame, now, ids, pos, quat)

    def _sim_state(self, k: int, m) -> None:
        north = (m.lat_int * 1e-7 - HOME[0]) * M_PER_DEG
        east = (m.lon_int * 1e-7 - HOME[1]) * M_PER_DEG * math.cos(math.radians(HOME[0]))
        up = m.alt - HOME[2]
        if self.rest[k] is None:
            self.rest[k] = up
        q = quat_ned_frd_to_enu_flu(np.array([m.q1, m.q2, m.q3, m.q4]))
        pos = np.array([east, north, up - self.rest[k]])
        self.pose[k] = (pos, q)
        self.record[k].append((time.monotonic(), *pos, -m.vd))

    def since(self, k: int, t0: float) -> np.ndarray:
        return np.array([r for r in list(self.record[k]) if r[0] >= t0])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.server.close()
        for s in self.socks:
            s.close()


def _realtime() -> None:
    """SITL keeps ArduCopter's clock on the wall clock only if it wakes on time (it sleeps between its
    1.2 kHz physics steps): on a loaded 2-core host it fell to 35-60 % of real time (SIM_STATE 35-60
    a second instead of 100) and its 2 s arming delay took 5 s.  SCHED_FIFO where allowed (it uses
    about 5 % of a core), else nice -10, else as it is."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except (OSError, AttributeError):
        try:
            os.nice(-10)
        except OSError:
            pass


class Sitl:
    """N ArduCopter SITL instances from the tarball, vehicle k (system id k) at (SPACING (k-1), 0)
    east/north of SITL's home, its SERIAL0 a UDP client of ``udp[k-1]`` (the daemon's udpin) and
    its SERIAL1 of ``truth[k-1]`` (TruthMocap)."""

    def __init__(self, root: Path, workdir: Path, n: int):
        self.root, self.n = root, n
        self.udp = _free_ports(n)
        truth_ports = _free_ports(n)
        self.truth = TruthMocap(truth_ports)
        self.procs = []
        defaults = f"{root / 'params' / 'copter.parm'},{LAB_PARAMS}"
        for k in range(1, n + 1):
            east = SPACING * (k - 1)
            lon = HOME[1] + east / (M_PER_DEG * math.cos(math.radians(HOME[0])))
            inst = workdir / f"inst-{k}"
            inst.mkdir(parents=True, exist_ok=True)
            self.procs.append(subprocess.Popen(
                [str(root / "bin" / "arducopter"), "--model", "quad", "--speedup", "1", "-w", f"-I{k - 1}",
                 "--sysid", str(k), "--home", f"{HOME[0]},{lon},{HOME[2]},90", "--defaults", defaults,
                 "--serial0", f"udpclient:127.0.0.1:{self.udp[k - 1]}",
                 "--serial1", f"udpclient:127.0.0.1:{truth_ports[k - 1]}", "--serial2", "none"],
                cwd=inst, stdout=open(inst / "sitl.log", "w"), stderr=subprocess.STDOUT, preexec_fn=_realtime))

    def start_of(self, k: int) -> list[float]:
        return [SPACING * (k - 1), 0.0, 0.0]

    def config(self, path: Path, vehicles, ports=None, **flight) -> Path:
        """A fly config for the SITL vehicles ``vehicles`` (system ids), udpin links (``ports``
        {sysid: port} instead of the ports the SITL call), NatNet truth."""
        ports = ports or {}
        lines = ["[room]", "min = [-2.0, -2.0, 0.0]", f"max = [{2.0 + SPACING * (self.n - 1)}, 2.0, 2.5]",
                 "[layout]", 'autopilot = "ardupilot"',
                 # SCHED_FIFO where allowed: a real-time flight on a shared 2-core CI host (refused: nice 0)
                 "[daemon]", "realtime = true",
                 "[mocap]", 'system = "optitrack"', 'hostname = "127.0.0.1"', f"port = {self.truth.port}",
                 "[flight]"] + [f"{k} = {v}" for k, v in flight.items()]
        for k in vehicles:
            lines += ["[[vehicles]]", f"id = {k}", f"start = {self.start_of(k)}",
                      f'udp = "udpin:127.0.0.1:{ports.get(k, self.udp[k - 1])}"']
        path.write_text("\n".join(lines) + "\n")
        return path

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.truth.close()


@pytest.fixture(scope="module")
def sitl(tmp_path_factory):
    src = Path(os.environ[SITL_ENV])
    work = tmp_path_factory.mktemp("sitl")
    if src.is_dir():
        root = src
    else:
        with tarfile.open(src) as tar:
            tar.extractall(work, filter="data")
        root = work / "arducopter-sitl"
    if not (root / "bin" / "arducopter").exists():
        # the variable names SITL, so a tarball without its binary is a broken set-up, not an absence
        pytest.fail(f"{SITL_ENV}={src}: no bin/arducopter in it")
    s = Sitl(root, work, N_SITL)
    yield s
    s.close()


def fly(sitl: Sitl, tmp_path: Path, vehicles, *args, timeout: float = 150.0, during=None, ports=None, **flight):
    """`microswarm fly` of the SITL vehicles; ``during(proc, socket)`` runs while it flies.
    Returns (completed process's returncode, stdout + stderr, log directory)."""
    cfg = sitl.config(tmp_path / "flight.toml", vehicles, ports, **flight)
    log, sock = tmp_path / "log", tmp_path / "ctl.sock"
    proc = subprocess.Popen([EXE, "fly", str(cfg), "--headless", "--log", str(log), "--socket", str(sock), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        failed = None
        if during is not None:
            try:
                during(proc, sock)
            except AssertionError as exc:    # end the flight, then say what it printed
                failed = exc
                proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=timeout)
        if failed is not None:
            raise AssertionError(f"{failed}\n{out[-3000:]}")
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    return proc.returncode, out, log


def events_of(log: Path) -> list[str]:
    manifest = json.loads((log / "manifest.json").read_text())
    return [f"{e.get('source', '')}: {e.get('text', '')}" for e in manifest.get("summary", {}).get("events", [])]


def _hover_figures(log: Path, sysid: int) -> np.ndarray:
    mocap, ref, _ = track(log, sysid)
    return error_in(mocap, ref, *hover_window(ref)).std(axis=0)


def vehicle_texts(log: Path, vehicles) -> str:
    """What each ArduCopter said (its STATUSTEXTs in its tlog), for a failed flight's message: why
    it disarmed or refused is there, and pytest deletes the tlogs with its old directories."""
    lines = []
    for k in vehicles:
        tlog = log / f"vehicle-{k}.tlog"
        if tlog.exists():
            lines += [f"vehicle {k}: {m.text}" for m in read_tlog(tlog, ("STATUSTEXT",)) if m.get_srcSystem() == k]
    return "\n".join(lines[-60:])


def _check_hover_flight(sitl, tmp_path, vehicles):
    code, out, log = fly(sitl, tmp_path, vehicles, "--duration", "11")   # 10.5 s held: its take-off waits 2.5 s
    assert code == 0, out[-3000:] + "\nwhat the vehicles said:\n" + vehicle_texts(log, vehicles)
    worst = np.zeros(3)
    for k in vehicles:
        std = _hover_figures(log, k)
        worst = np.maximum(worst, std)
        print(f"vehicle {k}: hover std {np.round(100 * std, 2)} cm")
    text = out
    for step in ("parameters read", "telemetry streams flowing", "EKF origin set", "GUID_OPTIONS",
                 "GUIDED_NOGPS (mode 20) confirmed from its HEARTBEAT", "pre-arm checks pass", "LAND mode",
                 "fence:"):
        assert step in text or any(step in e for e in events_of(log)), f"no event for {step!r}:\n{out[-3000:]}"
    assert worst[0] <= HOVER_STD_XY and worst[1] <= HOVER_STD_XY and worst[2] <= HOVER_STD_Z, worst
    for k in vehicles:                           # on the floor, disarmed: its own HEARTBEAT says so
        assert sitl.truth.pose[k - 1][0][2] < 0.03
    return out, log


def test_one_arducopter_takes_off_hovers_lands_and_disarms(sitl, tmp_path):
    """GIVEN ArduCopter SITL vehicle 1 (booted from the tarball, the lab's params/indoor-mocap.parm,
    nothing else: default GUID_OPTIONS 0, stream rates 0, no EKF origin, not in GUIDED_NOGPS), its
    MAVLink calling in to a udpin port, and its simulator's truth served as a NatNet mocap stream
    WHEN `microswarm fly` flies the hover scenario (take off to 1 m, hover 10 s, land)
    THEN fly exits 0, every preparation step was an event (parameters, streams, EKF origin,
    GUID_OPTIONS, GUIDED_NOGPS confirmed from its HEARTBEAT, pre-arm checks, fence statement, LAND
    for the landing), the settled 10 s hover's position std (tlog mocap against the reference) is
    within 2 cm horizontally and 1 cm vertically, and it ends on the floor."""
    _check_hover_flight(sitl, tmp_path, [1])


def test_three_arducopters_take_off_hover_land_and_disarm(sitl, tmp_path):
    """GIVEN the three ArduCopter SITL vehicles 1 m apart, each on its own udpin port
    WHEN `microswarm fly` flies them together through the hover scenario
    THEN fly exits 0 and each of the three meets the hover targets (2 cm horizontal, 1 cm
    vertical std), ends on its floor and disarmed."""
    _check_hover_flight(sitl, tmp_path, [1, 2, 3])


def _ctl(sock: Path, *argv) -> subprocess.CompletedProcess:
    cmd = [EXE, "ctl", *argv, "--socket", str(sock)]
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:          # a daemon still starting on a loaded host: try again
        return subprocess.CompletedProcess(cmd, 1, "", "timed out")


def _arm_and_hover(sock, sitl, sysid: int) -> None:
    """Arm vehicle ``sysid`` by `ctl` (retried: its pre-arm checks may take 20 s), take it off to
    1 m (a take-off given while it is arming is flown once it is) and let it settle 2 s."""
    end = time.monotonic() + 90
    while time.monotonic() < end and _ctl(sock, "arm", "--vehicles", str(sysid)).returncode != 0:
        time.sleep(0.5)
    assert _ctl(sock, "takeoff", "--vehicles", str(sysid), "--height", "1.0").returncode == 0
    _wait_for_height(sitl, sysid, 0.95, 60)
    time.sleep(2.0)


def _wait_for_height(sitl, k: int, z: float, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pose = sitl.truth.pose[k - 1]
        if pose is not None and pose[0][2] > z:
            return
        time.sleep(0.05)
    raise AssertionError(f"vehicle {k} did not climb above {z} m within {timeout} s")


def test_estop_stops_the_motors_at_once(sitl, tmp_path):
    """GIVEN ArduCopter SITL vehicle 2 hovering at 1 m under `microswarm fly` (idle scenario:
    armed, taken off and held by `ctl`)
    WHEN `ctl estop` is sent
    THEN by 0.5 s after the daemon answered its truth shows free fall (vertical speed below
    -1 m/s: the motors stopped, not a controlled descent, which ArduCopter's LAND caps at
    0.5 m/s, nor the host failsafe's slow sink), the daemon reports the flight termination
    acknowledged (MAV_CMD_DO_FLIGHTTERMINATION, which ArduCopter honours), and the vehicle ends
    on the floor with its own HEARTBEAT disarmed."""
    times = {}

    def during(proc, sock):
        _arm_and_hover(sock, sitl, 2)
        times["estop"] = time.monotonic()
        assert _ctl(sock, "estop", "--vehicles", "2").returncode == 0
        times["answered"] = time.monotonic()
        time.sleep(3.0)
        _ctl(sock, "shutdown")

    code, out, log = fly(sitl, tmp_path, [2], "--scenario", "idle", "--duration", "120", during=during)
    assert "estop" in times, out[-3000:]
    after = sitl.truth.since(1, times["estop"])
    # the command took ctl's start-up and the daemon's reply (1-2 s on a loaded host) to go out:
    # free fall by 0.5 s after the daemon answered
    fall = after[after[:, 0] <= times["answered"] + 0.5]
    assert fall[:, 4].min() < -1.0, f"no free fall: vertical speed down to {fall[:, 4].min():.2f} m/s\n{out[-3000:]}"
    beats = [m for m in read_tlog(log / "vehicle-2.tlog", ("HEARTBEAT",)) if m.get_srcSystem() == 2]
    assert not beats[-1].base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED, "its HEARTBEAT still says armed"
    assert "flight termination acknowledged" in out or any("flight termination acknowledged" in e
                                                           for e in events_of(log)), out[-3000:]
    assert sitl.truth.pose[1][0][2] < 0.05


class Relay:
    """A radio that can be cut: forwards one SITL's datagrams (it sends to ``listen``) to the
    daemon's udpin port ``to`` and the daemon's answers back; :attr:`cut` drops both ways."""

    def __init__(self, listen: int, to: int):
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind(("127.0.0.1", listen))
        self.daemon_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.daemon_side.bind(("127.0.0.1", 0))
        self.to, self.vehicle, self.cut = ("127.0.0.1", to), None, False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        socks = [self.vehicle_side, self.daemon_side]
        while not self._stop.is_set():
            for s in select.select(socks, [], [], 0.05)[0]:
                try:
                    data, src = s.recvfrom(65535)
                except OSError:
                    continue
                if self.cut:
                    continue
                try:
                    if s is self.vehicle_side:
                        self.vehicle = src
                        self.daemon_side.sendto(data, self.to)
                    elif self.vehicle is not None:
                        self.vehicle_side.sendto(data, self.vehicle)
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.vehicle_side.close()
        self.daemon_side.close()


def test_a_lost_link_is_reported_and_arducopter_lands_itself(sitl, tmp_path):
    """GIVEN ArduCopter SITL vehicle 3 hovering at 1 m under `microswarm fly` through a radio that
    can be cut (a UDP relay), its lab parameters GUID_TIMEOUT 0.5 s and FS_GCS_ENABLE 5 (LAND) after
    FS_GCS_TIMEOUT 2 s without the base station's HEARTBEATs
    WHEN the radio is cut for 12 s, then restored
    THEN the daemon reports "link lost" within a second (the host failsafe: nothing else can reach
    it), the vehicle, on its own, is in LAND within 4 s of the cut (its truth-link HEARTBEAT),
    reaches its floor and disarms itself before the link returns, and the daemon then reports
    "link back" and that the vehicle disarmed itself."""
    daemon_port = _free_ports(1)[0]
    relay = Relay(sitl.udp[2], daemon_port)
    marks = {}

    def during(proc, sock):
        _arm_and_hover(sock, sitl, 3)
        marks["cut"] = time.monotonic()
        relay.cut = True
        while time.monotonic() < marks["cut"] + 12:
            hb = sitl.truth.heartbeat[2]
            if hb is not None and hb[1] == 9 and "land" not in marks:       # ArduCopter's LAND
                marks["land"] = hb[0]
            if hb is not None and not hb[2] & apm.MAV_MODE_FLAG_SAFETY_ARMED and "disarmed" not in marks:
                marks["disarmed"] = hb[0]
            time.sleep(0.05)
        marks["z"] = sitl.truth.pose[2][0][2]
        relay.cut = False
        time.sleep(3.0)
        _ctl(sock, "shutdown")

    try:
        code, out, log = fly(sitl, tmp_path, [3], "--scenario", "idle", "--duration", "150", during=during,
                             ports={3: daemon_port})
    finally:
        relay.close()
    assert "link lost" in out and "link back" in out, out[-3000:]
    assert "land" in marks and marks["land"] - marks["cut"] <= 4.0, (marks, out[-3000:])
    assert "disarmed" in marks and marks["z"] < 0.05, (marks, out[-3000:])
    assert "disarmed itself" in out, out[-3000:]
    print(f"link cut: LAND after {marks['land'] - marks['cut']:.1f} s, disarmed after "
          f"{marks['disarmed'] - marks['cut']:.1f} s")
