"""Sect. 2 of the paper as a small tool: how linear and angular acceleration change with size.

For each airframe (every TOML file of microswarm/airframes/ unless files are named), it
prints and writes what the paper's scaling argument predicts and what loopback measures:

- predicted, relative to the micro75 reference: Froude scaling (w ~ R^-1/2: a ~ L^0,
  alpha ~ L^-1) and Mach scaling (w ~ R^-1: alpha ~ L^-2; the paper prints a ~ L, but its
  own a ~ w^2 L with w ~ 1/L gives a ~ L^-1: both are shown), L the arm length;
- predicted from the airframe's own constants (eq. 1-2 at the rotor speed limits):
  a_max = 4 k_F w_max^2 / m - g, climbing level at full thrust, and alpha_max = the largest
  pitch moment of eq. 2 with every w_i in [w_min, w_max], over I_yy (k_F L (w_max^2 -
  w_min^2) / I_yy for the plus frame), which is what the firmware's mixer can give: it keeps
  roll and pitch before thrust;
- measured: the real C firmware built from that airframe (``make -C firmware_c airframe``)
  in the numpy plant, in virtual time, at attitude level (SET_ATTITUDE_TARGET bytes at
  100 Hz, as tests/test_attitude_response.py flies it):
  * a flip about y (Fig. 5b) at full effort: a body-rate command at 90 % of the pitch gyro's
    range (a saturated gyro corrupts the estimate), braked with a zero-rate command once the
    rest of the turn equals the angle it took to spin up (a bang-bang flip); peak angular
    acceleration (10 ms mean of the true d omega/dt), peak rate, duration (rate above 5 %
    of its peak, as the test);
  * a 20 deg roll step (Fig. 5a): 5 % settling time against the 2nd-order response of the
    airframe's eq. 6 gains (wn = sqrt(K_R / I), zeta = K_w / (2 sqrt(K_R I)));
  * a climb at full thrust, level, from hover: peak vertical acceleration (10 ms mean).

Usage: .venv/bin/python tools/experiments/scaling.py [--out DIR] [--quick] [--seed N] [AIRFRAME.toml ...]
(micro75 is always flown: it is the reference of the scaling laws).  docs/scaling.md has more.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import sys
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from attitude_rig import (FLIP_CAP, design, ensure_firmware, eq2_limits, flip_prediction,  # noqa: E402,F401
                          fly_climb, fly_flip, fly_step, settling_time)

from microswarm.airframe import DEFAULT_AIRFRAME, Airframe, load_airframe  # noqa: E402

NAME = "scaling"
TITLE = "Sect. 2: agility against size (Froude and Mach scaling, eq. 1-2 limits, loopback flights)"

AIRFRAMES = DEFAULT_AIRFRAME.parent            # the airframe files flown by default
FROUDE, MACH = 0.5, 1.0                        # w ~ R^-k, the two similitudes of sect. 2
REF_LENGTH = load_airframe(DEFAULT_AIRFRAME).arm_length   # [m] micro75's arm, L of the laws
PAPER_FLIP = (1850.0, 0.4)                     # Fig. 5b: peak [deg/s], duration [s] (micro75)
TOL_ALPHA, TOL_A, TOL_PEAK, TOL_FLIP_TIME, TOL_SETTLE, TOL_LAW = 0.15, 0.10, 0.10, 0.30, 0.30, 0.15


# ---- the scaling argument --------------------------------------------------------------------

def scaling_exponents(k: float) -> tuple[float, float]:
    """(exponent of a, of alpha) in L for rotor speed w ~ R^-k (R ~ L): sect. 2's F ~ w^2 L^4
    over m ~ L^3 gives a ~ w^2 L, over I ~ L^5 with the arm L gives alpha ~ w^2."""
    return 1.0 - 2.0 * k, -2.0 * k


def scaled(reference: float, length_ratio: float, k: float) -> tuple[float, float]:
    """(a, alpha) of an airframe ``length_ratio`` times the reference's size, w ~ R^-k, from
    the reference's a = alpha = ``reference`` (pass 1.0 for the ratios)."""
    ea, eal = scaling_exponents(k)
    return reference * length_ratio**ea, reference * length_ratio**eal


# ---- the experiment --------------------------------------------------------------------------

@dataclasses.dataclass
class Measured:
    alpha: float
    flip_peak: float
    flip_time: float
    rotation: float
    settle: float
    overshoot: float
    a: float
    states: list[str]
    trace: dict


def measure(af: Airframe, seeds: list[int], quick: bool) -> Measured:
    """Every flight of one airframe, the means over ``seeds``."""
    hover = 0.8 if quick else 1.5                   # before a manoeuvre: the estimator settles
    flips = [fly_flip(af, s, hover) for s in seeds]
    steps = [fly_step(af, s, hover) for s in seeds]
    climbs = [fly_climb(af, s, hover) for s in seeds]
    mean = lambda runs, key: float(np.mean([r[key] for r in runs]))  # noqa: E731
    return Measured(alpha=mean(flips, "alpha"), flip_peak=mean(flips, "peak"), flip_time=mean(flips, "duration"),
                    rotation=mean(flips, "rotation"), settle=mean(steps, "settle"),
                    overshoot=mean(steps, "overshoot"), a=mean(climbs, "a"),
                    states=sorted({r["state"] for r in flips + steps + climbs}), trace=flips[0]["trace"])


def airframe_files(names=None) -> list[Path]:
    """The default airframe first, then ``names`` (default: every file of microswarm/airframes/)."""
    files = [Path(n) for n in names] if names else sorted(AIRFRAMES.glob("*.toml"))
    return [DEFAULT_AIRFRAME] + [f for f in files if f.resolve() != DEFAULT_AIRFRAME.resolve()]


def run(out_dir: Path, quick: bool, seed: int, airframes=None) -> common.Result:
    afs = [load_airframe(f) for f in airframe_files(airframes)]
    afs = [afs[0]] + sorted(afs[1:], key=lambda a: a.arm_length)
    seeds = [seed] if quick else [seed, seed + 1, seed + 2]
    ref = afs[0]
    a_ref, alpha_ref = eq2_limits(ref)
    out, rows, notes = [], [], []
    for af in afs:
        ensure_firmware(af)                 # make: only what is out of date
        m = measure(af, seeds, quick)
        a_lim, alpha_lim = eq2_limits(af)
        lam = af.arm_length / ref.arm_length
        cap = FLIP_CAP * af.gyro_range[1]
        peak, flip_t = flip_prediction(alpha_lim, cap)
        wn, zeta = design(af)
        entry = {"airframe": af.name, "arm_length": af.arm_length, "length_ratio": lam, "mass": af.mass,
                 "eq2": {"a_max": a_lim, "alpha_max": alpha_lim, "flip_peak": peak, "flip_time": flip_t,
                         "settle": settling_time(wn, zeta), "wn": wn, "zeta": zeta},
                 "froude": dict(zip(("a", "alpha"), scaled(1.0, lam, FROUDE))),
                 "mach": dict(zip(("a", "alpha"), scaled(1.0, lam, MACH))),
                 "measured": dataclasses.asdict(m)}
        out.append(entry)
        rows += airframe_rows(af, entry, a_ref, alpha_ref, out[0]["measured"], is_ref=af is ref)
        if af is not ref:
            rpm = lambda w: w * 60.0 / (2.0 * math.pi)  # noqa: E731
            r = af.prop_radius / ref.prop_radius
            notes.append(f"{af.name}: hover speed {rpm(af.hover_rotor_speed):,.0f} rpm; from micro75's "
                         f"{rpm(ref.hover_rotor_speed):,.0f} rpm with R x {r:.2f}, Froude (w ~ R^-1/2) predicts "
                         f"{rpm(ref.hover_rotor_speed * r**-FROUDE):,.0f} and Mach (w ~ 1/R) "
                         f"{rpm(ref.hover_rotor_speed * r**-MACH):,.0f}; mass {af.mass:g} kg against m ~ L^3's "
                         f"{ref.mass * (af.arm_length / ref.arm_length)**3:.3g} kg")
        if m.states != ["flying"]:
            notes.append(f"{af.name}: a flight ended {m.states} (not flying)")
    rows += exponent_rows(out)
    notes += [
        f"Measured: the C firmware built from each airframe, in the numpy plant at 600 Hz, virtual time, "
        f"{'1 seed' if quick else f'means of {len(seeds)} seeds'}; default sensor noise; the default room air "
        "scaled to each airframe's mass and inertia (attitude_rig.room_air: the same relative air at every size).",
        "Froude and Mach columns: micro75's eq. 1-2 limits scaled by L = arm length. The paper prints "
        "a ~ L for Mach scaling; its own a ~ w^2 L with w ~ 1/L gives a ~ L^-1, shown beside it.",
        "The larger airframes keep micro75's thrust-to-weight (2.17) and mass distribution (I ~ m L^2): "
        "then a_max is the same at every size and alpha_max ~ k_F L w^2 / (m L^2) ~ 1/L, Froude's laws, "
        "whatever w does (their published hover speeds, 5,000 and 5,400 rpm, are nearer Mach's w ~ 1/R). "
        "docs/scaling.md.",
        f"Flip: rate command {FLIP_CAP:.0%} of the pitch gyro's range; micro75's is limited by the gyro "
        "(it could spin faster), the larger ones by their rotors.",
    ]
    figure = plot(out, out_dir)
    return common.Result(NAME, TITLE, rows, figure=figure, notes=notes, data={"airframes": out})


def _law_row(quantity: str, laws: str, ratio: float, froude: float, mach: float) -> common.Row:
    """A measured ratio to micro75's, judged inside the Froude .. Mach range (+-TOL_LAW)."""
    lo, hi = sorted((froude, mach))
    return common.Row(quantity, f"{laws}: {froude:.2f} .. {mach:.2f}", ratio, "", f"inside, +-{TOL_LAW:.0%}",
                      lo / (1 + TOL_LAW) <= ratio <= hi * (1 + TOL_LAW))


def airframe_rows(af: Airframe, e: dict, a_ref: float, alpha_ref: float, ref_measured: dict,
                  is_ref: bool) -> list[common.Row]:
    """The rows of one airframe: measured against its eq. 1-2 limits, and (not the reference)
    its ratios to the reference's against the scaling laws."""
    m, eq2, lam, n = e["measured"], e["eq2"], e["length_ratio"], af.name
    fr, ma = e["froude"], e["mach"]
    law_alpha = f"Froude {fr['alpha'] * alpha_ref:.0f}, Mach {ma['alpha'] * alpha_ref:.0f}"
    rows = [common.Row(
        f"{n} (L {af.arm_length:g} m): alpha_max, flip",
        "not given; Fig. 5b's 1850 deg/s in ~0.2 s needs > 160" if is_ref else law_alpha,
        m["alpha"], "rad/s^2", f"+-{TOL_ALPHA:.0%} of eq. 1-2's {eq2['alpha_max']:.0f}",
        abs(m["alpha"] / eq2["alpha_max"] - 1.0) <= TOL_ALPHA)]
    if not is_ref:
        rows.append(_law_row(f"{n}: alpha_max / micro75's", "L^-1 (Froude) .. L^-2 (Mach)",
                             m["alpha"] / ref_measured["alpha"], fr["alpha"], ma["alpha"]))
    rows.append(common.Row(
        f"{n}: a_max, climb at full thrust",
        "-" if is_ref else f"Froude {fr['a'] * a_ref:.1f}; Mach as printed (L) {lam * a_ref:.1f}, by a ~ w^2 L {ma['a'] * a_ref:.1f}",
        m["a"], "m/s^2", f"+-{TOL_A:.0%} of eq. 1-2's {eq2['a_max']:.1f}", abs(m["a"] / eq2["a_max"] - 1.0) <= TOL_A))
    if not is_ref:
        rows.append(_law_row(f"{n}: a_max / micro75's", "L^0 (Froude) .. L^-1 (Mach, a ~ w^2 L)",
                             m["a"] / ref_measured["a"], fr["a"], ma["a"]))
    # sect. 2: a smaller vehicle turns faster.  Both rows judge the flip against its own
    # prediction, and a larger vehicle's against micro75's (slower, longer); a smaller one's
    # peak rate is capped by the same gyro as micro75's, so it is judged "not below" it and
    # its flip "not longer"
    larger = af.arm_length > REF_LENGTH
    if is_ref:
        peak_paper, time_paper = f"{PAPER_FLIP[0]:,.0f} deg/s", f"about {PAPER_FLIP[1]} s"
        peak_order = time_order = True
    elif larger:
        peak_paper, time_paper = "lower than micro75's (sect. 2)", "longer than micro75's"
        peak_order = m["flip_peak"] < ref_measured["flip_peak"]
        time_order = m["flip_time"] > ref_measured["flip_time"]
    else:
        peak_paper, time_paper = "not lower than micro75's (both gyro-capped)", "shorter than micro75's"
        peak_order = m["flip_peak"] >= (1.0 - TOL_PEAK) * ref_measured["flip_peak"]
        time_order = m["flip_time"] < ref_measured["flip_time"]
    order = "" if is_ref else ("; below micro75's" if larger else "; not below micro75's by more")
    rows += [
        common.Row(f"{n}: flip peak rate", peak_paper, math.degrees(m["flip_peak"]), "deg/s",
                   f"+-{TOL_PEAK:.0%} of {math.degrees(eq2['flip_peak']):.0f} (bang-bang at alpha_max, capped)" + order,
                   abs(m["flip_peak"] / eq2["flip_peak"] - 1.0) <= TOL_PEAK and peak_order),
        common.Row(f"{n}: flip duration (360 deg)", time_paper, m["flip_time"], "s",
                   f"+-{TOL_FLIP_TIME:.0%} of bang-bang {eq2['flip_time']:.2f}"
                   + ("" if is_ref else ("; longer than micro75's" if larger else "; shorter than micro75's")),
                   abs(m["flip_time"] / eq2["flip_time"] - 1.0) <= TOL_FLIP_TIME and time_order),
        common.Row(f"{n}: 20 deg step, 5 % settling",
                   "< 0.2 s, about critically damped (Fig. 5a)" if is_ref else
                   ("about 2 x micro75's (AscTec's own controller, sect. 4.2)" if n == "hummingbird" else "-"),
                   m["settle"], "s",
                   f"+-{TOL_SETTLE:.0%} of eq. 6's 2nd order {eq2['settle']:.3f} (wn {eq2['wn']:.0f}, zeta {eq2['zeta']:.2f})"
                   + ("; < 0.2" if is_ref else ""),
                   abs(m["settle"] / eq2["settle"] - 1.0) <= TOL_SETTLE and (not is_ref or m["settle"] < 0.2)),
    ]
    return rows


def exponent_rows(out: list[dict]) -> list[common.Row]:
    """Least-squares exponents of the measured accelerations in L (log-log slopes)."""
    if len(out) < 2:
        return []
    logl = np.log([e["arm_length"] for e in out])
    slope = lambda key: float(np.polyfit(logl, np.log([e["measured"][key] for e in out]), 1)[0])  # noqa: E731
    s_alpha, s_a = slope("alpha"), slope("a")
    return [
        common.Row("exponent of L in alpha_max (fit)", "-1 (Froude) .. -2 (Mach)", s_alpha, "",
                   "in [-2.15, -0.85]", -2.15 <= s_alpha <= -0.85),
        common.Row("exponent of L in a_max (fit)", "0 (Froude); Mach: +1 printed, -1 by a ~ w^2 L", s_a, "",
                   "in [-1.1, 0.1] (Froude .. Mach by a ~ w^2 L)", -1.1 <= s_a <= 0.1),
    ]


def plot(out: list[dict], out_dir: Path) -> str:
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter, ScalarFormatter
    out_dir.mkdir(parents=True, exist_ok=True)
    ls = np.array([e["arm_length"] for e in out])
    grid = np.geomspace(ls.min() / 1.5, ls.max() * 1.5, 50)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, key, unit, label in ((axes[0], "alpha", "alpha_max [rad/s^2]", "angular"),
                                 (axes[1], "a", "a_max [m/s^2]", "linear (climb)")):
        ref = out[0]["eq2"][f"{key}_max"]
        for k, name, style in ((FROUDE, "Froude", "-"), (MACH, "Mach", "--")):
            ea, eal = scaling_exponents(k)
            ax.plot(grid, ref * (grid / ls[0]) ** (eal if key == "alpha" else ea), "k" + style, lw=1,
                    label=f"{name} (L^{eal if key == 'alpha' else ea:g})")
        if key == "a":
            ax.plot(grid, ref * grid / ls[0], ":", color="grey", lw=1, label="Mach as printed (L^1)")
        ax.plot(ls, [e["eq2"][f"{key}_max"] for e in out], "s", mfc="none", ms=10, label="eq. 1-2 limit")
        ax.plot(ls, [e["measured"][key] for e in out], "o", label="loopback, measured")
        for k, e in enumerate(out):        # labels above and below in turn: neighbours do not overlap
            ax.annotate(e["airframe"], (e["arm_length"], e["measured"][key]), textcoords="offset points",
                        xytext=(6, 8 if k % 2 == 0 else -14), fontsize=8)
        ax.set_xscale("log"), ax.set_yscale("log")
        ax.set_xticks([0.02, 0.03, 0.05, 0.1, 0.2, 0.3])
        ax.set_yticks([20, 50, 100, 200, 500, 1000, 2000] if key == "alpha" else [2, 3, 5, 10, 20, 30, 50])
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_formatter(ScalarFormatter())
            axis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("characteristic length L (arm) [m]"), ax.set_ylabel(unit)
        ax.set_title(f"{label} acceleration against size")
        ax.grid(True, which="both", alpha=0.3), ax.legend(fontsize=8)
    fig.tight_layout()
    name = f"{NAME}.png"
    fig.savefig(out_dir / name, dpi=120)
    plt.close(fig)
    return name


def main(argv=None) -> int:
    """common.experiment_main with the airframe files as extra arguments."""
    ap = common.parser(NAME, __doc__)
    ap.add_argument("airframe", nargs="*", type=Path,
                    help="airframe files to fly (default: every file of microswarm/airframes/; micro75 always)")
    args = ap.parse_args(argv)
    for f in args.airframe:
        if not f.is_file():
            ap.error(f"{f}: no such airframe file")
    module = types.SimpleNamespace(NAME=NAME, TITLE=TITLE, run=functools.partial(run, airframes=args.airframe))
    print(f"{NAME}: {TITLE}{' (quick)' if args.quick else ''} ...", file=sys.stderr, flush=True)
    result = common.run_one(module, args.out, args.quick, args.seed)
    print(result.markdown())
    print(f"written: {args.out / (result.name + '.md')}", file=sys.stderr)
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main())
