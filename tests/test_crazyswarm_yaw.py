"""Yaw of a Crazyswarm CSV logged and reported (issue 27 #1): the reference heading psi_T goes
into each control tick's POSITION_TARGET_LOCAL_NED (NED yaw, from north towards east) and
``report`` gives the flown heading's error against it."""
import json

import numpy as np
import pytest

from tlogs import read_tlog
from microswarm.cli import main

YAW = 1.5          # [rad] turned through while moving 0.5 m along x in 4 s


def _smooth(s):
    """Rest-to-rest 0 -> 1 over s in [0, 1] (quintic: zero velocity and acceleration at both ends)."""
    return 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5


def _write(path, T=4.0):
    from microswarm.planner.crazyswarm_csv import write_csv
    from microswarm.trajectory import PiecewisePolynomial
    quintic = np.array([6.0, -15.0, 10.0, 0.0, 0.0, 0.0]) / T ** np.arange(5, -1, -1)   # highest power first
    coeffs = np.zeros((1, 6, 3))
    coeffs[0, :, 0] = 0.5 * quintic
    write_csv(PiecewisePolynomial([0.0, T], coeffs, YAW * quintic[None]), path)


@pytest.mark.flight
def test_the_reference_yaw_is_logged_in_ned_and_the_flown_yaw_reported(tmp_path):
    """GIVEN a Crazyswarm CSV that moves 0.5 m along x (east) while turning its yaw from 0 to
    1.5 rad in 4 s (towards north, about up), flown in loopback (``--plan-frame grid``)
    WHEN its log is read with pymavlink and ``microswarm report`` is run on it
    THEN every POSITION_TARGET_LOCAL_NED of the trajectory uses its yaw (type_mask's yaw bits
    clear) and holds pi/2 - psi_T (NED) to 1e-4 rad, psi_T the file's at the logged position
    (x and yaw share one profile; a sign or frame slip is off by up to 3 rad); the flown heading
    follows it: report.json's yaw_tracking_rms_rad below 0.05 rad and its max below 0.15 rad."""
    csv, log = tmp_path / "turn.csv", tmp_path / "log"
    _write(csv)
    assert main(["fly", "--sim", "1", "--plan", str(csv), "--fast", "--headless", "--log", str(log)]) == 0
    targets = [m for m in read_tlog(log / "vehicle-1.tlog", ("POSITION_TARGET_LOCAL_NED",))
               if m.get_srcSystem() == 255]
    yaw_ignore = 1024 | 2048
    assert targets and all(m.type_mask & yaw_ignore == 0 for m in targets)
    east = np.array([m.y for m in targets])                  # NED y is ENU x
    moving = (east > east.min() + 0.01) & (east < east.max() - 0.01)
    assert moving.sum() > 200
    psi = YAW * (east[moving] - east.min()) / 0.5           # x and yaw share their profile in the file
    logged = np.array([m.yaw for m in targets])[moving]
    wrapped = np.mod(logged - (np.pi / 2 - psi) + np.pi, 2 * np.pi) - np.pi
    assert np.abs(wrapped).max() < 1e-4, np.abs(wrapped).max()
    assert main(["report", str(log), "--out", str(tmp_path / "report")]) == 0
    v = json.loads((tmp_path / "report" / "report.json").read_text())["vehicles"]["1"]
    print(f"yaw tracking: RMS {v['yaw_tracking_rms_rad']:.4f} rad, max {v['yaw_tracking_max_rad']:.4f} rad")
    assert v["yaw_tracking_rms_rad"] < 0.05 and v["yaw_tracking_max_rad"] < 0.15
