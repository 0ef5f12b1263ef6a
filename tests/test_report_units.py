"""Report plots and tables that read right (issue 27 #3): errors in cm everywhere, tick labels
without matplotlib's offset, gaps drawn as gaps, the setpoint rate against flight time."""
import io

import matplotlib
import numpy as np
import pytest

from microswarm.bridge.daemon.scenario import Scenario
from microswarm.bridge.logs import report
from microswarm.bridge.operator.ctl import format_status
from microswarm.config import load_config

from flights import build_flight, fly

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


@pytest.fixture(scope="module")
def step_flight(tmp_path_factory):
    """One vehicle flies the step scenario (two steps: a settle phase after each is left out of
    the steady phases, so its formation-error series has two holes), reported with its plots
    kept open for inspection."""
    d = tmp_path_factory.mktemp("units")
    cfg = load_config(None, n_sim=1)
    flight = fly(build_flight(d / "log", cfg=cfg, scenario=Scenario("step", 4.0, cfg["flight"],
                                                                   cfg["layout"]["hover_height"])))
    log = report.read_log(flight.log_dir)
    rep, series = report.analyse(log)
    figures = []
    close = plt.close
    plt.close = figures.append            # keep each figure plot_all draws
    try:
        out = d / "plots"
        out.mkdir()
        report.plot_all(rep, series, out)
    finally:
        plt.close = close
    yield rep, series, {f._suptitle.get_text(): f for f in figures}
    for f in figures:
        close(f)


@pytest.mark.flight
def test_the_table_gives_errors_in_cm_as_report_json_holds_them_in_m(step_flight):
    """GIVEN the reported step flight
    WHEN the table is printed
    THEN its titles say cm and the vehicle's hover σx is report.json's hover_std_m[0] x 100
    (a table in mm would show a number 10 times as large)."""
    rep, _, _ = step_flight
    buf = io.StringIO()
    report.print_table(rep, file=buf)
    text = buf.getvalue()
    assert "errors in cm" in text and "mm" not in text.replace("[ms]", "")
    row = next(line.split() for line in text.splitlines() if line.split()[:1] == ["1"])
    assert float(row[2]) == pytest.approx(100 * rep["vehicles"]["1"]["hover_std_m"][0], abs=0.006)
    assert "gap [ms]" in text                              # a time, in ms, survives rich's markup


def test_ctl_status_gives_the_error_in_cm():
    """GIVEN a status whose vehicle is 12.3 mm off its reference
    WHEN ctl status formats it
    THEN the column is "err cm" and reads 1.2 (not 12.3)."""
    st = {"t": 1.0, "mocap_hz": 100.0, "groups": [{"vehicles": [{
        "sysid": 1, "group": "g1", "state": "flying", "pos": [0.0, 0.0, 1.0], "error_m": 0.0123,
        "setpoint_hz": 100.0, "telemetry_hz": 50.0, "loss": 0.0, "battery": 90}]}]}
    head, row = format_status(st).splitlines()[1:3]
    assert "err cm" in head and "mm" not in head
    assert row.split()[6] == "1.2"


@pytest.mark.flight
def test_no_plot_uses_an_offset_on_its_ticks(step_flight):
    """GIVEN every plot of the report of a virtual-time flight (setpoint intervals all 10 ms,
    the case where matplotlib wrote 0.00000-0.00025 with '+1e1')
    WHEN each figure is drawn
    THEN no axis has an offset text, and the interval histogram spans at least 1 ms around 10 ms."""
    _, _, figures = step_flight
    assert len(figures) == 5
    for title, fig in figures.items():
        fig.canvas.draw()
        for ax in fig.axes:
            for axis in (ax.xaxis, ax.yaxis):
                assert axis.get_major_formatter().get_offset() == "", (title, ax.get_title())
    rate = figures["Setpoint rate and gaps, all vehicles"]
    lo, hi = rate.axes[1].get_xlim()
    assert lo <= 9.5 and hi >= 10.5


@pytest.mark.flight
def test_the_formation_plot_breaks_its_line_at_the_excluded_settle_phases(step_flight):
    """GIVEN the one-vehicle step flight, whose steady frames stop at each step's settle phase
    WHEN its formation-error line is read back from the figure
    THEN the line holds NaN exactly where the frames' times jump (a gap is drawn as a gap, not
    as a straight segment across the settle second), at least one per step."""
    _, series, figures = step_flight
    g = series["groups"]["g1"]
    jumps = int((np.diff(g["t"]) > report.GAP_FACTOR * np.median(np.diff(g["t"]))).sum())
    assert jumps >= 2
    ax = figures["Formation and local errors (cf. Fig. 11b)"].axes[0]
    e_f = next(line for line in ax.get_lines() if line.get_label() == "e_f")
    x = np.asarray(e_f.get_xdata(), float)
    assert int(np.isnan(x).sum()) == jumps
    finite = x[np.isfinite(x)]
    assert np.array_equal(finite, g["t"])


@pytest.mark.flight
def test_the_setpoint_rate_is_drawn_against_flight_time(step_flight):
    """GIVEN the reported flight
    WHEN the setpoint-rate plot's left axes is read
    THEN it is a line over flight time (x within the flight, one point per whole second) at
    100 Hz, not a histogram of rates."""
    rep, _, figures = step_flight
    ax = figures["Setpoint rate and gaps, all vehicles"].axes[0]
    assert ax.get_xlabel() == "flight time [s]"
    (line,) = ax.get_lines()
    x, y = np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)
    assert 0 <= np.nanmin(x) and np.nanmax(x) <= rep["log"]["duration_s"]
    assert np.allclose(np.diff(x[np.isfinite(x)]), 1.0)
    assert np.nanmedian(y) == pytest.approx(100.0, abs=1.0)


def test_gapped_inserts_one_nan_row_per_gap():
    """GIVEN samples at 10 ms with two holes (0.5 s and 2 s)
    WHEN gapped
    THEN two NaN rows are inserted, each right after the sample before a hole, in every series."""
    t = np.concatenate([np.arange(0, 1, 0.01), np.arange(1.5, 2, 0.01), np.arange(4, 4.5, 0.01)])
    y = np.column_stack([t, 2 * t])
    gt, gy = report.gapped(t, y)
    assert len(gt) == len(t) + 2
    nan = np.flatnonzero(np.isnan(gt))
    assert list(nan) == [100, 151]
    assert np.isnan(gy[nan]).all() and np.array_equal(gy[~np.isnan(gt)], y)


def test_a_directory_without_a_log_writes_nothing_and_exits_2(tmp_path, capsys):
    """GIVEN an empty directory
    WHEN reported with --out
    THEN one line on stderr, exit 2, and no report directory."""
    from microswarm.cli import main
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
