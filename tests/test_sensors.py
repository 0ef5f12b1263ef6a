"""Loopback IMU and mocap models: saturation, bias, noise statistics, latency, dropouts."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from microswarm.airframe import GRAVITY, load_airframe
from microswarm.bridge.loopback.plant import Plant
from microswarm.rotations import exp_so3, quat_to_rot
from microswarm.bridge.loopback.sensors import Imu, ImuNoise, MocapModel, MocapNoise

AF = load_airframe()
NO_NOISE = ImuNoise(gyro_std=0.0, accel_std=0.0, gyro_bias_std=0.0, accel_bias_std=0.0)


def resting(n: int) -> Plant:
    return Plant(AF, n, np.random.default_rng(0), disturbance=None)


def test_gyro_saturates_at_the_airframe_range_per_axis():
    """GIVEN two vehicles turning beyond range: 50 rad/s about b1 and b2 (above the 2000 deg/s
    roll/pitch range) and 20 rad/s about b3, inside the roll/pitch range but above the 500 deg/s
    yaw gyro (paper 3.2), so a single scalar range cannot pass; no noise
    WHEN the IMU is sampled
    THEN each axis reads its true rate clipped to its own range, with the sign kept."""
    p = resting(2)
    p.omega[0] = (50.0, -50.0, 20.0)
    p.omega[1] = (-20.0, 20.0, -20.0)
    gyro, _ = Imu(AF, 2, np.random.default_rng(1), NO_NOISE).sample(p)
    r = AF.gyro_range
    np.testing.assert_allclose(gyro[0], (r[0], -r[1], r[2]))
    np.testing.assert_allclose(gyro[1], (-20.0, 20.0, -r[2]))


def test_accelerometer_saturates_at_the_airframe_range():
    """GIVEN an airframe whose accelerometer range (5 m/s^2) is below g, a vehicle at rest, no noise
    WHEN the IMU is sampled
    THEN the resting reading is clipped to (0, 0, 5)."""
    af = dataclasses.replace(AF, accel_range=5.0)  # below g, so the resting reading clips
    _, accel = Imu(af, 1, np.random.default_rng(1), NO_NOISE).sample(resting(1))
    np.testing.assert_allclose(accel[0], (0, 0, 5.0))


def test_accelerometer_at_rest_reads_g_on_b3_plus_its_bias():
    """GIVEN 4 vehicles resting on the floor, with bias but no white noise
    WHEN the IMU is sampled twice
    THEN the accelerometer reads (0, 0, +g) (specific force, not gravity: a -g sign slip fails)
    plus its bias and the gyro its bias; the biases differ per vehicle, are non-zero, and are
    constant in time (the second sample is identical)."""
    noise = dataclasses.replace(ImuNoise(), gyro_std=0.0, accel_std=0.0)
    imu = Imu(AF, 4, np.random.default_rng(2), noise)
    gyro, accel = imu.sample(resting(4))
    np.testing.assert_allclose(accel, np.array([0, 0, GRAVITY]) + imu.accel_bias)
    np.testing.assert_allclose(gyro, imu.gyro_bias)
    assert np.all(np.abs(imu.accel_bias) > 0) and not np.allclose(imu.accel_bias[0], imu.accel_bias[1])
    g2, a2 = imu.sample(resting(4))
    assert np.array_equal(a2, accel) and np.array_equal(g2, gyro)


def test_imu_noise_std_matches_configuration():
    """GIVEN 100 vehicles at rest, 2000 samples each: 2e5 values per axis, so the sample std is
    within ~0.3 % of the true one (2 % is a 6-sigma bound)
    WHEN the bias and g are taken out of the samples
    THEN the gyro and accelerometer noise std are the configured ones (2 %), which are the
    documented conversion of the MPU-6000 densities at 600 Hz, and the gyro biases spread as
    configured (300 values: 20 %)."""
    n, k = 100, 2000
    noise = ImuNoise()
    imu = Imu(AF, n, np.random.default_rng(3), noise)
    p = resting(n)
    g = np.empty((k, n, 3))
    a = np.empty((k, n, 3))
    for i in range(k):
        g[i], a[i] = imu.sample(p)
    g -= imu.gyro_bias
    a -= imu.accel_bias + np.array([0, 0, GRAVITY])
    np.testing.assert_allclose(g.reshape(-1, 3).std(axis=0), noise.gyro_std, rtol=0.02)
    np.testing.assert_allclose(a.reshape(-1, 3).std(axis=0), noise.accel_std, rtol=0.02)
    # the documented conversion from the MPU-6000 densities at 600 Hz
    assert noise.gyro_std == pytest.approx(0.005 * math.pi / 180 * math.sqrt(300))
    assert noise.accel_std == pytest.approx(400e-6 * 9.81 * math.sqrt(300))
    # biases: one per vehicle and axis, spread as configured (300 values: 20 % bound)
    assert imu.gyro_bias.std() == pytest.approx(noise.gyro_bias_std, rel=0.2)


def test_imu_random_walk_grows_as_sqrt_time():
    """GIVEN only a gyro bias random walk of 0.01 rad/s/sqrt(s), 400 vehicles at rest
    WHEN the IMU is sampled for 1 s at 600 Hz
    THEN the spread of the gyro readings is rw * sqrt(1 s) (1200 values: 10 %)."""
    rw = 0.01
    imu = Imu(AF, 400, np.random.default_rng(4), dataclasses.replace(NO_NOISE, gyro_random_walk=rw))
    p = resting(400)
    for _ in range(600):
        gyro, _ = imu.sample(p)
    assert gyro.std() == pytest.approx(rw, rel=0.1)


def test_mocap_sample_arrives_after_its_latency():
    """GIVEN frames of 3 vehicles (one at (1, 2, 0.5)) taken at 100 Hz with 8 ms latency, no dropout
    WHEN the model is polled before, at and well after the latency
    THEN nothing is ready before t + latency; at it exactly that frame, with its sample and
    arrival times, every row valid and the pose within the noise; a poll that falls behind gets
    every late frame, oldest first, and then nothing."""
    p = resting(3)
    p.set_pose(1, (1.0, 2.0, 0.5))
    mocap = MocapModel(3, np.random.default_rng(5), MocapNoise(dropout_prob=0.0))
    mocap.capture(0.0, p)
    assert mocap.ready(0.0) == [] and mocap.ready(0.0079) == []
    mocap.capture(0.01, p)
    got = mocap.ready(0.008)
    assert len(got) == 1 and got[0].t_sample == 0.0 and got[0].t_arrival == pytest.approx(0.008)
    np.testing.assert_allclose(got[0].pos[1], (1.0, 2.0, 0.5), atol=3e-3)
    assert got[0].valid.all() and list(got[0].vehicle) == [0, 1, 2]
    # a poll that falls behind gets every late frame, oldest first, then nothing
    mocap.capture(0.02, p)
    late = mocap.ready(0.05)
    assert [b.t_sample for b in late] == [0.01, 0.02] and mocap.ready(0.05) == []


def test_mocap_dropout_rate_and_invalid_rows():
    """GIVEN 5 % dropout, 100 vehicles, 1000 frames: 1e5 draws, so the rate's std is 0.07 %
    WHEN every frame is taken
    THEN the invalid fraction is 5 % (within 0.4 %), dropped rows are NaN (never a stale or zero
    pose) and present rows finite, and dropouts are independent per vehicle (no frame loses
    half its vehicles)."""
    n, k, prob = 100, 1000, 0.05
    mocap = MocapModel(n, np.random.default_rng(6), MocapNoise(dropout_prob=prob))
    p = resting(n)
    for i in range(k):
        mocap.capture(i * 0.01, p)
    frames = mocap.ready(k * 0.01)
    valid = np.array([f.valid for f in frames])
    assert 1.0 - valid.mean() == pytest.approx(prob, abs=0.004)
    # dropped rows are NaN (never a stale or zero pose), present rows are finite
    pos = np.array([f.pos for f in frames])
    assert np.isnan(pos[~valid]).all() and np.isfinite(pos[valid]).all()
    # dropouts are independent per vehicle: not whole frames at once
    assert (valid.sum(axis=1) > n // 2).all()


def test_mocap_noise_std_and_attitude_convention():
    """GIVEN 50 vehicles at a yawed (0.7 rad) and tilted (0.3 rad) attitude (non-commuting, so an
    [x, y, z, w] order or a transposed R fails the mean check), 400 frames without dropout
    WHEN the measured positions and attitudes are compared with the truth
    THEN the position noise has the configured std (3 %) and zero mean; quaternions have w >= 0;
    the attitude error R^T R_measured, in the body frame, has the configured std (3 %) and
    zero mean."""
    n, k = 50, 400
    noise = MocapNoise(dropout_prob=0.0)
    r = exp_so3(np.array([[0.0, 0.0, 0.7]]))[0] @ exp_so3(np.array([[0.3, 0.0, 0.0]]))[0]
    p = resting(n)
    p.set_pose(slice(None), (0.5, -0.5, 1.0), r)
    mocap = MocapModel(n, np.random.default_rng(7), noise)
    for i in range(k):
        mocap.capture(i * 0.01, p)
    frames = mocap.ready(10.0)
    pos = np.array([f.pos for f in frames]).reshape(-1, 3)
    np.testing.assert_allclose(pos.std(axis=0), noise.pos_std, rtol=0.03)
    np.testing.assert_allclose(pos.mean(axis=0), (0.5, -0.5, 1.0), atol=1e-5)
    quat = np.array([f.quat for f in frames]).reshape(-1, 4)
    assert (quat[:, 0] >= 0).all()
    err = np.einsum("ji,njk->nik", r, quat_to_rot(quat))  # R^T R_measured, body frame
    rotvec = np.stack([err[:, 2, 1] - err[:, 1, 2], err[:, 0, 2] - err[:, 2, 0],
                       err[:, 1, 0] - err[:, 0, 1]], axis=1) / 2
    np.testing.assert_allclose(rotvec.std(axis=0), noise.att_std, rtol=0.03)
    np.testing.assert_allclose(rotvec.mean(axis=0), 0.0, atol=1e-4)


def test_sensors_deterministic_under_a_seed():
    """GIVEN two IMUs with default noise made with the same seed, on the same resting vehicles
    WHEN each is sampled once
    THEN their gyro and accelerometer readings are bit-identical."""
    p = resting(5)
    a = Imu(AF, 5, np.random.default_rng(11)).sample(p)
    b = Imu(AF, 5, np.random.default_rng(11)).sample(p)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
