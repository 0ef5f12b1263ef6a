"""Crazyswarm's polynomial trajectory CSV (planner/crazyswarm_csv.py): its column order
against rows written by hand, a round trip, and malformed files."""
import numpy as np
import pytest

from microswarm.errors import ConfigError
from microswarm.planner.crazyswarm_csv import HEADER, read_csv, write_csv
from microswarm.trajectory import PiecewisePolynomial


def _row(duration, x=(), y=(), z=(), yaw=()):
    cols = [duration]
    for c in (x, y, z, yaw):
        cols += list(c) + [0.0] * (8 - len(c))
    return ",".join(f"{v:g}" for v in cols)


def test_columns_are_duration_then_each_axis_lowest_power_first(tmp_path):
    """GIVEN a CSV written by hand in Crazyswarm's layout: piece 1 lasts 2 s with
    x = 1 + 2 t, y = 3 t^2, z = 0.5 + t^7 / 128, yaw = 0.1 t; piece 2 lasts 1 s at rest
    WHEN it is read
    THEN at t = 1 s the position is (3, 3, 0.5 + 1/128) and yaw 0.1; at t = 2 s (piece 1's
    end) x = 5, y = 12, z = 1.5; piece 2 starts at 2 s and the trajectory ends at 3 s: the
    first column is each piece's duration, and each axis's coefficients run from t^0 up."""
    path = tmp_path / "t.csv"
    path.write_text("\n".join([HEADER, _row(2.0, (1, 2), (0, 0, 3), (0.5, 0, 0, 0, 0, 0, 0, 1 / 128), (0, 0.1)),
                               _row(1.0, (5,), (12,), (1.5,))]) + "\n")
    tr = read_csv(path)
    s = tr.sample(1.0)
    assert np.allclose(s.pos, [3.0, 3.0, 0.5 + 1 / 128]) and np.isclose(s.yaw, 0.1)
    assert np.allclose(tr.sample(2.0).pos, [5.0, 12.0, 1.5])
    assert list(tr.breaks) == [0.0, 2.0, 3.0]


def test_a_trajectory_written_and_read_back_is_the_same(tmp_path):
    """GIVEN a random 5-piece degree-7 trajectory with yaw, and a degree-3 one
    WHEN each is written as a Crazyswarm CSV and read back
    THEN both sample the same (1e-9) at 300 times; the header is Crazyswarm's, 33 columns."""
    rng = np.random.default_rng(7)
    for degree in (7, 3):
        tr = PiecewisePolynomial(np.cumsum(np.r_[0, rng.uniform(0.5, 2, 5)]), rng.normal(size=(5, degree + 1, 3)),
                                 rng.normal(size=(5, degree + 1)))
        path = tmp_path / f"d{degree}.csv"
        write_csv(tr, path)
        assert path.read_text().splitlines()[0] == HEADER and len(HEADER.split(",")) == 33
        back = read_csv(path)
        ts = np.linspace(tr.t_start, tr.t_end, 300)
        assert np.allclose(back.sample(ts).pos, tr.sample(ts).pos, atol=1e-9)
        assert np.allclose(back.sample(ts).yaw, tr.sample(ts).yaw, atol=1e-9)


@pytest.mark.parametrize("body, key", [
    (_row(1.0, (1,))[:-4], "row 2"),                        # a column short
    (_row(1.0, (float("nan"),)), "row 2"),
    (_row(-1.0, (1,)), "row 2"),
    (_row(1.0, (1,)).replace("1,", "x,", 1), "row 2"),
    ("", None),                                             # no pieces
])
def test_a_malformed_csv_names_the_file_and_the_row(tmp_path, body, key):
    """GIVEN a CSV with a row a column short, a NaN, a negative duration, a word for a number,
    or no pieces at all
    WHEN it is read
    THEN a ConfigError names the file and the row (where there is one)."""
    path = tmp_path / "bad.csv"
    path.write_text(HEADER + "\n" + body + "\n")
    with pytest.raises(ConfigError) as e:
        read_csv(path)
    assert str(path) in str(e.value) and (key is None or key in str(e.value))


def test_a_polynomial_above_degree_seven_is_fitted_within_its_reported_error(tmp_path):
    """GIVEN a degree-9 trajectory of three pieces (2 s, 1 s, 1.5 s) with every coefficient
    non-zero, continuous in position, velocity and acceleration at its breaks (min-snap
    through four points, degree 9: what planner/team.py writes)
    WHEN it is written as a Crazyswarm CSV (degree 7) and read back
    THEN the reported largest position error is at most the 0.5 mm tolerance and is what an
    independent 1 kHz sampling measures (to 2 %); position, velocity and acceleration are
    continuous at every break of the written pieces (1e-6): a fit piece by piece without the
    end constraints jumps there, and dropping the two highest powers misses by centimetres."""
    from microswarm.planner.crazyswarm_csv import FIT_TOLERANCE
    from microswarm.planner.minsnap import min_snap
    sp = min_snap([0.0, 2.0, 3.0, 4.5], np.array([[0, 0, 1], [1.2, 0.4, 1.5], [0.3, 1.0, 1.2], [0, 0, 1.0]]),
                  degree=9)
    tr = PiecewisePolynomial(sp.breaks, sp.tau_coeffs())
    assert tr.coeffs.shape[1] == 10 and np.all(tr.coeffs[:, 0, :3] != 0)
    how = write_csv(tr, tmp_path / "x.csv")
    back = read_csv(tmp_path / "x.csv")
    ts = np.linspace(0.0, 4.5, 4501)
    err = np.abs(back.sample(ts).pos - tr.sample(ts).pos).max()
    assert how.fitted and how.pieces_in == 3 and how.pieces_out >= 3
    assert err <= FIT_TOLERANCE and how.max_position_error_m == pytest.approx(err, rel=0.02)
    for b in back.breaks[1:-1]:
        before, after = back.sample(b - 1e-9), back.sample(b + 1e-9)
        for k in ("pos", "vel", "acc"):
            assert np.allclose(getattr(before, k), getattr(after, k), atol=1e-6), (b, k)
    assert back.breaks[-1] == pytest.approx(4.5)


def test_a_trajectory_of_degree_seven_or_less_is_written_exactly(tmp_path):
    """GIVEN a degree-5 trajectory starting at t = 1 s (a plan's vehicle that waits)
    WHEN it is written and read back
    THEN it is the same trajectory to 1e-9 m from t = 0, holding its start for its first
    second (Crazyswarm starts every vehicle's file at once), and nothing was fitted."""
    c = np.zeros((1, 6, 3))
    c[0, :, 0] = [0.01, -0.02, 0.03, 0.1, 0.5, 0.2]
    tr = PiecewisePolynomial([1.0, 3.0], c)
    how = write_csv(tr, tmp_path / "x.csv")
    back = read_csv(tmp_path / "x.csv")
    ts = np.linspace(0.0, 3.0, 301)
    assert not how.fitted and how.pieces_out == 2
    assert np.abs(back.sample(ts).pos - tr.sample(ts).pos).max() < 1e-9
