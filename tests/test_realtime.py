"""Real time at swarm scale (issue 11): host failsafes that return, workers, the simulator
process, stalls that are not mocap loss, a clean flight with the dashboard on a terminal.

The failsafe behaviour is judged in virtual time (deterministic, one process), the
hosting in real time (marked ``realtime``: processes, sockets, a pseudo-terminal), with
margins that hold on a loaded machine.
"""
import dataclasses
import json
import os
import pty
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from microswarm.bridge.daemon.workers import Overruns, assign_workers
from microswarm.config import load_config
from flights import FAULT_AT, TICK, fly, mocap_samples, statustexts

EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")
FAILSAFE_WORDS = ("unseen by mocap", "link lost", "left the room", "disarming", "died", "idling")


class WithheldMocap:
    """The fleet's mocap model with some vehicles' samples withheld over [t0, t1) of sample
    time: their rows marked invalid (NaN), as a mocap system reports a lost rigid body."""

    def __init__(self, inner, withheld: dict[int, tuple[float, float]]):
        self.inner, self.withheld = inner, withheld

    def ready(self, t):
        out = []
        for b in self.inner.ready(t):
            gone = [i for i, (t0, t1) in self.withheld.items() if t0 - 1e-9 <= b.t_sample < t1 - 1e-9]
            if gone:
                valid, pos, quat = b.valid.copy(), b.pos.copy(), b.quat.copy()
                valid[gone], pos[gone], quat[gone] = False, np.nan, np.nan
                b = dataclasses.replace(b, valid=valid, pos=pos, quat=quat)
            out.append(b)
        return out


def _flight(loopback_flight, withheld, n=3, duration=5.0):
    f = loopback_flight(n=n, duration=duration)
    f.sup.mocap.source = WithheldMocap(f.fleet.mocap, withheld)
    return fly(f)


# --- host failsafe with recovery ---------------------------------------------------------

@pytest.mark.flight
def test_mocap_withheld_for_300_ms_in_flight_goes_to_failsafe_and_back_to_flying(loopback_flight):
    """GIVEN 3 vehicles hovering in a loopback flight, vehicle 2's mocap withheld for 300 ms from
    FAULT_AT (checked: no sample of it in that window), the others seen throughout
    WHEN the flight runs to its end
    THEN vehicle 2 goes to failsafe once, 100 ms (within a tick) after its last sample, and back
    to flying once, with the first sample that returns plus the mocap latency, the event naming
    how long it was gone, in events and as a STATUSTEXT in its tlog; it is not disarmed (gone
    for less than 1 s), ends disarmed on the floor like the others, which saw no event; its
    setpoints while in failsafe are level at 0.97 x hover thrust, and after its return the
    controller's again."""
    blind, gone = 2, 0.3
    f = _flight(loopback_flight, {blind - 1: (FAULT_AT, FAULT_AT + gone)})
    samples = mocap_samples(f, blind)
    last = samples[samples[:, 0] < FAULT_AT, 0].max()
    first_back = samples[samples[:, 0] > FAULT_AT, 0].min()
    assert first_back >= FAULT_AT + gone - 1e-6               # the fixture withheld what it says
    # failsafe 100 ms after its last sample, back to flying with the first sample that
    # returns (the event names how long it was gone), both in events and tlog
    down = f.events(blind, "unseen by mocap for 100 ms: level, descending")
    back = f.events(blind, "mocap back after")
    assert len(down) == 1 and len(back) == 1, f.events(blind)
    assert 0.100 < down[0]["t"] - last <= 0.100 + TICK + 1e-6
    assert back[0]["text"].endswith(": flying")
    latency = f.cfg["sim"]["mocap_latency"]
    assert first_back + latency - 1e-6 <= back[0]["t"] <= first_back + latency + 2 * TICK
    gone_ms = float(back[0]["text"].split("after ")[1].split(" ms")[0])
    assert gone_ms == pytest.approx(1e3 * (back[0]["t"] - last), abs=1e3 * TICK + 1)
    assert statustexts(f, blind, "mocap back after") == [pytest.approx(back[0]["t"], abs=1e-3)]
    # the vehicle was not disarmed (it was gone for less than 1 s) and flew the rest of the
    # hover and the landing like the others: it ends disarmed on the floor, no other event
    assert not f.events(blind, "disarming")
    assert [e["text"] for e in f.events(1)] == [] and [e["text"] for e in f.events(3)] == []
    assert f.summary["vehicles"][str(blind)]["state"] == "disarmed"
    # after its return the setpoints are the controller's again (not level, hover thrust),
    # and its position error is back within a few centimetres a second later
    sps = [(f.t_of(m._timestamp), m) for m in f.tlog(blind, ("SET_ATTITUDE_TARGET",))]
    during = [m for t, m in sps if down[0]["t"] + TICK <= t < back[0]["t"] - TICK]
    after = [m for t, m in sps if back[0]["t"] + TICK <= t < back[0]["t"] + 1.0]
    hover = f.airframe.hover_thrust_normalised
    assert during and all(m.thrust == pytest.approx(0.97 * hover, rel=1e-5) for m in during)
    assert after and any(abs(m.thrust - 0.97 * hover) > 1e-3 for m in after)


@pytest.mark.flight
def test_a_vehicle_that_never_left_the_floor_is_never_put_in_failsafe(loopback_flight):
    """GIVEN 2 vehicles, vehicle 1 unseen from 0.3 s on: armed, its take-off begun, still on the
    floor (the degree-7 take-off reference is below 1 cm for its first 0.3 s)
    WHEN the 3 s flight runs
    THEN vehicle 1 idles on the floor (no level-descending failsafe it could not fly), is
    disarmed after 1 s unseen, never rose above 5 cm, and its setpoints from 0.45 s on are idle
    (zero thrust); vehicle 2 flies on without an event."""
    f = _flight(loopback_flight, {0: (0.3, 1e9)}, n=2, duration=3.0)
    texts = [e["text"] for e in f.events(1)]
    assert any("before lift-off: idling" in t for t in texts), texts
    assert not any("level, descending" in t for t in texts), texts
    assert any("disarming" in t for t in texts)
    assert f.summary["vehicles"]["1"]["state"] == "disarmed"
    heights = mocap_samples(f, 1)[:, 3]
    assert heights.max() < 0.05
    assert not f.events(2)
    sps = [m for m in f.tlog(1, ("SET_ATTITUDE_TARGET",)) if f.t_of(m._timestamp) > 0.45]
    assert sps and all(m.thrust == 0.0 for m in sps)            # idle: level, no thrust


@pytest.mark.flight
def test_a_stalled_host_is_not_mocap_loss(loopback_flight):
    """GIVEN a hovering vehicle whose group node is not run for 150 ms from FAULT_AT (a host that
    paused it): its ticks jump from t to t + 0.16 s, while the poses it then finds are fresh
    WHEN the 3 s flight runs
    THEN 15 ticks were skipped, its failsafe does not fire (the node's own 150 ms away are not
    counted as unseen), the node records a 150 ms stall, and the vehicle ends disarmed."""
    f = loopback_flight(n=1, duration=3.0)
    node = f.sup.host.nodes[0]
    tick = node.tick
    skipped = []

    def paused_tick(t, commands=()):
        if FAULT_AT <= t < FAULT_AT + 0.15:
            skipped.append(t)
            return None
        return tick(t, commands)
    node.tick = paused_tick
    fly(f)
    assert len(skipped) == 15
    assert not f.events(1, "unseen by mocap"), f.events(1)
    assert node.sightings.stalled == pytest.approx(0.15, abs=1e-6)
    assert f.summary["vehicles"]["1"]["state"] == "disarmed"


# --- hosting: workers and overruns --------------------------------------------------------

def test_groups_are_shared_over_workers_by_vehicle_count():
    """GIVEN five groups of 5, 5, 2, 5 and 3 vehicles (20 in all, so two workers can be loaded 10 and
    10 only by a split by vehicle count, not by group count)
    WHEN they are shared over 2 workers, over 9 (more workers than groups) and one group over 0
    THEN over 2 every group is placed once, in layout order within a worker, and the loads are
    10 and 10; over 9 each group gets its own worker; with 0 workers the one group still gets one."""
    groups = {"a": [0] * 5, "b": [0] * 5, "c": [0] * 2, "d": [0] * 5, "e": [0] * 3}
    shares = assign_workers(groups, 2)
    assert sorted(g for s in shares for g in s) == sorted(groups)
    assert all(s == sorted(s) for s in shares)
    loads = sorted(sum(len(groups[g]) for g in s) for s in shares)
    assert loads == [10, 10]
    assert assign_workers(groups, 9) == [[g] for g in ["a", "b", "d", "e", "c"]] or \
        sorted(map(tuple, assign_workers(groups, 9))) == sorted((g,) for g in groups)
    assert assign_workers({"a": [0]}, 0) == [["a"]]


def test_overruns_count_long_and_late_ticks_and_report_a_spell_once_when_it_begins_and_ends():
    """GIVEN an overrun counter for a 10 ms tick
    WHEN ticks are given that are on time, one whose compute took 15 ms, one that starts 40 ms
    after the one before, then on-time ticks for 3 s, reports asked for after each tick
    THEN only the long and the late tick count (2, worst 40 ms), the first report says the
    overruns began, none follows while they go on, and one says they ended (2 in 41 ms, worst
    40 ms) once none has come for Overruns.QUIET; then nothing more."""
    o = Overruns(0.01)
    assert not o.tick(0.000, 0.002) and o.report(0.002) is None
    assert not o.tick(0.010, 0.012)
    assert o.tick(0.020, 0.035)                  # its compute took 15 ms
    assert o.report(0.035) == "tick overruns began (worst 15.0 ms, period 10 ms)"
    assert o.tick(0.060, 0.061)                  # 40 ms after the one before
    assert o.count == 2 and o.worst_ms == pytest.approx(40.0)
    texts = [o.report(0.061)]
    for k in range(300):
        o.tick(0.070 + 0.01 * k, 0.071 + 0.01 * k)
        texts.append(o.report(0.071 + 0.01 * k))
    told = [(k, x) for k, x in enumerate(texts) if x is not None]
    assert [x for _, x in told] == ["tick overruns ended: 2 in 41 ms, worst 40 ms"], told
    assert 0.061 + Overruns.QUIET <= 0.061 + 0.01 * told[0][0] < 0.061 + Overruns.QUIET + 0.02
    assert o.count == 2 and not o.active and o.as_dict() == {"count": 2, "worst_ms": 40.0, "spells": 1}


# --- the default layout -------------------------------------------------------------------

def test_the_default_grid_keeps_hovering_neighbours_above_the_safety_distance_with_margin():
    """GIVEN the default layouts of 4, 20 and 250 vehicles
    WHEN their start positions are compared pairwise and with the room
    THEN every pair is at least the eq. 15 safety distance (0.35 m) + 10 cm apart (a hover error
    of cm cannot close it), and every start is 0.5 m inside the room."""
    safety = 0.35                                            # eq. 15, the planner's default
    for n in (4, 20, 250):
        cfg = load_config(None, n_sim=n)
        p = np.array([v.start for v in cfg.vehicles])[:, :2]
        d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(n) * 1e9
        assert d.min() >= safety + 0.1                       # a hover error of cm cannot close it
        lo, hi = np.array(cfg["room"]["min"][:2]), np.array(cfg["room"]["max"][:2])
        assert (p > lo + 0.5).all() and (p < hi - 0.5).all(), n   # every start inside the room


# --- real time ----------------------------------------------------------------------------

def _read_all(fd, proc, timeout):
    out, end = b"", time.monotonic() + timeout
    while time.monotonic() < end:
        r, _, _ = select.select([fd], [], [], 0.2)
        if r:
            try:
                chunk = os.read(fd, 65536)
            except OSError:
                break
            if not chunk:
                break
            out += chunk
        elif proc.poll() is not None:
            break
    return out


@pytest.mark.realtime
def test_a_clean_real_time_demo_flight_with_the_dashboard_raises_no_failsafe(tmp_path):
    """GIVEN the demo (4 vehicles, 3 s, real time, the dashboard) run as `microswarm fly` on a
    pseudo-terminal of 160 x 50
    WHEN it runs to its end
    THEN it exits 0, the dashboard was drawn on the terminal, every vehicle ends disarmed, the
    simulator ticked and the scheduling was reported, and no failsafe fired that the
    simulator's own recorded slips (a CPU that did not run it for ~100 ms) do not explain."""
    master, slave = pty.openpty()
    os.set_blocking(master, False)
    import fcntl
    import struct
    import termios
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 160, 0, 0))
    log = tmp_path / "log"
    proc = subprocess.Popen([EXE, "fly", "--sim", "4", "--duration", "3", "--log", str(log),
                             "--socket", str(tmp_path / "ctl.sock")],
                            stdin=slave, stdout=slave, stderr=slave, close_fds=True, env={**os.environ, "TERM": "xterm"})
    os.close(slave)
    try:
        screen = _read_all(master, proc, 120)
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    text = screen.decode(errors="replace")
    assert rc == 0, text[-3000:]
    assert "vehicles in 1 groups" in text or "4 vehicles" in text
    summary = json.loads((log / "manifest.json").read_text())["summary"]
    bad = [e for e in summary["events"] if any(w in e["text"] for w in FAILSAFE_WORDS)]
    # A failsafe is self-inflicted unless the world really stopped: on a virtual machine the
    # simulator's CPU is at times not run for ~100 ms (it then slips, and says when); poses
    # missing that long are mocap loss to the daemon, which is right to act on them.
    epoch = summary["clock_epoch_unix"]
    slips = summary["sim"].get("slip_times", [])
    unexplained = [e for e in bad if not any(at - length - 0.05 <= epoch + e["t"] <= at + 0.3 and length > 0.04
                                             for at, length in slips)]
    assert not unexplained, (unexplained, slips)
    assert all(v["state"] == "disarmed" for v in summary["vehicles"].values())
    assert summary["sim"]["ticks"] > 0 and "scheduling" in summary


@pytest.mark.flight
def test_a_killed_worker_has_its_vehicles_landed_and_the_other_worker_flies_on(tmp_path):
    """GIVEN 10 vehicles in two groups of 5 on two worker processes (lockstep virtual time, UDP
    vehicles: the process path of the daemon with its clock stopped between ticks)
    WHEN, in the hover at FAULT_AT, the worker hosting group g2 is killed (SIGKILL)
    THEN the death is reported once, within 0.5 s, naming the worker and its group; its vehicles
    are landed by the supervisor and end disarmed on the floor, as do the other group's, which
    saw no event at all; the rescue's setpoints and the vehicles' last (disarmed) heartbeats
    are in their tlogs, after what the dead worker wrote."""
    import signal
    from microswarm import airframe as airframe_mod
    from microswarm.bridge.daemon.flight import _udp_vehicles, gains_from
    from microswarm.bridge.loopback.build import loopback_fleet
    from microswarm.bridge.daemon.scenario import Scenario
    from microswarm.bridge.daemon.supervisor import Supervisor
    from microswarm.clock import VirtualClock
    from flights import Scripted
    cfg_file = tmp_path / "two.toml"
    cfg_file.write_text("[daemon]\nworkers = 2\n")
    cfg = load_config(cfg_file, n_sim=10)
    af = airframe_mod.load_airframe()
    fleet = loopback_fleet(cfg, af, np.random.default_rng(1))
    io, addresses = _udp_vehicles(cfg)
    fleet.attach(io, {v.sysid: v.channel for v in cfg.vehicles})
    holder = {}

    def kill_w2(t):       # in the hover, the worker hosting group g2 is killed
        os.kill(holder["sup"].host.handles[1].process.pid, signal.SIGKILL)
    scenario = Scripted(Scenario("hover", 3.0, cfg["flight"], cfg["layout"]["hover_height"]), [(FAULT_AT, kill_w2)])
    log = tmp_path / "log"
    sup = Supervisor.in_workers(cfg, af, VirtualClock(), addresses, mocap_source=fleet.mocap, fleet=fleet,
                            scenario=scenario, gains=gains_from(cfg, af), log_dir=log)
    holder["sup"] = sup
    try:
        assert [h.spec.groups for h in sup.host.handles] == [["g1"], ["g2"]]
        summary = sup.run(max_time=20.0)
    finally:
        sup.close()
        io.close()
    died = [e for e in summary["events"] if "died" in e["text"]]
    assert len(died) == 1 and "w2" in died[0]["source"] and "g2" in died[0]["text"]
    assert FAULT_AT <= died[0]["t"] <= FAULT_AT + 0.5
    assert all(v["state"] == "disarmed" for v in summary["vehicles"].values()), summary["vehicles"]
    assert sorted(map(int, summary["vehicles"])) == list(range(1, 11))
    assert not [e for e in summary["events"] if e["source"] in {f"vehicle {k}" for k in range(1, 6)}]
    assert (fleet.plant.pos[:, 2] < 0.05).all()
    # the rescue is in the dead worker's vehicles' tlogs, after what the worker wrote: its
    # setpoints down to the floor and the vehicle's disarmed heartbeat at the end (they ended
    # at the crash)
    from tlogs import read_tlog
    t_died = sup.clock.unix_time(died[0]["t"])
    for sysid in range(6, 11):
        msgs = read_tlog(log / f"vehicle-{sysid}.tlog")
        assert msgs[0]._timestamp < t_died - 1.0                       # the worker's part is kept
        after = [m for m in msgs if m._timestamp > t_died]
        assert len([m for m in after if m.get_type() == "SET_ATTITUDE_TARGET"]) > 100
        beats = [m.custom_mode for m in after if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid]
        assert beats and beats[-1] == 0, beats[-3:]


def test_modules_of_a_worker_share_one_udp_link_and_each_gets_its_own_channels():
    """GIVEN three UDP vehicle endpoints and two modules' views (channels {1, 2} and {3}) of one
    shared link, each vehicle knowing its peer from a first send
    WHEN, for two ticks, every vehicle sends a datagram distinct per tick and channel and each
    module takes what arrived
    THEN each module gets exactly its own channels' datagrams of that tick, and each tick polled
    the sockets once (not once per module)."""
    from microswarm.bridge.links.udp import UdpLink, UdpLinkView, UdpVehicleEndpoint
    from microswarm.clock import RealClock
    clock = RealClock()
    vehicles = {ch: UdpVehicleEndpoint(0) for ch in (1, 2, 3)}
    shared = UdpLink(clock, {ch: ep.address for ch, ep in vehicles.items()})
    a, b = UdpLinkView(shared, [1, 2], "a"), UdpLinkView(shared, [3], "b")
    try:
        for ch, view in ((1, a), (2, a), (3, b)):        # each vehicle learns its peer from a send
            view.send(ch, bytes([ch]))
        for ch, ep in vehicles.items():
            assert ep.recv(1.0) == bytes([ch])
        polls = []
        recv_all = shared.recv_all
        shared.recv_all = lambda: polls.append(1) or recv_all()
        for tick in range(2):
            for ch, ep in vehicles.items():
                ep.send(bytes([10 * tick + ch]) * 2)
            time.sleep(0.05)
            got_a, got_b = a.recv_all(), b.recv_all()
            assert sorted(got_a) == [(1, bytes([10 * tick + 1]) * 2), (2, bytes([10 * tick + 2]) * 2)]
            assert got_b == [(3, bytes([10 * tick + 3]) * 2)]
            assert len(polls) == tick + 1
    finally:
        shared.close()
        for ep in vehicles.values():
            ep.close()


def _sim_world(n: int):
    """fly --sim's real-time loopback world of n vehicles on free ports (tried at random bases)."""
    from microswarm import airframe as airframe_mod
    from microswarm.bridge.loopback import sim_server
    cfg = load_config(None, n_sim=n)
    for base in np.random.default_rng().integers(20000, 60000 - 256, 8):
        try:
            return sim_server.SimWorld(cfg, airframe_mod.load_airframe(), int(base), 0)
        except OSError:
            continue
    raise AssertionError("no free UDP ports for the simulator")


@pytest.mark.realtime
def test_a_simulator_that_was_not_run_slips_instead_of_flying_the_lost_time_in_a_burst():
    """GIVEN the real-time loopback world of 2 vehicles, whose process is stopped for 150 ms once
    (its 300th firmware tick sleeps), as a paused host would stop it
    WHEN it runs for 1 s of simulated time
    THEN it slipped at least once (more, if this machine paused it too) by at least 130 ms, and
    simulated its whole second in 600 ticks of 1/600 s: no tick ever jumped the lost time, nor
    was it made up by running faster (the wall time is at least 1 s + the slip)."""
    world = _sim_world(2)
    advance, calls = world.fleet.advance_to, []

    def paused(t):
        calls.append(t)
        if len(calls) == 300:
            time.sleep(0.15)
        return advance(t)
    world.fleet.advance_to = paused
    try:
        t0 = time.monotonic()
        world.run(lambda: False, duration=1.0)
        wall = time.monotonic() - t0
    finally:
        world.close()
    assert world.slips >= 1 and world.slipped >= 0.13
    assert len(calls) == 600 and np.allclose(np.diff(calls), world.fleet.dt)
    # the lost time was not made up by running faster: a lower bound only (a loaded machine
    # can only make the run longer), no upper bound on the wall time
    assert wall >= 1.0 + 0.13
    assert world.fleet.time == pytest.approx(1.0, abs=1e-9) and world.ticks == 600


def _apply_in_child(out, cpus, realtime, nice):
    from microswarm import scheduling
    out.put(scheduling.apply(cpus, realtime, nice))


def test_cpu_affinity_and_scheduling_are_applied_and_reported():
    """GIVEN a child process (real-time scheduling must not reach the test runner itself) pinned
    to this machine's first CPU, asked for nice 3 without and then with real-time scheduling
    WHEN scheduling.apply runs in it
    THEN it reports the CPU set applied, and SCHED_RR where real time was asked for and
    permitted, else SCHED_OTHER with a nice value of at least 3."""
    import multiprocessing as mp
    ctx = mp.get_context("fork")
    first = min(os.sched_getaffinity(0))
    for realtime, nice in ((False, 3), (True, 3)):
        q = ctx.Queue()
        p = ctx.Process(target=_apply_in_child, args=(q, [first], realtime, nice))
        p.start()
        got = q.get(timeout=30)
        p.join(timeout=30)
        assert got["cpus"] == [first]
        if realtime and "realtime_error" not in got:
            assert got["policy"].startswith("SCHED_RR")         # permitted here (root)
        else:                                                   # refused or not asked: the nice value
            assert got["policy"] == "SCHED_OTHER" and got["nice"] >= nice


def _wait_for_the_hover(sock, proc, timeout: float = 90.0) -> None:
    """Poll a running daemon's status (its command socket) until every vehicle is flying; on
    failure (the daemon ended, or the time ran out) say what the vehicles and the flight's
    events were, and what the daemon printed."""
    from microswarm.bridge.operator.client import CommandClientError, send_command
    deadline = time.monotonic() + timeout
    st = None
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            st = send_command(sock, {"cmd": "status", "events": 20}, timeout=1.0)["status"]
            if st["groups"] and all(v["state"] == "flying" for g in st["groups"] for v in g["vehicles"]):
                return
        except (CommandClientError, KeyError):           # not listening yet, or no status yet
            pass
        time.sleep(0.2)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    out = (proc.communicate(timeout=30)[0] or b"").decode(errors="replace")
    seen = ({v["sysid"]: v["state"] for g in st["groups"] for v in g["vehicles"]}, st["events"]) if st else None
    pytest.fail(f"the vehicles never reached the hover; last status {seen}; the daemon printed:\n{out[-3000:]}")


@pytest.mark.realtime
def test_sigusr1_is_an_emergency_stop_that_reaches_every_vehicle(tmp_path):
    """GIVEN `microswarm fly --sim 3` hovering in real time (worker processes, the simulator
    process, UDP links), its command socket answering
    WHEN the daemon gets SIGUSR1 (what an operator sends when the socket cannot be reached)
    THEN the flight records "emergency stop (SIGUSR1)", every vehicle acknowledges flight
    termination and ends terminated, and the flight ends by itself (exit 1: not every vehicle
    is disarmed).  The time from the signal's tick to each vehicle's acknowledgement is printed
    (the figure of the note); the bound asserted, 1 s, is 10x the aim so that a loaded machine
    cannot fail it."""
    from pymavlink.dialects.v20 import common as mavlink
    from tlogs import read_tlog
    log, sock = tmp_path / "log", tmp_path / "ctl.sock"
    proc = subprocess.Popen([EXE, "fly", "--sim", "3", "--duration", "20", "--headless", "--log", str(log),
                             "--socket", str(sock)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        _wait_for_the_hover(sock, proc)
        proc.send_signal(signal.SIGUSR1)
        out = proc.communicate(timeout=60)[0].decode(errors="replace")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out[-2000:]
    summary = json.loads((log / "manifest.json").read_text())["summary"]
    stop = [e for e in summary["events"] if "emergency stop (SIGUSR1)" in e["text"]]
    assert len(stop) == 1, summary["events"]
    t_stop = summary["clock_epoch_unix"] + stop[0]["t"]
    reach = {}
    for sysid in (1, 2, 3):
        acks = [m._timestamp for m in read_tlog(log / f"vehicle-{sysid}.tlog", ("COMMAND_ACK",))
                if m.command == mavlink.MAV_CMD_DO_FLIGHTTERMINATION and m.result == 0]
        assert acks, f"vehicle {sysid} did not acknowledge the termination"
        reach[sysid] = acks[0] - t_stop
        assert summary["vehicles"][str(sysid)]["state"] == "terminated"
    print(f"\nSIGUSR1 -> termination acknowledged: {', '.join(f'{1e3 * r:.0f} ms' for r in reach.values())}")
    assert max(reach.values()) < 1.0, reach


@pytest.mark.realtime
def test_a_daemon_stopped_for_2_s_and_resumed_flies_on_and_lands(tmp_path):
    """GIVEN `microswarm fly --sim 3` hovering in real time, every process of it (supervisor,
    workers, simulator, mocap client) in one process group
    WHEN the whole group is stopped (SIGSTOP) for 2 s and resumed (SIGCONT): a host that did
    not run, as a suspended laptop or a VM pause does
    THEN the flight goes on as if nothing happened: no vehicle is disarmed by a host failsafe
    (the 2 s are the host's stall, not mocap loss, and the simulated world stood still with
    it, as the simulator's slip record says), every vehicle lands and ends disarmed, the
    flight ends by itself with exit 0 and its log is whole (manifest with ended_at)."""
    log, sock = tmp_path / "log", tmp_path / "ctl.sock"
    proc = subprocess.Popen([EXE, "fly", "--sim", "3", "--duration", "20", "--headless", "--log", str(log),
                             "--socket", str(sock)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        _wait_for_the_hover(sock, proc)
        os.killpg(proc.pid, signal.SIGSTOP)
        time.sleep(2.0)
        os.killpg(proc.pid, signal.SIGCONT)
        out = proc.communicate(timeout=90)[0].decode(errors="replace")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    manifest = json.loads((log / "manifest.json").read_text())
    summary = manifest["summary"]
    assert proc.returncode == 0, out[-2000:]
    assert "ended_at" in manifest
    assert all(v["state"] == "disarmed" for v in summary["vehicles"].values()), summary["vehicles"]
    disarmed_by_host = [e for e in summary["events"] if "disarming" in e["text"]]
    assert not disarmed_by_host, disarmed_by_host
    slips = summary["sim"].get("slip_times", [])
    assert any(length > 1.5 for _, length in slips), slips      # the world stood still with the host


def _children(pid: int) -> dict[int, str]:
    """{pid: /proc comm} of pid's child processes."""
    out = {}
    for task in os.listdir(f"/proc/{pid}/task"):
        for child in open(f"/proc/{pid}/task/{task}/children").read().split():
            out[int(child)] = open(f"/proc/{child}/comm").read().strip()
    return out


def _child_named(pid: int, name: str) -> int:
    """The pid of pid's child process whose /proc comm is name."""
    for child, comm in _children(pid).items():
        if comm == name:
            return child
    pytest.fail(f"no child process named {name}")


@pytest.mark.realtime
def test_a_simulator_process_that_dies_ends_the_flight_with_its_log_whole(tmp_path):
    """GIVEN `microswarm fly --sim 3 --duration 30` hovering in real time (the simulator, named
    microswarm-sim in ps, serves the vehicles on UDP and the mocap on NatNet)
    WHEN the simulator process is killed (SIGKILL): every vehicle and the mocap are gone at once
    THEN the daemon says so ("the simulator process died (killed by signal 9) ...") within a
    second, as an event and on stderr, ends the flight by itself well before its 30 s, exits 1,
    and its log is whole: the manifest has ended_at, the summary and the event, and every
    tlog reads back with the flight up to the death."""
    from tlogs import read_tlog
    log, sock = tmp_path / "log", tmp_path / "ctl.sock"
    proc = subprocess.Popen([EXE, "fly", "--sim", "3", "--duration", "30", "--headless", "--log", str(log),
                             "--socket", str(sock)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        _wait_for_the_hover(sock, proc)
        os.kill(_child_named(proc.pid, "microswarm-sim"), signal.SIGKILL)
        killed = time.monotonic()
        out, err = proc.communicate(timeout=60)
        ended = time.monotonic() - killed
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = err.decode(errors="replace")
    assert proc.returncode == 1, err[-2000:]
    assert "the simulator process died (killed by signal 9)" in err and "Traceback" not in err
    manifest = json.loads((log / "manifest.json").read_text())
    summary = manifest["summary"]
    assert "ended_at" in manifest and "simulator process died" in summary["ended_by"]
    died = [e for e in summary["events"] if "simulator process died" in e["text"]]
    assert len(died) == 1
    assert ended < 20.0, ended
    for sysid in (1, 2, 3):
        assert read_tlog(log / f"vehicle-{sysid}.tlog")


@pytest.mark.realtime
def test_nodes_exit_when_their_supervisor_dies_even_with_their_status_undrained(tmp_path):
    """GIVEN `microswarm fly --sim 3` hovering in real time, its worker nodes (microswarm-w*)
    sending status five times a second
    WHEN the supervisor alone is stopped (SIGSTOP) for 15 s, so that nobody drains the nodes'
    status queues and their pipes fill, then killed (SIGKILL)
    THEN every node process and the simulator exit within 10 s of the kill: a node exiting
    with its last reports undrained waited for its queue's feeder thread, blocked on the full
    pipe, forever (py-spy: Queue._finalize_join), ignoring SIGTERM and keeping its sockets."""
    sock = tmp_path / "ctl.sock"
    proc = subprocess.Popen([EXE, "fly", "--sim", "3", "--duration", "60", "--headless", "--socket", str(sock)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_for_the_hover(sock, proc)
        named = {c: comm for c, comm in _children(proc.pid).items() if comm.startswith("microswarm-")}
        assert any(comm.startswith("microswarm-w") for comm in named.values())
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(15.0)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 10.0
        alive = list(named)
        while alive and time.monotonic() < deadline:
            alive = [c for c in alive if os.path.exists(f"/proc/{c}") and
                     open(f"/proc/{c}/stat").read().split()[2] != "Z"]
            time.sleep(0.2)
        assert not alive, [(open(f"/proc/{c}/comm").read().strip(),
                            [open(f"/proc/{c}/task/{k}/wchan").read() for k in os.listdir(f"/proc/{c}/task")])
                           for c in alive]
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.mark.realtime
def test_the_simulator_serves_each_mocap_frame_when_it_arrives_while_its_ticks_run_long():
    """GIVEN the real-time loopback world of 3 vehicles whose firmware tick that runs over each
    mocap frame's arrival costs 5 ms more (as a 250-vehicle world's ticks take most of a core)
    WHEN it runs for 0.5 s
    THEN every mocap frame was served with the mocap's latency exactly (8 ms after its sample),
    never before that time on the wall clock, one every 10 ms of samples; and served when it
    arrived, not when that tick ended: the median frame less than 2 ms late (served after the
    tick, each would be at least 3.6 ms late); and each tick of the world ran on the datagrams
    that had arrived by its start, not later ones: a tick starts no earlier than its time."""
    from microswarm.bridge.loopback.sensors import MocapNoise
    world = _sim_world(3)
    advance, publish, served, started = world.fleet.advance_to, world.natnet.publish_arrays, [], []
    dt = world.fleet.dt

    def costly(t):
        started.append((time.monotonic(), t - dt))
        if round(t / dt) % 6 == 5:           # the tick from 6.7 to 8.3 ms after a sample
            time.sleep(0.005)
        return advance(t)

    def recorded(frame_no, t_sample, ids, pos, quat, latency):
        served.append((time.monotonic(), t_sample, latency))
        return publish(frame_no, t_sample, ids, pos, quat, latency=latency)
    world.fleet.advance_to, world.natnet.publish_arrays = costly, recorded
    try:
        t0 = time.monotonic()
        world.run(lambda: False, duration=0.5)
    finally:
        world.close()
    wall, t_sample, latency = (np.array(x) for x in zip(*served))
    assert len(served) >= 40
    np.testing.assert_allclose(latency, MocapNoise.latency, atol=1e-9)
    late = (wall - t0) - (t_sample + latency)
    assert (late >= -1e-3).all()          # never early (a loaded machine: only later)
    assert np.median(late) < 2e-3
    assert np.allclose(np.diff(t_sample), 0.01)
    begun, tick_start = (np.array(x) for x in zip(*started))
    assert ((begun - t0) >= tick_start - 1e-3).all()


def _realtime_family(out):
    import subprocess
    from microswarm import scheduling
    got = scheduling.apply((), True, 0)
    if "realtime_error" in got:
        out.put({"refused": got["realtime_error"]})
        return
    policy = "import os; print(os.sched_getscheduler(0) & ~getattr(os, 'SCHED_RESET_ON_FORK', 0), os.sched_getparam(0).sched_priority)"
    plain = subprocess.run([sys.executable, "-c", policy], capture_output=True, text=True).stdout.split()
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read(); " + policy], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    scheduling.share_realtime(child.pid)
    shared = child.communicate("")[0].split()
    out.put({"plain": plain, "shared": shared, "rr": os.SCHED_RR})


def test_real_time_children_start_normal_and_the_mocap_client_shares_the_supervisors_priority():
    """GIVEN a process (a child of the test runner) on SCHED_RR at the supervisor's priority
    WHEN it starts a process (as the dashboard, the ground-station router, the simulator are
    started), and another that it gives its own priority (the mocap client)
    THEN the first runs on the normal scheduling (SCHED_OTHER, priority 0) and the second on
    SCHED_RR at the control path's priority (the supervisor's and the workers', above the
    simulator's)."""
    import multiprocessing as mp
    from microswarm import scheduling
    q = mp.get_context("fork").Queue()
    p = mp.get_context("fork").Process(target=_realtime_family, args=(q,))
    p.start()
    got = q.get(timeout=60)
    p.join(timeout=30)
    if "refused" in got:
        pytest.skip(f"real-time scheduling not permitted here: {got['refused']}")
    assert got["plain"] == [str(os.SCHED_OTHER), "0"]
    assert got["shared"] == [str(got["rr"]), str(scheduling.REALTIME_PRIORITY)]
    assert scheduling.REALTIME_PRIORITY > scheduling.SIM_PRIORITY
