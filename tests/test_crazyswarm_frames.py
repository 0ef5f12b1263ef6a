"""Crazyswarm CSVs as they are written: ``fly --plan-frame world|grid`` (DESIGN.md "Command
line") and ``plan --export-crazyswarm`` (planner/cli.py, planner/crazyswarm_csv.py).

The fixtures under tests/data/crazyswarm/ are Crazyswarm's own files, unchanged
(USC-ACTLab/crazyswarm at beb0549, MIT licence; tests/data/crazyswarm/SOURCE.md):
``crossing4/pp1..4.csv`` (scripts/crossing4_pps: four vehicles cross at (1, 1), two of them
climbing 0.9 m over the others; x, y in the room's frame, z from 0: flown by Crazyswarm with
``relative=True`` after a take-off to 1 m at ``initialPosition``) and ``figure8.csv``.
"""
import json
import re

import numpy as np
import pytest

from tlogs import read_tlog
from microswarm.cli import main

DATA = "tests/data/crazyswarm"
CROSSING4 = ",".join(f"{DATA}/crossing4/pp{k}.csv" for k in range(1, 5))


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("files, n, named", [(CROSSING4, 4, "crossing4/pp1.csv"),
                                             (f"{DATA}/figure8.csv", 1, "figure8.csv")])
def test_crazyswarms_own_files_in_the_world_frame_are_refused_in_one_line(capsys, files, n, named):
    """GIVEN Crazyswarm's crossing4 set and its figure8, whose z starts at 0 (written for
    relative=True)
    WHEN they are flown where they are written (``--plan-frame world``)
    THEN fly exits 2 before anything flies, with one line naming the (first) file, how it
    leaves the room (crossing4 dips below the floor, figure8 stays on it) and the frame it was
    written for: a world frame that anchored the files, or checked nothing, would have flown
    vehicles on the floor."""
    assert main(["fly", "--sim", str(n), "--plan", files, "--plan-frame", "world", "--fast", "--headless"]) == 2
    err = _one_line(capsys)
    assert named in err and ("leaves the room" in err or "below 0.15 m above the floor" in err), err
    assert "it starts on the floor" in err and "--plan-frame grid" in err


def test_crossing4_where_crazyswarm_flies_it_is_refused_for_vehicles_above_one_another(tmp_path, capsys):
    """GIVEN crossing4 and a configuration whose vehicles stand at the files' first points
    (crazyflies.yaml's initialPosition in Crazyswarm's script), and the default grid frame:
    exactly Crazyswarm's flight (take-off to 1 m, then relative=True)
    WHEN it is flown
    THEN fly exits 2 in one line: vehicles 1 and 2 come within the 21 cm tip-to-tip span
    horizontally, vehicle 2 passing about 0.9 m above vehicle 1 (eq. 15 keeps vehicles out of
    one another's downwash: no vehicle flies above another), with the time and both positions."""
    cfg = tmp_path / "crossing4.toml"
    cfg.write_text("\n".join(f"[[vehicles]]\nid = {k + 1}\nstart = [{x}, {y}, 0.0]\n"
                             for k, (x, y) in enumerate([(0, 1), (2, 1), (1, 0), (1, 2)])))
    assert main(["fly", str(cfg), "--sim", "4", "--plan", CROSSING4, "--fast", "--headless"]) == 2
    err = _one_line(capsys)
    assert "vehicles 1 and 2 come within 0.21 m" in err
    one, two = (np.array(p, float) for p in re.findall(r"\(([-\d.]+), ([-\d.]+), ([-\d.]+)\)", err)[-2:])
    assert np.abs(one[:2] - two[:2]).max() < 0.21 and abs(two[2] - one[2]) > 0.5, err


def _write_csv(path, start):
    """A 4 s straight line of 0.5 m along x from ``start``, rest to rest, as a Crazyswarm CSV."""
    from microswarm.planner.crazyswarm_csv import write_csv
    from microswarm.planner.minsnap import min_snap
    from microswarm.trajectory import PiecewisePolynomial
    sp = min_snap([0.0, 4.0], np.array([start, np.add(start, [0.5, 0.0, 0.0])]), degree=7)
    write_csv(PiecewisePolynomial(sp.breaks, sp.tau_coeffs()), path)


def test_world_frame_takes_the_start_layout_from_the_first_points_and_checks_it(tmp_path, capsys):
    """GIVEN two CSVs written in the room's frame at 1 m whose first points are 0.30 m apart in
    y (the rotors 9 cm clear: no trajectory check refuses them) but closer than the 0.35 m
    that vehicles stand apart on the floor (eq. 15)
    WHEN they are flown with ``--plan-frame world``
    THEN fly exits 2 in one line naming the second file and the first points; moved 0.1 m
    further apart they fly (exit 0) from the floor under those points: the log's first mocap
    sample of each vehicle is within 2 cm of its first point's x, y (the grid is elsewhere)."""
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    _write_csv(a, [1.0, 1.0, 1.0])
    _write_csv(b, [1.0, 1.3, 1.0])
    assert main(["fly", "--sim", "2", "--plan", f"{a},{b}", "--plan-frame", "world", "--fast", "--headless"]) == 2
    err = _one_line(capsys)
    assert str(b) in err and "first points" in err and "0.30 m apart" in err
    _write_csv(b, [1.0, 1.4, 1.0])
    log = tmp_path / "log"
    assert main(["fly", "--sim", "2", "--plan", f"{a},{b}", "--plan-frame", "world", "--fast", "--headless",
                 "--log", str(log)]) == 0
    for sysid, (x, y) in ((1, (1.0, 1.0)), (2, (1.0, 1.4))):
        m = next(iter(read_tlog(log / f"vehicle-{sysid}.tlog", ("ATT_POS_MOCAP",))))
        assert np.hypot(m.y - x, m.x - y) < 0.02          # NED: x north = ENU y


def _flown(log_dir, sysid):
    """(flight time [s], ENU position) of the mocap samples in a vehicle's tlog."""
    a = np.array([(m.time_usec * 1e-6, m.y, m.x, -m.z)
                  for m in read_tlog(log_dir / f"vehicle-{sysid}.tlog", ("ATT_POS_MOCAP",))])
    return a[:, 0] - a[0, 0], a[:, 1:]


@pytest.mark.flight
@pytest.mark.parametrize("scenario", ["obstacles", "figure_eight_1"])
def test_an_exported_plan_flies_the_same_path_as_the_plan(tmp_path, scenario, capsys):
    """GIVEN a plan (four vehicles between two pillars, degree 7; or one vehicle on the
    section 6.4 figure eight, degree 9, so fitted to Crazyswarm's degree 7 within 0.5 mm)
    WHEN it is exported with ``plan --export-crazyswarm DIR``, and the plan and the exported
    CSVs (``--plan-frame world``) are each flown in loopback, same seed
    THEN the export line reports the fit (degree 9) or an exact copy (degree 7), and every
    vehicle's flown path is the plan's to 1 mm at every mocap sample: a CSV read with the
    wrong power order, moved onto the grid, or fitted without its end constraints does not."""
    if scenario == "figure_eight_1":       # one vehicle on a half-size eight: a 10 s flight
        text = open("planner/scenarios/figure_eight.toml").read()
        for a, b in (("n = 16", "n = 1"), ("period = 20.0", "period = 8.0"), ("ramp = 3.0", "ramp = 1.0"),
                     ("half_length = 2.6", "half_length = 1.3"), ("half_width = 1.3", "half_width = 0.65")):
            assert a in text
            text = text.replace(a, b)
        path = tmp_path / "figure_eight_1.toml"
        path.write_text(text)
    else:
        path = f"planner/scenarios/{scenario}.toml"
    plan, out = tmp_path / "plan.json", tmp_path / "cs"
    assert main(["plan", str(path), "--out", str(plan), "--export-crazyswarm", str(out)]) == 0
    said = capsys.readouterr().out
    export = next(line for line in said.splitlines() if "Crazyswarm CSVs" in line)
    ids = sorted(v["sysid"] for v in json.loads(plan.read_text())["vehicles"])
    assert ("fitted by least squares" in export) == (scenario == "figure_eight_1"), export
    csvs = ",".join(str(out / f"vehicle-{s}.csv") for s in ids)
    for name, what in (("plan", [str(plan)]), ("csv", [csvs, "--plan-frame", "world"])):
        assert main(["fly", "--sim", str(len(ids)), "--plan", *what, "--fast", "--headless",
                     "--log", str(tmp_path / name)]) == 0
    worst = 0.0
    for k, s in enumerate(ids):
        t_p, p = _flown(tmp_path / "plan", s)
        t_c, c = _flown(tmp_path / "csv", k + 1)
        n = min(len(t_p), len(t_c))
        assert n > 100 and np.allclose(t_p[:n], t_c[:n], atol=1e-6)
        worst = max(worst, float(np.linalg.norm(p[:n] - c[:n], axis=1).max()))
    print(f"{scenario}: flown paths differ by at most {1e3 * worst:.3f} mm")
    assert worst <= 1e-3
