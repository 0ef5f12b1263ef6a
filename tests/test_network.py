"""Flights across hosts over zenoh (bridge/network/, docs/network.md).

The wire formats against their own decoders and against malformed bytes; the supervisor's
join, liveness and readmission against a real worker-side link over a real zenoh session
on 127.0.0.1; and whole flights across three hosts made of Linux network namespaces (the
simulator, the supervisor and a worker, each on its own address), over zenoh's TLS with
mutual authentication, a stranger on a fourth host getting no session; skipped with the
reason where namespaces cannot be made.
"""
import json
import os
import select
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from microswarm.bridge.commands import Arm, EStop, FollowTrajectory, GoTo, Land, TakeOff
from microswarm.bridge.network import wire
from microswarm.mocap.pose_bus import SLOT
from microswarm.trajectory import PiecewisePolynomial

EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")


# --- wire formats -------------------------------------------------------------------------

def test_every_command_crosses_as_json_and_comes_back_equal():
    """GIVEN one command of each kind with every field set (targets of all three forms, a
    team trajectory with yaw)
    WHEN each is encoded to JSON bytes and decoded
    THEN it comes back equal, field by field (the trajectory's breaks and coefficients to the
    bit): nothing is pickled, and nothing is lost."""
    tr = PiecewisePolynomial([0.0, 1.0, 2.5], np.arange(2 * 3 * 3, dtype=float).reshape(2, 3, 3) / 7,
                             np.array([[0.1, 0.2, 0.3], [0.0, 0.0, 1.0]]))
    cmds = [Arm({"vehicles": [1, 2]}), Land("all", 2.0), TakeOff({"group": "g2"}, 1.2, 3.0),
            GoTo("all", None, (0.5, -0.25, 0.1), 2.0), GoTo({"vehicles": [3]}, (1.0, 2.0, 1.5), None, 0.0),
            FollowTrajectory("all", None, {4: tr, 7: tr}, False), FollowTrajectory("all", tr), EStop()]
    for c in cmds:
        back = wire.command_from_dict(wire.decode_json(wire.encode_json(wire.command_to_dict(c))))
        assert type(back) is type(c)
        for name in c.__dataclass_fields__:
            a, b = getattr(c, name), getattr(back, name)
            if isinstance(a, PiecewisePolynomial):
                assert np.array_equal(a.breaks, b.breaks) and np.array_equal(a.coeffs, b.coeffs)
            elif isinstance(a, dict) and a and isinstance(next(iter(a.values())), PiecewisePolynomial):
                assert a.keys() == b.keys()
                assert all(np.array_equal(a[k].coeffs, b[k].coeffs) for k in a)
            else:
                assert a == b, name


def test_a_pose_sample_crosses_bit_for_bit_and_a_wrong_one_is_refused():
    """GIVEN a pose sample of 7 vehicles (random slots, NaN where a vehicle was never seen)
    WHEN it is encoded and decoded for a flight of 7, then of 6, then cut short or with
    another magic
    THEN the 7-vehicle decode is bit for bit the same; every other one is a WireError."""
    rows = np.random.default_rng(3).normal(size=(7, SLOT))
    rows[2] = np.nan
    data = wire.encode_poses(41, 12.5, rows)
    seq, t, back = wire.decode_poses(data, 7)
    assert (seq, t) == (41, 12.5)
    assert np.array_equal(back, rows, equal_nan=True)
    for bad, n in ((data, 6), (data[:-1], 7), (b"XXXX" + data[4:], 7), (data[:10], 7)):
        with pytest.raises(wire.WireError):
            wire.decode_poses(bad, n)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_any_bytes_decode_or_raise_a_wire_error_only(data):
    """GIVEN any bytes (what a broken or hostile peer on the network could publish)
    WHEN they are decoded as a pose sample, a command and a status
    THEN each decode returns a value or raises WireError, never anything else (the receiver
    counts a WireError and drops the message; anything else would kill its loop)."""
    for decode in (lambda b: wire.decode_poses(b, 3),
                   lambda b: wire.command_from_dict(wire.decode_json(b)),
                   lambda b: wire.status_from_dict(wire.decode_json(b))):
        try:
            decode(data)
        except wire.WireError:
            pass


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["cmd", "target", "duration", "position", "offset", "height",
                                        "trajectory", "trajectories", "relative", "x"]),
                       st.one_of(st.none(), st.integers(), st.floats(), st.text(max_size=5),
                                 st.lists(st.floats(), max_size=4), st.sampled_from(["arm", "goto", "trajectory"])),
                       max_size=6))
def test_any_json_object_is_a_command_or_a_wire_error(obj):
    """GIVEN any JSON object with command-like fields of any type
    WHEN it is decoded as a command
    THEN it is a typed command or a WireError, never another exception."""
    try:
        wire.command_from_dict(obj)
    except wire.WireError:
        pass


# --- join, liveness, readmission over a real zenoh session ----------------------------------

WORKER_A = """
import sys, time
from microswarm.bridge.network.session import open_session
from microswarm.bridge.network.worker_link import SupervisorLink
from microswarm.mocap.pose_bus import PoseBus
s = open_session(connect=[sys.argv[1]], lease=0.3)
a = SupervisorLink(s, "test", "A", 9)
ok = a.measure_clock(3) and a.join(["g2"], {"host": "a"}, 5.0)["admit"]
bus = PoseBus(9)
a.start(bus, [])
print("joined", bool(ok), flush=True)
time.sleep(60)
"""

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_lost_worker_is_reported_within_half_a_second_and_refused_its_groups_until_readmitted():
    """GIVEN a supervisor's RemoteWorkers for remote groups g2, g3 listening on 127.0.0.1, and
    worker-side links (bridge/network/worker_link.py) connecting to it, each in its own zenoh
    session
    WHEN worker A joins for g2, worker B asks for g2 too, B asks for g9, A's session ends (as
    when its process is killed or its host unplugged), A' asks for g2 again, the operator
    readmits g2, A' asks once more
    THEN A is admitted and seen alive; B is refused both times with the reason; A's loss (its
    process killed with SIGKILL: no goodbye, only the 0.3 s link lease runs out) is an event
    within 0.5 s that names g2 and the onboard failsafe, and its vehicles read as failed; A'
    is refused until the readmission, then admitted."""
    from microswarm.bridge.network.remote import RemoteWorkers
    from microswarm.bridge.network.session import open_session
    from microswarm.bridge.network.worker_link import SupervisorLink
    from microswarm.clock import RealClock
    from microswarm.config import load_config
    from microswarm.bridge.daemon.supervisor import groups_of
    from microswarm.mocap.pose_bus import PoseBus
    cfg = load_config(None, n_sim=9)
    groups = {g: vs for g, vs in groups_of(cfg).items()}
    cfg_groups = dict(zip(["g2", "g3"], [groups["g1"][:3], groups["g1"][3:]]))
    ep = f"tcp/127.0.0.1:{_free_port()}"
    clock, bus = RealClock(), PoseBus(9)
    sup_session = open_session(listen=[ep], lease=0.3)
    remote = RemoteWorkers(sup_session, "test", cfg_groups, clock, bus)
    sessions = []

    def worker(name):
        s = open_session(connect=[ep], lease=0.3)
        sessions.append(s)
        return s, SupervisorLink(s, "test", name, 9)
    # worker A in a process of its own, so that it can be killed as a host dies: no goodbye
    child = subprocess.Popen([sys.executable, "-c", WORKER_A, ep], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "joined True"
        deadline = time.monotonic() + 10
        while "g2" in remote.missing() and time.monotonic() < deadline:
            remote.poll(clock.now())
            time.sleep(0.01)
        assert remote.missing() == ["g3"]
        _, b = worker("B")
        refused = b.join(["g2"], {}, 5.0)
        assert not refused["admit"] and "already flown" in refused["why"]
        assert "not remote groups" in b.join(["g9"], {}, 5.0)["why"]
        child.kill()                    # SIGKILL: the session ends without a word
        t_end = clock.now()
        while not remote.events or "lost" not in remote.events[-1].text:
            remote.poll(clock.now())
            time.sleep(0.005)
            assert clock.now() - t_end < 5.0, "the loss was never reported"
        lost = remote.events[-1]
        print(f"worker loss reported {1e3 * (lost.t - t_end):.0f} ms after SIGKILL (lease 0.3 s)")
        assert lost.t - t_end < 0.5
        assert "g2" in lost.text and "onboard failsafe" in lost.text
        assert remote.states()[cfg_groups["g2"][0].sysid] == "failed"
        _, a2 = worker("A2")
        again = a2.join(["g2"], {}, 5.0)
        assert not again["admit"] and "readmit" in again["why"]
        assert remote.readmit(["g2"]) == ["g2"]
        assert a2.join(["g2"], {}, 5.0)["admit"]
    finally:
        child.kill()
        child.wait()
        remote.close()
        for s in sessions:
            try:
                s.close()
            except Exception:
                pass
        sup_session.close()
        bus.close()


SUPERVISOR_SIDE = """
import sys, time
from microswarm.bridge.network.remote import RemoteWorkers
from microswarm.bridge.network.security import Security
from microswarm.bridge.network.session import open_session
from microswarm.bridge.daemon.supervisor import groups_of
from microswarm.clock import RealClock
from microswarm.config import load_config
from microswarm.mocap.pose_bus import PoseBus
ep, d = sys.argv[1], sys.argv[2]
groups = groups_of(load_config(None, n_sim=9))
s = open_session(listen=[ep], lease=0.3, security=Security(f"{d}/lab-ca.pem", f"{d}/sup.pem", f"{d}/sup.key"))
clock, bus = RealClock(), PoseBus(9)
remote = RemoteWorkers(s, "test", {"g2": groups["g1"][:3]}, clock, bus)
print("listening", flush=True)
remote.wait_joined(20.0)
print("joined", flush=True)
while not any("lost" in e.text for e in remote.events):
    remote.publish_poses()                  # 100 Hz, as in flight: the send buffer fills once unplugged
    remote.poll(clock.now())
    time.sleep(0.01)
print("lost", time.monotonic(), flush=True)
"""

WORKER_SIDE = """
import sys, time
from microswarm.bridge.network.security import Security
from microswarm.bridge.network.session import open_session
from microswarm.bridge.network.worker_link import SupervisorLink
from microswarm.bridge.status import Event
from microswarm.mocap.pose_bus import PoseBus
ep, d = sys.argv[1], sys.argv[2]
s = open_session(connect=[ep], lease=0.3, security=Security(f"{d}/lab-ca.pem", f"{d}/wrk.pem", f"{d}/wrk.key"))
link = SupervisorLink(s, "test", "W", 9)
assert link.measure_clock(3) and link.join(["g2"], {"host": "wrk"}, 10.0)["admit"]
link.start(PoseBus(9), [])
events = [Event(0.0, "worker W", "x" * 200) for _ in range(8)]
while not link.supervisor_gone():
    link.send_status([], events, {})        # 100 Hz of 2 kB: its send buffer fills too
    time.sleep(0.01)
print("gone", time.monotonic(), flush=True)
"""


def test_an_unplugged_host_is_reported_lost_on_both_sides_of_a_tls_link_whose_send_buffers_are_full(hosts, tmp_path):
    """GIVEN a supervisor's RemoteWorkers on host sup and a worker's link on host wrk, over
    zenoh's TLS with mutual authentication, each publishing at 100 Hz (pose samples one way,
    2 kB status the other) through TCP send buffers of 8 kB (`net.ipv4.tcp_wmem` on each
    host: a buffer that fills before the 0.3 s lease runs out, as on a slow or busy network)
    WHEN the worker's host is unplugged (its link down: silence, no TCP reset)
    THEN the supervisor reports the worker lost, and the worker sees the supervisor gone,
    each within 0.5 s (asserted under 1 s). zenoh deletes a peer's liveliness tokens only
    after closing its TLS link, which flushes into the full buffer for minutes (the worker
    was never reported lost before bridge/network/remote.py took the link's end)."""
    from pki import CA
    ca = CA(tmp_path, "lab")
    ca.issue("sup", [hosts.addr["sup"]])
    ca.issue("wrk", [])
    for host in ("sup", "wrk"):
        subprocess.run(hosts.command(host, ["sysctl", "-q", "-w", "net.ipv4.tcp_wmem=4096 8192 8192"]), check=True)
    ep = f"tls/{hosts.addr['sup']}:7447"
    procs = []

    def start(host, code):
        procs.append(subprocess.Popen(hosts.command(host, [sys.executable, "-c", code, ep, str(tmp_path)]),
                                      stdout=subprocess.PIPE, text=True, start_new_session=True))
        return procs[-1]
    try:
        sup = start("sup", SUPERVISOR_SIDE)
        assert sup.stdout.readline().strip() == "listening"
        wrk = start("wrk", WORKER_SIDE)
        assert sup.stdout.readline().strip() == "joined"
        time.sleep(1.0)                     # both ways at 100 Hz
        t_unplug = time.monotonic()
        hosts.unplug("wrk")
        seen = {}
        for who, p in (("supervisor", sup), ("worker", wrk)):
            if not select.select([p.stdout], [], [], max(0.0, t_unplug + 5.0 - time.monotonic()))[0]:
                pytest.fail(f"the {who} never noticed the other's host unplugged, 5 s on")
            seen[who] = float(p.stdout.readline().split()[-1]) - t_unplug
        print(f"\nunplugged over TLS, full send buffers: the supervisor reported the worker lost "
              f"{1e3 * seen['supervisor']:.0f} ms after, the worker saw it gone {1e3 * seen['worker']:.0f} ms after")
        assert seen["supervisor"] < 1.0 and seen["worker"] < 1.0, seen
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


# --- three hosts: the simulator, the supervisor, a worker -----------------------------------

def _three_host_config(tmp_path, hosts) -> dict:
    """One lab.toml, copied to a directory of each host (sup/, wrk/) beside that host's own
    certificate and key (host.pem, host.key) and the lab's CA (lab-ca.pem), as on real
    hosts; the supervisor's certificate names its address. Returns {host: config path}."""
    from pki import CA
    sim, sup = hosts.addr["sim"], hosts.addr["sup"]
    text = f"""
[layout]
vehicles = 12
group_size = 3
module_size = 3

[daemon]
udp_host = "{sim}"
udp_base = 14560

[mocap]
system = "optitrack"
hostname = "{sim}"
port = 1510
connect_timeout = 20.0

[network]
listen = ["tls/{sup}:7447"]
connect = ["tls/{sup}:7447"]
remote_groups = ["g3", "g4"]
join_timeout = 60.0
ca_file = "lab-ca.pem"
cert_file = "host.pem"
key_file = "host.key"
"""
    ca = CA(tmp_path, "lab")
    out = {}
    for host, addresses in (("sup", [sup]), ("wrk", [])):
        d = tmp_path / host
        d.mkdir()
        cert, key = ca.issue(host, addresses)
        cert.rename(d / "host.pem")
        key.rename(d / "host.key")
        (d / "lab-ca.pem").write_bytes(ca.pem.read_bytes())
        out[host] = d / "lab.toml"
        out[host].write_text(text)
    return out


@pytest.fixture
def hosts():
    from netns import Hosts, skip_reason
    why = skip_reason()
    if why is not None:
        pytest.skip(f"three hosts need network namespaces: {why}")
    with Hosts(["sim", "sup", "wrk", "stranger"]) as h:
        yield h


class Flight:
    """`microswarm sim` on host sim, a worker for g3, g4 on host wrk, `microswarm fly` on host sup."""

    def __init__(self, hosts, tmp_path, duration: float):
        self.sock = tmp_path / "ctl.sock"
        self.sup_log, self.wrk_log = tmp_path / "sup-log", tmp_path / "wrk-log"
        configs = _three_host_config(tmp_path, hosts)
        self.cfg, self.tmp = configs["sup"], tmp_path
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.sim = subprocess.Popen(hosts.command("sim", [EXE, "sim", "--vehicles", "12", "--config", str(self.cfg),
                                                          "--host", hosts.addr["sim"], "--duration", "300"]),
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True,
                                    start_new_session=True)
        line = self.sim.stdout.readline()           # the simulator's banner: its ports are bound
        assert "12 vehicles on UDP" in line, line
        self.worker = subprocess.Popen(hosts.command("wrk", [EXE, "worker", str(configs["wrk"]), "--groups",
                                                             "g3,g4", "--log", str(self.wrk_log)]),
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True,
                                       start_new_session=True)
        self.sup = subprocess.Popen(hosts.command("sup", [EXE, "fly", str(self.cfg), "--headless", "--duration",
                                                          str(duration), "--log", str(self.sup_log),
                                                          "--socket", str(self.sock)]),
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True,
                                    start_new_session=True)

    def close(self) -> None:
        for p in (self.sup, self.worker, self.sim):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _setpoint_rates(tlog) -> list[float]:
    """SET_ATTITUDE_TARGET frames per second of flight, one figure per whole second from the
    first setpoint to the last."""
    from tlogs import read_tlog
    times = [m._timestamp for m in read_tlog(tlog, ("SET_ATTITUDE_TARGET",))]
    if len(times) < 2:
        return []
    edges = np.arange(times[0], times[-1], 1.0)
    return list(np.histogram(times, bins=edges)[0]) if len(edges) > 1 else []


def _strangers(f, hosts) -> dict:
    """What peers on host ``stranger`` get from the supervisor's endpoint while it flies (see
    test_network_tls.probe): one with the worker's certificate (the control: the probe can
    see a session), one with no certificate, one with another CA's, one on plain TCP."""
    from pki import CA
    from test_network_tls import probe
    sup, d = hosts.addr["sup"], f.tmp
    other = CA(d, "other")
    cert, key = other.issue("intruder", [hosts.addr["stranger"]])
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:          # the supervisor's listener is up
        try:
            socket.create_connection((sup, 7447), timeout=0.5).close()
            break
        except OSError:
            time.sleep(0.2)
    ep, ca, run = f"tls/{sup}:7447", d / "sup" / "lab-ca.pem", lambda argv: hosts.command("stranger", argv)
    return {"worker's certificate": probe("tls", ep, ca, d / "wrk" / "host.pem", d / "wrk" / "host.key",
                                          "microswarm", 5.0, run),
            "no certificate": probe("tls", ep, ca, "-", "-", "microswarm", 3.0, run),
            "another CA": probe("tls", ep, ca, cert, key, "microswarm", 3.0, run),
            "plain TCP": probe("tcp", f"tcp/{sup}:7447", "-", "-", "-", "microswarm", 3.0, run)}


@pytest.mark.realtime
def test_three_hosts_fly_twelve_vehicles_with_two_groups_on_a_worker(hosts, tmp_path):
    """GIVEN three hosts (network namespaces on one bridge): `microswarm sim --vehicles 12
    --host SIM` serving UDP vehicles and NatNet on its address; the supervisor (`fly CONFIG`)
    flying g1, g2 and leaving g3, g4 to a worker (`microswarm worker CONFIG --groups g3,g4`) on
    the third host, over zenoh's TLS with mutual authentication (each host its own certificate
    of the lab's CA); and a fourth host, a stranger's
    WHEN the hover scenario flies (take-off, 6 s hover, landing), and meanwhile peers on the
    stranger's host connect to the supervisor: with a copy of the worker's certificate (the
    control), with none, with one of another CA, and on plain TCP
    THEN the control has a session (the supervisor as its peer, its clock answering); each
    stranger has no peer, no clock reply, no pose sample; both exit 0; all 12 vehicles end
    disarmed; the worker's join (with its measured clock
    offset) is in the summary; the supervisor's log holds the tlogs of vehicles 1..6 and the
    worker's of 7..12, each read back by pymavlink, each group's setpoints at 100 Hz (94..100
    setpoints in the median second of every vehicle measured on a quiet machine; asserted: at
    least 50, and the worker's groups at least 0.8 of the supervisor's, which holds however
    loaded the machine) and each tlog holding its vehicle's
    landing to disarmed."""
    from tlogs import read_tlog
    f = Flight(hosts, tmp_path, duration=6.0)
    try:
        seen = _strangers(f, hosts)
        out, err = f.sup.communicate(timeout=240)
        w_out, w_err = f.worker.communicate(timeout=60)
    finally:
        f.close()
    print(f"\nfrom the stranger's host: {seen}")
    control = seen.pop("worker's certificate")
    assert control["peers"] == 1 and control["clock_replies"] >= 1, control
    for who, got in seen.items():
        assert got == {"peers": 0, "clock_replies": 0, "poses": 0}, (who, got)
    assert f.sup.returncode == 0, err[-3000:]
    assert f.worker.returncode == 0, w_err[-3000:]
    manifest = json.loads((f.sup_log / "manifest.json").read_text())
    summary = manifest["summary"]
    assert sorted(summary["vehicles"], key=int) == [str(s) for s in range(1, 13)]
    assert all(v["state"] == "disarmed" for v in summary["vehicles"].values()), summary["vehicles"]
    joined = [e for e in summary["events"] if "joined from" in e["text"]]
    assert len(joined) == 1 and "g3, g4" in joined[0]["text"]
    remote = [n for n in summary["nodes"].values() if "clock" in n]
    assert len(remote) == 1 and "offset_ms" in remote[0]["clock"]
    medians = {}
    for sysid in range(1, 13):
        where = f.sup_log if sysid <= 6 else f.wrk_log
        other = f.wrk_log if sysid <= 6 else f.sup_log
        assert not (other / f"vehicle-{sysid}.tlog").exists()
        tlog = where / f"vehicle-{sysid}.tlog"
        rates = _setpoint_rates(tlog)
        # 100 Hz on a quiet machine; a group not run, or run at half its rate, is below 50, and a
        # worker that ticked twice per pose sample would be near 200.  Under load a worker ticks on
        # its clock when a sample is 1.5 periods late and again when the sample comes: 102-103 a
        # second were seen (a CI run beside two 250-vehicle benchmarks), hence 105
        assert len(rates) >= 8 and 50 <= np.median(rates) <= 105, (sysid, rates)
        medians[sysid] = float(np.median(rates))
        states = [m.custom_mode for m in read_tlog(tlog, ("HEARTBEAT",)) if m.get_srcSystem() == sysid]
        assert 2 in states and states[-1] == 0, (sysid, states[-5:])        # flew, ended disarmed
    # the worker's groups keep the supervisor's pace, whatever the machine's load (2 cores, 3
    # hosts and 7 processes here; beside other jobs the supervisor's groups were seen at 64 Hz)
    here, there = np.median([medians[s] for s in range(1, 7)]), np.median([medians[s] for s in range(7, 13)])
    print(f"\nsetpoint rate, median: supervisor's groups {here:.0f} Hz, worker's {there:.0f} Hz")
    assert there >= 0.8 * here, medians


@pytest.mark.realtime
@pytest.mark.parametrize("how", ["killed", "unplugged"])
def test_a_worker_lost_in_flight_leaves_its_vehicles_to_their_failsafe_and_the_rest_fly_on(hosts, tmp_path, how):
    """GIVEN the three-host flight of 12 vehicles hovering, g3 and g4 on the worker's host
    WHEN the worker is killed (its whole process group, SIGKILL: its kernel closes its TCP
    connection) or its host is unplugged (its link down: no word at all, only the 0.3 s
    zenoh lease running out)
    THEN the supervisor reports it lost within 0.5 s (asserted under 1 s, for a loaded
    machine; the figure is printed), naming g3, g4 and the onboard failsafe; the
    worker's six vehicles, read from their own telemetry, go to their failsafe (level and
    descend) and then disarm; the supervisor's own six vehicles hover on: their median hover
    error in the 3 s after the kill is within 2 cm of the 3 s before; and the flight, ended
    by `ctl shutdown`, exits 1 naming no traceback (vehicles were lost)."""
    from microswarm.bridge.operator.client import send_command
    from pymavlink.dialects.v20 import common as mavlink
    f = Flight(hosts, tmp_path, duration=60.0)
    try:
        _wait_for_twelve_flying(f)
        before = _hover_errors(f.sock, 3.0)
        t_kill = send_command(f.sock, {"cmd": "ping"})["t"]
        if how == "killed":
            os.killpg(f.worker.pid, signal.SIGKILL)
        else:
            hosts.unplug("wrk")
        states = _firmware_states(hosts.addr["sim"], range(7, 13), seconds=3.0)
        after = _hover_errors(f.sock, 3.0)
        st = send_command(f.sock, {"cmd": "status", "events": 200})["status"]
        send_command(f.sock, {"cmd": "shutdown"})
        out, err = f.sup.communicate(timeout=120)
    finally:
        f.close()
    lost = [e for e in st["events"] if "lost" in e["text"] and e["source"].startswith("worker")]
    assert len(lost) == 1 and "g3, g4" in lost[0]["text"] and "onboard failsafe" in lost[0]["text"], \
        (f"t_kill {t_kill:.2f}, status t {st['t']:.2f}, events total {st.get('events_total')}: "
         + "; ".join(f"{e['t']:.2f} {e['source']}: {e['text'][:90]}" for e in st["events"][-30:])
         + f"\nsupervisor's stderr: {err[-3000:]}")
    delay = lost[0]["t"] - t_kill
    print(f"worker loss ({how}) reported {1e3 * delay:.0f} ms after it happened")
    assert delay < 1.0
    for sysid, seen in states.items():
        assert 3 in seen and seen[-1] == 0, (sysid, seen)       # failsafe (level, descend), then disarmed
    assert np.median(after) <= np.median(before) + 0.02, (np.median(before), np.median(after))
    assert f.sup.returncode == 1 and "Traceback" not in err, err[-3000:]


def _wait_for_twelve_flying(f, timeout: float = 150.0) -> None:
    from microswarm.bridge.operator.client import CommandClientError, send_command
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if f.sup.poll() is not None:
            pytest.fail(f"the supervisor exited: {f.sup.stderr.read()[-2000:]}")
        try:
            st = send_command(f.sock, {"cmd": "status"}, timeout=1.0)["status"]
            vs = [v for g in st["groups"] for v in g["vehicles"]]
            if len(vs) == 12 and all(v["state"] == "flying" for v in vs):
                time.sleep(1.0)
                return
        except (CommandClientError, KeyError):
            pass
        time.sleep(0.2)
    pytest.fail("the twelve vehicles never reached the hover")


def _hover_errors(sock, seconds: float) -> list[float]:
    """|r - r_T| of the supervisor's own vehicles (1..6), from status snapshots over ``seconds``."""
    from microswarm.bridge.operator.client import send_command
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        st = send_command(sock, {"cmd": "status", "events": 0})["status"]
        out += [v["error_m"] for g in st["groups"] for v in g["vehicles"]
                if v["sysid"] <= 6 and v["error_m"] is not None]
        time.sleep(0.2)
    return out


def _firmware_states(host: str, sysids, seconds: float) -> dict[int, list[int]]:
    """The firmware state (HEARTBEAT custom_mode) of each vehicle over ``seconds``, read by
    this test from the vehicles themselves: a sim vehicle answers the last sender, so a
    heartbeat from here makes it report here."""
    from pymavlink.dialects.v20 import common as mavlink
    mav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
    socks = {}
    for s in sysids:
        k = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        k.setblocking(False)
        socks[s] = k
    parsers = {s: mavlink.MAVLink(None) for s in sysids}
    seen = {s: [] for s in sysids}
    end, next_hb = time.monotonic() + seconds, 0.0
    while time.monotonic() < end:
        if time.monotonic() >= next_hb:
            hb = mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)
            for s, k in socks.items():
                k.sendto(hb, (host, 14560 + s - 1))
            next_hb = time.monotonic() + 0.05
        for s, k in socks.items():
            try:
                data = k.recv(65536)
            except BlockingIOError:
                continue
            for m in parsers[s].parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and (not seen[s] or seen[s][-1] != m.custom_mode):
                    seen[s].append(m.custom_mode)
        time.sleep(0.002)
    for k in socks.values():
        k.close()
    return seen
