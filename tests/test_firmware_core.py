"""The C core (estimator, attitude controller eq. 6, mixer = inverse of eq. 2) against
numpy references written here from the equations, on the same randomised inputs.

The references use scipy's Rotation (scalar-last) for R(q), so a quaternion-order or
transpose mistake in the C code cannot be mirrored by the reference.
"""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from microswarm.airframe import GRAVITY, load_airframe
from microswarm.onboard import ONBOARD

fw = pytest.importorskip("microswarm.bridge.loopback.firmware")

AF = load_airframe()
DT = ONBOARD.tick_dt


def est_gains(kp, ki, gate, k_yaw, ki_yaw, k_tilt=0.0, acc_mocap=1.0):
    """Estimator parameters by name (the binding takes overrides of the firmware's
    defaults); k_tilt = 0 and acc_mocap = 1 unless given: yaw-only mocap correction,
    accelerometer always trusted."""
    return {"EST_KP": kp, "EST_KI": ki, "EST_ACC_GATE": gate, "EST_K_YAW": k_yaw,
            "EST_KI_YAW": ki_yaw, "EST_K_TILT": k_tilt, "EST_ACC_MOCAP": acc_mocap}




def R(q):
    """body -> world rotation of q = [w, x, y, z]."""
    q = np.asarray(q, float)
    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()


def to_q(rot):
    x, y, z, w = rot.as_quat()
    return np.array([w, x, y, z])


def rand_q(rng):
    return to_q(Rotation.random(random_state=rng))


def vee(m):
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


# ---------------- attitude controller, eq. 6 ----------------

def ref_att(q, w, q_des, w_des, kr, kw, rate_only=False):
    if rate_only:
        e_r, e_w = np.zeros(3), w - w_des
    else:
        r, rd = R(q), R(q_des)
        e_r = 0.5 * vee(rd.T @ r - r.T @ rd)
        e_w = w - r.T @ rd @ w_des
    return -kr * e_r - kw * e_w, e_r, e_w


def test_att_ctrl_matches_reference_on_random_inputs_with_flipped_signs(core):
    """GIVEN 300 random attitudes, targets, rates and gains (every tenth with zero gains), each
    quaternion's sign flipped at random (q and -q are one rotation, so a controller that
    depends on the sign fails)
    WHEN the C attitude controller runs on the flipped quaternions
    THEN e_R, e_w and the moment equal the numpy reference of eq. 6 on the unflipped ones, and
    zero gains give exactly zero moments."""
    rng = np.random.default_rng(1)
    for k in range(300):
        q, qd = rand_q(rng), rand_q(rng)
        w, wd = rng.normal(0, 5, 3), rng.normal(0, 5, 3)
        kr, kw = rng.uniform(0, 0.2, 3), rng.uniform(0, 0.01, 3)
        if k % 10 == 0:
            kr, kw = np.zeros(3), np.zeros(3)           # zero gains: zero moments
        s1, s2 = rng.choice([-1, 1], 2)
        # sign-flipped quaternions: the same rotations
        m, er, ew = core.att_ctrl(s1 * q, w, s2 * qd, wd, kr, kw)
        m_ref, er_ref, ew_ref = ref_att(q, w, qd, wd, kr, kw)
        np.testing.assert_allclose(er, er_ref, atol=2e-6)
        np.testing.assert_allclose(ew, ew_ref, atol=1e-4)
        np.testing.assert_allclose(m, m_ref, atol=1e-6 + 1e-5 * np.abs(m_ref).max())
        if not kr.any():
            assert not np.any(m)


def test_att_ctrl_rate_only_mode_ignores_attitude(core):
    """GIVEN random attitudes and rates, the airframe's gains and a flip profile's target rate
    (32 rad/s about y, about 1850 deg/s)
    WHEN the controller runs in rate-only mode
    THEN e_R is zero and the moment is -kw (w - w_des)."""
    rng = np.random.default_rng(2)
    kr, kw = np.array(AF.attitude_kr), np.array(AF.attitude_kw)
    w, wd = rng.normal(0, 10, 3), np.array([0.0, 32.0, 0.0])   # a flip profile, 1850 deg/s
    m, er, _ = core.att_ctrl(rand_q(rng), w, rand_q(rng), wd, kr, kw, rate_only=True)
    np.testing.assert_allclose(er, 0)
    np.testing.assert_allclose(m, -kw * (w - wd), rtol=1e-5)


def test_att_ctrl_small_roll_error_gives_restoring_moment(core):
    """GIVEN the vehicle rolled +0.1 rad about b1, a level target, the airframe's gains
    WHEN the controller runs
    THEN e_R is +sin(0.1) about b1 and the moment rolls it back (negative about b1, nothing
    about b2, b3)."""
    q = to_q(Rotation.from_rotvec([0.1, 0, 0]))
    m, er, _ = core.att_ctrl(q, np.zeros(3), [1, 0, 0, 0], np.zeros(3), np.array(AF.attitude_kr),
                             np.array(AF.attitude_kw))
    np.testing.assert_allclose(er, [np.sin(0.1), 0, 0], atol=1e-6)
    assert m[0] < 0 and abs(m[1]) < 1e-9 and abs(m[2]) < 1e-9


# ---------------- mixer, inverse of eq. 2 ----------------

A = AF.allocation_matrix
LO, HI = AF.rotor_speed_min**2, AF.rotor_speed_max**2


def ref_mixer(u):
    """Priorities by bisection (not the C pairwise formula): roll/pitch, then yaw, then thrust."""
    inv = np.linalg.inv(A)
    col, rp, yaw = inv[:, 0] * u[0], inv[:, 1:3] @ u[1:3], inv[:, 3] * u[3]
    rng_ = HI - LO
    spread = lambda v: v.max() - v.min()  # noqa: E731
    rp_s = min(1.0, rng_ / spread(rp)) if spread(rp) > 0 else 1.0
    rp = rp * rp_s
    t = np.clip(col.mean(), LO - rp.min(), HI - rp.max())      # thrust: only for roll/pitch
    fits = lambda k: np.all(t + rp + k * yaw <= HI * (1 + 1e-9)) and np.all(t + rp + k * yaw >= LO * (1 - 1e-9))  # noqa: E731
    y_s = 1.0
    if not fits(1.0):
        lo_k, hi_k = 0.0, 1.0
        for _ in range(60):
            mid = 0.5 * (lo_k + hi_k)
            lo_k, hi_k = (mid, hi_k) if fits(mid) else (lo_k, mid)
        y_s = lo_k
    d = t + rp + y_s * yaw
    return np.sqrt(np.clip(d, LO, HI)), rp_s, y_s


def moments_of(w):
    return A @ (np.asarray(w, float) ** 2)


def test_mixer_unsaturated_inverts_eq2(core):
    """GIVEN 200 random commands around hover thrust (0.6..1.4) with small moments, all within
    the rotors' range
    WHEN the C mixer runs
    THEN it reports no clipping and the rotor speeds give back the command through eq. 2."""
    rng = np.random.default_rng(3)
    hover = AF.mass * GRAVITY
    for _ in range(200):
        u = np.array([hover * rng.uniform(0.6, 1.4), *rng.normal(0, 2e-3, 2), rng.normal(0, 3e-4)])
        w, clipped = core.mixer(u[0], u[1:])
        assert not clipped
        np.testing.assert_allclose(moments_of(w), u, rtol=1e-4, atol=1e-7)


def test_mixer_matches_reference_including_saturation(core):
    """GIVEN 500 random commands up to 1.2 times max thrust with moments large enough to saturate
    WHEN the C mixer runs
    THEN its rotor speeds equal an independent reference (priorities found by bisection, not
    the C pairwise formula: roll/pitch, then yaw, then thrust), stay within
    [rotor_speed_min, rotor_speed_max], and clipping is reported whenever the reference had to
    scale roll/pitch or yaw."""
    rng = np.random.default_rng(4)
    for _ in range(500):
        u = np.array([rng.uniform(0, AF.max_thrust * 1.2), *rng.normal(0, 0.03, 2), rng.normal(0, 4e-3)])
        w, clipped = core.mixer(u[0], u[1:])
        w_ref, rp_s, y_s = ref_mixer(u)
        np.testing.assert_allclose(w, w_ref, rtol=2e-4, atol=0.5)
        assert np.all(w >= AF.rotor_speed_min - 1e-3) and np.all(w <= AF.rotor_speed_max + 1e-3)
        if rp_s < 1 - 1e-4 or y_s < 1 - 1e-4:
            assert clipped


def test_mixer_gives_up_yaw_before_roll_pitch_and_thrust(core):
    """GIVEN hover thrust, a moderate roll moment and an impossible yaw moment
    WHEN the mixer runs
    THEN it reports clipping, keeps thrust and roll (and zero pitch), and reduces yaw but keeps
    its sign."""
    u = np.array([AF.mass * GRAVITY, 5e-3, 0.0, 0.05])
    w, clipped = core.mixer(u[0], u[1:])
    got = moments_of(w)
    assert clipped
    np.testing.assert_allclose(got[:3], u[:3], rtol=1e-3, atol=1e-6)
    assert 0 < got[3] < u[3]


def test_mixer_gives_up_thrust_before_roll(core):
    """GIVEN full thrust and a roll moment (rotor 2 would exceed w_max), then zero thrust
    WHEN the mixer runs
    THEN it reports clipping, keeps the roll moment and gives up thrust; zero thrust is lifted
    to idle (rotor_speed_min), clipped, never below."""
    u = np.array([AF.max_thrust, 0.02, 0.0, 0.0])
    w, clipped = core.mixer(u[0], u[1:])
    got = moments_of(w)
    assert clipped
    np.testing.assert_allclose(got[1], u[1], rtol=1e-3)
    assert got[0] < u[0]
    # and zero thrust is lifted to idle, never below w_min
    w0, clipped0 = core.mixer(0.0, [0, 0, 0])
    assert clipped0 and np.allclose(w0, AF.rotor_speed_min, rtol=1e-5)


def test_mixer_scales_roll_pitch_only_when_their_spread_alone_exceeds_range(core):
    """GIVEN hover thrust and a roll/pitch moment far beyond what the rotors can give
    WHEN the mixer runs
    THEN it reports clipping, keeps the direction of the (roll, pitch) moment, and the rotors
    span their whole range (max and min speed)."""
    u = np.array([AF.mass * GRAVITY, 1.0, -0.5, 0.0])   # far beyond the rotors
    w, clipped = core.mixer(u[0], u[1:])
    got = moments_of(w)
    assert clipped
    # direction of the (roll, pitch) moment kept, rotors at the ends of their range
    np.testing.assert_allclose(got[1] / got[2], u[1] / u[2], rtol=1e-3)
    assert np.isclose(w.max(), AF.rotor_speed_max, rtol=1e-5)
    assert np.isclose(w.min(), AF.rotor_speed_min, rtol=1e-4)


def test_mixer_non_finite_input_idles(core):
    """GIVEN a NaN thrust
    WHEN the mixer runs
    THEN it reports clipping and every rotor idles at rotor_speed_min."""
    w, clipped = core.mixer(float("nan"), [0, 0, 0])
    assert clipped and np.allclose(w, AF.rotor_speed_min)


# ---------------- estimator (Mahony) ----------------

def qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def ref_estimator(q, b, init, gains, gyro, accel, q_mocap, dt, mocap_age=1e9):
    g = {**ONBOARD.defaults(AF), **gains}
    kp, ki, gate, k_yaw, ki_yaw, k_tilt, acc_mocap = (g[k] for k in (
        "EST_KP", "EST_KI", "EST_ACC_GATE", "EST_K_YAW", "EST_KI_YAW", "EST_K_TILT", "EST_ACC_MOCAP"))
    n = np.linalg.norm(accel)
    wa = float(np.clip(1 - abs(n - GRAVITY) / (gate * GRAVITY), 0, 1))
    if mocap_age < 0.5:        # fresh mocap: the accelerometer is trusted less
        wa *= acc_mocap
    if not init and wa > 0.5:
        # level attitude: the rotation taking the measured up direction onto a3
        rot, _ = Rotation.align_vectors([[0, 0, 1]], [accel / n])
        q, init = to_q(rot), True
    e = np.zeros(3)
    if wa > 0:
        e = wa * np.cross(accel / n, R(q).T @ [0, 0, 1])
    b = b - ki * e * dt
    w = gyro - b + kp * e
    q = qmul(q, to_q(Rotation.from_rotvec(w * dt)))
    q /= np.linalg.norm(q)
    rates = gyro - b
    if q_mocap is not None:
        err = Rotation.from_matrix(R(q_mocap) @ R(q).T)
        qe = to_q(err)
        yaw = np.arctan2(np.sin(2 * np.arctan2(qe[3], qe[0])), np.cos(2 * np.arctan2(qe[3], qe[0])))
        e_b = R(q).T @ [0, 0, yaw]
        q = qmul(to_q(Rotation.from_rotvec([0, 0, k_yaw * yaw])), q)
        q /= np.linalg.norm(q)
        b = b - ki_yaw * e_b
        # tilt: turn the estimate's b3 towards the mocap's b3 by k_tilt of the angle
        b3e, b3m = R(q)[:, 2], R(q_mocap)[:, 2]
        axis = np.cross(b3e, b3m)
        if np.linalg.norm(axis) > 1e-7:
            angle = np.arctan2(np.linalg.norm(axis), b3e @ b3m)
            q = qmul(to_q(Rotation.from_rotvec(axis / np.linalg.norm(axis) * k_tilt * angle)), q)
            q /= np.linalg.norm(q)
    return q, b, init, rates


def same_rotation(q1, q2, atol):
    return min(np.abs(q1 - q2).max(), np.abs(q1 + q2).max()) < atol


def test_estimator_matches_reference_over_random_sequence(core):
    """GIVEN 20 random sequences of 50 ticks: random rates, specific forces in and outside the
    accelerometer gate, sporadic mocap samples, fresh or stale mocap ages, half of them
    starting uninitialised (levelled from the first sample), all gains non-zero
    WHEN the C estimator and the numpy Mahony reference step on the same inputs (the reference
    restarted from the C state each tick, so float32 rounding cannot accumulate)
    THEN the initialisation, attitude (up to sign), gyro bias and rates agree at every tick."""
    rng = np.random.default_rng(5)
    gains = est_gains(1.0, 0.05, 0.15, 0.1, 0.01, 0.2, 0.1)
    for trial in range(20):
        q_c = q_r = rand_q(rng)
        b_c = b_r = rng.normal(0, 0.02, 3)
        init = trial % 2 == 0       # half start uninitialised: levelled from the first sample
        init_c = init_r = init
        for k in range(50):
            gyro = rng.normal(0, 3, 3)
            accel = R(q_r).T @ [0, 0, GRAVITY] * rng.uniform(0.8, 1.2) + rng.normal(0, 0.3, 3)
            qm = rand_q(rng) if k % 7 == 3 else None
            age = 1e9 if k < 3 else rng.choice([0.1, 0.6])   # fresh or stale mocap
            q_c, b_c, init_c, r_c = core.estimator_step(q_c, b_c, init_c, gains, gyro, accel, qm, DT, age)
            q_r, b_r, init_r, r_r = ref_estimator(q_r, b_r, init_r, gains, gyro, accel, qm, DT, age)
            assert init_c == init_r
            assert same_rotation(q_c, q_r, 2e-4), (trial, k, q_c, q_r)
            np.testing.assert_allclose(b_c, b_r, atol=2e-5)
            np.testing.assert_allclose(r_c, r_r, atol=2e-5)
            q_r, b_r = q_c.astype(float), b_c.astype(float)   # no float32 drift accumulation


def test_estimator_gate_ignores_accel_far_from_g(core):
    """GIVEN a level estimate, zero rates and an accelerometer reading of 2 g pointing sideways
    (outside the 15 % gate)
    WHEN the estimator steps
    THEN neither the attitude nor the bias moves."""
    q, b, _, _ = core.estimator_step([1, 0, 0, 0], np.zeros(3), True, est_gains(1, 0.05, 0.15, 0.1, 0.01),
                                     np.zeros(3), [2 * GRAVITY, 0, 0])
    np.testing.assert_allclose(q, [1, 0, 0, 0], atol=1e-7)
    np.testing.assert_allclose(b, 0, atol=1e-9)


def test_estimator_mocap_correction_is_about_world_z_only(core):
    """GIVEN an estimate at yaw 0.3, pitch 0.2, roll -0.1 and a mocap attitude with another yaw
    (1.0) and another tilt, the yaw gain 0.5, no tilt gain, no accelerometer
    WHEN one mocap sample arrives
    THEN the body's tilt (the world z row of R) is unchanged and the yaw moved towards 1.0,
    without reaching it."""
    rng = np.random.default_rng(6)
    q0 = to_q(Rotation.from_euler("ZYX", [0.3, 0.2, -0.1]))
    qm = to_q(Rotation.from_euler("ZYX", [1.0, -0.3, 0.4]))
    q1, _, _, _ = core.estimator_step(q0, np.zeros(3), True, est_gains(0, 0, 0.15, 0.5, 0),
                                      np.zeros(3), [0, 0, 0], qm)
    np.testing.assert_allclose(R(q1)[2], R(q0)[2], atol=1e-6)
    yaw = lambda q: Rotation.from_quat([*q[1:], q[0]]).as_euler("ZYX")[0]  # noqa: E731
    assert yaw(q0) < yaw(q1) < 1.0
    del rng


def test_estimator_mocap_tilt_correction_turns_b3_not_yaw(core):
    """GIVEN an estimate tilted 20 deg about x and a level mocap attitude with the same yaw
    WHEN one mocap sample arrives with k_tilt = 0.25 and no yaw gain
    THEN the tilt is 15 deg (a quarter removed) and the heading of b1 is unchanged."""
    q0 = to_q(Rotation.from_euler("ZYX", [0.7, 0.0, np.radians(20)]))
    qm = to_q(Rotation.from_euler("ZYX", [0.7, 0.0, 0.0]))
    q1, _, _, _ = core.estimator_step(q0, np.zeros(3), True, est_gains(0, 0, 0.15, 0.0, 0, 0.25, 1.0),
                                      np.zeros(3), [0, 0, 0], qm)
    tilt = np.degrees(np.arccos(R(q1)[2, 2]))
    assert tilt == pytest.approx(15.0, abs=0.01)
    heading = lambda q: np.arctan2(R(q)[1, 0], R(q)[0, 0])  # noqa: E731
    assert heading(q1) == pytest.approx(heading(q0), abs=1e-5)


def test_estimator_trusts_accel_less_while_mocap_is_fresh(core):
    """GIVEN a level estimate, an accelerometer reading tilted 10 deg (inside the gate), kp = 1,
    and acc_mocap = 0
    WHEN the estimator steps with mocap fresh (age 0.1 s) and with it stale (0.6 s)
    THEN the fresh case moves nothing and the stale one tilts towards the reading."""
    a = GRAVITY * np.array([np.sin(np.radians(10)), 0, np.cos(np.radians(10))])
    g = est_gains(1.0, 0.0, 0.15, 0.0, 0.0, 0.0, 0.0)
    fresh, _, _, _ = core.estimator_step([1, 0, 0, 0], np.zeros(3), True, g, np.zeros(3), a, None, DT, 0.1)
    stale, _, _, _ = core.estimator_step([1, 0, 0, 0], np.zeros(3), True, g, np.zeros(3), a, None, DT, 0.6)
    np.testing.assert_allclose(fresh, [1, 0, 0, 0], atol=1e-7)
    assert np.abs(stale[1:]).max() > 1e-5


def test_estimator_learns_gyro_bias_at_rest(core):
    """GIVEN a level vehicle at rest whose gyro reads a constant bias (0.02, -0.03, 0) rad/s
    WHEN the estimator steps for 60 s at 600 Hz
    THEN its roll and pitch bias estimates converge to the bias within 2 mrad/s."""
    bias = np.array([0.02, -0.03, 0.0])
    q, b, init = np.array([1.0, 0, 0, 0]), np.zeros(3), True
    for _ in range(600 * 60):
        q, b, init, _ = core.estimator_step(q, b, init, est_gains(1.0, 0.05, 0.15, 0.1, 0.01), bias,
                                            [0, 0, GRAVITY])
    np.testing.assert_allclose(b[:2], bias[:2], atol=2e-3)
