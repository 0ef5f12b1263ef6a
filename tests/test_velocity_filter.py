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
