"""Flights across hosts over zenoh (bridge/network/, docs/network.md).

The wire formats against their own decoders and against malformed bytes; the supervisor's
join, liveness and readmission against a real worker-side link over a real zenoh session
on 127.0.0.1; and whole flights across three hosts made of Linux network namespaces (the
simulator, the supervisor and a worker, each on its own address), skipped with the reason
where namespaces cannot be made.
"""
import json
import os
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
