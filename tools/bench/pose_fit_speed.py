"""Pose fit + velocity filter time per mocap frame, for 1, 20, 100 and 300 vehicles.

Each vehicle carries the default 4-marker pattern in the 35 cm grid and flies a smooth
path (tilting, turning); clouds have 0.4 mm noise, 5 % occluded markers, 0.5 ghosts per
frame and label swaps (mocap/markers.py MarkerNoise defaults).  Timed per frame: the
PoseFitter.fit of the cloud and the VelocityFilter / AttitudeRateFilter updates of the
accepted poses (what MarkerMocapSource + MocapNode do per frame, without the pose bus).
Cloud generation is not timed.  Prints one line per size and one JSON line.

    .venv/bin/python tools/bench/pose_fit_speed.py [--frames 300]
"""
import argparse
import json
import time

import numpy as np

from microswarm.rotations import exp_so3, quat_to_rot
from microswarm.config import grid_layout
from microswarm.mocap.markers import MarkerCloudModel, MarkerNoise
from microswarm.mocap.pose_fit import PoseFitter
from microswarm.mocap.velocity import AttitudeRateFilter, VelocityFilter


def poses(t, starts):
    ph = np.arange(len(starts))
    pos = starts + np.stack([0.05 * np.sin(1.5 * t + ph), 0.05 * np.cos(1.1 * t + ph), 0.03 * np.sin(2 * t + 0 * ph)], 1)
    return pos, exp_so3(np.stack([0.3 * np.sin(2 * t + ph), 0.2 * np.cos(1.7 * t + ph), 1.0 * t + ph], 1))


def bench(n, frames, rng):
    starts = np.array(grid_layout(n, 0.35)) + [0.0, 0.0, 1.0]
    clouds = MarkerCloudModel(n, rng, noise=MarkerNoise())
    fitter, vf, arf = PoseFitter(n), VelocityFilter(n, 3e-4, 3.0), AttitudeRateFilter(n)
    p0, r0 = poses(0.0, starts)
    fitter.init_known(np.arange(n), p0, r0, 0.0)
    fit_s, all_s, err = [], [], []
    for k in range(1, frames + 1):
        t = 0.01 * k
        pos, R = poses(t, starts)
        pts = clouds.cloud(t, pos, R).points
        t0 = time.perf_counter()
        res = fitter.fit(t, pts)
        t1 = time.perf_counter()
        idx = np.flatnonzero(res.valid)
        vf.update(idx, np.full(len(idx), t), res.pos[idx])
        arf.update(idx, np.full(len(idx), t), quat_to_rot(res.quat[idx]))
        t2 = time.perf_counter()
        fit_s.append(t1 - t0)
        all_s.append(t2 - t0)
        err.append(np.linalg.norm(res.pos[idx] - pos[idx], axis=1))
    err = np.concatenate(err)
    return dict(vehicles=n, fit_ms=1e3 * float(np.median(fit_s)), fit_filter_ms=1e3 * float(np.median(all_s)),
                p90_ms=1e3 * float(np.percentile(all_s, 90)), accepted=len(err) / (n * frames),
                pos_err_rms_mm=1e3 * float(np.sqrt(np.mean(err**2))))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    out = []
    for n in (1, 20, 100, 300):
        r = bench(n, args.frames, rng)
        out.append(r)
        print(f"{n:4d} vehicles: fit {r['fit_ms']:.3f} ms, fit + filters {r['fit_filter_ms']:.3f} ms median "
              f"(p90 {r['p90_ms']:.3f} ms) per frame; accepted {100 * r['accepted']:.1f} %, "
              f"position error RMS {r['pos_err_rms_mm']:.3f} mm")
    print(json.dumps({"bench": "pose_fit_speed", "frames": args.frames, "results": out}))


if __name__ == "__main__":
    main()
