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


# the window's MIQP has no proof of optimality in reach: its time limit only bounds the wait
LIMITS = {"window": ["--time-limit", "15"]}


@pytest.mark.parametrize("name", ["waypoints", "assignment", "obstacles", "figure_eight", "window",
                                  "helix", "pyramid"])
def test_scenario_plans_and_passes_check(tmp_path, name):
    rc, out = _run(tmp_path, name, *LIMITS.get(name, []))
    plan = load_plan(out)
    assert rc == 0 and plan.ok, plan.check["violations"][:3]
    refs = plan.references()
    assert all(isinstance(r, PiecewisePolynomial) for r in refs.values())
    if name == "figure_eight":     # no two vehicles at the crossing at once (t_c/32 apart)
        assert plan.info["crossing_min_gap_s"] == pytest.approx(plan.info["period_s"] / 32)


def test_csv_export_header_and_rows(tmp_path):
    csv = tmp_path / "w.csv"
    rc, out = _run(tmp_path, "waypoints", "--export-csv", str(csv), "--rate", "50")
    lines = csv.read_text().splitlines()
    assert lines[0] == CSV_HEADER and len(lines) == 1 + 8 * 50 + 1
    row = np.array(lines[1].split(","), float)
    assert row[1] == 1 and np.allclose(row[2:5], [-2.0, 0.0, 1.0])


def test_bad_scenario_names_file_and_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((SCN / "obstacles.toml").read_text().replace("safety_distance = 0.35", "safety = 0.35"))
    ap = argparse.ArgumentParser()
    cli.add_parser(ap.add_subparsers())
    with pytest.raises(ConfigError) as e:
        cli.run(ap.parse_args(["plan", str(bad), "--out", str(tmp_path / "o.json")]))
    assert e.value.file == str(bad) and e.value.key == "vehicle.safety_distance"
