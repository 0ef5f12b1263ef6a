"""Loopback plant against closed forms of Kushleyev et al. 2013, eq. 1-4 and 9.

Fixtures are chosen so that a wrong implementation fails; each test says why.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from microswarm.airframe import GRAVITY, load_airframe
from microswarm.bridge.loopback.plant import Plant, ground_effect_factor, hover_std
from microswarm.rotations import exp_so3, quat_to_rot, rot_to_quat

DT = 1.0 / 600.0
AF = load_airframe()
AF_NODRAG = dataclasses.replace(AF, drag_coefficient=0.0)


def rot(axis: int, angle: float) -> np.ndarray:
    v = np.zeros(3)
    v[axis] = angle
    return exp_so3(v[None])[0]


def quiet(n=1, af=AF, **kw) -> Plant:
    """A plant without the air disturbance, so that closed forms hold exactly."""
    return Plant(af, n, np.random.default_rng(0), disturbance=None, **kw)


def test_free_fall_follows_closed_form_then_rests_on_floor():
    """GIVEN a vehicle at 2 m, rotors off, no drag, so z(t) = z0 - g t^2 / 2 exactly; a
    semi-implicit Euler integrator would be off by g dt t / 2 (4 mm at 0.5 s), far outside
    the 1e-9 m tolerance, and a floor that lets it through would give z < 0
    WHEN it falls until the floor (0.639 s) and 1 s more is stepped at 600 Hz
    THEN height and speed follow the closed form at every step, it never goes below the floor,
    and it ends at rest there: same x, y, z = 0, no velocity, the accelerometer reading +g on b3."""
    p = quiet(af=AF_NODRAG)
    p.set_pose(0, (0.3, -0.2, 2.0))
    off = np.zeros((1, 4))
    t_floor = math.sqrt(2 * 2.0 / GRAVITY)  # 0.639 s
    k = 0
    while (k + 1) * DT < t_floor:
        p.step(off, DT)
        k += 1
        t = k * DT
        assert p.pos[0, 2] == pytest.approx(2.0 - 0.5 * GRAVITY * t * t, abs=1e-9)
        assert p.vel[0, 2] == pytest.approx(-GRAVITY * t, abs=1e-9)
    for _ in range(600):
        p.step(off, DT)
        assert p.pos[0, 2] >= 0.0
    np.testing.assert_allclose(p.pos[0], (0.3, -0.2, 0.0), atol=1e-12)
    np.testing.assert_allclose(p.vel[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(p.specific_force_body()[0], (0, 0, GRAVITY), atol=1e-12)


def test_hover_rotor_speed_balances_gravity():
    """GIVEN a level vehicle at 1 m with every rotor at the airframe's hover speed (a wrong k_F,
    mass or sign of gravity would drift metres in a second)
    WHEN it is stepped for one second
    THEN nothing moves: position, velocity and body rates unchanged, the accelerometer reads +g on b3."""
    p = quiet()
    p.set_pose(0, (0, 0, 1.0))
    w = np.full((1, 4), AF.hover_rotor_speed)
    p.rotor_speed[:] = w
    for _ in range(600):
        p.step(w, DT)
    np.testing.assert_allclose(p.pos[0], (0, 0, 1.0), atol=1e-9)
    np.testing.assert_allclose(p.vel[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(p.omega[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(p.specific_force_body()[0], (0, 0, GRAVITY), atol=1e-9)


@pytest.mark.parametrize("rotor, axis, sign", [
    (2, 0, +1),  # eq. 2 row 2: u2 = k_F L (w2^2 - w4^2): rotor 2 faster -> positive roll rate (b1)
    (4, 0, -1),  # rotor 4 faster -> negative roll rate
    (3, 1, +1),  # eq. 2 row 3: u3 = k_F L (w3^2 - w1^2): rotor 3 faster -> positive pitch rate (b2)
    (1, 1, -1),  # rotor 1 faster -> negative pitch rate
])
def test_unequal_rotors_give_eq2_moment_signs(rotor, axis, sign):
    """GIVEN a hovering vehicle with one rotor (paper numbering 1-4) 5 % faster; a mixed-up
    rotor order or a row of eq. 2 with the wrong sign turns the wrong way
    WHEN it is stepped once
    THEN it turns about that rotor's body axis with the sign of eq. 2 (rows 2 and 3: rotors 2/4
    roll about b1, 3/1 pitch about b2), and the other tilt axis gets only the gyroscopic
    coupling with the yaw rate the same rotor causes (second order in dt: below 1e-4 of the
    main rate)."""
    p = quiet()
    p.set_pose(0, (0, 0, 1.0))
    w = np.full((1, 4), AF.hover_rotor_speed)
    w[0, rotor - 1] *= 1.05
    p.rotor_speed[:] = w
    p.step(w, DT)
    rate = p.omega[0]
    assert np.sign(rate[axis]) == sign
    assert abs(rate[1 - axis]) < 1e-4 * abs(rate[axis])


def test_yaw_moment_sign_follows_spin():
    """GIVEN a hovering vehicle with rotor 1 (spin +1 in eq. 2's last row) 5 % faster, so
    u4 = k_M (w1^2 - w2^2 + w3^2 - w4^2) > 0; a flipped spin convention turns the other way
    WHEN it is stepped once
    THEN its yaw rate about b3 is positive."""
    p = quiet()
    p.set_pose(0, (0, 0, 1.0))
    w = np.full((1, 4), AF.hover_rotor_speed)
    w[0, 0] *= 1.05
    p.rotor_speed[:] = w
    p.step(w, DT)
    assert p.omega[0, 2] > 0


def test_angular_acceleration_is_eq4_with_gyroscopic_term():
    """GIVEN a vehicle spinning about all three axes (3, -2, 5 rad/s) with unequal rotors; the
    inertia has Ixx = Iyy != Izz, so w x I w has non-zero x and y components
    ((Iz - Iy) wy wz, (Ix - Iz) wz wx): a dropped or sign-flipped gyroscopic term changes w
    by ~0.016 rad/s per step, far above the tolerances
    WHEN it is stepped once, and then to 0.1 s
    THEN the rate of change over the first step is eq. 4 at its start (to 1 %), and after 0.1 s
    the rates are those of eq. 4 integrated by scipy's solve_ivp at 1e-12 (to 1e-4 rad/s: RK2 is
    O(dt^2), 2e-5 here)."""
    from scipy.integrate import solve_ivp
    p = quiet()
    p.set_pose(0, (0, 0, 5.0))
    w0 = np.array([3.0, -2.0, 5.0])
    p.omega[0] = w0
    w = np.array([[1300.0, 1100.0, 1250.0, 1200.0]])
    p.rotor_speed[:] = w
    inertia = np.array(AF.inertia)
    u = AF.allocation_matrix @ (w[0] ** 2)  # eq. 2, moments u2..u4 held (rotors at command)

    def eq4(_t, om):
        return (u[1:] - np.cross(om, inertia * om)) / inertia

    p.step(w, DT)
    # the rate of change is eq. 4 at the start of the step (to O(dt)) ...
    np.testing.assert_allclose((p.omega[0] - w0) / DT, eq4(0, w0), atol=0.01 * np.linalg.norm(eq4(0, w0)))
    # ... and the trajectory is that of eq. 4 integrated accurately (independent solver)
    for _ in range(59):
        p.step(w, DT)
    ref = solve_ivp(eq4, (0, 60 * DT), w0, rtol=1e-12, atol=1e-12).y[:, -1]
    np.testing.assert_allclose(p.omega[0], ref, atol=1e-4)  # RK2: O(dt^2), 2e-5 here
    assert abs(np.cross(w0, inertia * w0)[0]) > 1e-5  # the fixture exercises the term


def test_motor_lag_is_first_order_step_response():
    """GIVEN rotors at rest and a held command of 1000 rad/s, at two step sizes (1/600 s, 1 ms); a
    forward-Euler lag, w += dt/tau (c - w), would miss 1 - exp(-t/tau) by ~1 %
    WHEN it is stepped 40 times at each step size
    THEN every rotor speed is 1000 (1 - exp(-t/tau)) to 1e-12 relative at every step."""
    for dt in (DT, 1e-3):
        p = quiet()
        p.set_pose(0, (0, 0, 100.0))
        cmd = np.full((1, 4), 1000.0)
        for k in range(1, 41):
            p.step(cmd, dt)
            expected = 1000.0 * (1.0 - math.exp(-k * dt / AF.motor_time_constant))
            np.testing.assert_allclose(p.rotor_speed[0], expected, rtol=1e-12)


def test_rotor_speeds_stay_within_limits():
    """GIVEN rotors at 900 rad/s and commands above the maximum (5000, 1e9) and below zero (-300, -1e9)
    WHEN it is stepped for one second
    THEN the speeds stay within [0, rotor_speed_max] at every step and settle at the limits,
    not beyond."""
    p = quiet()
    p.set_pose(0, (0, 0, 100.0))
    p.rotor_speed[:] = 900.0
    cmd = np.array([[5000.0, -300.0, 1e9, -1e9]])
    for _ in range(600):
        p.step(cmd, DT)
        assert (p.rotor_speed >= 0).all() and (p.rotor_speed <= AF.rotor_speed_max).all()
    np.testing.assert_allclose(p.rotor_speed[0], [AF.rotor_speed_max, 0, AF.rotor_speed_max, 0],
                               atol=1e-6)


def test_non_finite_command_raises():
    """GIVEN a plant
    WHEN it is stepped with a NaN rotor command
    THEN it raises ValueError (a NaN would otherwise spread into the state silently)."""
    p = quiet()
    with pytest.raises(ValueError):
        p.step(np.array([[1.0, np.nan, 1.0, 1.0]]), DT)


def test_rotation_stays_orthonormal_while_tumbling():
    """GIVEN a torque-free vehicle (rotors off, no drag, far above the floor) tumbling about all
    axes at (20, -15, 8) rad/s
    WHEN it is stepped 10^4 times
    THEN R is a rotation to round-off (R^T R = I, det 1 to 1e-12), and the world angular
    momentum R I w, conserved without torque, has kept its direction and size (0.1 %): a
    body/world mix-up in the attitude update (exp applied on the left) or in the gyroscopic
    term breaks this."""
    p = quiet(af=AF_NODRAG)
    p.set_pose(0, (0, 0, 1e5))
    p.omega[0] = (20.0, -15.0, 8.0)
    inertia = np.array(AF.inertia)
    h0 = p.R[0] @ (inertia * p.omega[0])
    off = np.zeros((1, 4))
    for _ in range(10_000):
        p.step(off, DT)
    r = p.R[0]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    h = r @ (inertia * p.omega[0])
    np.testing.assert_allclose(h, h0, rtol=1e-3)


def test_thrust_points_along_b3_of_yawed_tilted_vehicle():
    """GIVEN a vehicle yawed 0.7 rad then rolled 0.3 rad (these do not commute, so an R used as
    world-to-body, or a thrust taken from a row instead of the column b3, fails), rotors at
    1400 rad/s, no drag
    WHEN it is stepped once
    THEN m a = u1 b3 - m g a3, and the accelerometer reads u1/m on b3 only."""
    r = rot(2, 0.7) @ rot(0, 0.3)
    p = quiet(af=AF_NODRAG)
    p.set_pose(0, (0, 0, 1.0), r)
    w = np.full((1, 4), 1400.0)
    p.rotor_speed[:] = w
    p.step(w, DT)
    u1 = 4 * AF.k_f * 1400.0**2
    acc = p.vel[0] / DT
    np.testing.assert_allclose(acc, u1 / AF.mass * r[:, 2] - (0, 0, GRAVITY), atol=1e-9)
    np.testing.assert_allclose(p.specific_force_body()[0], (0, 0, u1 / AF.mass), atol=1e-9)


def test_floor_is_never_penetrated_and_holds_vehicles_at_rest():
    """GIVEN 40 vehicles dropped from up to 1.5 m at random attitudes, moving and spinning, with
    thrust below weight and the air disturbance on (which alone would push a free vehicle
    ~cm in this time)
    WHEN they fall for 2 s, then 1 s more is stepped
    THEN no vehicle is ever below the floor, every one ends on it (z = 0) stopped, and over the
    last second none slides or turns."""
    rng = np.random.default_rng(3)
    n = 40
    p = Plant(AF, n, np.random.default_rng(4))
    p.pos[:] = rng.uniform((-1, -1, 0.0), (1, 1, 1.5), (n, 3))
    p.R[:] = exp_so3(rng.normal(0, 0.5, (n, 3)))
    p.vel[:] = rng.normal(0, 1.0, (n, 3))
    p.omega[:] = rng.normal(0, 3.0, (n, 3))
    cmd = rng.uniform(0, 0.8 * AF.hover_rotor_speed, (n, 4))
    for _ in range(1200):
        p.step(cmd, DT)
        assert (p.pos[:, 2] >= 0.0).all()
    assert (p.pos[:, 2] == 0.0).all()
    np.testing.assert_allclose(p.vel, 0.0, atol=1e-9)
    pos, r = p.pos.copy(), p.R.copy()
    for _ in range(600):
        p.step(cmd, DT)
    np.testing.assert_allclose(p.pos, pos, atol=1e-9)
    np.testing.assert_allclose(p.R, r, atol=1e-9)


def test_vehicle_on_floor_takes_off_when_thrust_exceeds_weight():
    """GIVEN a vehicle resting on the floor with rotors at 1.1 x hover speed (a floor that held it
    regardless of thrust would keep it there)
    WHEN it is stepped for 0.1 s
    THEN it has left the floor, climbing."""
    p = quiet()
    w = np.full((1, 4), 1.1 * AF.hover_rotor_speed)
    p.rotor_speed[:] = w
    for _ in range(60):
        p.step(w, DT)
    assert p.pos[0, 2] > 0.0 and p.vel[0, 2] > 0.0


def test_ground_effect_factor_is_eq9_and_finite_at_the_floor():
    """GIVEN heights z = R and 2R (R the propeller radius), heights at and below R/2 (down to
    -1 m), and 10 m
    WHEN eq. 9's factor 1 / (1 - (R / 4z)^2) is evaluated
    THEN it is 16/15 and 64/63 at R and 2R, held at 4/3 at and below R/2 (finite at the floor,
    where eq. 9 diverges), and 1 far away."""
    r = AF.prop_radius
    # eq. 9 at z = R and z = 2R; at and below R/2 it is held at 1/(1 - 1/4) = 4/3
    assert ground_effect_factor(np.array(r), r) == pytest.approx(1 / (1 - 1 / 16))
    assert ground_effect_factor(np.array(2 * r), r) == pytest.approx(1 / (1 - 1 / 64))
    near = ground_effect_factor(np.array([0.5 * r, 0.1 * r, 0.0, -1.0]), r)
    np.testing.assert_allclose(near, 4 / 3)
    assert ground_effect_factor(np.array(10.0), r) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("ground_effect", [False, True])
def test_ground_effect_raises_lift_near_the_floor_only_with_the_flag(ground_effect):
    """GIVEN a level vehicle at z = R (4 cm: factor 16/15) at hover rotor speed, no drag, with
    ground effect on and off
    WHEN it is stepped once
    THEN its vertical acceleration is (factor - 1) g with the flag and zero without it, and it
    does not turn (level: the factor is equal on every rotor)."""
    z = AF.prop_radius
    p = quiet(af=AF_NODRAG, ground_effect=ground_effect)
    p.set_pose(0, (0, 0, z))
    w = np.full((1, 4), AF.hover_rotor_speed)
    p.rotor_speed[:] = w
    p.step(w, DT)
    factor = 1 / (1 - (AF.prop_radius / (4 * z)) ** 2) if ground_effect else 1.0
    assert p.vel[0, 2] / DT == pytest.approx((factor - 1) * GRAVITY, abs=1e-9)
    np.testing.assert_allclose(p.omega[0], 0.0, atol=1e-12)  # level: equal on every rotor


def test_vectorised_step_equals_single_vehicle_steps():
    """GIVEN 5 vehicles in distinct states (one on the floor), with ground effect, and distinct
    commands, and 5 one-vehicle plants in the same states
    WHEN all are stepped 300 times
    THEN row i of the batch is vehicle i alone (no mixing of rows, no broadcast slip): position,
    attitude, rates and rotor speeds."""
    rng = np.random.default_rng(5)
    n = 5
    pos = rng.uniform((-1, -1, 0.5), (1, 1, 2.0), (n, 3))
    pos[2, 2] = 0.0
    r = exp_so3(rng.normal(0, 0.4, (n, 3)))
    omega = rng.normal(0, 2.0, (n, 3))
    cmd = rng.uniform(800, 1600, (n, 4))
    many = quiet(n, ground_effect=True)
    many.set_pose(slice(None), pos, r)
    many.omega[:] = omega
    singles = []
    for i in range(n):
        s = quiet(1, ground_effect=True)
        s.set_pose(0, pos[i], r[i])
        s.omega[0] = omega[i]
        singles.append(s)
    for _ in range(300):
        many.step(cmd, DT)
        for i, s in enumerate(singles):
            s.step(cmd[i:i + 1], DT)
    for i, s in enumerate(singles):
        np.testing.assert_allclose(many.pos[i], s.pos[0], atol=1e-12)
        np.testing.assert_allclose(many.R[i], s.R[0], atol=1e-12)
        np.testing.assert_allclose(many.omega[i], s.omega[0], atol=1e-10)
        np.testing.assert_allclose(many.rotor_speed[i], s.rotor_speed[0], atol=1e-9)


def run(seed: int) -> Plant:
    p = Plant(AF, 3, np.random.default_rng(seed))
    p.set_pose(slice(None), (0, 0, 1.0))
    w = np.full((3, 4), AF.hover_rotor_speed)
    for _ in range(300):
        p.step(w, DT)
    return p


def test_deterministic_under_a_seed():
    """GIVEN three hovering plants with the air disturbance, two seeded 7 and one 8
    WHEN each is stepped 300 times
    THEN the two with seed 7 are bit-identical and the one with seed 8 differs (the disturbance
    is really drawn, not zero)."""
    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a.pos, b.pos) and np.array_equal(a.R, b.R)
    assert not np.allclose(a.pos, c.pos, atol=1e-9)  # the disturbance is really drawn


def test_disturbance_defaults_give_hover_errors_of_paper_order():
    """GIVEN the default disturbance and the default eq. 5 gains, the closed loop seen as
    m (e'' + 2 zeta wn e' + wn^2 e) = F
    WHEN the stationary hover std is computed from them (hover_std)
    THEN it is the documented calibration (Disturbance docstring), 0.65 cm in x and 0.17 cm in z
    to 3 %, a little under the paper's Fig. 6a (0.75 cm, 0.2 cm)."""
    from microswarm.bridge.control.position import PositionGains
    from microswarm.bridge.loopback.plant import DEFAULT_DISTURBANCE as d
    g = PositionGains.default(AF)
    wn = np.sqrt(np.asarray(g.kp) / AF.mass)
    zeta = np.asarray(g.kv) / (2 * AF.mass * wn)
    for axis, expected in ((0, 0.0065), (2, 0.0017)):
        std = hover_std(d.force_sigma[axis], d.correlation_time, AF.mass, wn[axis], zeta[axis])
        assert std == pytest.approx(expected, rel=0.03)


def test_disturbance_force_has_configured_stationary_std():
    """GIVEN 400 level vehicles at hover speed, no drag, high above the floor, so the world
    specific force times m is thrust + disturbance
    WHEN they are stepped once and the disturbance is read back from the accelerometer truth
    (f - thrust)
    THEN its spread over vehicles is the configured sigma per axis (15 %): the process starts
    stationary, not from zero."""
    from microswarm.bridge.loopback.plant import DEFAULT_DISTURBANCE as d
    n = 400
    p = Plant(AF_NODRAG, n, np.random.default_rng(9))
    p.set_pose(slice(None), (0, 0, 10.0))
    w = np.full((n, 4), AF.hover_rotor_speed)
    p.rotor_speed[:] = w
    p.step(w, DT)
    f = np.einsum("nij,nj->ni", p.R, p.specific_force_body()) * AF.mass
    f[:, 2] -= AF.mass * GRAVITY
    np.testing.assert_allclose(f.std(axis=0), d.force_sigma, rtol=0.15)


def test_quaternion_round_trip_and_order():
    """GIVEN 90 deg about z (q = [cos 45, 0, 0, sin 45] in [w, x, y, z]: an [x, y, z, w] order
    fails), 200 random rotations including 180 deg about x (the pivot must not be w)
    WHEN they are turned into quaternions and back, and set as plant poses
    THEN the 90 deg quaternion is exact, every rotation survives the round trip to 1e-12, and the
    plant's quat() gives the poses back with w >= 0."""
    q = rot_to_quat(rot(2, math.pi / 2)[None])[0]
    np.testing.assert_allclose(q, [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], atol=1e-15)
    rng = np.random.default_rng(2)
    phi = rng.normal(0, 2.0, (200, 3))
    phi[0] = (math.pi, 0, 0)  # 180 deg: the pivot must not be w
    r = exp_so3(phi)
    np.testing.assert_allclose(quat_to_rot(rot_to_quat(r)), r, atol=1e-12)
    p = quiet(3)
    p.set_pose(slice(None), (0, 0, 1.0), r[:3])
    np.testing.assert_allclose(quat_to_rot(p.quat()), r[:3], atol=1e-12)
    assert (p.quat()[:, 0] >= 0).all()
