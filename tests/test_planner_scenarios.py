"""Example scenarios plan and pass the sampled check; CLI, PLAN.json and CSV round trip."""
import argparse
from pathlib import Path

import numpy as np
import pytest

from microswarm.trajectory import PiecewisePolynomial
from microswarm.errors import ConfigError
from microswarm.planner import cli
from microswarm.planner.plan import CSV_HEADER, load_plan

SCN = Path(__file__).resolve().parents[1] / "planner" / "scenarios"


def _run(tmp_path, name, *extra):
    ap = argparse.ArgumentParser()
    cli.add_parser(ap.add_subparsers())
    out = tmp_path / f"{name}.json"
    rc = cli.run(ap.parse_args(["plan", str(SCN / f"{name}.toml"), "--out", str(out), *extra]))
    return rc, out


# MIQP time limits per solve [s]: inputs, and the tests need only a first check-passing
# incumbent within them, so each is >= 10x what that takes here (measured on a loaded
# two-core machine) and a slow solve returns the same plan rather than none.
# window: no proof of optimality in reach, so it always runs to its limit (the limit bounds
# the wait); a check-passing plan came at 1.5 s, none at 0.8 s: 30 s is 20x.
# helix: stops at its 5 % gap (~18 s per solve here, two solves), its plan is found by
# ~3.5 s and a 5 s limit gives the same plan; the scenario's 20 s was under 6x, 60 s is 17x.
LIMITS = {"window": ["--time-limit", "30"], "helix": ["--time-limit", "60"]}


@pytest.mark.parametrize("name", ["waypoints", "assignment", "obstacles", "figure_eight", "window",
                                  "helix", "pyramid"])
def test_scenario_plans_and_passes_check(tmp_path, name):
    """GIVEN each example scenario in planner/scenarios/, between them every planner path:
    plain min-snap through waypoints (eq. 12), Hungarian goal assignment, the MIQP with
    obstacles (eq. 13-15), the figure-eight team path (eq. 11, section 6.4), groups through
    a window (eq. 10, fig. 14) and sub-regions with mirrored solutions (fig. 15)
    WHEN `microswarm plan` runs on it and the written PLAN.json is loaded back
    THEN it exits 0 and the loaded plan passes its sampled check (room, obstacles,
    separation), every vehicle's reference is a PiecewisePolynomial, and on the figure
    eight the smallest gap between two vehicles' crossing times equals t_c/32 (the
    15/32 - 17/32 split of the loops; an even split would put two vehicles at the
    crossing at once)."""
    rc, out = _run(tmp_path, name, *LIMITS.get(name, []))
    plan = load_plan(out)
    assert rc == 0 and plan.ok, plan.check["violations"][:3]
    refs = plan.references()
    assert all(isinstance(r, PiecewisePolynomial) for r in refs.values())
    if name == "figure_eight":     # no two vehicles at the crossing at once (t_c/32 apart)
        assert plan.info["crossing_min_gap_s"] == pytest.approx(plan.info["period_s"] / 32)


def test_csv_export_header_and_rows(tmp_path):
    """GIVEN the waypoints scenario (one vehicle, 8 s, starting at (-2, 0, 1))
    WHEN it is planned with --export-csv at 50 Hz
    THEN the file starts with CSV_HEADER and has one row per 50 Hz sample, ends included
    (1 + 8 x 50 + 1 lines), and its first row is vehicle 1 at the start position."""
    csv = tmp_path / "w.csv"
    rc, out = _run(tmp_path, "waypoints", "--export-csv", str(csv), "--rate", "50")
    lines = csv.read_text().splitlines()
    assert lines[0] == CSV_HEADER and len(lines) == 1 + 8 * 50 + 1
    row = np.array(lines[1].split(","), float)
    assert row[1] == 1 and np.allclose(row[2:5], [-2.0, 0.0, 1.0])


def test_bad_scenario_names_file_and_key(tmp_path):
    """GIVEN the obstacles scenario with vehicle.safety_distance misspelt as safety
    WHEN `microswarm plan` loads it
    THEN it raises ConfigError naming the file and the missing key
    vehicle.safety_distance."""
    bad = tmp_path / "bad.toml"
    bad.write_text((SCN / "obstacles.toml").read_text().replace("safety_distance = 0.35", "safety = 0.35"))
    ap = argparse.ArgumentParser()
    cli.add_parser(ap.add_subparsers())
    with pytest.raises(ConfigError) as e:
        cli.run(ap.parse_args(["plan", str(bad), "--out", str(tmp_path / "o.json")]))
    assert e.value.file == str(bad) and e.value.key == "vehicle.safety_distance"
