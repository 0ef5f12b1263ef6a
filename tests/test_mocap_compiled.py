"""The mocap node's compiled per-frame arithmetic (mocap/compiled) against its numpy references:
the velocity filter, the attitude-rate filter and relative_rotvec (mocap/velocity.py), the
node's check of a frame and what it publishes (mocap/node.py), the mocap client's wire poses
(mocap/sources.ClientStream)."""
from __future__ import annotations

import json
import struct

import numpy as np
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from microswarm.mocap import compiled
from microswarm.mocap.frame import MocapBatch
from microswarm.mocap.node import MocapNode
from microswarm.mocap.pose_bus import PoseBus
from microswarm.mocap.sources import POSES, ClientStream
from microswarm.mocap.velocity import AttitudeRateFilter, VelocityFilter, relative_rotvec

TIGHT = dict(rtol=1e-12, atol=1e-12)   # libm and einsum's order may differ elsewhere; here they are bitwise


def _same(a, b, exact: bool) -> None:
    if exact:
        np.testing.assert_array_equal(a, b)   # NaN equals NaN here
    else:
        np.testing.assert_allclose(a, b, **TIGHT)


# a frame: (vehicle indices, what happens to the time of each: a step, a duplicate, late, NaN)
_frame = st.tuples(
    st.lists(st.integers(0, 5), max_size=8),
    st.lists(st.sampled_from(["step", "step", "step", "dup", "late", "nan_t", "nan_z", "mid", "long"]), min_size=8, max_size=8),
    st.integers(0, 2**32 - 1),
    st.booleans())


@settings(max_examples=200, deadline=None)
@given(frames=st.lists(_frame, min_size=1, max_size=25), reset=st.integers(-1, 24))
def test_compiled_velocity_filter_equals_the_numpy_reference_bit_for_bit(frames, reset):
    """GIVEN two velocity filters of 6 vehicles, one compiled, one the numpy reference, and
    frames of any vehicles (none, some, one several times: those go through the reference),
    with random steps of time, duplicate times, late samples, NaN times and positions, long gaps,
    first samples of a vehicle and a reset of some vehicles midway
    WHEN both are fed the same frames
    THEN every state array (t, p, v, P00, P01, P11) and counter is equal bit for bit, and so
    is the prediction to a later time."""
    a, b = VelocityFilter(6, 3e-4, 3.0), VelocityFilter(6, 3e-4, 3.0, compiled=False)
    assert a._kernel is not None and b._kernel is None
    t_now = np.zeros(6)
    for k, (idx, kinds, seed, _) in enumerate(frames):
        rng = np.random.default_rng(seed)
        ts, z = np.empty(len(idx)), rng.normal(0, 2.0, (len(idx), 3))
        for j, i in enumerate(idx):
            kind = kinds[j]
            if kind == "step":
                t_now[i] += rng.uniform(1e-4, 0.03)
            elif kind in ("mid", "long"):
                t_now[i] += rng.uniform(0.05, 3.0)
            ts[j] = {"late": t_now[i] - 0.004, "nan_t": np.nan}.get(kind, t_now[i])
            if kind == "nan_z":
                z[j, rng.integers(3)] = rng.choice([np.nan, np.inf])
        a.update(idx, ts, z)
        b.update(idx, ts, z)
        if k == reset:
            a.reset([1, 3])
            b.reset([1, 3])
    for name in compiled.VelocityKernel.NAMES:
        _same(getattr(a, name), getattr(b, name), exact=True)
    for x, y in zip(a.state_at(t_now.max() + 0.01), b.state_at(t_now.max() + 0.01)):
        _same(x, y, exact=True)


@settings(max_examples=200, deadline=None)
@given(frames=st.lists(_frame, min_size=1, max_size=25),
       turn=st.sampled_from(["random", "near_pi", "pi", "tiny", "zero"]))
def test_compiled_attitude_rate_filter_equals_the_numpy_reference(frames, turn):
    """GIVEN two attitude-rate filters of 6 vehicles, one compiled, one the numpy reference, and
    frames of any vehicles (one several times in a frame: the reference's), their attitudes
    turned between samples by any rotation, by nearly pi or exactly pi, by tiny angles (the
    Taylor branch) or not at all, either sign of quaternion and not unit, some NaN or zero,
    with random steps of time, duplicates, late samples, NaN times and gaps about and beyond max_dt
    WHEN both are fed the same frames
    THEN the rates, variances, attitudes and times are equal to 1e-12 (bit for bit with this
    libm) and the ignored counts exactly."""
    a, b = AttitudeRateFilter(6), AttitudeRateFilter(6, compiled=False)
    t_now, last = np.zeros(6), np.tile([1.0, 0, 0, 0], (6, 1))
    for idx, kinds, seed, flip in frames:
        rng = np.random.default_rng(seed)
        ts, q = np.empty(len(idx)), np.empty((len(idx), 4))
        for j, i in enumerate(idx):
            kind = kinds[j]
            t_now[i] += {"step": rng.uniform(1e-4, 0.03), "mid": rng.uniform(0.05, 0.15),      # about max_dt
                         "long": rng.uniform(0.1, 0.5)}.get(kind, 0.0)
            ts[j] = {"late": t_now[i] - 0.004, "nan_t": np.nan}.get(kind, t_now[i])
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            angle = {"random": rng.uniform(0, np.pi), "near_pi": np.pi - rng.uniform(0, 1e-6), "pi": np.pi,
                     "tiny": rng.uniform(0, 2e-3), "zero": 0.0}[turn]
            dq = Rotation.from_rotvec(angle * axis).as_quat()[[3, 0, 1, 2]]
            w0, v0, w1, v1 = last[i, 0], last[i, 1:], dq[0], dq[1:]
            q[j] = np.concatenate([[w0 * w1 - v0 @ v1], w0 * v1 + w1 * v0 + np.cross(v0, v1)])
            last[i] = q[j]
            q[j] *= (-1.0 if flip and j % 2 else 1.0) * rng.uniform(0.5, 2.0)
            if kind == "nan_z":
                q[j] = [np.nan, 0, 0, 0] if j % 2 else 0.0
        a.update_quat(idx, ts, q)
        b.update_quat(idx, ts, q)
    for name in ("omega", "P", "quat", "t"):
        _same(getattr(a, name), getattr(b, name), exact=False)
    np.testing.assert_array_equal(a.ignored, b.ignored)


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), angle=st.one_of(st.floats(0, np.pi), st.floats(np.pi - 1e-6, np.pi),
                                                        st.floats(0, 2e-3)), sign=st.sampled_from([1.0, -1.0]))
def test_compiled_relative_rotvec_equals_the_numpy_reference(seed, angle, sign):
    """GIVEN pairs of unit attitudes turned by any angle, by nearly pi, or by a tiny angle (the
    Taylor branch), the second of either sign
    WHEN relative_rotvec is computed in C and by the numpy reference
    THEN they agree to 1e-12 (bit for bit with this libm)."""
    rng = np.random.default_rng(seed)
    q0 = Rotation.random(16, random_state=seed % 2**31)
    axes = rng.normal(size=(16, 3))
    q1 = q0 * Rotation.from_rotvec(angle * axes / np.linalg.norm(axes, axis=1, keepdims=True))
    a, b = q0.as_quat()[:, [3, 0, 1, 2]], sign * q1.as_quat()[:, [3, 0, 1, 2]]
    _same(compiled.relative_rotvec(a, b), relative_rotvec(a, b), exact=False)


class _Frames:
    """A mocap source (the node's interface): the frames given for each tick."""

    def __init__(self, ticks):
        self.ticks = list(ticks)

    def ready(self, t):
        return self.ticks.pop(0) if self.ticks else []


def _node_frames(rng, n, steps):
    """Frames of n vehicles for each tick: most complete, some with vehicles missing (lost and
    regained), NaN positions, zero or NaN quaternions, unknown rows, or malformed."""
    ticks = []
    for s in range(steps):
        t = 0.01 * s
        pos = rng.normal(0, 1, (n, 3))
        quat = Rotation.random(n, random_state=int(rng.integers(2**31))).as_quat()[:, [3, 0, 1, 2]]
        quat *= rng.choice([-1.0, 1.0], (n, 1)) * rng.uniform(0.9, 1.1, (n, 1))
        valid = np.ones(n, bool)
        what = rng.choice(["all"] * 6 + ["missing", "nan", "unknown", "malformed", "none", "two"])
        if 30 <= s < 50:
            valid[2] = False                                    # unseen for 0.2 s: lost, then regained
        if what == "missing":
            valid[rng.integers(n, size=3)] = False
        elif what == "nan":
            pos[rng.integers(n)] = np.nan
            quat[rng.integers(n)] = 0.0
            quat[rng.integers(n), 1] = np.inf
        frame = MocapBatch(t - 0.004, t, pos, quat, valid)
        if what == "unknown":                                   # rows past n: no vehicle
            frame = MocapBatch(t - 0.004, t, np.vstack([pos, pos[:2]]), np.vstack([quat, quat[:2]]),
                               np.concatenate([valid, [True, True]]))
        elif what == "malformed":
            frame = MocapBatch(np.nan, t, pos, quat, valid)
        ticks.append([] if what == "none" else [frame] if what != "two" else
                     [frame, MocapBatch(t - 0.002, t, pos + 0.001, quat, valid)])
    return ticks


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.sampled_from([3, 7, 40]))
def test_compiled_node_publishes_and_reports_what_the_numpy_node_does(seed, n):
    """GIVEN two mocap nodes of n vehicles on pose buses of their own, one compiled, one the
    numpy reference, and 80 ticks of frames: most of every vehicle, some with vehicles missing
    (one unseen for 0.2 s: tracking lost, then regained), NaN positions, zero and infinite
    quaternions, rows of no vehicle, a NaN sample time (malformed), no frame, two frames
    WHEN both tick through them
    THEN both buses hold the same slots (the publication time aside), to 1e-12, with the same
    flags, and the two nodes report the same events and counts."""
    rng = np.random.default_rng(seed)
    ticks = _node_frames(rng, n, 80)
    with PoseBus(n) as bus_c, PoseBus(n) as bus_r:
        nodes = [MocapNode(_Frames(ticks), n, bus_c), MocapNode(_Frames(ticks), n, bus_r, compiled=False)]
        for s in range(80):
            for node in nodes:
                node.tick(0.01 * s + 0.005)
            rows_c, rows_r = bus_c.rows(), bus_r.rows()
            _same(rows_c[:, :15], rows_r[:, :15], exact=False)
            np.testing.assert_array_equal(rows_c[:, 14], rows_r[:, 14])
        assert list(nodes[0].events) == list(nodes[1].events)
        assert nodes[0].stats == nodes[1].stats
        assert (nodes[0].frames, nodes[0].samples) == (nodes[1].frames, nodes[1].samples)
        assert any(kind == "tracking_lost" for _, kind, _ in nodes[0].events)
        assert any(kind == "tracking_regained" for _, kind, _ in nodes[0].events)
        _same(nodes[0].rates.omega, nodes[1].rates.omega, exact=False)


def _stats():
    return dict(frames=0, bodies=0, unknown=0, nonfinite=0, dropped=0, malformed=0, stalls=0)


@settings(max_examples=200, deadline=None)
@given(names=st.lists(st.sampled_from(["cf1", "cf2", "cf3", "ghost", "other"]), max_size=6, unique=True),
       values=st.lists(st.one_of(st.floats(-3, 3, width=32), st.sampled_from([np.nan, np.inf, 0.0, 3e-7, 1e-4])),
                       min_size=42, max_size=42),
       axis_up=st.sampled_from(["z", "y"]), lat=st.sampled_from([0.003, np.nan, 2.0]),
       qscale=st.sampled_from([1.0, 1.0, 1e-4, 4e-7]))
def test_compiled_wire_poses_equal_the_numpy_reference(names, values, axis_up, lat, qscale):
    """GIVEN two client streams of vehicles cf1..cf3, one compiled, one the numpy reference, a
    names record of any of them and of unmapped bodies in any order, and a poses record of those
    bodies holding any float32 values (NaN, infinities, zero and tiny quaternions), for a z-up or a y-up
    system, with a reported latency or none
    WHEN both are fed the names, then the poses twice (the names again between)
    THEN both give the same frames (positions, unit quaternions, valid rows, times; bit for bit
    with this libm, 1e-12) or none, and the same counts."""
    streams = [ClientStream({"cf1": 0, "cf2": 1, "cf3": 2}, 3, axis_up, 0.004, _stats(), lambda k, t: None,
                            compiled=c) for c in (True, False)]
    k = len(names)
    v = np.asarray(values[:7 * k], np.float32).reshape(k, 7) if k else np.zeros((0, 7), np.float32)
    v[:, 3:] *= np.float32(qscale)                   # quaternions about the 1e-6 floor, some
    payload = struct.pack("<d", lat) + v[:, :3].tobytes() + v[:, 3:].tobytes()
    names_rec = json.dumps({"names": names}).encode()
    for _ in range(2):
        got = []
        for cs in streams:
            cs.feed(ord("J"), names_rec, 1.0)
            got.append(cs.feed(POSES, payload, 5.0))
        a, b = got
        assert (a is None) == (b is None)
        if a is not None:
            assert (a.t_sample, a.t_arrival) == (b.t_sample, b.t_arrival)
            np.testing.assert_array_equal(a.valid, b.valid)
            _same(a.pos, b.pos, exact=True)
            _same(a.quat, b.quat, exact=False)
        assert streams[0].stats == streams[1].stats


def test_compiled_pose_check_applies_the_nodes_rule():
    """GIVEN rows with finite poses, a NaN and an infinite position, an infinite, a NaN, a zero
    and a tiny (1e-7) quaternion, and a non-unit one
    WHEN they are checked in C (MocapNode._check's rule)
    THEN exactly the finite rows with |q| > 1e-6 are good, the count of the others is returned,
    and the good quaternions are q / |q|."""
    pos = np.array([[0, 0, 1.0], [np.nan, 0, 0], [np.inf, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0],
                    [1, 2, 3]])
    quat = np.array([[1, 0, 0, 0.0], [1, 0, 0, 0], [1, 0, 0, 0], [np.inf, 0, 0, 0], [0, np.nan, 0, 0],
                     [0, 0, 0, 0], [1e-7, 0, 0, 0], [0, 3, 0, 4]])
    good, q, bad = compiled.pose_check(pos, quat)
    assert good.tolist() == [True, False, False, False, False, False, False, True] and bad == 6
    np.testing.assert_allclose(q[[0, 7]], [[1, 0, 0, 0], [0, 0.6, 0, 0.8]], atol=1e-15)


def test_compiled_filters_leave_odd_indices_to_the_reference():
    """GIVEN compiled and numpy filters of 3 vehicles with a first sample each
    WHEN each is given an index past the last vehicle, then one sample of index -1 (numpy's
    last row), then two samples of one vehicle in one call (in shuffled time order)
    THEN both raise IndexError for the first, and end in the same state after the others
    (the compiled filter changed nothing before handing them to the reference)."""
    pairs = [(VelocityFilter(3), VelocityFilter(3, compiled=False)),
             (AttitudeRateFilter(3), AttitudeRateFilter(3, compiled=False))]
    q = np.array([[1.0, 0, 0, 0], [0.99, 0.1, 0, 0]])
    for f in pairs[0]:
        f.update([0, 1, 2], [0.0, 0.0, 0.0], np.zeros((3, 3)))
    for f in pairs[1]:
        f.update_quat([0, 1, 2], [0.0, 0.0, 0.0], np.tile(q[0], (3, 1)))
    for a, b in pairs:
        for f in (a, b):
            try:
                if isinstance(f, VelocityFilter):
                    f.update([0, 3], [0.01, 0.01], np.ones((2, 3)))
                else:
                    f.update_quat([0, 3], [0.01, 0.01], q)
            except IndexError:
                pass
            else:
                raise AssertionError("no IndexError for vehicle 3 of 3")
            if isinstance(f, VelocityFilter):
                f.update([-1], [0.02], [[1.0, 2.0, 3.0]])
                f.update([1, 1], [0.04, 0.03], [[0.2, 0, 0], [0.1, 0, 0]])
            else:
                f.update_quat([-1], [0.02], q[1:])
                f.update_quat([1, 1], [0.04, 0.03], q)
        for name in (compiled.VelocityKernel.NAMES if isinstance(a, VelocityFilter) else compiled.AttitudeKernel.NAMES):
            _same(getattr(a, name), getattr(b, name), exact=True)
    assert pairs[0][0].samples.tolist() == [1, 3, 2]


def test_compiled_usual_frame_is_published_at_time_monotonic():
    """GIVEN a compiled mocap node of 5 vehicles and a frame of every vehicle (the usual frame,
    its pose-bus slots built in C)
    WHEN the node ticks
    THEN every slot's publication time is on Python's time.monotonic clock, between the times
    read just before and after the tick, and every slot is valid at the frame's sample time."""
    import time
    pos, quat = np.ones((5, 3)), np.tile([1.0, 0, 0, 0], (5, 1))
    with PoseBus(5) as bus:
        node = MocapNode(_Frames([[MocapBatch(0.996, 1.0, pos, quat, np.ones(5, bool))]]), 5, bus)
        t0 = time.monotonic()
        node.tick(1.0)
        t1 = time.monotonic()
        got = bus.read(slice(None))
    assert (t0 <= got.t_pub).all() and (got.t_pub <= t1).all()
    assert got.valid.all() and not got.tracking_lost.any() and (got.t_sample == 0.996).all()


def _consistent_reads(name: str, n: int, seconds: float, out) -> None:
    """A reader process: whole-bus reads for ``seconds``; puts (reads, slots whose raw x, y, z
    or sample time disagree) on ``out``."""
    import time
    bus = PoseBus(n, name)
    reads = torn = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        got = bus.read(slice(None))
        seen = np.isfinite(got.t_sample)
        raw = got.raw[seen]
        k = np.rint((got.t_sample[seen] - 0.996) / 0.01)
        torn += int(np.count_nonzero((raw[:, 0] != raw[:, 1]) | (raw[:, 1] != raw[:, 2]) | (raw[:, 0] != k)))
        reads += 1
    bus.close()
    out.put((reads, torn))


def test_compiled_usual_frame_is_written_onto_the_bus_under_its_sequence_locks():
    """GIVEN a compiled mocap node of 250 vehicles on a pose bus, and a reader process reading the
    whole bus as fast as it can
    WHEN the node ticks 3000 usual frames (frame k: every vehicle at (k, k, k), sampled at
    0.996 + 0.01 k) with no pause between them
    THEN the node's C call wrote each frame's slots onto the bus itself (FrameKernel.on_bus), every
    slot's sequence lock is even and advanced by 2 a frame, and the reader, which read the bus
    many times while it was being written, never saw a slot of two frames (x, y, z and the sample
    time of one frame)."""
    import multiprocessing as mp
    n, frames = 250, 3000
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    ticks = [[MocapBatch(0.996 + 0.01 * k, 1.0 + 0.01 * k, np.full((n, 3), float(k)), quat, np.ones(n, bool))]
             for k in range(frames)]
    ctx = mp.get_context("fork")
    with PoseBus(n) as bus:
        node = MocapNode(_Frames(ticks), n, bus)
        out = ctx.Queue()
        reader = ctx.Process(target=_consistent_reads, args=(bus.name, n, 1.0, out), daemon=True)
        reader.start()
        seq0 = bus.shared[1].copy()
        on_bus = []
        for k in range(frames):
            node.tick(1.0 + 0.01 * k)
            on_bus.append(node._frame.on_bus)
        seq = bus.shared[1].copy()
        reads, torn = out.get(timeout=10.0)
        reader.join(timeout=5.0)
    assert all(on_bus)
    assert (seq - seq0 == 2 * frames).all() and (seq % 2 == 0).all()
    assert reads > 10 and torn == 0
