"""Loopback sensor models: the onboard IMU (600 Hz) and the motion-capture system (100 Hz).

Both read the plant's truth (:class:`~microswarm.bridge.loopback.plant.Plant`) and
add noise drawn from the ``rng`` they are given, so a run is deterministic under a
seed.  Every array is ``(n, ...)`` over vehicles; nothing loops over vehicles.
"""
from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np

from microswarm.airframe import Airframe
from microswarm.bridge.loopback.plant import Plant
from microswarm.mocap.frame import MocapBatch
from microswarm.onboard import ONBOARD
from microswarm.rotations import exp_so3, rot_to_quat

IMU_RATE_HZ = float(ONBOARD.tick_hz)    # firmware tick (paper 3.3), microswarm/onboard.toml
MOCAP_RATE_HZ = 100.0  # Vicon rate of the paper (sect. 3.3)

_DEG = math.pi / 180.0
_MG = 9.81e-3  # [m/s^2] per milli-g


@dataclasses.dataclass(frozen=True)
class ImuNoise:
    """IMU noise, per axis, SI units.

    Source: InvenSense MPU-6000/MPU-6050 Product Specification PS-MPU-6000A-00
    rev. 3.4, sect. 6.1-6.2 (a typical MEMS IMU of the paper's period):
    gyro rate noise spectral density 0.005 deg/s/sqrt(Hz), accelerometer power
    spectral density 400 ug/sqrt(Hz).  A density D becomes a per-sample std
    ``D sqrt(B)`` for a noise bandwidth B; the sensor's low-pass filter is taken at
    the Nyquist frequency of the 600 Hz sample rate, B = 300 Hz (the datasheet's
    filter goes up to 256-260 Hz), so
    gyro  0.005 deg/s/sqrt(Hz) * sqrt(300 Hz) = 0.087 deg/s = 1.51e-3 rad/s,
    accel 400e-6 * 9.81 m/s^2/sqrt(Hz) * sqrt(300 Hz) = 0.068 m/s^2.

    Constant bias (drawn once per vehicle, N(0, bias_std) per axis): the datasheet's
    raw tolerances (gyro ZRO +-20 deg/s, accel zero-g +-50 mg x/y, +-80 mg z) are
    worst cases before calibration; an airframe is flown after a level/at-rest
    calibration, so the defaults are an estimate of the residual: 0.2 deg/s (the
    datasheet's power-supply sensitivity of the ZRO, 0.2 deg/s, as its floor) and
    5 mg.  Random walk of the bias [unit/sqrt(s)]: the datasheet gives none; off by
    default (0), set it to study estimator drift.
    """

    gyro_std: float = 0.005 * _DEG * math.sqrt(0.5 * IMU_RATE_HZ)    # [rad/s] per sample
    accel_std: float = 400e-6 * 9.81 * math.sqrt(0.5 * IMU_RATE_HZ)  # [m/s^2] per sample
    gyro_bias_std: float = 0.2 * _DEG      # [rad/s]
    accel_bias_std: float = 5.0 * _MG      # [m/s^2]
    gyro_random_walk: float = 0.0          # [rad/s/sqrt(s)]
    accel_random_walk: float = 0.0         # [m/s^2/sqrt(s)]


class Imu:
    """3-axis gyro and accelerometer of each vehicle, body FLU, sampled at 600 Hz.

    ``sample(plant)`` returns ``(gyro (n,3) [rad/s], accel (n,3) [m/s^2])``:
    truth (body rates; specific force, (0, 0, g) at rest) + constant per-vehicle
    bias (``self.gyro_bias``, ``self.accel_bias``, drawn at construction) + random
    walk (advanced by 1/rate_hz per sample) + white noise, then saturated per axis at
    the airframe's ``gyro_range`` (per axis: the paper's 2000/2000/500 deg/s) and
    ``accel_range``.
    """

    def __init__(self, airframe: Airframe, n: int, rng: np.random.Generator,
                 noise: ImuNoise = ImuNoise(), rate_hz: float = IMU_RATE_HZ):
        self.n, self.rng, self.noise = int(n), rng, noise
        self.gyro_range = np.array(airframe.gyro_range)
        self.accel_range = float(airframe.accel_range)
        self.gyro_bias = noise.gyro_bias_std * rng.standard_normal((n, 3))
        self.accel_bias = noise.accel_bias_std * rng.standard_normal((n, 3))
        self._walk = np.zeros((n, 6))  # gyro, accel
        self._walk_step = np.repeat([noise.gyro_random_walk, noise.accel_random_walk], 3) \
            * math.sqrt(1.0 / rate_hz)
        self._white = np.repeat([noise.gyro_std, noise.accel_std], 3)

    def sample(self, plant: Plant) -> tuple[np.ndarray, np.ndarray]:
        """Take one sample of every vehicle's IMU (does not block). See the class."""
        if self._walk_step.any():
            self._walk += self._walk_step * self.rng.standard_normal((self.n, 6))
        e = self._white * self.rng.standard_normal((self.n, 6)) + self._walk
        gyro = plant.omega + self.gyro_bias + e[:, :3]
        accel = plant.specific_force_body() + self.accel_bias + e[:, 3:]
        np.clip(gyro, -self.gyro_range, self.gyro_range, out=gyro)
        np.clip(accel, -self.accel_range, self.accel_range, out=accel)
        return gyro, accel


@dataclasses.dataclass(frozen=True)
class MocapNoise:
    """Motion-capture errors, Vicon-class (the paper's system, sect. 3.3).

    Sources/estimates: Vicon quotes sub-millimetre positional accuracy for a
    calibrated room, so 0.3 mm std per axis; the attitude of a ~10 cm marker
    constellation with 0.3 mm marker noise is then ~0.003 rad (0.17 deg), taken as
    the std of a small rotation about each body axis; end-to-end latency (camera
    exposure, processing, network) of a Vicon system of the period is 5-10 ms, 8 ms
    taken; dropouts (a vehicle not reported in a frame: occlusion, marker swap) are
    rare, 0.2 % of samples, independent per sample and vehicle.
    """

    pos_std: float = 0.3e-3      # [m] per axis, world ENU
    att_std: float = 0.003       # [rad] per body axis
    latency: float = 0.008       # [s] from taking a sample to its availability
    dropout_prob: float = 0.002  # [-] per sample, per vehicle


class MocapModel:
    """The motion-capture system: noisy, late, occasionally missing poses at 100 Hz.

    The caller ``capture(t, plant)`` at each mocap instant (every 1/100 s) and polls
    ``ready(t)``, which hands over, oldest first, the frames whose arrival time
    ``t_sample + latency`` is <= t.
    """

    def __init__(self, n: int, rng: np.random.Generator, noise: MocapNoise = MocapNoise()):
        self.n, self.rng, self.noise = int(n), rng, noise
        self._queue: collections.deque[MocapBatch] = collections.deque()

    def capture(self, t: float, plant: Plant) -> None:
        """Take a frame of every vehicle at time t [s] from the plant's truth (no block)."""
        nz = self.noise
        pos = plant.pos + nz.pos_std * self.rng.standard_normal((self.n, 3))
        r = plant.R @ exp_so3(nz.att_std * self.rng.standard_normal((self.n, 3)))
        quat = rot_to_quat(r)
        valid = self.rng.random(self.n) >= nz.dropout_prob
        pos[~valid] = np.nan
        quat[~valid] = np.nan
        self._queue.append(MocapBatch(t, t + nz.latency, pos, quat, valid))

    def next_arrival(self) -> float | None:
        """When the oldest frame taken arrives [s] (None: none waiting).  One thread may take
        frames (:meth:`capture`) while another serves them (:meth:`ready`): the deque's
        append and popleft are atomic, and this reads its head once."""
        try:
            return self._queue[0].t_arrival
        except IndexError:
            return None

    def ready(self, t: float) -> list[MocapBatch]:
        """Frames that have arrived by time t [s], oldest first (removed from the queue).

        A 1e-9 s tolerance absorbs the round-off of summed time steps, so a frame due
        exactly at t is not held back a tick.
        """
        out = []
        while self._queue and self._queue[0].t_arrival <= t + 1e-9:
            out.append(self._queue.popleft())
        return out
