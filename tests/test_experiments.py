"""tools/experiments/: the paper's experiments as commands (issue 16).

The experiments' measuring functions are checked against closed forms; the cheap
experiments are run in their quick form end to end (a loopback flight through the daemon,
the log read back) and their files checked; the full runs are `make experiments`."""
import json
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools" / "experiments"))
import common  # noqa: E402
import fig06  # noqa: E402
import virtual_flights as flights  # noqa: E402
import scenes  # noqa: E402


def second_order_step(t, zeta, wn):
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), 0 < zeta < 1."""
    wd = wn * math.sqrt(1 - zeta ** 2)
    return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2) * np.sin(wd * t))


def test_step_metrics_match_the_closed_form_of_a_second_order_system():
    """GIVEN the step response of a second-order system (zeta 0.5, wn 8 rad/s) sampled at 1 kHz,
    from y0 = 2 m, step 0.5 m at t0 = 1 s
    WHEN fig06.step_metrics measures it
    THEN overshoot is exp(-pi zeta / sqrt(1 - zeta^2)) = 16.3 %, and the 5 % settling time is
    the last time the envelope-bounded response leaves the band (found by brute force here)."""
    zeta, wn, t0, y0, size = 0.5, 8.0, 1.0, 2.0, 0.5
    t = np.arange(0.0, 4.0, 0.001)
    y = y0 + size * np.where(t >= t0, second_order_step(np.maximum(t - t0, 0), zeta, wn), 0.0)
    m = fig06.step_metrics(t, y, t0, y0, size)
    assert m["overshoot"] == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)), abs=1e-3)
    s = second_order_step(np.arange(0, fig06.WINDOW, 0.001), zeta, wn)
    last_out = np.flatnonzero(np.abs(s - 1) > 0.05)[-1]
    assert m["settle_s"] == pytest.approx((last_out + 1) * 0.001, abs=2e-3)
    # rise 10-90 %: the first crossings, found independently by interpolation
    tt = np.arange(0, 1, 1e-5)
    ss = second_order_step(tt, zeta, wn)
    assert m["rise_s"] == pytest.approx(tt[np.argmax(ss >= 0.9)] - tt[np.argmax(ss >= 0.1)], abs=2e-3)


def test_the_configuration_writer_round_trips_through_tomllib():
    """GIVEN a configuration with top-level scalars, a quoted string, tables, inline tables
    and an array of tables
    WHEN flights.toml_text writes it
    THEN tomllib reads back the same document, integers as integers."""
    doc = {"duration": 4.0, "name": "a \"quoted\" one",
           "layout": {"spacing": 0.35, "group_size": 4, "fast": True},
           "vehicles": [{"id": 1, "start": [-2.0, 0.0, 1.0]}, {"id": 2, "start": [0, 1, 0.5]}],
           "formation": {"start": {"shape": "grid", "centre": [0.0, 0.0, 1.0]}}}
    back = tomllib.loads(flights.toml_text(doc))
    assert back == {**doc, "vehicles": [{"id": 1, "start": [-2.0, 0.0, 1.0]}, {"id": 2, "start": [0, 1, 0.5]}]}
    assert isinstance(back["layout"]["group_size"], int) and isinstance(back["duration"], float)


def test_a_prism_overlapping_a_box_is_found_and_one_clear_of_it_is_not():
    """GIVEN the window's left wall and the planner's prism (half extents 0.125, 0.125, 0.15 m)
    WHEN samples 10 and 14 cm from the wall's end and from its face are checked
    THEN the ones closer than the half extent overlap and the others are clear."""
    lo, hi, half = np.array([-0.1, -3, 0]), np.array([0.1, -1, 2.5]), np.array([0.125, 0.125, 0.15])
    pos = np.array([[0.0, -0.9, 1.0],       # 0.1 m from the wall's end: prism reaches 0.025 in
                    [0.0, -0.86, 1.0],      # 0.14 m: clear by 1.5 cm
                    [0.2, -2.0, 1.0],       # beside the wall, 0.1 m off its face: overlaps
                    [0.24, -2.0, 1.0]])     # 0.14 m off: clear
    assert scenes.inside_box(pos, lo, hi, half).tolist() == [True, False, True, False]


def test_a_result_is_written_as_markdown_and_json_with_its_verdict(tmp_path):
    """GIVEN a result with a row within tolerance, one without a verdict and one outside
    WHEN it is written
    THEN the Markdown shows each verdict, and the JSON says not ok and holds the data."""
    r = common.Result("x", "X", [common.Row("a", "1 cm", 0.9, "cm", "< 2", True),
                                 common.Row("b", "-", float("nan"), "", "-", None),
                                 common.Row("c", "small", 3.0, "cm", "< 2", False)], None, ["n"], {"v": np.ones(2)})
    common.write(r, tmp_path)
    md = (tmp_path / "x.md").read_text()
    assert "| a | 1 cm | 0.9 cm | < 2 | yes |" in md and "| c | small | 3 cm | < 2 | **no** |" in md
    doc = json.loads((tmp_path / "x.json").read_text())
    assert doc["ok"] is False and doc["data"]["v"] == [1.0, 1.0]


@pytest.mark.flight
def test_fig06_quick_flies_one_vehicle_and_writes_its_figure_and_table(tmp_path):
    """GIVEN the quick Fig. 6 (a hover and the step scenario, one vehicle, through the daemon)
    WHEN it runs
    THEN the hover std is of the paper's order, both steps are found and settle as the
    default gains were designed to, and the PNG, Markdown and JSON exist."""
    r = common.run_one(fig06, tmp_path, quick=True, seed=3)
    assert (tmp_path / "fig06.png").stat().st_size > 10_000
    doc = json.loads((tmp_path / "fig06.json").read_text())
    std = np.array(doc["data"]["hover_std_m"])
    assert 0.002 < std[0] < 0.015 and 0.0005 < std[2] < 0.004
    assert set(doc["data"]["steps"]) == {"x", "z"}
    assert r.ok, r.markdown()
