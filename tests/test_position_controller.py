"""Position controller (eq. 5, Mellinger & Kumar's R_des and flatness rates) against an
independent computation written here with scipy's Rotation."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from microswarm.airframe import GRAVITY, load_airframe
from microswarm.bridge.control import PositionController, PositionGains
from microswarm.bridge.control.reference import smooth_move
from microswarm.trajectory import FlatState

AF = load_airframe()


def _ref(n, pos=(0, 0, 1), vel=(0, 0, 0), acc=(0, 0, 0), jerk=(0, 0, 0), yaw=0.0, yaw_rate=0.0):
    b = lambda v: np.tile(np.asarray(v, float), (n, 1))  # noqa: E731
    return FlatState(b(pos), b(vel), b(acc), b(jerk), b((0, 0, 0)), np.full(n, float(yaw)),
                     np.full(n, float(yaw_rate)))


def _independent_eq5(gains, pos, vel, R, ref):
    """Eq. 5 with feed-forward, written out per vehicle; R_des from scipy's align_vectors:
    b3_des exactly along F_des (infinite weight), b1_des as close to x_c as b3_des allows."""
    out = []
    for i in range(len(pos)):
        F = (-gains.kp * (pos[i] - ref.pos[i]) - gains.kv * (vel[i] - ref.vel[i])
             + AF.mass * ref.acc[i] + AF.mass * GRAVITY * np.array([0, 0, 1]))
        u1 = F @ R[i][:, 2]
        x_c = [np.cos(ref.yaw[i]), np.sin(ref.yaw[i]), 0.0]
        rot, _ = Rotation.align_vectors([F, x_c], [[0, 0, 1], [1, 0, 0]], weights=[np.inf, 1])
        out.append((u1 / AF.max_thrust, rot))
    return out


def test_default_gains_follow_the_stated_design():
    """GIVEN the airframe's default position gains
    WHEN their natural frequency sqrt(kp / m) and damping kv / (2 wn m) are computed per axis
    THEN they are the stated design: wn = 7, 7, 9 rad/s and zeta = 0.95 on every axis."""
    g = PositionGains.default(AF)
    wn = np.sqrt(g.kp / AF.mass)
    np.testing.assert_allclose(wn, [7, 7, 9])
    np.testing.assert_allclose(g.kv / (2 * wn * AF.mass), 0.95)


def test_zero_error_hover_gives_hover_thrust_and_identity():
    """GIVEN two level vehicles exactly at a hover reference at 1 m, at rest
    WHEN the controller is updated once
    THEN the thrust is the normalised hover thrust, the attitude setpoint is the identity (as
    quaternion and R_des), the body rates are zero and nothing is saturated."""
    ctl = PositionController(AF, 2)
    cmd = ctl.update(np.array([[0, 0, 1.0]] * 2), np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)), _ref(2), 0.01)
    np.testing.assert_allclose(cmd.thrust, AF.hover_thrust_normalised, rtol=1e-12)
    np.testing.assert_allclose(cmd.quat, [[1, 0, 0, 0]] * 2, atol=1e-12)
    np.testing.assert_allclose(cmd.R_des, np.tile(np.eye(3), (2, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(cmd.body_rates, 0.0, atol=1e-12)
    assert not cmd.saturated.any()


def test_yawed_accelerating_reference_with_errors_matches_independent_eq5():
    """GIVEN a yawed reference (psi = 1.1 rad: x_c is neither a1 nor a2, so swapped axes or a wrong
    sign of psi fail), an accelerating reference (a_T with all three components non-zero and of
    mixed sign), position and velocity errors, non-default gains per axis, and measured
    attitudes that are tilted (so u1 = F . b3 differs from |F|), for 5 vehicles
    WHEN the controller is updated once
    THEN thrust, R_des and the quaternion (w >= 0) agree with eq. 5 written out here per vehicle
    with R_des from scipy's align_vectors (to 1e-12), and nothing is saturated."""
    rng = np.random.default_rng(3)
    n = 5
    gains = PositionGains(kp=np.array([3.0, 4.0, 6.0]), kv=np.array([1.0, 1.2, 1.5]),
                          ki=np.zeros(3), i_limit=0.0, max_tilt=1.2)
    ref = _ref(n, pos=(0.3, -0.2, 1.0), vel=(0.5, 0.1, -0.2), acc=(1.0, -0.5, 0.3), yaw=1.1)
    pos = ref.pos + rng.normal(scale=0.05, size=(n, 3))
    vel = ref.vel + rng.normal(scale=0.1, size=(n, 3))
    R = Rotation.from_rotvec(rng.normal(scale=0.3, size=(n, 3))).as_matrix()
    cmd = PositionController(AF, n, gains).update(pos, vel, R, ref, 0.01)
    for i, (thrust, rot) in enumerate(_independent_eq5(gains, pos, vel, R, ref)):
        assert cmd.thrust[i] == pytest.approx(thrust, rel=1e-12)
        np.testing.assert_allclose(cmd.R_des[i], rot.as_matrix(), atol=1e-12)
        q = rot.as_quat(scalar_first=True)
        np.testing.assert_allclose(cmd.quat[i], q * np.sign(q[0]), atol=1e-12)
    assert not cmd.saturated.any()


def test_body_rates_match_the_derivative_of_R_des_along_the_flat_trajectory():
    """GIVEN vehicles exactly on a reference with non-zero jerk and yaw rate, tilted 10-20 deg (a
    move in x and y with a simultaneous yaw from 0.2 to 1.1 rad), so that p, q and r are all
    non-zero and a sign error in any of them, or the level-only r of Mellinger & Kumar, fails;
    the vehicles are the samples t - h, t, t + h of the same trajectory at four times
    WHEN the controller is updated once for all of them
    THEN the feed-forward body rates equal vee(R_des^T dR_des/dt) by central differences of the
    R_des it computed (to 2e-6 rad/s; paper 4.1), every component is exercised (p and q with
    both signs), and M&K's r = psi' (a3 . b3_des) is off by more than 1e-3 here."""
    tr = smooth_move([0, 0, 1], [2.0, -1.5, 1.6], t0=0.0, duration=2.2, yaw0=0.2, yaw1=1.1)
    ts, h = np.array([0.4, 0.7, 1.5, 1.9]), 1e-5
    t_all = np.concatenate([ts - h, ts, ts + h])
    s = tr.sample(t_all)
    n = len(t_all)
    ctl = PositionController(AF, n, PositionGains.default(AF))
    cmd = ctl.update(s.pos, s.vel, np.tile(np.eye(3), (n, 1, 1)), s, 0.01)
    assert not cmd.saturated.any()
    k = len(ts)
    Rm, R0, Rp = cmd.R_des[:k], cmd.R_des[k:2 * k], cmd.R_des[2 * k:]
    # Omega^ = R^T dR/dt (body frame, paper 4.1), vee of its skew part
    W = np.einsum("kji,kjl->kil", R0, (Rp - Rm) / (2 * h))
    omega_fd = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=1)
    rates = cmd.body_rates[k:2 * k]
    assert np.all(np.abs(rates).max(axis=0) > 0.1)    # every component exercised,
    assert np.all(rates[:, :2].min(axis=0) < -0.1) and np.all(rates[:, :2].max(axis=0) > 0.1)  # both signs
    np.testing.assert_allclose(rates, omega_fd, atol=2e-6)
    # the level-only r = psi' (a3 . b3_des) of M&K would be off by more than the tolerance here
    r_mk = s.yaw_rate[k:2 * k] * R0[:, 2, 2]
    assert np.abs(r_mk - omega_fd[:, 2]).max() > 1e-3


def test_tilt_limit_and_anti_windup():
    """GIVEN a vehicle 3 m to the side of its reference (F_des far beyond the tilt limit) and one
    5 cm too high (unsaturated), both level
    WHEN the controller is updated 500 times (5 s)
    THEN the first one's b3_des is at max_tilt, tilting towards -x, it is flagged saturated and
    its integral stayed frozen at zero; the second one's integral is clamped to i_limit and
    pushes down by exactly i_limit on top of the PD term."""
    gains = PositionGains.default(AF)
    ctl = PositionController(AF, 2, gains)
    pos = np.array([[3.0, 0, 1], [0, 0, 1.05]])       # vehicle 1: 5 cm too high, unsaturated
    R = np.tile(np.eye(3), (2, 1, 1))
    for _ in range(500):
        cmd = ctl.update(pos, np.zeros((2, 3)), R, _ref(2), 0.01)
    tilt = np.arccos(cmd.R_des[0, 2, 2])
    assert tilt == pytest.approx(gains.max_tilt, rel=1e-12)
    assert cmd.R_des[0, 0, 2] < 0
    assert cmd.saturated[0] and not cmd.saturated[1]
    np.testing.assert_array_equal(ctl.integral[0], 0.0)
    assert gains.ki[2] * ctl.integral[1, 2] == pytest.approx(gains.i_limit)
    # the clamped integral pushes down by exactly i_limit on top of the PD term
    u1_pd = AF.mass * GRAVITY - gains.kp[2] * 0.05
    assert cmd.thrust[1] * AF.max_thrust == pytest.approx(u1_pd - gains.i_limit, rel=1e-12)


def test_thrust_clamps_and_freezes_integral():
    """GIVEN one reference that falls faster than gravity (a_z = -2 g) and one that climbs at 3 g
    WHEN the controller is updated once
    THEN the thrusts are clamped to 0 and 1, the first is level with zero thrust (never
    inverted), both are flagged saturated and neither integral moved."""
    ctl = PositionController(AF, 2)
    ref = _ref(2)
    ref.acc[0] = [0.5, 0, -2 * GRAVITY]
    ref.acc[1] = [0, 0, 3 * GRAVITY]
    cmd = ctl.update(np.array([[0, 0, 0.9]] * 2), np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)), ref, 0.01)
    np.testing.assert_allclose(cmd.thrust, [0.0, 1.0])
    np.testing.assert_allclose(cmd.R_des[0], np.eye(3), atol=1e-12)
    assert cmd.saturated.all() and np.all(ctl.integral == 0.0)


def test_vectorised_equals_one_vehicle_at_a_time():
    """GIVEN 7 vehicles with random references (every flat output and yaw distinct), errors and
    random attitudes
    WHEN the controller is updated once for all of them and once per vehicle alone
    THEN the quaternion, thrust, body rates and R_des of each row equal those of that vehicle
    alone (1e-14): no mixing of rows, no broadcast slip."""
    rng = np.random.default_rng(11)
    n = 7
    ref = FlatState(*(rng.normal(size=(n, 3)) for _ in range(5)), rng.uniform(-3, 3, n), rng.normal(size=n))
    pos, vel = ref.pos + rng.normal(scale=0.1, size=(n, 3)), rng.normal(size=(n, 3))
    R = Rotation.random(n, random_state=2).as_matrix()
    batch = PositionController(AF, n).update(pos, vel, R, ref, 0.01)
    for i in range(n):
        one = FlatState(*(getattr(ref, f)[i:i + 1] for f in ("pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate")))
        c = PositionController(AF, 1).update(pos[i:i + 1], vel[i:i + 1], R[i:i + 1], one, 0.01)
        for f in ("quat", "thrust", "body_rates", "R_des"):
            np.testing.assert_allclose(getattr(batch, f)[i], getattr(c, f)[0], atol=1e-14)
