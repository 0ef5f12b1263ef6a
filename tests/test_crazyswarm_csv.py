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


def test_a_polynomial_above_degree_seven_is_not_written(tmp_path):
    """GIVEN a degree-9 trajectory (Crazyswarm's pieces are degree 7)
    WHEN it is written
    THEN ValueError says so, and no file is left."""
    tr = PiecewisePolynomial([0.0, 1.0], np.ones((1, 10, 3)))
    with pytest.raises(ValueError, match="degree 9"):
        write_csv(tr, tmp_path / "x.csv")
    assert not (tmp_path / "x.csv").exists()
