"""The mocap node's velocity (and body-rate) estimates against truth, with the documented bound.

A known smooth flight of 4 vehicles (0.6 m/s, 0.7 m/s^2, about 1 m/s^3 peak, different
per vehicle and axis) is sampled by the loopback mocap model (0.3 mm, 3 mrad noise,
8 ms latency) with 10 % of samples dropped, and each frame's arrival jittered by up to
15 ms more, so frames also arrive out of order.  The frames go through a MocapNode in
arrival order.  The bound is mocap/velocity.py's: sqrt(P11_ss(T / (1 - p))) per axis, p the fraction of
samples not used (dropped, or late and discarded).
"""
import types

import numpy as np
from scipy.spatial.transform import Rotation

from microswarm.rotations import exp_so3, quat_to_rot
from microswarm.bridge.loopback.sensors import MocapModel, MocapNoise
from microswarm.mocap.node import MocapNode
from microswarm.mocap.pose_bus import PoseBus
from microswarm.mocap.velocity import AttitudeRateFilter

N, T, P_DROP, DURATION = 4, 0.01, 0.10, 8.0
K = np.arange(N)[:, None]


def pos(t):
    t = np.asarray(t, float).reshape(-1, 1) if np.ndim(t) else np.full((N, 1), t)
    return np.concatenate([0.5 * np.sin(1.2 * t + K), 0.4 * np.sin(0.9 * t + 2 * K), 1 + 0.2 * np.sin(1.5 * t + K)], 1)


def vel(t):
    t = np.full((N, 1), t)
    return np.concatenate([0.6 * np.cos(1.2 * t + K), 0.36 * np.cos(0.9 * t + 2 * K), 0.3 * np.cos(1.5 * t + K)], 1)


def att(t):
    """Attitudes: tilts up to 0.3 rad and a yaw turn, (N, 3, 3)."""
    t = np.full(N, t)
    k = np.arange(N)
    return exp_so3(np.stack([0.3 * np.sin(1.1 * t + k), 0.2 * np.sin(0.8 * t), 0.5 * t + k], 1))


def body_rate(t, h=1e-6):
    """Truth body rates [rad/s] (N, 3): vee(R^T dR/dt) by a central difference."""
    a, b = att(t - h), att(t + h)
    w = np.einsum("nji,njk->nik", (a + b) / 2, (b - a) / (2 * h))
    return np.stack([w[:, 2, 1], w[:, 0, 2], w[:, 1, 0]], 1)


class JitteredSource:
    """The mocap model's frames, each arriving up to `jitter` [s] later still, in arrival order."""

    def __init__(self, rng, jitter=0.015):
        self.model = MocapModel(N, rng, MocapNoise(dropout_prob=P_DROP))
        self.rng, self.jitter, self.pending, self.delivered = rng, jitter, [], []

    def capture(self, t):
        self.model.capture(t, types.SimpleNamespace(pos=pos(t), R=att(t)))
        for b in self.model.ready(np.inf):
            self.pending.append((b.t_arrival + self.jitter * self.rng.random(), b))

    def ready(self, t):
        self.pending.sort(key=lambda x: x[0])
        out = [b for ta, b in self.pending if ta <= t + 1e-9]
        self.pending = [(ta, b) for ta, b in self.pending if ta > t + 1e-9]
        self.delivered += out
        return out


def test_velocity_within_documented_bound_and_better_than_finite_differences():
    """GIVEN a known smooth flight of 4 vehicles seen by the loopback mocap model (0.3 mm, 3 mrad,
    8 ms latency), 10 % of samples dropped and each frame's arrival jittered by up to 15 ms
    more, so frames also arrive out of order, fed to a MocapNode in arrival order for 8 s
    WHEN its velocity estimates, and its positions predicted to the control time, are compared
    with the truth after 0.5 s of convergence
    THEN the velocity error RMS per axis is within mocap/velocity.py's bound
    sqrt(P11_ss(T / (1 - p))) (p the fraction of samples not used) and under 0.7x that of
    finite differences of the same samples at their midpoints (their best); the predicted
    position is within its bound for the RMS sample age and under 0.3x the error of the last
    raw sample, which lags by v * age; and the jitter did reorder frames, which were counted
    late, not used (9-25 % of samples not used)."""
    rng = np.random.default_rng(3)
    src = JitteredSource(rng)
    bus = PoseBus(N)
    try:
        node = MocapNode(src, N, bus, pos_noise_m=MocapNoise().pos_std)
        ev, ep, eraw, ages = [], [], [], []
        for k in range(int(DURATION / T)):
            t = k * T
            src.capture(t)
            node.tick(t)
            f = node.filter
            if t < 0.5:
                continue                                  # convergence from v = 0
            ev.append(f.v - np.array([vel(ti)[i] for i, ti in enumerate(f.t)]))
            p_ctl, _, valid = node.state_at(t)            # predicted to the control time
            ep.append((p_ctl - pos(t))[valid])
            eraw.append((node._raw - pos(t))[valid])      # the last sample as it is, no prediction
            ages.append((t - f.t)[valid])
        ev, ep, eraw, ages = map(np.concatenate, (ev, ep, eraw, ages))
        # finite differences of the same samples (in arrival order, those newer than the last
        # used, as the filter takes them), judged at the interval midpoints (their best)
        used = {i: [] for i in range(N)}
        for b in src.delivered:
            for i in b.vehicle:
                if not used[i] or b.t_sample > used[i][-1][0]:
                    used[i].append((b.t_sample, b.pos[i]))
        efd = []
        for i, s in used.items():
            ts, z = np.array([a for a, _ in s]), np.array([b for _, b in s])
            keep = ts >= 0.5
            mid = (ts[1:] + ts[:-1]) / 2
            fd = np.diff(z, axis=0) / np.diff(ts)[:, None]
            efd.append((fd - np.array([vel(m)[i] for m in mid]))[keep[1:]])
        efd = np.concatenate(efd)
        f = node.filter
        dropped = 1 - sum(len(s) for s in used.values()) / (N * DURATION / T)
        p_b, v_b = f.steady_state_std(T / (1 - dropped))
        rms_v, rms_fd = np.sqrt((ev**2).mean(0)), np.sqrt((efd**2).mean(0))
        rms_p, rms_raw = np.sqrt((ep**2).mean(0)), np.sqrt((eraw**2).mean(0))
        tau = np.sqrt((ages**2).mean())
        p_bound, _ = f.steady_state_std(T / (1 - dropped), tau=tau)
        print(f"\nvelocity error RMS per axis {np.round(100 * rms_v, 2)} cm/s, bound {100 * v_b[0]:.2f} cm/s, "
              f"finite differences {np.round(100 * rms_fd, 2)} cm/s; samples not used {100 * dropped:.1f} % "
              f"(late {f.late.sum()}, duplicate {f.duplicates.sum()}, nonfinite {f.rejected.sum()})")
        print(f"position at the control time (age RMS {1e3 * tau:.1f} ms): error RMS {np.round(1e3 * rms_p, 3)} mm, "
              f"bound {1e3 * p_bound[0]:.3f} mm; last raw sample without prediction {np.round(1e3 * rms_raw, 2)} mm")
        # the velocity is within the documented bound and better than finite differences,
        assert (rms_v <= v_b).all() and (rms_v < 0.7 * rms_fd).all()
        # the prediction to the control time compensates the latency (within its bound; the
        # uncompensated sample lags by v * age, several mm),
        assert (rms_p <= p_bound).all() and (rms_p < 0.3 * rms_raw).all()
        # the jitter did reorder frames, which were counted, not used
        assert f.late.sum() > 0 and 0.09 < dropped < 0.25
    finally:
        bus.close()


def test_body_rates_from_successive_attitudes_beat_finite_differences():
    """GIVEN the attitudes of the same flight (3 mrad noise, 10 % dropped), with a duplicate and a
    5 ms older copy of every vehicle's sample mixed in every 0.5 s, and the filter's
    angular-acceleration noise set for this trajectory (2 rad/s^2)
    WHEN they are fed to the attitude-rate filter in time order and its rates are judged at the
    middle of each sample interval (its half-sample lag), after 0.5 s
    THEN the filtered body rates' RMS error is under 0.8x that of finite differences of the same
    successive attitudes on every axis, and every duplicate and late copy was ignored (at least
    80 % of those offered: fewer when a vehicle was dropped from that frame)."""
    rng = np.random.default_rng(8)
    model = MocapModel(N, rng, MocapNoise(dropout_prob=P_DROP))
    # the model's angular-acceleration noise set for this trajectory (below 0.4 rad/s^2);
    # the default (10 rad/s^2, for flight manoeuvres) smooths less
    arf = AttitudeRateFilter(N, alpha_noise=2.0)
    err, efd = [], []
    for k in range(int(DURATION / T)):
        t = k * T
        model.capture(t, types.SimpleNamespace(pos=pos(t), R=att(t)))
        for b in model.ready(np.inf):
            idx = b.vehicle
            R = quat_to_rot(b.quat[idx])
            t0, r0 = arf.t[idx].copy(), arf.R[idx].copy()
            arf.update(idx, np.full(len(idx), b.t_sample), R)
            if k % 50 == 7:
                arf.update(idx, np.full(len(idx), b.t_sample), R)
                arf.update(idx, np.full(len(idx), b.t_sample - 0.005), R)
            dt = b.t_sample - t0
            ok = (dt < 0.05) & (t >= 0.5)
            if ok.any():
                # the estimate refers to the interval's middle (half-sample lag): judged there
                truth = np.array([body_rate((b.t_sample + t0[j]) / 2)[i] for j, i in enumerate(idx)])[ok]
                err.append(arf.omega[idx[ok]] - truth)
                fd = Rotation.from_matrix(r0[ok].transpose(0, 2, 1) @ R[ok]).as_rotvec() / dt[ok, None]
                efd.append(fd - truth)
    rms, rms_fd = np.sqrt((np.concatenate(err) ** 2).mean(0)), np.sqrt((np.concatenate(efd) ** 2).mean(0))
    print(f"\nbody rate error RMS {np.round(rms, 3)} rad/s (alpha_noise {np.sqrt(arf.q):g} rad/s^2), "
          f"finite differences {np.round(rms_fd, 3)} rad/s; ignored {arf.ignored.sum()}")
    assert (rms < 0.8 * rms_fd).all()
    copies = 2 * N * sum(1 for k in range(int(DURATION / T)) if k % 50 == 7)
    assert 0.8 * copies <= arf.ignored.sum() <= copies      # fewer: vehicles dropped from a frame
