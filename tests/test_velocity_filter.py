"""Velocity filter: batched numpy Kalman filter against filterpy's KalmanFilter, sample handling."""
import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from microswarm.mocap.velocity import VelocityFilter

SIG_P, SIG_A, VEL0 = 1e-3, 4.0, 1.0


def _truth(t, k):
    """Vehicle k's smooth path [m] (different per vehicle and axis, accelerating)."""
    return np.stack([np.sin(1.3 * t + k), 0.5 * np.cos(0.7 * t * (k + 1)), 1.0 + 0.2 * np.sin(2.1 * t)], -1)


def _reference_filters(times, z):
    """filterpy, one KalmanFilter per axis of one vehicle, fed the same samples in order."""
    kfs = []
    for a in range(3):
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[SIG_P**2]])
        kf.x = np.array([[z[0, a]], [0.0]])
        kf.P = np.diag([SIG_P**2, VEL0**2])
        kfs.append(kf)
    t_prev = times[0]
    for t, zz in zip(times[1:], z[1:]):
        dt = t - t_prev
        for a, kf in enumerate(kfs):
            kf.F = np.array([[1.0, dt], [0.0, 1.0]])
            kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=SIG_A**2)
            kf.predict()
            kf.update(np.array([[zz[a]]]))
        t_prev = t
    return np.array([kf.x[0, 0] for kf in kfs]), np.array([kf.x[1, 0] for kf in kfs]), t_prev


def test_batched_filter_matches_filterpy_with_drops_jitter_and_late_samples():
    """GIVEN 4 vehicles on distinct accelerating paths sampled at 100 Hz with +-2 ms timestamp
    jitter and 1 mm noise, each missing different samples (15 % dropped: longer predicts), and
    late and duplicate samples mixed in (which must be ignored)
    WHEN they are fed to the batched filter, and the samples each vehicle should have used (those
    newer than its last) are fed in order to filterpy's KalmanFilter, one per axis
    THEN every vehicle's position and velocity equal filterpy's (1e-9), its state predicted to
    the last time is p + dt v, every vehicle is valid, late and duplicate samples were counted,
    and each vehicle's sample count is that of the samples used."""
    rng = np.random.default_rng(5)
    n, steps = 4, 300
    vf = VelocityFilter(n, pos_noise_m=SIG_P, accel_noise=SIG_A, vel0_std=VEL0)
    used = [([], []) for _ in range(n)]
    t_last = np.full(n, -np.inf)
    for s in range(steps):
        t = s * 0.01 + rng.uniform(-2e-3, 2e-3, n)
        keep = rng.random(n) > 0.15
        idx = np.flatnonzero(keep)
        if s % 17 == 5 and s > 0:                     # a late sample: older than the filter's time
            t[idx] = t_last[idx] - 0.004
        if s % 23 == 7 and s > 0:                     # a duplicate of the last sample's time
            t[idx] = t_last[idx]
        z = np.stack([_truth(t[k], k) for k in range(n)]) + rng.normal(scale=SIG_P, size=(n, 3))
        vf.update(idx, t[idx], z[idx])
        for k in idx:
            if t[k] > t_last[k]:
                used[k][0].append(t[k])
                used[k][1].append(z[k])
                t_last[k] = t[k]
    pos, vel, valid = vf.state_at(t_last.max())
    for k in range(n):
        p_ref, v_ref, t_ref = _reference_filters(np.array(used[k][0]), np.array(used[k][1]))
        dt = t_last.max() - t_ref
        np.testing.assert_allclose(vf.v[k], v_ref, atol=1e-9, rtol=0)
        np.testing.assert_allclose(vf.p[k], p_ref, atol=1e-9, rtol=0)
        np.testing.assert_allclose(pos[k], p_ref + dt * v_ref, atol=1e-9, rtol=0)
    assert valid.all()
    assert vf.late.sum() > 0 and vf.duplicates.sum() > 0
    assert (vf.samples == [len(u[0]) for u in used]).all()


def test_velocity_beats_finite_differences_under_noise():
    """GIVEN one vehicle on an accelerating path with 1 mm mocap noise at 100 Hz, for 6 s
    WHEN the filter's velocity is compared with the truth after the first second, and so is a
    backward finite difference of the same samples (~0.17 m/s error)
    THEN the filter's RMS velocity error is under half that of finite differences."""
    rng = np.random.default_rng(9)
    t = np.arange(0, 6, 0.01)
    truth_p = _truth(t, 0)
    truth_v = np.gradient(truth_p, t, axis=0)
    z = truth_p + rng.normal(scale=SIG_P, size=truth_p.shape)
    vf = VelocityFilter(1, pos_noise_m=SIG_P, accel_noise=SIG_A)
    est = []
    for ti, zi in zip(t, z):
        vf.update([0], [ti], zi[None])
        est.append(vf.state_at(ti)[1][0])
    est = np.array(est)[100:]                         # after the first second (start-up)
    fd = (np.diff(z, axis=0) / 0.01)[99:]              # backward difference at the same times
    rms = lambda e: np.sqrt(np.mean(np.sum(e**2, axis=1)))  # noqa: E731
    err_kf, err_fd = rms(est - truth_v[100:]), rms(fd - truth_v[100:])
    assert err_kf < 0.5 * err_fd, (err_kf, err_fd)


def test_first_samples_nan_and_staleness():
    """GIVEN a filter of 3 vehicles with a 50 ms maximum age and no sample yet
    WHEN vehicle 1 gets only a NaN sample and vehicles 0 and 2 two samples, 0 moving +x
    THEN nothing is valid before a sample, the NaN one is rejected and counted (vehicle 1 stays
    invalid, with no sample used), vehicle 0 moves +x and is predicted ahead to the asked time,
    and 0.19 s after the last sample every vehicle is stale (invalid)."""
    vf = VelocityFilter(3, max_age=0.05)
    _, _, valid = vf.state_at(0.0)
    assert not valid.any()
    vf.update([0, 1, 2], [0.0, 0.0, 0.0], [[0, 0, 1], [np.nan, 0, 0], [1, 1, 1]])
    vf.update([0, 2], [0.01, 0.01], [[0.01, 0, 1], [1, 1, 1]])
    pos, vel, valid = vf.state_at(0.02)
    assert vf.rejected[1] == 1 and vf.samples.tolist() == [2, 0, 2]
    np.testing.assert_array_equal(valid, [True, False, True])
    assert vel[0, 0] > 0 and pos[0, 0] > 0.01         # moving +x, predicted ahead to t = 0.02
    assert not vf.state_at(0.2)[2].any()              # no sample for 0.19 s: stale


def test_several_samples_of_one_vehicle_in_one_call_are_used_in_time_order():
    """GIVEN four samples of one vehicle moving along x, fed one by one to a filter, and the same
    four in shuffled order in one call to another
    WHEN the two velocities are compared
    THEN they are equal (the call sorts by time) and no sample was taken as late."""
    a, b = VelocityFilter(1), VelocityFilter(1)
    ts = np.array([0.0, 0.01, 0.02, 0.03])
    zs = np.array([[0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0.0]])
    for t, z in zip(ts, zs):
        a.update([0], [t], z[None])
    order = [2, 0, 3, 1]
    b.update(np.zeros(4, int), ts[order], zs[order])
    np.testing.assert_allclose(b.v, a.v, atol=1e-15)
    assert b.late.sum() == 0


# -- attitude rates: the closed-form rotation vector against scipy --------------------------
from hypothesis import given, settings, strategies as st  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from microswarm.mocap.velocity import AttitudeRateFilter, relative_rotvec  # noqa: E402

_unit = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 1e-3)


def _scipy_rotvec(q0, q1):
    """log(R0^T R1) by scipy (matrices and rotation vector), quaternions [w, x, y, z]."""
    r0, r1 = (Rotation.from_quat(np.asarray(q)[:, [1, 2, 3, 0]]).as_matrix() for q in (q0, q1))
    return Rotation.from_matrix(np.transpose(r0, (0, 2, 1)) @ r1).as_rotvec()


@settings(max_examples=300, deadline=None)
@given(q0=_unit, q1=_unit, small=st.floats(0, 1e-2), axis=st.lists(st.floats(-1, 1), min_size=3, max_size=3))
def test_relative_rotation_vector_equals_scipys(q0, q1, small, axis):
    """GIVEN two attitudes of any kind (any quaternions, either sign), and a second pair whose
    relative rotation is tiny (up to 0.01 rad about any axis, the Taylor-series branch)
    WHEN the rotation vector between each pair is computed by relative_rotvec (closed form)
    and by scipy (Rotation.from_matrix(R0^T R1).as_rotvec(), the code it replaced)
    THEN they agree to 1e-9, up to the sign of a rotation by pi (both are the same rotation)."""
    q0, q1 = (np.asarray(q, float) / np.linalg.norm(q) for q in (q0, q1))
    ax = np.asarray(axis) / (np.linalg.norm(axis) or 1.0)
    dq = np.concatenate([[np.cos(small / 2)], np.sin(small / 2) * ax])
    w0, v0, w1, v1 = q0[0], q0[1:], dq[0], dq[1:]
    q2 = np.concatenate([[w0 * w1 - v0 @ v1], w0 * v1 + w1 * v0 + np.cross(v0, v1)])   # q0 dq
    a, b = np.array([q0, q0]), np.array([q1, q2])
    got, ref = relative_rotvec(a, b), _scipy_rotvec(a, b)
    for g, r in zip(got, ref):
        if abs(np.linalg.norm(r) - np.pi) < 1e-6:
            assert np.allclose(g, r, atol=1e-9) or np.allclose(g, -r, atol=1e-9)
        else:
            np.testing.assert_allclose(g, r, atol=1e-9)
    np.testing.assert_allclose(got[1], _scipy_rotvec(a[1:], b[1:])[0], atol=1e-12)


def test_attitude_rate_filter_equals_the_scipy_formulation():
    """GIVEN 5 vehicles turning at different, changing rates, sampled every 10 ms with jitter,
    some samples dropped (longer dt), some older than the last (ignored), and one vehicle
    silent for 0.2 s (longer than max_dt: its rate is not updated over the gap)
    WHEN they are fed to AttitudeRateFilter as quaternions (update_quat), to another one as
    matrices (update), and to the filter's equations written here with scipy's rotation
    vector of R_prev^T R
    THEN all three have the same body rates (1e-9) and count the same ignored samples."""
    rng = np.random.default_rng(3)
    n, r_att, q_alpha, max_dt = 5, 0.003**2, 10.0**2, 0.1
    fq, fm = AttitudeRateFilter(n), AttitudeRateFilter(n)
    t_ref, R_ref = np.full(n, -np.inf), np.tile(np.eye(3), (n, 1, 1))
    om_ref, P_ref, ignored = np.zeros((n, 3)), np.full((n, 3), np.inf), np.zeros(n, int)
    for k in range(300):
        t = 0.01 * k + rng.uniform(-0.002, 0.002, n)
        rates = np.stack([np.sin(0.02 * k + j) * (j + 1) for j in range(n)])[:, None] * [1.0, -0.5, 2.0]
        rot = Rotation.from_rotvec(rates * t[:, None]) * Rotation.from_rotvec(rng.normal(0, 1e-3, (n, 3)))
        keep = rng.random(n) > 0.15
        if 100 <= k < 120:
            keep[4] = False
        if k % 37 == 0:
            t = t - 0.03                                            # older than the last: ignored
        idx = np.flatnonzero(keep)
        quat = rot.as_quat()[:, [3, 0, 1, 2]] * rng.choice([-1.0, 1.0], (n, 1))   # either sign
        fq.update_quat(idx, t[idx], quat[idx])
        fm.update(idx, t[idx], rot.as_matrix()[idx])
        for i in idx:                                               # the filter's equations, scipy's log
            dt = t[i] - t_ref[i]
            if not dt > 0:
                ignored[i] += 1
                continue
            R = rot[int(i)].as_matrix()
            if dt <= max_dt:
                z = Rotation.from_matrix(R_ref[i].T @ R).as_rotvec() / dt
                rz = 2 * r_att / dt**2
                if np.isfinite(P_ref[i]).all():
                    prior = P_ref[i] + q_alpha * dt
                    gain = prior / (prior + rz)
                    om_ref[i] += gain * (z - om_ref[i])
                    P_ref[i] = (1 - gain) * prior
                else:
                    om_ref[i], P_ref[i] = z, rz
            R_ref[i], t_ref[i] = R, t[i]
    np.testing.assert_allclose(fq.omega, om_ref, atol=1e-9)
    np.testing.assert_allclose(fm.omega, om_ref, atol=1e-9)
    assert (fq.ignored == ignored).all() and (fm.ignored == ignored).all() and ignored.sum() > 0
    np.testing.assert_allclose(fq.R, R_ref, atol=1e-12)
