"""Velocity from mocap positions: a constant-velocity Kalman filter per vehicle and axis.

Model, per world axis (ENU, independent axes), state x = [p, v] ([m], [m/s]):
    x(t + dt) = [[1, dt], [0, 1]] x(t) + w,   Q = s_a^2 [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]
    z = p + n,                                 R = s_p^2
i.e. the acceleration is piecewise-constant white noise of std s_a = accel_noise
[m/s^2] over each interval (filterpy's ``Q_discrete_white_noise(2, dt, s_a^2)``), and
s_p = pos_noise_m is the mocap position noise [m].

Why constant velocity, not constant acceleration: the vehicle's acceleration is what
the controller commands and changes at every tick, so a CA model needs a large jerk
noise and then gives a noisier velocity for the same lag; the velocity is all the
controller (eq. 5, e_v) needs from here, and the reference supplies the acceleration.

Driven by sample timestamps: each sample is predicted to from the filter's time (a
variable dt; a dropped sample is just a longer predict), then used.  A sample older
than the filter's time (late, out of order) is discarded and counted in ``late``, one at
the filter's time (a duplicate) is ignored and counted in ``duplicates``, one with a
non-finite position (occlusion) in ``rejected``.  ``state_at(t)`` predicts the mean to
the control time (latency compensation) without changing the filter.

Vectorised: every update is one numpy pass over the k vehicles sampled.  The covariance
is kept per vehicle and axis as its three distinct entries (n, 3) each.

Error bound (tests/test_velocity_bounds.py).  For samples every T [s] the filter's
covariance converges to the solution P_ss(T) of the discrete Riccati equation
(:meth:`VelocityFilter.steady_state_std`).  When the true acceleration varies less than the
model's white noise s_a allows (a flying 75 g vehicle: |jerk| of a few m/s^3 against
s_a^2 / T = 900 m^2/s^5 for s_a = 3 m/s^2, T = 10 ms), P_ss is an upper bound of the actual
error covariance.  With a fraction p of the samples dropped the mean interval is
T / (1 - p); the documented bound per axis is

    velocity error RMS <= sqrt(P11_ss(T / (1 - p)))        (e.g. 0.3 mm, 3 m/s^2, 100 Hz:
                                                            3.0 cm/s; 10 % dropped: 3.1 cm/s)

against sqrt(2) s_p / T (4.2 cm/s) for finite differences of successive samples, and the
position predicted to the control time a latency tau [s] later has error RMS at most
sqrt(P00 + 2 tau P01 + tau^2 P11) at P_ss.  Timestamps are the system's: an error in
the reported latency is a time shift, not filtered.

Attitude rate: :class:`AttitudeRateFilter` estimates body rates from successive attitudes.

Compiled: both filters' updates of a frame run in one C call each (``mocap/compiled``,
``filters.h``), the numpy code here compiled operation for operation (equal bit for bit,
tests/test_mocap_compiled.py); ``compiled=False`` runs the numpy reference.  The C call takes
a frame of distinct vehicles (the usual one); several samples of one vehicle in a call, and
indices outside 0..n-1, go through the reference.
"""
from __future__ import annotations

import numpy as np

from microswarm.mocap.compiled import AttitudeKernel, VelocityKernel
from microswarm.rotations import matrix_from_quat, quat_from_matrix


def _rows(idx: np.ndarray, n: int):
    """idx (distinct rows) as a slice when it is every row 0..n-1 in order (the usual frame:
    views instead of gathers and scatters), else idx itself."""
    if len(idx) == n and n and idx[0] == 0 and idx[-1] == n - 1 and (idx[1:] > idx[:-1]).all():
        return slice(None)
    return idx


def relative_rotvec(q0, q1) -> np.ndarray:
    """Rotation vectors (k, 3) [rad] of the rotations from attitudes q0 to q1 (k, 4) [w, x, y, z]
    unit, body-to-world, expressed in q0's body frame: log(R0^T R1), angle in [0, pi].

    Closed form, no per-call object: the quaternion q0* q1 taken with w >= 0, angle
    2 atan2(|v|, w), rotvec = v angle / sin(angle / 2) (a Taylor series below 1e-3 rad), as
    scipy's Rotation.as_rotvec does (tests/test_velocity_filter.py checks it against scipy).
    """
    w0, x0, y0, z0 = np.asarray(q0, float).T
    w1, x1, y1, z1 = np.asarray(q1, float).T
    w = w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1                  # q0* q1 = (w, v)
    v = np.empty((len(w), 3))
    v[:, 0] = w0 * x1 - w1 * x0 - y0 * z1 + z0 * y1
    v[:, 1] = w0 * y1 - w1 * y0 - z0 * x1 + x0 * z1
    v[:, 2] = w0 * z1 - w1 * z0 - x0 * y1 + y0 * x1
    s = np.sqrt(np.einsum("ij,ij->i", v, v))
    angle = 2.0 * np.arctan2(s, np.abs(w))                      # of the quaternion with w >= 0
    a2 = angle * angle
    small = angle <= 1e-3
    scale = np.where(small, 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0,
                     angle / (np.sin(angle / 2.0) + small))     # (+ small: no 0/0 where unused)
    scale /= np.sqrt(w * w + s * s)                             # a unit quaternion's v
    scale[w < 0] *= -1.0                                        # -q: the same rotation
    return scale[:, None] * v


class VelocityFilter:
    """Constant-velocity Kalman filters of n vehicles (module docstring).

    pos_noise_m: mocap position noise std [m] (scalar or per axis (3,));
    accel_noise: acceleration noise std [m/s^2] (scalar or (3,));
    vel0_std: velocity std at the first sample [m/s];
    max_age: a vehicle is valid only while its last sample is at most this old [s];
    compiled: updates in one C call (module docstring; raises MocapNotBuilt here if the
    library is missing), else in numpy.
    """

    def __init__(self, n: int, pos_noise_m=5e-4, accel_noise=5.0, vel0_std: float = 1.0,
                 max_age: float = 0.05, compiled: bool = True):
        self.n = n
        self.r = np.broadcast_to(np.asarray(pos_noise_m, float) ** 2, (3,)).copy()
        self.qa = np.broadcast_to(np.asarray(accel_noise, float) ** 2, (3,)).copy()
        self.vel0_var = vel0_std**2
        self.max_age = max_age
        self.t = np.full(n, -np.inf)          # time of each filter's state [s]
        self.p = np.zeros((n, 3))             # position estimate [m], ENU
        self.v = np.zeros((n, 3))             # velocity estimate [m/s], ENU
        self.P00 = np.zeros((n, 3))           # covariance entries per axis
        self.P01 = np.zeros((n, 3))
        self.P11 = np.zeros((n, 3))
        self.samples = np.zeros(n, dtype=np.int64)
        self.late = np.zeros(n, dtype=np.int64)
        self.duplicates = np.zeros(n, dtype=np.int64)
        self.rejected = np.zeros(n, dtype=np.int64)
        self._kernel = VelocityKernel(self) if compiled else None

    def reset(self, idx=None) -> None:
        """Forget the state of vehicles idx (default all); their next sample starts afresh."""
        sel = slice(None) if idx is None else idx
        self.t[sel] = -np.inf
        self.samples[sel] = 0

    def update(self, idx, t_sample, pos) -> None:
        """Use mocap samples: vehicle indices idx (k,), sample times t_sample (k,) [s] on the
        flight clock, positions pos (k, 3) world ENU [m].  Does not block."""
        idx = np.asarray(idx, dtype=np.intp).reshape(-1)
        ts = np.asarray(t_sample, float).reshape(-1)
        z = np.asarray(pos, float).reshape(-1, 3)
        if self._kernel is not None and self._kernel.update(idx, ts, z):   # distinct vehicles: done
            return
        if len(idx) > 1 and np.bincount(idx).max() > 1:   # several samples of one vehicle: in time order
            order = np.argsort(ts, kind="stable")
            idx, ts, z = idx[order], ts[order], z[order]
            while len(idx):
                _, first = np.unique(idx, return_index=True)
                self._update_unique(idx[first], ts[first], z[first])
                rest = np.setdiff1d(np.arange(len(idx)), first)
                idx, ts, z = idx[rest], ts[rest], z[rest]
            return
        self._update_unique(idx, ts, z)

    def _update_unique(self, idx, ts, z) -> None:
        # idx holds each vehicle once, so counters take `a[idx[m]] += 1` (np.add.at is slow)
        finite = np.isfinite(z).all(axis=1) & np.isfinite(ts)
        t_f = self.t[idx]
        use = finite & (ts > t_f)
        if use.all() and self.samples[idx].all():     # the usual frame: every filter runs, nothing to count
            self._predict_update(idx, ts, z)
            self.samples[idx] += 1
            return
        self.rejected[idx[~finite]] += 1
        late = finite & (ts < t_f)
        dup = finite & (ts == t_f)
        self.late[idx[late]] += 1
        self.duplicates[idx[dup]] += 1
        new = use & (self.samples[idx] == 0)
        run = use & ~new

        # first sample: p = z, v = 0, P = diag(R, vel0_var)
        i = idx[new]
        self.p[i], self.v[i] = z[new], 0.0
        self.P00[i], self.P01[i], self.P11[i] = self.r, 0.0, self.vel0_var
        self.t[i] = ts[new]
        self._predict_update(idx[run], ts[run], z[run])
        self.samples[idx[use]] += 1

    def _predict_update(self, i, ts, zz) -> None:
        """One Kalman step of filters i (distinct, each with a state) to samples zz at ts."""
        i = _rows(i, self.n)
        dt = (ts - self.t[i])[:, None]
        p, v = self.p[i], self.v[i]
        P00, P01, P11 = self.P00[i], self.P01[i], self.P11[i]
        # predict: x = F x, P = F P F^T + Q (piecewise white acceleration)
        p = p + dt * v
        dt2 = dt * dt
        P00 = P00 + 2.0 * dt * P01 + dt2 * P11 + self.qa * dt2 * dt2 / 4.0
        P01 = P01 + dt * P11 + self.qa * dt2 * dt / 2.0
        P11 = P11 + self.qa * dt2
        # update with H = [1, 0]: K = P H^T / (H P H^T + R), P = (I - K H) P
        S = P00 + self.r
        K0, K1 = P00 / S, P01 / S
        y = zz - p
        self.p[i] = p + K0 * y
        self.v[i] = v + K1 * y
        self.P00[i] = (1.0 - K0) * P00
        self.P11[i] = P11 - K1 * P01
        self.P01[i] = (1.0 - K0) * P01
        self.t[i] = ts

    def state_at(self, t: float):
        """Estimates predicted to flight time t [s] (the control time), the filters unchanged.

        Returns pos (n, 3) [m], vel (n, 3) [m/s] world ENU, valid (n,) bool: at least two
        samples used and the last no older than max_age.  Invalid rows hold the last
        estimate (zeros before any sample).
        """
        valid = (self.samples >= 2) & (t - self.t <= self.max_age)
        dt = np.where(self.samples > 0, t - self.t, 0.0)[:, None]
        return self.p + dt * self.v, self.v.copy(), valid

    predict_to = state_at

    def steady_state_std(self, dt: float, tau: float = 0.0):
        """Steady-state error std per axis (3,) of position [m] and velocity [m/s] for samples
        every dt [s], the position predicted tau [s] past the last sample (module docstring:
        the filter's documented error bound).  Solves the discrete Riccati equation of the
        prior covariance and applies one update."""
        from scipy.linalg import solve_discrete_are
        f = np.array([[1.0, dt], [0.0, 1.0]])
        h = np.array([[1.0], [0.0]])
        pos, vel = np.empty(3), np.empty(3)
        for a in range(3):      # three 2x2 problems: the axes' noise may differ
            q = self.qa[a] * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
            prior = solve_discrete_are(f.T, h, q, np.array([[self.r[a]]]))
            k = prior[:, :1] / (prior[0, 0] + self.r[a])
            post = prior - k @ prior[:1, :]
            pos[a] = np.sqrt(post[0, 0] + 2 * tau * post[0, 1] + tau**2 * post[1, 1])
            vel[a] = np.sqrt(post[1, 1])
        return pos, vel


class AttitudeRateFilter:
    """Body angular rates of n vehicles from successive mocap attitudes.

    Measurement: omega_m = log(R_prev^T R) / dt, body FLU [rad/s] (the rotation between two
    samples, expressed in the earlier body frame), noise var 2 s_att^2 / dt^2 per axis for an
    attitude noise s_att [rad] per axis.  Model per body axis: the rate is a random walk of
    angular acceleration noise s_alpha [rad/s^2] (var s_alpha^2 dt per interval), i.e. a
    scalar Kalman filter per axis; the estimate refers to the middle of each interval
    (a half-sample lag).  Dropped samples are a longer dt; samples not newer than the last
    one (duplicates, late) are ignored and counted in ``ignored``.  Vectorised over vehicles;
    ``compiled``: :meth:`update_quat` in one C call (module docstring), else in numpy.
    """

    def __init__(self, n: int, att_noise: float = 0.003, alpha_noise: float = 10.0, max_dt: float = 0.1,
                 compiled: bool = True):
        self.n, self.r_att, self.q, self.max_dt = n, att_noise**2, alpha_noise**2, max_dt
        self.t = np.full(n, -np.inf)              # time of the last attitude [s]
        self.quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))   # last attitude, body-to-world [w, x, y, z]
        self.omega = np.zeros((n, 3))             # body rates [rad/s]
        self.P = np.full((n, 3), np.inf)          # variance per axis [(rad/s)^2]
        self.ignored = np.zeros(n, dtype=np.int64)
        self._kernel = AttitudeKernel(self) if compiled else None

    @property
    def R(self) -> np.ndarray:
        """(n, 3, 3) the last attitude of each vehicle, body-to-world."""
        return matrix_from_quat(self.quat)

    def update(self, idx, t_sample, R) -> None:
        """Use attitudes R (k, 3, 3) body-to-world of vehicles idx (k,) at t_sample (k,) [s]
        (one sample per vehicle per call): :meth:`update_quat` of their quaternions."""
        R = np.asarray(R, float).reshape(-1, 3, 3)
        with np.errstate(invalid="ignore"):
            self.update_quat(idx, t_sample, quat_from_matrix(R))

    def update_quat(self, idx, t_sample, quat) -> None:
        """Use attitudes quat (k, 4) [w, x, y, z] body-to-world (normalised here) of vehicles
        idx (k,) at t_sample (k,) [s] (one sample per vehicle per call).  Does not block."""
        idx = np.asarray(idx, dtype=np.intp).reshape(-1)
        ts = np.asarray(t_sample, float)
        if ts.shape != idx.shape:
            ts = np.broadcast_to(ts, idx.shape)
        q = np.asarray(quat, float).reshape(-1, 4)
        if self._kernel is not None and self._kernel.update(idx, ts, q):   # distinct vehicles: done
            return
        with np.errstate(invalid="ignore", divide="ignore"):
            q = q / np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
        good = np.isfinite(ts) & np.isfinite(q).all(axis=1)
        dt = ts - self.t[idx]
        fresh = good & (dt > 0)
        use = fresh & (dt <= self.max_dt)
        if not fresh.all():
            self.ignored[idx[good & ~fresh]] += 1     # one sample per vehicle: no np.add.at needed
        if use.all():                                 # the usual frame: no selection
            i, d, qu = idx, dt[:, None], q
        else:
            i, d, qu = idx[use], dt[use][:, None], q[use]
        if len(i):
            i = _rows(i, self.n)
            z = relative_rotvec(self.quat[i], qu) / d
            rz = 2.0 * self.r_att / d**2
            P = self.P[i]
            first = ~np.isfinite(P)                   # no rate yet: take the measurement
            prior = np.where(first, 1.0, P + self.q * d)
            k = np.where(first, 1.0, prior / (prior + rz))
            self.omega[i] += k * (z - self.omega[i])
            self.P[i] = np.where(first, rz, (1.0 - k) * prior)
        if fresh.all():
            self.quat[idx], self.t[idx] = q, ts
        else:
            self.quat[idx[fresh]], self.t[idx[fresh]] = q[fresh], ts[fresh]
