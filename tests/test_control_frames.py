"""The group node's control tick compiled (issue 24): ``GroupNode._control`` in two C calls, the
controller with the finiteness check and the host failsafe attitude (PositionKernel.control,
ms_control_update), then the boundary's frame change with the packing (GroupCodec.control_rows,
msc_pack_control_enu).

The reference is the numpy path, the code as it was: the controller's numpy reference
(``compiled=False``), ``np.isfinite`` of the row sums, failsafe.failsafe_attitude, the ArduPilot
thrust, and the boundary's numpy maps (enu_to_ned, flu_to_frd, quat_enu_flu_to_ned_frd,
enu_yaw_to_ned) before ``GroupCodec.control``; pymavlink decodes the frames as the independent
reader.  Frames are compared byte for byte.
"""
from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from pymavlink.dialects.v20 import common as mavlink

from microswarm.airframe import load_airframe
from microswarm.bridge.control import reference as ref_mod
from microswarm.bridge.control.failsafe import FAILSAFE_THRUST, failsafe_attitude
from microswarm.bridge.control.position import PositionController, PositionGains
from microswarm.bridge.events import EventKind as K
from microswarm.bridge.mavlink import ardupilot
from microswarm.bridge.mavlink.boundary import GroupCodec, time_boot_ms
from microswarm.bridge.phases import Phase
from microswarm.trajectory import N_DERIV

from support.nodes import air_node

AF = load_airframe()
KEY = bytes(range(32))
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# a double: ordinary values, the wrap of a heading, zeros of both signs, beyond float32's range
VALUE = st.one_of(st.floats(-10, 10), st.floats(-1e3, 1e3), st.sampled_from([0.0, -0.0, math.pi, -math.pi,
                  math.pi / 2, -math.pi / 2, 3 * math.pi / 2, 2 * math.pi, 1e39, -1e39]))


def _numpy_frames(codec: GroupCodec, rows, ms, quat, rates, thrust, table):
    """What GroupNode._control packed before: the rows gathered, boundary.py's numpy maps,
    BatchCodec.control (GroupCodec.control)."""
    pos, vel, acc = table[:, 0, :3], table[:, 1, :3], table[:, 2, :3]
    return codec.control(rows, ms, quat[rows], rates[rows], thrust[rows], pos[rows], vel[rows], acc[rows],
                         table[rows, 0, 3], table[rows, 1, 3], arrays=True)


def _same_each(got, want):
    """Frame j, c of got is frame j, c of want, byte for byte (the buffers' layouts may differ:
    the node packs its setpoints first, their log frames after the send), and nothing else."""
    (g, g_off, g_len), (w, w_off, w_len) = got, want
    assert g_off.shape == w_off.shape and len(g) == len(w)
    for j in range(len(w_off)):
        for c in range(w_off.shape[1]):
            assert g[g_off[j, c]:g_off[j, c] + g_len[j, c]] == w[w_off[j, c]:w_off[j, c] + w_len[j, c]]


def _same_frames(got, want):
    data, off, length = got
    w_data, w_off, w_length = want
    assert data == w_data
    np.testing.assert_array_equal(off, w_off)
    np.testing.assert_array_equal(length, w_length)


@SETTINGS
@given(st.data())
def test_control_rows_packs_the_numpy_boundarys_frames(data):
    """GIVEN a group (signed or not, sequence numbers near the wrap) and per row random ENU/FLU
    quaternions (either sign of w), rates, thrust and a reference table with headings across
    many turns, and a batch of rows in any order (hypothesis)
    WHEN the frames are packed by control_rows (the frame change in C) and by the numpy maps and
    GroupCodec.control from the same starting state; or by control_rows(log=False), then
    another call on the codec's buffers (ATT_POS_MOCAP), then control_log (the node's way: the
    setpoints go before their log frames are packed)
    THEN the two are the same bytes, frame for frame, the sequence numbers and signing timestamps
    advanced alike, and pymavlink reads back the boundary's maps of the inputs as float32; the
    setpoints of log=False are already those bytes, with no log frame yet (column 1 is -1),
    and control_log has nothing more to give after its one call."""
    n = data.draw(st.integers(1, 8), label="n")
    key = data.draw(st.sampled_from([None, KEY]), label="key")
    seq = data.draw(st.lists(st.integers(250, 255), min_size=n, max_size=n), label="seq")
    codecs = [GroupCodec(list(range(1, n + 1)), key, 1000) for _ in range(2)]
    for c in codecs:
        c.batch.link_seq[:] = seq
        c.batch.log_seq[:] = seq[::-1]
    v = lambda size: np.array(data.draw(st.lists(VALUE, min_size=size, max_size=size)), float)  # noqa: E731
    quat, rates, thrust = v(4 * n).reshape(n, 4), v(3 * n).reshape(n, 3), v(n)
    table = v(n * N_DERIV * 4).reshape(n, N_DERIV, 4)
    rows = np.array(data.draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=2 * n), label="rows"), np.intp)
    ms = data.draw(st.integers(0, 2 ** 32 - 1), label="ms")
    want = _numpy_frames(codecs[1], rows, ms, quat, rates, thrust, table)
    if data.draw(st.booleans(), label="log after"):
        first, f_off, f_len = codecs[0].control_rows(rows, ms, quat, rates, thrust, table, log=False)
        assert (f_off[:, 1] == -1).all() and (f_len[:, 1] == -1).all()
        for j in range(len(rows)):
            o, size = f_off[j, 0], f_len[j, 0]
            assert first[o:o + size] == want[0][want[1][j, 0]:want[1][j, 0] + want[2][j, 0]]
        for c in codecs:              # to the vehicles: the link stream, after the setpoints either way
            c.att_pos_mocap(np.arange(n), np.zeros(n, np.uint64), np.ones((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)),
                            True, arrays=True)
        got = codecs[0].control_log()
        assert codecs[0].control_log() is None
        assert got[0][:len(first)] == first     # the setpoints as they went, then the log frames
        _same_each(got, want)
    else:
        got = codecs[0].control_rows(rows, ms, quat, rates, thrust, table)
        _same_frames(got, want)
    for a in ("link_seq", "log_seq", "sign_ts"):
        np.testing.assert_array_equal(getattr(codecs[0].batch, a), getattr(codecs[1].batch, a))
    # pymavlink's reading of the first row's frames
    from microswarm.bridge.mavlink.boundary import enu_to_ned, enu_yaw_to_ned, flu_to_frd, quat_enu_flu_to_ned_frd
    data_, off, length = got
    r = int(rows[0])
    f32 = lambda x: np.asarray(x, np.float64).astype(np.float32).tolist()  # noqa: E731
    with np.errstate(over="ignore"):
        sp = mavlink.MAVLink(None).decode(bytearray(data_[off[0, 0]:off[0, 0] + length[0, 0]]))
        lg = mavlink.MAVLink(None).decode(bytearray(data_[off[0, 1]:off[0, 1] + length[0, 1]]))
        assert (sp.target_system, sp.time_boot_ms, lg.time_boot_ms) == (r + 1, ms, ms)
        assert f32(sp.q) == f32(quat_enu_flu_to_ned_frd(quat[r]))
        assert f32([sp.body_roll_rate, sp.body_pitch_rate, sp.body_yaw_rate]) == f32(flu_to_frd(rates[r]))
        assert f32(sp.thrust) == f32(thrust[r])
        assert f32([lg.x, lg.y, lg.z, lg.vx, lg.vy, lg.vz, lg.afx, lg.afy, lg.afz]) == f32(
            np.concatenate([enu_to_ned(table[r, 0, :3]), enu_to_ned(table[r, 1, :3]), enu_to_ned(table[r, 2, :3])]))
        assert f32([lg.yaw, lg.yaw_rate]) == f32([enu_yaw_to_ned(table[r, 0, 3]), -table[r, 1, 3]])


def test_control_rows_refuses_a_row_outside_the_group_and_a_short_table():
    """GIVEN a group of 3
    WHEN control_rows is asked for row 3, or given a reference table of the wrong size
    THEN IndexError, ValueError: nothing packed, no sequence number advanced."""
    codec = GroupCodec([1, 2, 3])
    q, w, u, table = np.tile([1.0, 0, 0, 0], (3, 1)), np.zeros((3, 3)), np.zeros(3), np.zeros((3, N_DERIV, 4))
    with pytest.raises(IndexError):
        codec.control_rows([0, 3], 0, q, w, u, table)
    with pytest.raises(ValueError):
        codec.control_rows([0], 0, q, w, u, np.zeros((3, 2)))
    assert codec.batch.link_seq.tolist() == codec.batch.log_seq.tolist() == [0, 0, 0]


def _state(rng, n):
    """A group in flight, tilted, near its references; a few rows of every kind of trouble."""
    start = rng.uniform(-2, 2, (n, 3)) + [0, 0, 1.5]
    refs = ref_mod.ReferenceBatch([ref_mod.smooth_move(p, p + rng.uniform(-1, 1, 3), 0.0, 3.0, 0.0, rng.uniform(-7, 7))
                                   for p in start])
    ref = refs.sample(rng.uniform(0, 3))
    pos = ref.pos + rng.normal(0, 0.05, (n, 3))
    vel = ref.vel + rng.normal(0, 0.1, (n, 3))
    q = rng.normal(0, 0.15, (n, 4))
    q[:, 0] = 1.0
    R = np.stack([_matrix(x / np.linalg.norm(x)) for x in q])
    R[:, :, :] = R[rng.permutation(n)]
    trouble = rng.choice(["nan_pos", "inf_vel", "far", "nan_ref", "none"], n, p=[0.1, 0.1, 0.1, 0.1, 0.6])
    pos[trouble == "nan_pos", rng.integers(0, 3)] = np.nan
    vel[trouble == "inf_vel", 2] = np.inf
    pos[trouble == "far"] += 1e3
    ref.table[trouble == "nan_ref", 3, 1] = np.nan           # the jerk: rates not finite
    return pos, vel, R, ref


def _matrix(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(1, 30))
def test_compiled_control_tick_equals_the_numpy_path(seed, n):
    """GIVEN a group in flight with rows of NaN positions, infinite velocities, far errors and
    NaN reference jerk, random level and descend masks, every third row on ArduPilot's gains
    (hypothesis)
    WHEN PositionController.control runs compiled (one C call) and in numpy (the controller's
    reference, np.isfinite of the row sums, failsafe_attitude on level | not finite)
    THEN quat, rates, thrust and the finiteness are the same bits, the integrals too (NaN for
    NaN), and no row's output is left non-finite."""
    rng = np.random.default_rng(seed)
    pos, vel, R, ref = _state(rng, n)
    vg = {i: PositionGains.for_attitude_lag(AF.mass, ardupilot.ATTITUDE_TC, ardupilot.VERTICAL_TC)
          for i in range(0, n, 3)}
    c_ctl, py_ctl = PositionController(AF, n, None, vg), PositionController(AF, n, None, vg, compiled=False)
    c_ctl.integral[:] = py_ctl.integral[:] = rng.normal(0, 0.01, (n, 3))
    level, descend = rng.random(n) < 0.3, rng.random(n) < 0.5
    with np.errstate(all="ignore"):
        for _ in range(2):                                # the integral carried to a second tick
            got = c_ctl.control(pos, vel, R, ref, 0.01, level, descend, AF.hover_thrust_normalised)
            want = py_ctl.control(pos, vel, R, ref, 0.01, level, descend, AF.hover_thrust_normalised)
            for a, b, what in zip(got, want, ("quat", "rates", "thrust", "finite")):
                assert a.tobytes() == b.tobytes(), what
            np.testing.assert_array_equal(c_ctl.integral, py_ctl.integral)
    assert np.isfinite(got[0]).all() and np.isfinite(got[1]).all() and np.isfinite(got[2]).all()
    over = level | ~got[3]
    assert (got[2][over & descend] == FAILSAFE_THRUST * AF.hover_thrust_normalised).all()
    assert (got[2][over & ~descend] == 0.0).all() and (got[1][over] == 0.0).all()


# ---- the node's tick ----

def _node(autopilots, key):
    node, _, bus, _, _ = air_node(autopilots, key, AF)
    return node, bus


def _old_control(node, ctl, codec, act, ref):
    """GroupNode._control's frames as the numpy path made them (the code before issue 24's)."""
    cmd = ctl.update(node.pos, node.vel, node.R, ref, node.dt)
    quat, rates, thrust = cmd.quat, cmd.body_rates, cmd.thrust
    finite = np.isfinite(quat.sum(axis=1) + rates.sum(axis=1) + thrust)
    level = act.level | (act.setpoints & ~finite)
    quat, rates, thrust = failsafe_attitude(quat, rates, thrust, node.R, level, act.descend,
                                            AF.hover_thrust_normalised)
    ap = node._ap_rows
    if len(ap):
        thrust = thrust.copy()
        thrust[ap] = ardupilot.autopilot_thrust(thrust[ap], quat[ap], AF.hover_thrust_normalised,
                                                [node.vehicles[i].ap.hover for i in ap.tolist()])
    rows = np.flatnonzero(act.setpoints)
    return rows, _numpy_frames(codec, rows, node._ms_now, quat, rates, thrust, ref.table), finite


@pytest.mark.parametrize("seed", range(6))
def test_the_nodes_control_tick_sends_the_numpy_paths_frames(seed):
    """GIVEN a node of 20 vehicles, some on ArduPilot (their hover thrust not the airframe's) or none,
    signed or not, in flight, with rows of NaN or infinite state, random active, level and
    descend masks (inactive rows among them) over three ticks
    WHEN GroupNode._control runs (two C calls)
    THEN each tick's frames are the numpy path's byte for byte (the same starting sequence
    numbers, integral and signing timestamps), pymavlink decodes every setpoint as finite, a
    vehicle that was not finite is sent the failsafe attitude and told once as
    setpoint_not_finite, and the ArduPilot rows carry their autopilot thrust."""
    rng = np.random.default_rng(seed)
    n = 20
    share = 0.0 if seed == 0 else 0.25                    # seed 0: no ArduPilot row (the usual node)
    autopilots = ["ardupilot" if rng.random() < share else "microswarm" for _ in range(n)]
    node, bus = _node(autopilots, KEY if seed % 2 else None)
    with bus:
        for i in node._ap_rows.tolist():
            node.vehicles[i].ap.hover = float(rng.uniform(0.2, 0.5))
        t = 1.0
        node.take_over(t, {v.sysid: Phase.FLYING for v in node.vehicles})
        told = []
        node._emit = lambda events: told.extend(events)          # the events _control tells
        dec = mavlink.MAVLink(None)
        for tick in range(3):
            t += node.dt
            pos, vel, R, ref = _state(rng, n)
            node.pos, node.vel, node.R = pos, vel, R
            # references from the state: a NaN position gives a NaN reference (logged as it is)
            node.references = ref_mod.ReferenceBatch([ref_mod.smooth_move(p, p + 0.5, 0.0, 3.0, 0.0, 1.0 + tick)
                                                      for p in pos])
            act = node._supervise(t)
            act = dataclasses.replace(act, setpoints=rng.random(n) < 0.8, level=rng.random(n) < 0.2,
                                      descend=rng.random(n) < 0.5)
            node._ms_now = time_boot_ms(t)
            ctl = copy.copy(node.controller)
            ctl._kernel, ctl.integral = None, node.controller.integral.copy()
            codec = GroupCodec(node.codec.sysids, node.settings.signing_key)
            for a in ("link_seq", "log_seq", "sign_ts"):
                getattr(codec.batch, a)[:] = getattr(node.codec.batch, a)
            got = []                  # the tick's frames whole, once their log frames are packed
            real = node.codec.control_log
            node.codec.control_log = lambda: got.append(real()) or got[-1]
            with np.errstate(all="ignore"):
                node._control(t, act)
                node._whole_records()
                rows, want, finite = _old_control(node, ctl, codec, act, node.references.sample(t))
            del node.codec.control_log
            assert len(got) == 1
            _same_each(got[0], want)
            np.testing.assert_array_equal(node.controller.integral, ctl.integral)
            data, off, length = got[0]
            ap = set(node._ap_rows.tolist())
            for j, r in enumerate(rows.tolist()):
                sp = dec.decode(bytearray(data[off[j, 0]:off[j, 0] + length[j, 0]]))
                assert sp.target_system == node.vehicles[r].sysid
                assert np.isfinite(list(sp.q) + [sp.body_roll_rate, sp.body_pitch_rate, sp.body_yaw_rate, sp.thrust]).all()
                if not finite[r]:
                    assert sp.body_roll_rate == sp.body_pitch_rate == sp.body_yaw_rate == 0.0
                    assert abs(sp.q[1]) < 1e-6 and abs(sp.q[2]) < 1e-6          # level
                    want_u = FAILSAFE_THRUST * AF.hover_thrust_normalised if act.descend[r] else 0.0
                    if r not in ap:
                        assert sp.thrust == pytest.approx(want_u, abs=1e-6)
            wild = np.flatnonzero(act.setpoints & ~finite)
            assert set(wild.tolist()) <= {i for i, k, _ in told if k is K.SETPOINT_NOT_FINITE} | set(
                np.flatnonzero(node.sup.wild).tolist())
    assert any(k is K.SETPOINT_NOT_FINITE for _, k, _ in told)


# ---- the references sampled ----

class _Circle:
    """A Trajectory that is not a PiecewisePolynomial (sampled one by one by the batch)."""

    duration = 10.0

    def sample(self, t):
        return ref_mod.hold([math.cos(t), math.sin(t), 1.0]).sample(t)


@st.composite
def _trajectories(draw):
    """Piecewise polynomials of 1-4 segments (zero-length ones too), degrees 0-9, yaw of its own
    degree, and now and then a trajectory of another kind."""
    if draw(st.integers(0, 9)) == 0:
        return _Circle()
    S = draw(st.integers(1, 4))
    t0 = draw(st.floats(-5, 5))
    steps = draw(st.lists(st.sampled_from([0.0, 0.01, 0.5, 1.0, 2.5]), min_size=S, max_size=S))
    breaks = t0 + np.cumsum([0.0] + steps)
    d = draw(st.integers(0, 9))
    coef = st.floats(-3, 3)
    coeffs = np.array(draw(st.lists(coef, min_size=S * (d + 1) * 3, max_size=S * (d + 1) * 3))).reshape(S, d + 1, 3)
    dy = draw(st.integers(0, 3))
    yaw = np.array(draw(st.lists(coef, min_size=S * (dy + 1), max_size=S * (dy + 1)))).reshape(S, dy + 1)
    from microswarm.trajectory import PiecewisePolynomial
    return PiecewisePolynomial(breaks, coeffs, yaw)


@SETTINGS
@given(trajs=st.lists(_trajectories(), min_size=1, max_size=12), data=st.data())
def test_compiled_reference_sampling_equals_numpys(trajs, data):
    """GIVEN a group's trajectories: piecewise polynomials of different segment counts and
    degrees (zero-length segments among them) and other Trajectory objects (hypothesis)
    WHEN the batch samples them compiled (one C call) and in numpy (compiled=False), at times
    before, inside, on the breaks of and after them, and again after a vehicle's trajectory is
    swapped
    THEN every field agrees to 1e-12 of the size of its terms (the same trajectories with every
    coefficient's magnitude: a sum's rounding), the holds' derivatives are exactly 0."""
    from microswarm.trajectory import PiecewisePolynomial

    def magnitudes(trs):
        return ref_mod.ReferenceBatch([PiecewisePolynomial(tr.breaks, np.abs(tr.coeffs[..., :3]), np.abs(tr.coeffs[..., 3]))
                                       if hasattr(tr, "breaks") else tr for tr in trs], compiled=False)
    a, b, size = ref_mod.ReferenceBatch(trajs), ref_mod.ReferenceBatch(trajs, compiled=False), magnitudes(trajs)
    edges = [float(x) for tr in trajs if hasattr(tr, "breaks") for x in tr.breaks]
    times = data.draw(st.lists(st.one_of(st.floats(-8, 18), st.sampled_from(edges or [0.0])), min_size=1, max_size=5))
    for k, t in enumerate(times):
        if k == 2:
            swap = data.draw(_trajectories())
            a.set(0, swap)
            b.set(0, swap)
            size = magnitudes(a._trajs)
        got, want = a.sample(t), b.sample(t)
        assert got.table.shape == want.table.shape
        assert (np.abs(got.table - want.table) <= 1e-12 * (1.0 + size.sample(t).table)).all(), t
        still = [i for i, tr in enumerate(a._trajs) if hasattr(tr, "breaks") and not tr.breaks[0] <= t <= tr.breaks[-1]]
        assert (got.table[still, 1:] == 0).all()
