"""Plans flown in loopback (`microswarm plan`, then `microswarm fly --sim N --plan`).

The plan's check proves separation at 200 Hz on the *references*; these tests check the
*flown* positions, read back from the tlogs (ATT_POS_MOCAP), against the scenario's
safety distance (eq. 15: horizontal separation, no vehicle under another) and against
the plan itself (tracking error), so a plan flown with the wrong time shift, the wrong
vehicle or a lost offset between team members fails.
"""
import json

import numpy as np
import pytest

from tlogs import read_tlog
from microswarm.cli import main
from microswarm.planner.plan import load_plan
from microswarm.planner.scenario import load_scenario

SCENARIOS = "planner/scenarios"


def flown(log_dir, sysids):
    """{sysid: (t, pos ENU)} of the mocap samples in each vehicle's tlog."""
    out = {}
    for s in sysids:
        a = np.array([(m.time_usec * 1e-6, m.y, m.x, -m.z)
                      for m in read_tlog(log_dir / f"vehicle-{s}.tlog", ("ATT_POS_MOCAP",))])
        out[s] = (a[:, 0], a[:, 1:])
    return out


def min_airborne_separation(tracks, z_min=0.3):
    """Smallest horizontal distance [m] between two vehicles both above z_min, on a 100 Hz grid."""
    t0 = max(t[0] for t, _ in tracks.values())
    t1 = min(t[-1] for t, _ in tracks.values())
    ts = np.arange(t0, t1, 0.01)
    p = np.stack([np.stack([np.interp(ts, t, x[:, k]) for k in range(3)], axis=1) for t, x in tracks.values()])
    up = p[:, :, 2] > z_min
    best = np.inf
    for i in range(len(p)):
        for j in range(i + 1, len(p)):
            both = up[i] & up[j]
            if both.any():
                best = min(best, np.linalg.norm(p[i, both, :2] - p[j, both, :2], axis=1).min())
    return best


def obstacle_clearance(tracks, obstacles):
    """Smallest distance [m] from a flown vehicle centre to an obstacle box (negative: inside)."""
    best = np.inf
    for _, x in tracks.values():
        for lo, hi in obstacles:
            c, r = (np.asarray(lo) + hi) / 2, (np.asarray(hi) - lo) / 2
            out = np.abs(x - c) - r
            d = np.where(out.max(axis=1) > 0, np.linalg.norm(np.maximum(out, 0), axis=1), out.max(axis=1))
            best = min(best, float(d.min()))
    return best


@pytest.mark.flight
@pytest.mark.parametrize("name", ["pyramid", "figure_eight", "window"])
def test_plan_flies_in_loopback_without_separation_violation(tmp_path, name):
    """GIVEN a planned scenario (pyramid, figure eight, window: the window with a 15 s planning
    time limit) that passed its sampled check on the references
    WHEN it is flown by loopback vehicles (``microswarm fly --sim N --plan --fast``) and read
    back from the tlogs (ATT_POS_MOCAP)
    THEN the flown airborne vehicles keep the 0.35 m horizontal safety distance (eq. 15), no
    airframe centre comes within half the 21 cm span of an obstacle, and each vehicle flew its
    own trajectory: shifted by one common time offset (found on the first vehicle), the RMS
    tracking error against the plan is below 5 cm, so a wrong time shift, a swapped vehicle or
    a lost offset between team members fails."""
    plan_file = tmp_path / "plan.json"
    limit = ["--time-limit", "15"] if name == "window" else []
    assert main(["plan", f"{SCENARIOS}/{name}.toml", "--out", str(plan_file), *limit]) == 0
    plan = load_plan(plan_file)
    refs = plan.references()
    log = tmp_path / "log"
    assert main(["fly", "--sim", str(len(refs)), "--plan", str(plan_file), "--headless", "--fast",
                 "--log", str(log)]) == 0
    tracks = flown(log, sorted(refs))
    sep = min_airborne_separation(tracks)
    print(f"{name}: min flown horizontal separation {sep:.3f} m")
    assert sep >= 0.35
    # centre farther than half the 21 cm tip-to-tip span (the plan keeps 25 cm + 2 cm clear)
    obstacles = load_scenario(f"{SCENARIOS}/{name}.toml").obstacles
    if obstacles:
        clear = obstacle_clearance(tracks, obstacles)
        print(f"{name}: min flown centre-to-obstacle distance {clear:.3f} m")
        assert clear >= 0.105
    # one common time offset: the take-off before the plan
    shift = None
    worst = 0.0
    for s, tr in refs.items():
        t, x = tracks[s]
        if shift is None:   # the plan starts when the vehicles leave their start points together
            ref_t = np.linspace(tr.t_start, tr.t_end, 200)
            shift = _best_shift(t, x, tr, ref_t)
        ref_t = np.linspace(tr.t_start, tr.t_end, 400)
        err = np.linalg.norm(np.stack([np.interp(ref_t + shift, t, x[:, k]) for k in range(3)], 1)
                             - tr.sample(ref_t).pos, axis=1)
        worst = max(worst, float(np.sqrt(np.mean(err**2))))
    print(f"{name}: worst RMS tracking error {100 * worst:.1f} cm")
    assert worst < 0.05


def _best_shift(t, x, tr, ref_t):
    """The flight time offset of the plan's start, found by least squares over a coarse grid."""
    cands = np.arange(t[0], t[-1] - (tr.t_end - tr.t_start), 0.01) - tr.t_start
    ref = tr.sample(ref_t).pos
    cost = [np.sum((np.stack([np.interp(ref_t + c, t, x[:, k]) for k in range(3)], 1) - ref) ** 2) for c in cands]
    return cands[int(np.argmin(cost))]


def test_fly_refuses_a_plan_that_failed_its_check(tmp_path, capsys):
    """GIVEN a valid pyramid plan whose file is edited to record a failed check (a separation
    violation)
    WHEN ``microswarm fly --plan`` is asked to fly it
    THEN it refuses with exit status 2 and names the file on stderr."""
    good = tmp_path / "good.json"
    assert main(["plan", f"{SCENARIOS}/pyramid.toml", "--out", str(good)]) == 0
    doc = json.loads(good.read_text())
    doc["check"] = {**doc["check"], "ok": False,
                    "violations": [{"kind": "separation", "vehicles": [1, 2], "t": 1.0}]}
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    assert main(["fly", "--sim", str(len(doc["vehicles"])), "--plan", str(bad), "--fast", "--headless"]) == 2
    assert str(bad) in capsys.readouterr().err


@pytest.mark.parametrize("edit, problem", [
    ("shift", "leaves the room"),            # the whole plan 10 m along x, its check still ok
    ("nan", "a coefficient is not finite"),  # one coefficient NaN (JSON NaN), its check still ok
])
def test_fly_rechecks_a_plan_whatever_its_file_claims(tmp_path, capsys, edit, problem):
    """GIVEN a valid pyramid plan whose file is edited, with check.ok left true: every
    vehicle's trajectory moved 10 m outside the room, or one coefficient made NaN
    WHEN ``microswarm fly --plan`` is asked to fly it
    THEN it refuses (exit 2) with one line naming the file, the vehicle and what is wrong:
    the plan's own check is not trusted, the trajectories flown are checked against this
    flight's room and for finite states (before, both were flown)."""
    good = tmp_path / "good.json"
    assert main(["plan", f"{SCENARIOS}/pyramid.toml", "--out", str(good)]) == 0
    doc = json.loads(good.read_text())
    for v in doc["vehicles"]:
        if edit == "shift":
            v["coeffs"]["x"] = [seg[:-1] + [seg[-1] + 10.0] for seg in v["coeffs"]["x"]]
    if edit == "nan":
        doc["vehicles"][0]["coeffs"]["y"][0][0] = float("nan")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["fly", "--sim", str(len(doc["vehicles"])), "--plan", str(bad), "--fast", "--headless"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and problem in err[0], err


def _figure_eight(period=8.0, pieces=8, a=0.6):
    """A figure eight, x = a sin(w t), y = a sin(2 w t) / 2 (w = 2 pi / period), as degree-7
    pieces fitted per piece (the form Crazyswarm's uav_trajectories gives its figure eight),
    starting at the origin as those do."""
    from microswarm.trajectory import PiecewisePolynomial
    w = 2 * np.pi / period
    breaks = np.linspace(0.0, period, pieces + 1)
    coeffs = np.zeros((pieces, 8, 3))
    for s in range(pieces):
        tau = np.linspace(0.0, breaks[s + 1] - breaks[s], 60)
        t = breaks[s] + tau
        for axis, f in enumerate((a * np.sin(w * t), a * np.sin(2 * w * t) / 2, 0.0 * t)):
            coeffs[s, :, axis] = np.polyfit(tau, f, 7)
    return PiecewisePolynomial(breaks, coeffs)


def _rms_tracking(log, tr):
    t, x = flown(log, [1])[1]
    ref_t = np.linspace(tr.t_start, tr.t_end, 200)
    shift = _best_shift(t, x, tr, ref_t)
    ref_t = np.linspace(tr.t_start, tr.t_end, 400)
    err = np.linalg.norm(np.stack([np.interp(ref_t + shift, t, x[:, k]) for k in range(3)], 1)
                         - tr.sample(ref_t).pos, axis=1)
    return float(np.sqrt(np.mean(err ** 2)))


@pytest.mark.flight
def test_a_crazyswarm_csv_flies_like_the_same_native_plan(tmp_path):
    """GIVEN a figure eight written as a Crazyswarm polynomial CSV (Duration, x^0..x^7, ...,
    lowest power first, starting at the origin), and the same trajectory as a native
    PLAN.json, placed where the CSV is flown: Crazyswarm flies a CSV relative to where the
    vehicle is, so at its grid position at the hover height
    WHEN each is flown in loopback (`fly --sim 1 --plan ... --fast --log`)
    THEN both fly: the CSV flight tracks its trajectory (anchored) with an RMS error below 5 cm
    and within 10 % (+ 2 mm) of the native plan's; a reader that took the coefficients highest
    power first, or did not anchor, would not fly this close."""
    from microswarm.config import load_config
    from microswarm.planner.crazyswarm_csv import write_csv
    from microswarm.planner.plan import Plan, VehiclePlan
    fig8 = _figure_eight()
    csv = tmp_path / "figure8.csv"
    write_csv(fig8, csv)
    cfg = load_config(None, n_sim=1)
    start = np.array([*cfg.vehicles[0].start[:2], cfg["layout"]["hover_height"]])
    anchored = fig8.moved(start - fig8.sample(0.0).pos)
    native = tmp_path / "plan.json"
    Plan([VehiclePlan(1, anchored.breaks, anchored.coeffs[..., :3], anchored.coeffs[..., 3])], {"ok": True}).save(native)
    errors = {}
    for name, path in (("csv", csv), ("native", native)):
        log = tmp_path / f"log-{name}"
        assert main(["fly", "--sim", "1", "--plan", str(path), "--headless", "--fast", "--log", str(log)]) == 0
        errors[name] = _rms_tracking(log, anchored)
    print(f"RMS tracking error: CSV {100 * errors['csv']:.2f} cm, native plan {100 * errors['native']:.2f} cm")
    assert errors["csv"] < 0.05
    assert errors["csv"] <= 1.1 * errors["native"] + 0.002
