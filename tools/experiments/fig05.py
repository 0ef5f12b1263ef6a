"""Fig. 5 of Kushleyev et al. 2013 (sect. 4.2): the onboard attitude controller's step
response (a) and a 360 deg flip about y (b), micro75.

Flown at attitude level with tools/experiments/attitude_rig.py: one loopback vehicle (the
real C firmware in the numpy plant at 600 Hz, virtual time, default sensor noise and room
air), SET_ATTITUDE_TARGET bytes at 100 Hz and ATT_POS_MOCAP at 10 Hz as the bridge streams
them, the height held by a PD on the plant's true height (the bridge's position loop
replaced).  What is judged is the plant's truth.

The paper: "the attitude control is designed to be approximately critically damped with a
settling time of less than 0.2 s" (a), and "the vehicle completes a complete flip about its
y axis in about 0.4 s and reaches a maximum angular velocity of 1,850 deg/s" (b).

(a) a 20 deg attitude step from hover (roll; in the full run also roll -20 and pitch +-20,
three seeds each): the 5 % settling time of the true angle's change (worst run) under
0.2 s, its overshoot under 5 % (a second-order system overshoots 5 % at zeta 0.69: "about
critically damped"), and the mean settling time within 30 % of the second-order response
of micro75's eq. 6 gains (wn = sqrt(K_R / I), zeta = K_w / (2 sqrt(K_R I))).
(b) the paper's flip: a triangular pitch-rate profile to 1,850 deg/s and back, 4 pi /
1,850 deg/s = 0.39 s long, in rate-only mode at half the hover thrust (the paper does not
say how its flip was commanded; this profile has its peak and duration).  Judged: the true
rotation 360 +- 15 deg, the duration (rate above 5 % of its peak) 0.3 to 0.5 s, the peak
within 10 % of 1,850 deg/s, and the vehicle level (tilt < 5 deg) and flying 0.5 s after.
Beside it, the full-effort flip (bang-bang at 90 % of the 2,000 deg/s gyro's range, as
tools/experiments/scaling.py flies it): how much faster than the paper's 0.4 s the
airframe can flip, judged against the bang-bang prediction at eq. 1-2's alpha_max.

Usage: .venv/bin/python tools/experiments/fig05.py [--out DIR] [--quick] [--seed N]
"""
from __future__ import annotations

import math
import sys

import numpy as np

import attitude_rig as rig
import common
import virtual_flights as flights
from microswarm.airframe import load_airframe

NAME = "fig05"
TITLE = "Fig. 5: attitude step response (a) and a 360 deg flip about y (b), micro75"
PAPER_SETTLE = 0.2                       # [s] (a) "less than 0.2 s"
PAPER_FLIP_RATE = math.radians(1850.0)   # [rad/s] (b) peak pitch rate
PAPER_FLIP_TIME = 0.4                    # [s] (b) "about 0.4 s"
WINDOW = 0.6                             # [s] the step is held and judged over


def run(out_dir, quick=False, seed=1) -> common.Result:
    af = load_airframe()
    hover = 0.8 if quick else 1.5        # [s] of hover before a manoeuvre: the estimator settles
    seeds = [seed] if quick else [seed, seed + 1, seed + 2]
    cases = [(0, 1)] if quick else [(0, 1), (0, -1), (1, 1), (1, -1)]     # (axis, sign)
    steps = [dict(rig.fly_step(af, s, hover, axis, sign * rig.STEP, WINDOW), axis=axis, sign=sign, seed=s)
             for axis, sign in cases for s in seeds]
    flips = [rig.fly_rate_flip(af, s, hover, PAPER_FLIP_RATE) for s in seeds]
    full = rig.fly_flip(af, seed, hover)
    wn, zeta = rig.design(af, 0)
    settle_design = rig.settling_time(wn, zeta)
    _, alpha_max = rig.eq2_limits(af)
    bb_peak, bb_time = rig.flip_prediction(alpha_max, rig.FLIP_CAP * af.gyro_range[1])

    figure = plot(out_dir, steps[0], flips[0], full, wn, zeta)

    worst_settle = max(s["settle"] for s in steps)
    worst_over = max(s["overshoot"] for s in steps)
    mean_settle = float(np.mean([s["settle"] for s in steps]))
    deg = math.degrees
    rot = [f["rotation"] for f in flips]
    dur = [f["duration"] for f in flips]
    peak = [f["peak"] for f in flips]
    recovered = all(f["tilt_after"] < math.radians(5.0) and f["state"] == "flying" for f in flips)
    n_steps = f"{len(steps)} step{'s' if len(steps) > 1 else ''}"
    rows = [
        common.Row("(a) 20 deg step: 5 % settling time, worst", "< 0.2 s", worst_settle, "s", "< 0.2 s",
                   bool(worst_settle < PAPER_SETTLE)),
        common.Row("(a) overshoot, worst", "approximately critically damped", worst_over * 100, "%",
                   "< 5 % (zeta > 0.69)", bool(worst_over < 0.05)),
        common.Row("(a) 5 % settling time, mean", "-", mean_settle, "s",
                   f"+-30 % of eq. 6's 2nd order {settle_design:.3f} s (wn {wn:.0f} rad/s, zeta {zeta:.2f})",
                   bool(abs(mean_settle / settle_design - 1.0) <= 0.30)),
        common.Row("(a) rise time 10-90 %, mean", "-", float(np.mean([s["rise"] for s in steps])) * 1e3, "ms",
                   "-", None),
        common.Row("(a) other axis, largest excursion", "-", deg(max(s["cross_axis"] for s in steps)), "deg",
                   "< 2 deg", bool(max(s["cross_axis"] for s in steps) < math.radians(2.0))),
        common.Row("(b) flip: true rotation, worst", "360 deg (a complete flip)",
                   deg(max(rot, key=lambda r: abs(r - 2 * math.pi))), "deg", "360 +- 15 deg",
                   bool(all(abs(r - 2 * math.pi) < math.radians(15.0) for r in rot))),
        common.Row("(b) flip duration, mean", "about 0.4 s", float(np.mean(dur)), "s", "0.3-0.5 s, every run",
                   bool(all(0.3 <= d <= 0.5 for d in dur))),
        common.Row("(b) peak pitch rate, mean", "1,850 deg/s", deg(float(np.mean(peak))), "deg/s",
                   "+-10 %, every run", bool(all(abs(p / PAPER_FLIP_RATE - 1.0) <= 0.10 for p in peak))),
        common.Row("(b) one flip, level (< 5 deg) and flying 0.5 s after", "-", recovered, "", "yes, every run",
                   recovered and all(f["one_flip"] for f in flips)),
        common.Row("(b) full-effort flip: duration", "-", full["duration"], "s",
                   f"+-30 % of bang-bang {bb_time:.2f} s; <= 0.4 s", bool(abs(full["duration"] / bb_time - 1.0) <= 0.30
                                                                        and full["duration"] <= PAPER_FLIP_TIME)),
        common.Row("(b) full-effort flip: peak pitch rate", "-", deg(full["peak"]), "deg/s",
                   f"+-10 % of {deg(bb_peak):.0f} (90 % of the gyro's range)",
                   bool(abs(full["peak"] / bb_peak - 1.0) <= 0.10)),
        common.Row("(b) full-effort flip: peak angular acceleration", "-", full["alpha"], "rad/s^2",
                   f"+-15 % of eq. 1-2's {alpha_max:.0f}", bool(abs(full["alpha"] / alpha_max - 1.0) <= 0.15)),
    ]
    notes = [f"(a) {n_steps}: {', '.join(sorted({('roll', 'pitch')[a] + ('+' if s > 0 else '-') for a, s in cases}))}"
             f" x {len(seeds)} seed{'s' if len(seeds) > 1 else ''}, each from hover at 1 m after {hover} s; "
             "the angle is the true roll or pitch's change from its value when the step is sent "
             "(the hover's offset, about 0.5 deg, is the estimator's bias)",
             f"(b) {len(flips)} flip{'s' if len(flips) > 1 else ''} from hover at 2 m (the flip costs about 1 m); "
             f"lowest height {min(f['lowest_z'] for f in flips):.2f} m; largest roll/yaw rate during a flip "
             f"{deg(max(f['off_axis_rate'] for f in flips)):.0f} deg/s",
             "the paper's gyro reads 2,000 deg/s on roll and pitch (sect. 3.2): the 1,850 deg/s flip is within "
             "it; the full-effort flip is commanded at 1,800 deg/s (90 %)"]
    data = {"steps": [{k: v for k, v in s.items() if k != "trace"} for s in steps],
            "flips": [{k: v for k, v in f.items() if k != "trace"} for f in flips],
            "full_effort_flip": {k: v for k, v in full.items() if k != "trace"},
            "design": {"wn": wn, "zeta": zeta, "settle": settle_design, "alpha_max": alpha_max,
                       "bang_bang_peak": bb_peak, "bang_bang_time": bb_time},
            "traces": {"step": steps[0]["trace"], "flip": flips[0]["trace"], "full_effort_flip": full["trace"]}}
    return common.Result(NAME, TITLE, rows, figure, notes, data)


def plot(out_dir, step: dict, flip: dict, full: dict, wn: float, zeta: float) -> str:
    import matplotlib.pyplot as plt
    deg = np.degrees
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex="col")
    ts, size = np.array(step["trace"]["t"]), math.degrees(rig.STEP) * step["sign"]
    after = np.clip(ts, 0.0, None)
    model = np.where(ts >= 0, rig.second_order_step(after, wn, zeta), 0.0) * size
    axes[0, 0].axhspan(0.95 * size, 1.05 * size, color="0.9", label="+-5 %")
    axes[0, 0].plot(ts, np.where(ts >= 0, size, 0.0), "k--", lw=1, label="command")
    axes[0, 0].plot(ts, model, ":", color="grey", label=f"eq. 6 2nd order (wn {wn:.0f}, zeta {zeta:.2f})")
    axes[0, 0].plot(ts, deg(step["trace"]["angle"]), "b", label="true angle")
    axes[0, 0].axvline(PAPER_SETTLE, color="r", lw=0.8, label="0.2 s")
    axes[0, 0].set(title=f"(a) {size:+.0f} deg {('roll', 'pitch')[step['axis']]} step", ylabel="angle [deg]")
    axes[0, 0].legend(fontsize=8)
    axes[1, 0].plot(ts, deg(step["trace"]["rate"]), "b")
    axes[1, 0].set(xlabel="time from the step [s]", ylabel="body rate [deg/s]")
    tf = np.array(flip["trace"]["t"])
    period = flip["period"]
    cmd = PAPER_FLIP_RATE * np.maximum(0.0, 1.0 - np.abs(2.0 * tf / period - 1.0)) * ((tf >= 0) & (tf <= period))
    axes[0, 1].plot(tf, deg(flip["trace"]["angle"]), "b", label="paper-like flip (1,850 deg/s triangle)")
    axes[0, 1].plot(np.array(full["trace"]["t"]), deg(full["trace"]["angle"]), "g--", label="full-effort flip")
    axes[0, 1].axhline(360, color="k", lw=0.8, ls=":")
    axes[0, 1].set(title="(b) 360 deg flip about y", ylabel="angle turned [deg]")
    axes[0, 1].legend(fontsize=8)
    axes[1, 1].plot(tf, deg(cmd), "k--", lw=1, label="commanded rate")
    axes[1, 1].plot(tf, deg(flip["trace"]["rate"]), "b", label="true pitch rate")
    axes[1, 1].plot(np.array(full["trace"]["t"]), deg(full["trace"]["rate"]), "g--", label="full effort")
    axes[1, 1].axhline(1850, color="r", lw=0.8, label="1,850 deg/s (paper)")
    axes[1, 1].set(xlabel="time from the flip's start [s]", ylabel="pitch rate [deg/s]", xlim=(-0.1, 0.8))
    axes[1, 1].legend(fontsize=8)
    axes[0, 0].set_xlim(-0.1, WINDOW)
    fig.tight_layout()
    return flights.save_figure(fig, out_dir, NAME)


if __name__ == "__main__":
    sys.exit(common.experiment_main(sys.modules[__name__]))
