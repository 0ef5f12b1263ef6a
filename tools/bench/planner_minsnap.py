"""Min-snap solve time for one vehicle (x, y, z and yaw) through 5, 20 and 100 waypoints:
ours (planner.minsnap: the direct banded KKT solve, and its OSQP path for reference)
against rotorpy's ``MinSnap`` (rotorpy 3.0.0, cvxopt), same problem, same run.

Prints a table (medians [ms] over repeats, the ratio rotorpy / ours of this run, and the
optimal cost of each) and one JSON line.  Without rotorpy (the optional extra ``bench``:
``.venv/bin/python -m pip install -e '.[bench]'``) the rotorpy columns are skipped with a
message.  Usage::

    .venv/bin/python tools/bench/planner_minsnap.py [--repeats 31] [--rotorpy-repeats 3]

Making the comparison fair.  rotorpy's ``MinSnap(points, yaw_angles, ...)`` chooses its
own problem; we pose ours to be the same one:

- Waypoints: the same random points (seeded, in a 5 m cube) and random yaw angles.
  rotorpy drops a waypoint closer than 0.1 m to the previous one; the bench checks that
  none is.
- Segment times: rotorpy allocates T_i = |p_{i+1} - p_i| / v_avg; ours are given those
  same times (checked against rotorpy's ``t_keyframes``).
- Problem: degree 7, minimum snap, summed over x, y, z and yaw: rotorpy always solves a
  fourth QP for yaw, so ours solves the yaw column too (one more right-hand side).
- Boundary and continuity conditions: rotorpy fixes the position at both ends of every
  segment, velocity, acceleration, jerk and snap continuous at interior waypoints, and
  velocity (v_start = v_end = 0), acceleration and jerk zero at both ends, for yaw too:
  ours with its defaults (continuity up to k_r = 4, ``start = end = "rest"``, which for
  degree 7 fixes derivatives 1..3) is exactly that set of equalities.
- Inequalities: rotorpy always adds v(T_i / 2) <= v_max on every segment and axis (and
  the yaw rate against yaw_rate_max), and has no equality-only mode.  Both limits are set
  to 1e3, far above any speed of these paths, so they are never active and the optimum is
  the unconstrained one; rotorpy's interior-point solve still carries them, which is how
  its MinSnap works.  The equal optimal costs below confirm it.
- Cost: the integral of the squared snap summed over the four outputs, evaluated for both
  results the same way, from their polynomial coefficients with numpy.polynomial
  (independent of either planner's cost matrix); ours also reports its own (eq. 12).
- Timing: ours is one ``min_snap`` call (building and solving from the waypoints and
  times); rotorpy's is one ``MinSnap(...)`` constructor call (building its matrices, the
  four cvxopt solves and its derivative polynomials).  cvxopt's progress output is off.
"""
import argparse
import json
import statistics
import time

import numpy as np

from microswarm.planner.minsnap import MinSnapQP, min_snap

SIZES = (5, 20, 100)
V_AVG = 1.0            # [m/s] rotorpy's time allocation, used by both
LIMIT = 1e3            # [m/s], [rad/s] rotorpy's inequality limits, never active here


def problem(n: int):
    """Waypoints (n, 3) [m], yaw (n,) [rad] and rotorpy's waypoint times (n,) [s]."""
    rng = np.random.default_rng(n)
    pts = rng.uniform(-2.5, 2.5, (n, 3))
    yaw = rng.uniform(-np.pi, np.pi, n)
    dist = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert dist.min() > 0.1, "rotorpy would drop a waypoint"
    return pts, yaw, np.concatenate([[0.0], np.cumsum(dist / V_AVG)])


def snap_cost(breaks, coeffs) -> float:
    """Integral of the squared 4th derivative; coeffs (S, D+1, n) in tau, highest first."""
    total = 0.0
    for T, seg in zip(np.diff(breaks), coeffs):
        for c in seg.T:
            s = np.polyder(c, 4)
            total += np.polyval(np.polyint(np.polymul(s, s)), T)
    return float(total)


def median_ms(fn, repeats: int) -> float:
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append(1000 * (time.perf_counter() - t0))
    return statistics.median(runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=31, help="repeats of ours (median)")
    ap.add_argument("--rotorpy-repeats", type=int, default=3, help="repeats of rotorpy (median)")
    args = ap.parse_args()
    try:
        import cvxopt
        from rotorpy.trajectories.minsnap import MinSnap
        cvxopt.solvers.options["show_progress"] = False
    except ImportError as e:
        MinSnap = None
        print(f"rotorpy not importable ({e}): rotorpy columns skipped; "
              "install the extra with .venv/bin/python -m pip install -e '.[bench]'")
    out = {}
    head = f"{'waypoints':>9} | {'ours ms':>8} | {'ours OSQP ms':>12} | {'rotorpy ms':>10} | {'rotorpy/ours':>12} | " \
           f"{'cost ours':>12} | {'cost rotorpy':>12} | {'rel diff':>8}"
    print(head)
    print("-" * len(head))
    for n in SIZES:
        pts, yaw, t = problem(n)
        wp = np.column_stack([pts, yaw])
        sp = min_snap(t, wp)
        ours = median_ms(lambda: min_snap(t, wp), args.repeats)
        osqp_ms = median_ms(lambda: MinSnapQP(t, {0: wp}, solver="osqp").solve(), max(3, args.repeats // 4))
        cost = snap_cost(sp.breaks, sp.tau_coeffs())
        row = {f"waypoints_{n}_ms": ours, f"osqp_{n}_ms": osqp_ms, f"cost_{n}": cost,
               f"cost_eq12_{n}": sp.cost}
        rp_ms = rp_cost = ratio = rel = None
        if MinSnap is not None:
            def rotorpy():
                return MinSnap(pts, yaw, yaw_rate_max=LIMIT, v_max=LIMIT, v_avg=V_AVG, verbose=False)
            traj = rotorpy()
            assert np.allclose(traj.t_keyframes, t), "rotorpy's times differ from ours"
            rp_ms = median_ms(rotorpy, args.rotorpy_repeats)
            coeffs = np.concatenate([traj.x_poly, traj.yaw_poly], axis=1).transpose(0, 2, 1)
            rp_cost = snap_cost(traj.t_keyframes, coeffs)
            ratio, rel = rp_ms / ours, abs(rp_cost - cost) / cost
            row.update({f"rotorpy_{n}_ms": rp_ms, f"ratio_{n}": ratio, f"rotorpy_cost_{n}": rp_cost})
        out.update(row)
        fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
        print(f"{n:>9} | {ours:>8.3f} | {osqp_ms:>12.2f} | {fmt(rp_ms, '>10.1f'):>10} | "
              f"{fmt(ratio, '>11.0f') + ('x' if ratio else ''):>12} | {cost:>12.6f} | "
              f"{fmt(rp_cost, '>12.6f'):>12} | {fmt(rel, '>8.1e'):>8}")
    print(f"medians over {args.repeats} (ours), {max(3, args.repeats // 4)} (OSQP), "
          f"{args.rotorpy_repeats} (rotorpy); cost: integral of squared snap over x, y, z, yaw")
    print(json.dumps({"bench": "planner_minsnap", **out}))


if __name__ == "__main__":
    main()
