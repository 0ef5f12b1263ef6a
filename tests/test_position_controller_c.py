"""The compiled position controller (bridge/control/compiled) against its numpy reference
(position.reference_update) over random states of every regime, NaN for NaN, and the compiled
rotations against microswarm.rotations and scipy's Rotation."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from microswarm import rotations
from microswarm.airframe import GRAVITY, load_airframe
from microswarm.bridge.control import compiled
from microswarm.bridge.control.position import PositionController, PositionGains, reference_update
from microswarm.cbinding import LazyLibrary
from microswarm.trajectory import FlatState

AF = load_airframe()
FIELDS = ("quat", "thrust", "body_rates", "R_des")
# the regimes every drawn group holds one row of (and random rows besides)
KINDS = ("hover", "tilt", "thrust_max", "thrust_zero", "yaw_pi", "yaw_far", "nan_pos", "inf_vel",
         "nan_ref", "inf_jerk", "nan_yaw")
NOT_FINITE = {"nan_pos", "inf_vel", "nan_ref", "inf_jerk", "nan_yaw"}


def _close(a, b, what):
    """Equal to 1e-12 relative (1e-12 absolute near zero), NaN where the other is NaN, the same
    infinities; booleans exactly."""
    if a.dtype == np.bool_:
        np.testing.assert_array_equal(a, b, err_msg=what)
    else:
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, equal_nan=True, err_msg=what)


def _group(rng, kinds, drag, zero_i, ap_share):
    """A group with one row per kind: its controller settings, state and reference."""
    n = len(kinds)
    base = PositionGains.default(AF)
    if zero_i:
        base = PositionGains(base.kp, base.kv, np.zeros(3), 0.0, base.max_tilt)
    if drag:
        base = PositionGains(base.kp, base.kv, base.ki, base.i_limit, base.max_tilt, drag_feedforward=True)
    ap = PositionGains.for_attitude_lag(AF.mass, rng.uniform(0.1, 0.4), rng.uniform(0.05, 0.2),
                                        max_tilt=rng.uniform(0.2, 0.6))
    vehicle_gains = {i: ap for i in range(n) if rng.random() < ap_share}
    ref = FlatState(rng.normal(scale=1.0, size=(n, 3)) + [0, 0, 1.5], rng.normal(scale=1.0, size=(n, 3)),
                    rng.normal(scale=2.0, size=(n, 3)), rng.normal(scale=5.0, size=(n, 3)),
                    rng.normal(size=(n, 3)), rng.uniform(-np.pi, np.pi, n), rng.normal(scale=1.0, size=n))
    pos = ref.pos + rng.normal(scale=0.05, size=(n, 3))
    vel = ref.vel + rng.normal(scale=0.1, size=(n, 3))
    R = Rotation.from_rotvec(rng.normal(scale=0.3, size=(n, 3))).as_matrix()
    for i, kind in enumerate(kinds):
        if kind == "hover":                 # at rest on a still reference, level
            pos[i], vel[i], R[i] = ref.pos[i], 0.0, np.eye(3)
            ref.vel[i] = ref.acc[i] = ref.jerk[i] = 0.0
        elif kind == "tilt":                # metres off to the side, the reference accelerating
            off = rng.choice([-1, 1], 2) * rng.uniform(2.0, 5.0, 2)   # back at 2 g: beyond any tilt limit
            pos[i, :2] += off
            ref.acc[i] = [*(-2 * GRAVITY * off / np.linalg.norm(off)), 0.0]
        elif kind == "thrust_max":          # a reference climbing at 3 g, level (all of F_des is u1)
            ref.acc[i, 2], R[i] = 3 * GRAVITY, np.eye(3)
        elif kind == "thrust_zero":         # a reference accelerating down at 3 g: F_des points down
            pos[i], vel[i], ref.acc[i, 2] = ref.pos[i], ref.vel[i], -3 * GRAVITY
        elif kind == "yaw_pi":              # just either side of +-pi
            ref.yaw[i] = rng.choice([-1, 1]) * (np.pi + rng.uniform(-1e-9, 1e-9))
        elif kind == "yaw_far":             # several turns away
            ref.yaw[i] = rng.uniform(-40.0, 40.0)
        elif kind == "nan_pos":
            pos[i, rng.integers(3)] = np.nan
        elif kind == "inf_vel":
            vel[i, rng.integers(3)] = rng.choice([-np.inf, np.inf])
        elif kind == "nan_ref":
            getattr(ref, str(rng.choice(["pos", "vel", "acc"])))[i, rng.integers(3)] = np.nan
        elif kind == "inf_jerk":
            ref.jerk[i, rng.integers(3)] = np.inf
        elif kind == "nan_yaw":
            (ref.yaw if rng.random() < 0.5 else ref.yaw_rate)[i] = np.nan
    return base, vehicle_gains, pos, vel, R, ref


def _rows(ref, rows):
    return FlatState(*(getattr(ref, f)[rows] for f in ("pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate")))


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), extra=st.integers(0, 12), drag=st.booleans(), zero_i=st.booleans(),
       ap_share=st.sampled_from([0.0, 0.3, 1.0]), dt=st.floats(0.002, 0.05), ticks=st.integers(1, 40))
def test_compiled_controller_equals_the_numpy_reference(seed, extra, drag, zero_i, ap_share, dt, ticks):
    """GIVEN a group with one vehicle in each regime (hover; metres off, at the tilt limit; thrust
    saturated high and, with F_des pointing down, at zero; yaw at +-pi and several turns away; a
    NaN or an infinity in pos, vel, the reference, the jerk or the yaw) and up to 12 random ones,
    tilted attitudes, the default or zero integral gains, some or all rows on ArduPilot's gains
    (vehicle_gains), drag feed-forward on or off, a pre-loaded integral
    WHEN the compiled controller and the numpy reference are each updated for up to 40 ticks
    THEN at every tick quat, thrust, body rates and R_des agree to 1e-12 (NaN where numpy gives
    NaN), saturated is the same, and so are the integrals; the regimes were hit (tilt row and
    both thrust rows saturated, thrust 1 and 0); and the finite rows are exactly what a group of
    only those rows gives (a non-finite row touches no other)."""
    rng = np.random.default_rng(seed)
    kinds = list(KINDS) + ["random"] * extra
    rng.shuffle(kinds)
    base, vg, pos, vel, R, ref = _group(rng, kinds, drag, zero_i, ap_share)
    n = len(kinds)
    c_ctl = PositionController(AF, n, base, vg)
    py_ctl = PositionController(AF, n, base, vg, compiled=False)
    c_ctl.integral[:] = rng.uniform(-1, 1, (n, 3)) * c_ctl._i_max     # inside the clamp
    py_ctl.integral = c_ctl.integral.copy()
    finite = np.array([k not in NOT_FINITE for k in kinds])
    rows = np.flatnonzero(finite)
    alone = PositionController(AF, len(rows), base, {int(np.searchsorted(rows, i)): g for i, g in vg.items()
                                                      if finite[i]})
    alone.integral[:] = c_ctl.integral[rows]
    for tick in range(ticks):
        step = rng.normal(scale=0.01, size=(n, 3))        # the state moves between ticks
        pos, vel = pos + step, vel + step
        c = c_ctl.update(pos, vel, R, ref, dt)
        with np.errstate(invalid="ignore", divide="ignore"):      # the NaN rows, on purpose
            p = reference_update(py_ctl, pos, vel, R, ref, dt)
        for f in FIELDS + ("saturated",):
            _close(getattr(c, f), getattr(p, f), f"{f} at tick {tick}")
        _close(c_ctl.integral, py_ctl.integral, f"integral at tick {tick}")
        a = alone.update(pos[rows], vel[rows], R[rows], _rows(ref, rows), dt)
        for f in FIELDS + ("saturated",):
            np.testing.assert_array_equal(getattr(c, f)[rows], getattr(a, f), err_msg=f)
        if tick == 0:
            k = {kind: kinds.index(kind) for kind in KINDS}
            assert c.saturated[[k["tilt"], k["thrust_max"], k["thrust_zero"]]].all()
            assert c.thrust[k["thrust_max"]] == 1.0 and c.thrust[k["thrust_zero"]] == 0.0
            assert not c.saturated[k["hover"]]
            assert np.isfinite(c.thrust[rows]).all() and np.isnan(c.thrust[k["nan_pos"]])
    np.testing.assert_array_equal(c_ctl.integral[rows], alone.integral)


def test_integrals_agree_after_many_ticks_at_and_inside_the_clamp():
    """GIVEN 12 vehicles held 1-6 cm off their references (some above, some below, every axis),
    a third of them on ArduPilot's gains, one with a NaN position, the drag feed-forward on
    WHEN the compiled controller and the numpy reference are updated 1500 times (15 s at 100 Hz)
    THEN their integrals agree to 1e-12 at the end, several axes sit exactly at their clamp
    +-i_max and others inside it, the NaN vehicle's stayed zero (saturated: frozen), and the last
    commands agree."""
    rng = np.random.default_rng(21)
    n = 12
    g = PositionGains.default(AF)
    base = PositionGains(g.kp, g.kv, g.ki, g.i_limit, g.max_tilt, drag_feedforward=True)
    ap = PositionGains.for_attitude_lag(AF.mass, 0.25, 0.1)
    vg = {i: ap for i in range(0, n, 3)}
    ref = FlatState(rng.normal(size=(n, 3)) + [0, 0, 1.5], rng.normal(scale=0.5, size=(n, 3)), np.zeros((n, 3)),
                    np.zeros((n, 3)), np.zeros((n, 3)), rng.uniform(-np.pi, np.pi, n), np.zeros(n))
    pos = ref.pos + rng.choice([-1, 1], (n, 3)) * rng.uniform(0.01, 0.06, (n, 3))
    pos[5, 0] = np.nan
    R = Rotation.from_rotvec(rng.normal(scale=0.05, size=(n, 3))).as_matrix()
    c_ctl = PositionController(AF, n, base, vg)
    py_ctl = PositionController(AF, n, base, vg, compiled=False)
    for _ in range(1500):
        c = c_ctl.update(pos, ref.vel, R, ref, 0.01)
        p = reference_update(py_ctl, pos, ref.vel, R, ref, 0.01)
    _close(c_ctl.integral, py_ctl.integral, "integral")
    for f in FIELDS + ("saturated",):
        _close(getattr(c, f), getattr(p, f), f)
    at_clamp = np.abs(c_ctl.integral) == c_ctl._i_max
    assert 3 <= at_clamp.sum() < 3 * n - 3
    assert c.saturated[5] and np.all(c_ctl.integral[5] == 0.0)


def test_compiled_controller_matches_level_hover_and_yaw_by_hand():
    """GIVEN two level vehicles at rest on a hover reference, one yawed by 2.5 rad, the other 1 m
    to the +x side and 0.1 m low of it (a wrong sign or swapped axis changes the tilt direction)
    WHEN the compiled controller is updated once
    THEN the first's quaternion is [cos 1.25, 0, 0, sin 1.25] with hover thrust and zero rates,
    and the second tilts towards -x (R_des[0, 2] < 0, R_des[1, 2] = 0) pushing up harder than
    hover."""
    ref = FlatState(np.array([[0, 0, 1.0]] * 2), *(np.zeros((2, 3)) for _ in range(4)),
                    np.array([2.5, 0.0]), np.zeros(2))
    pos = np.array([[0, 0, 1.0], [1.0, 0, 0.9]])
    cmd = PositionController(AF, 2).update(pos, np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)), ref, 0.01)
    np.testing.assert_allclose(cmd.quat[0], [np.cos(1.25), 0, 0, np.sin(1.25)], atol=1e-15)
    assert cmd.thrust[0] == pytest.approx(AF.hover_thrust_normalised, rel=1e-12)
    np.testing.assert_allclose(cmd.body_rates[0], 0.0, atol=1e-15)
    assert cmd.R_des[1, 0, 2] < -0.1 and cmd.R_des[1, 1, 2] == 0.0
    assert cmd.thrust[1] > AF.hover_thrust_normalised


def test_wrong_shapes_and_a_missing_library_raise(monkeypatch, tmp_path):
    """GIVEN a 3-vehicle controller
    WHEN it is given 2 rows of pos, or a reference of 4 rows, or is built while the library file
    is missing
    THEN ValueError names the argument and its shape (C reads only what it was given), and
    ControlNotBuilt says to run make codec."""
    ctl = PositionController(AF, 3)
    z3 = np.zeros((3, 3))
    ref = FlatState(z3, z3, z3, z3, z3, np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match=r"pos: shape \(2, 3\)"):
        ctl.update(np.zeros((2, 3)), z3, np.tile(np.eye(3), (3, 1, 1)), ref, 0.01)
    ref4 = FlatState(*(np.zeros((4, 3)) for _ in range(5)), np.zeros(4), np.zeros(4))
    with pytest.raises(ValueError, match=r"ref.pos: shape \(4, 3\)"):
        ctl.update(z3, z3, np.tile(np.eye(3), (3, 1, 1)), ref4, 0.01)
    monkeypatch.setattr(compiled, "_library", LazyLibrary(compiled._ffi, tmp_path / "libmscontrol.so",
                                                          compiled.ControlNotBuilt, "run `make codec`"))
    with pytest.raises(compiled.ControlNotBuilt, match="make codec"):
        PositionController(AF, 3)
    PositionController(AF, 3, compiled=False)      # the numpy reference needs no library


def _awkward_matrices(rng):
    """Rotations, the ties and sign flips of Shepperd's pivot, non-orthogonal and NaN matrices."""
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 0, -1], [1, 1, 1]], float)
    half_turns = Rotation.from_rotvec(np.pi * axes / np.linalg.norm(axes, axis=1, keepdims=True)).as_matrix()
    random_axes = rng.normal(size=(40, 3))
    near_half = Rotation.from_rotvec((np.pi + rng.choice([-1e-9, 1e-9], (40, 1))) * random_axes
                                     / np.linalg.norm(random_axes, axis=1, keepdims=True)).as_matrix()
    mats = [Rotation.random(300, random_state=7).as_matrix(), half_turns, near_half, np.eye(3)[None],
            -half_turns, rng.normal(size=(100, 3, 3)), np.zeros((1, 3, 3))]
    nan = np.tile(np.eye(3), (9, 1, 1))
    nan.reshape(9, 9)[np.arange(9), np.arange(9)] = np.nan      # a NaN in each place in turn
    return np.concatenate(mats + [nan])


def test_compiled_quat_from_matrix_equals_rotations():
    """GIVEN random rotations, half turns (tied pivots), rotations just short of a half turn (w
    near 0, the sign flip), the identity, non-orthogonal, zero and NaN matrices
    WHEN the compiled and numpy quat_from_matrix convert them
    THEN they agree to 1e-12 (NaN for NaN), and for the rotations they are scipy's quaternion
    with w >= 0."""
    R = _awkward_matrices(np.random.default_rng(1))
    with np.errstate(invalid="ignore"):
        expect = rotations.quat_from_matrix(R)
    _close(compiled.quat_from_matrix(R), expect, "quat")
    rot = R[:300]
    q = Rotation.from_matrix(rot).as_quat(scalar_first=True)
    np.testing.assert_allclose(compiled.quat_from_matrix(rot), q * np.where(q[:, :1] < 0, -1, 1), atol=1e-12)
    assert compiled.quat_from_matrix(R.reshape(-1, 1, 3, 3)[:4]).shape == (4, 1, 4)


def test_compiled_matrix_from_quat_equals_rotations_and_scipy():
    """GIVEN random quaternions of any length (normalised by the call), NaN and zero ones, and a
    (2, 3, 4) stack of them
    WHEN the compiled and numpy matrix_from_quat convert them
    THEN they agree to 1e-12 (NaN for NaN), keep the leading shape, and the unit ones give scipy's
    matrix (so a transposed or sign-flipped term fails)."""
    rng = np.random.default_rng(2)
    q = rng.normal(size=(500, 4)) * rng.uniform(0.1, 10, (500, 1))
    odd = np.array([[0.0, 0, 0, 0], [np.nan, 0, 0, 1], [1, 0, np.inf, 0]])
    allq = np.concatenate([q, odd])
    with np.errstate(invalid="ignore", divide="ignore"):
        expect = rotations.matrix_from_quat(allq)
    _close(compiled.matrix_from_quat(allq), expect, "R")
    unit = q / np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(compiled.matrix_from_quat(unit),
                               Rotation.from_quat(unit, scalar_first=True).as_matrix(), atol=1e-12)
    stack = q[:6].reshape(2, 3, 4)
    np.testing.assert_allclose(compiled.matrix_from_quat(stack), rotations.matrix_from_quat(stack), rtol=1e-12)
