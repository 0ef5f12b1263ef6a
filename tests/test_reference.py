"""Reference trajectories: derivatives, continuity, rest ends, holding, batch = single."""
import numpy as np
import pytest

from microswarm.bridge.control.reference import ReferenceBatch, hold, land, smooth_move, step, take_off
from microswarm.trajectory import FlatState, PiecewisePolynomial, Trajectory, sequence


def _random_poly(rng, S=3, D=7):
    breaks = np.concatenate([[0.5], 0.5 + np.cumsum(rng.uniform(0.5, 2.0, S))])
    return PiecewisePolynomial(breaks, rng.normal(size=(S, D + 1, 3)), rng.normal(size=(S, D + 1)))


def _fd_check(traj, ts, h=1e-5):
    """Each derivative against a central difference of the one below it."""
    s, sp, sm = traj.sample(ts), traj.sample(ts + h), traj.sample(ts - h)
    chain = [("pos", "vel"), ("vel", "acc"), ("acc", "jerk"), ("jerk", "snap"), ("yaw", "yaw_rate")]
    for lo, hi in chain:
        fd = (getattr(sp, lo) - getattr(sm, lo)) / (2 * h)
        np.testing.assert_allclose(fd, getattr(s, hi), rtol=1e-5, atol=1e-4, err_msg=f"d {lo}/dt")


def test_derivatives_match_finite_differences():
    """GIVEN a random degree-7 piecewise polynomial of 3 segments (random coefficients: no
    derivative is zero by accident)
    WHEN it is sampled inside segments (times near a break left out)
    THEN each derivative (vel to snap, yaw rate) is the central finite difference of the one
    below it."""
    traj = _random_poly(np.random.default_rng(1))
    ts = np.array([0.7, 1.3, 2.2, 3.0])
    ts = ts[np.all(np.abs(ts[:, None] - traj.breaks) > 1e-3, axis=1)]
    _fd_check(traj, ts)


def test_smooth_move_endpoints_at_rest_and_continuous():
    """GIVEN a smooth move between two distinct points over 3 s from t0 = 2 s, yawing 0.1 -> 1.2 rad
    WHEN it is sampled at its ends, half way and inside
    THEN it starts and ends at the points and yaws with velocity, acceleration and jerk zero
    (degree 7); half way it is at the midpoint at the peak speed 35/16 D/T (symmetric); and
    its derivatives are the finite differences of each other."""
    p0, p1 = np.array([0.2, -0.3, 1.0]), np.array([1.5, 0.4, 0.6])
    tr = smooth_move(p0, p1, t0=2.0, duration=3.0, yaw0=0.1, yaw1=1.2)
    for t, p, yaw in [(2.0, p0, 0.1), (5.0, p1, 1.2)]:
        s = tr.sample(t)
        np.testing.assert_allclose(s.pos, p, atol=1e-12)
        assert s.yaw == pytest.approx(yaw)
        for d in (s.vel, s.acc, s.jerk):      # degree 7: vel, acc, jerk zero at both ends
            np.testing.assert_allclose(d, 0.0, atol=1e-9)
    mid = tr.sample(3.5)                      # symmetric: half way, at peak speed 35/16 D/T
    np.testing.assert_allclose(mid.pos, (p0 + p1) / 2, atol=1e-12)
    np.testing.assert_allclose(mid.vel, 35 / 16 * (p1 - p0) / 3.0, rtol=1e-12)
    _fd_check(tr, np.array([2.4, 3.1, 4.7]))


def test_holds_beyond_the_ends():
    """GIVEN a smooth move over [1, 3] s to (1, 2, 3), yawing to 0.5 rad
    WHEN it is sampled before its start (-5 s, just before 1 s) and after its end (just after
    3 s, 1000 s)
    THEN it holds its end points there, with every derivative exactly zero."""
    tr = smooth_move([0, 0, 0], [1, 2, 3], t0=1.0, duration=2.0, yaw1=0.5)
    before, after = tr.sample(np.array([-5.0, 0.999])), tr.sample(np.array([3.001, 1e3]))
    np.testing.assert_allclose(before.pos, 0.0, atol=1e-12)
    np.testing.assert_allclose(after.pos, [[1, 2, 3]] * 2, atol=1e-9)
    np.testing.assert_allclose(after.yaw, 0.5)
    for s in (before, after):
        for d in (s.vel, s.acc, s.jerk, s.snap, s.yaw_rate):
            assert np.all(d == 0.0)


def test_sequence_is_continuous_at_joins_and_fills_gaps():
    """GIVEN a take-off, a gap of 1 s, a move and a landing put in sequence
    WHEN the sequence is sampled at its joins, in the gap and after its end
    THEN position to jerk are continuous across each join (one-sided limits agree), the gap is
    filled with a hold at the take-off's end, the landing ends 5 cm below the floor (so the
    vehicle settles on it), and the take-off's duration follows from its speed limit (peak 0.5 m/s)."""
    up = take_off([0.5, 0.5, 0.02], 1.0, t0=0.0)
    move = smooth_move([0.5, 0.5, 1.0], [1.5, 0.5, 1.0], t0=up.t_end + 1.0, duration=2.0)
    down = land([1.5, 0.5, 1.0], t0=move.t_end, floor_z=0.0, below=0.05)
    tr = sequence(up, move, down)
    for tb in tr.breaks[1:-1]:
        a, b = tr.sample(tb - 1e-9), tr.sample(tb + 1e-9)
        for f in ("pos", "vel", "acc", "jerk"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-6)
    np.testing.assert_allclose(tr.sample(up.t_end + 0.5).pos, [0.5, 0.5, 1.0], atol=1e-12)
    # and landing ends below the floor so the vehicle settles on it
    np.testing.assert_allclose(tr.sample(tr.t_end + 1).pos, [1.5, 0.5, -0.05], atol=1e-12)
    # take-off duration from the speed limit: peak 0.5 m/s
    v = np.linalg.norm(up.sample(np.linspace(0, up.t_end, 201)).vel, axis=1)
    assert v.max() == pytest.approx(0.5, rel=1e-3)


def test_step_and_hold():
    """GIVEN a step from (0, 0, 1) to (0.3, 0, 1) at 2 s and a hold at (1, 2, 3), yaw 0.4 rad
    WHEN they are sampled
    THEN the step is at its start before 2 s and at its end from 2 s on; the hold is a
    Trajectory at its point and yaw, at rest."""
    st = step([0, 0, 1], [0.3, 0, 1], t_step=2.0)
    np.testing.assert_allclose(st.sample(np.array([1.99, 2.0, 5.0])).pos, [[0, 0, 1], [0.3, 0, 1], [0.3, 0, 1]])
    h = hold([1, 2, 3], yaw=0.4)
    assert isinstance(h, Trajectory)
    s = h.sample(10.0)
    np.testing.assert_allclose(s.pos, [1, 2, 3])
    assert s.yaw == pytest.approx(0.4) and np.all(s.vel == 0)


class _Circle:
    """A Trajectory that is not a PiecewisePolynomial (the batch's slow path)."""
    duration = 10.0

    def sample(self, t):
        c, s = np.cos(t), np.sin(t)
        z = 0.0 * t
        return FlatState(np.array([c, s, 1 + z]), np.array([-s, c, z]), np.array([-c, -s, z]),
                         np.array([s, -c, z]), np.array([c, s, z]), t, 1.0 + z)


def test_batch_matches_single_samples():
    """GIVEN trajectories of different segment counts and degrees (padding must not leak), a hold,
    a step and a circle that is not a piecewise polynomial (the batch's slow path)
    WHEN the batch is sampled at times before, inside and after them, then one vehicle's
    trajectory is replaced
    THEN every row of every flat output equals that trajectory sampled alone (1e-10), and after
    the replacement only that vehicle's row changes."""
    rng = np.random.default_rng(7)
    trajs = [_random_poly(rng, S=3, D=7), hold([1, 2, 3], 0.3), _Circle(), _random_poly(rng, S=1, D=4),
             step([0, 0, 1], [1, 0, 1], 1.0)]
    batch = ReferenceBatch(trajs)
    for t in [-1.0, 0.5, 0.9, 1.0, 1.7, 2.6, 4.0, 9.0]:
        got = batch.sample(t)
        for i, tr in enumerate(trajs):
            want = tr.sample(t)
            for f in ("pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate"):
                np.testing.assert_allclose(getattr(got, f)[i], getattr(want, f), atol=1e-10,
                                           err_msg=f"vehicle {i} {f} t={t}")
    # one vehicle's trajectory replaced: only its row changes
    before = batch.sample(1.2)
    batch.set(1, hold([-1, -1, 1]))
    after = batch.sample(1.2)
    np.testing.assert_allclose(after.pos[1], [-1, -1, 1])
    np.testing.assert_allclose(np.delete(after.pos, 1, 0), np.delete(before.pos, 1, 0))


def test_batch_shapes():
    """GIVEN a batch of 100 smooth moves
    WHEN it is sampled at one time
    THEN positions are (100, 3) and yaws (100,)."""
    batch = ReferenceBatch([smooth_move([0, 0, 0], [i, 0, 1], 0, 2) for i in range(100)])
    s = batch.sample(1.0)
    assert s.pos.shape == (100, 3) and s.yaw.shape == (100,)


def test_sample_kept_gives_the_same_references_into_two_tables_by_turns():
    """GIVEN a batch of moving references
    WHEN it is sampled kept (a group node's tick) at three times, and fresh at the same times
    THEN each kept sample equals the fresh one, the first still holds its values after the
    second call, and the third call reuses the first one's table (no allocation a tick)."""
    batch = ReferenceBatch([smooth_move([0, 0, 0], [i, 1, 1], 0, 2, 0.5 * i) for i in range(7)])
    a, b = batch.sample_kept(0.3), batch.sample_kept(0.9)
    for got, t in ((a, 0.3), (b, 0.9)):
        want = batch.sample(t)
        for f in ("pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate"):
            np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f"{f} t={t}")
    c = batch.sample_kept(1.5)
    assert c is a and c.table is a.table and b is not a
    np.testing.assert_array_equal(c.pos, batch.sample(1.5).pos)
