"""Min-snap QP (eq. 12) against an independent optimum and on its sampled derivatives."""
import numpy as np
import pytest

from microswarm.planner.errors import PlanInfeasible
from microswarm.planner.minsnap import allocate_times, assemble, min_snap, refine_times


def _kkt_cost(times, pts, **kw):
    """Closed form of the equality-constrained QP: [2P A^T; A 0] [x; nu] = [0; b]."""
    qp = assemble(times, {0: pts}, **kw)
    P, A, b = qp["P"].toarray(), qp["A"][: qp["n_eq"]].toarray(), qp["l"][: qp["n_eq"]]
    K = np.block([[2 * P, A.T], [A, np.zeros((len(b), len(b)))]])
    x = np.linalg.lstsq(K, np.r_[np.zeros(len(P)), b], rcond=None)[0][: len(P)]
    return x @ P @ x


def _quadrature_cost(sp, k):
    """Integral of the squared k-th derivative by Gauss-Legendre on each segment: checks P too."""
    u, w = np.polynomial.legendre.leggauss(20)
    total = 0.0
    for t0, t1 in zip(sp.breaks[:-1], sp.breaks[1:]):
        ts = t0 + (u + 1) / 2 * (t1 - t0)
        total += (w * (sp.eval(ts, k) ** 2).sum(axis=1)).sum() * (t1 - t0) / 2
    return total


@pytest.mark.parametrize("seed,n,k_r,degree", [(0, 4, 4, 7), (1, 7, 4, 9), (2, 5, 3, 7), (3, 3, 2, 8), (4, 6, 1, 7)])
def test_cost_matches_kkt_and_quadrature(seed, n, k_r, degree):
    """GIVEN random waypoints (n + 1 in a 4 m cube, seeded) at times from allocate_times,
    over a grid of derivative orders k_r = 1..4 and degrees 7..9 (more coefficients than
    constraints, so a solver that only satisfies the constraints and ignores P, the bug of
    one rotorpy minsnap.py, lands elsewhere; a P built for the wrong k_r or degree is
    caught by the quadrature)
    WHEN min_snap solves the QP of eq. 12 with OSQP
    THEN its reported cost equals the optimum of the equality-constrained QP solved in closed
    form (the KKT system [2P A^T; A 0], same P and A from assemble), rel 1e-6, and equals the
    integral of the squared k_r-th derivative of the returned spline by 20-point
    Gauss-Legendre quadrature per segment (an independent check of P itself), rel 1e-6."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-2, 2, (n + 1, 3))
    t = allocate_times(pts, 1.0, 2.0)
    sp = min_snap(t, pts, derivative=k_r, degree=degree)
    ref = _kkt_cost(t, pts, derivative=k_r, degree=degree)
    assert sp.cost == pytest.approx(ref, rel=1e-6)
    assert _quadrature_cost(sp, k_r) == pytest.approx(sp.cost, rel=1e-6)


def test_continuity_and_boundaries_on_samples():
    """GIVEN six random waypoints (seed 7) at allocated times, defaults k_r = 4, degree 7
    (continuity imposed up to order 4, rest boundaries on derivatives 1..3)
    WHEN min_snap solves and the spline is evaluated at and either side of the breaks
    THEN it passes through every waypoint (1e-8), derivatives 1..3 vanish at both ends
    (1e-7), and derivatives 0..6 are continuous at the interior waypoints (jump within
    1e-5 x max(1, largest |value|)): orders 5 and 6 are not imposed but follow from optimality
    (the natural conditions of eq. 12), so a spline that is not the optimum fails there."""
    rng = np.random.default_rng(7)
    pts = rng.uniform(-2, 2, (6, 3))
    t = allocate_times(pts, 1.0, 2.0)
    sp = min_snap(t, pts)
    assert np.allclose(sp.eval(t, 0), pts, atol=1e-8)
    for k in range(1, 4):                                     # at rest at both ends
        assert np.allclose(sp.eval(t[[0, -1]], k), 0, atol=1e-7)
    eps = 1e-9
    for k in range(7):   # C^4 imposed, C^5 and C^6 follow from optimality (natural conditions)
        jump = np.abs(sp.eval(t[1:-1] - eps, k) - sp.eval(t[1:-1] + eps, k)).max()
        assert jump < 1e-5 * max(1.0, np.abs(sp.eval(t, k)).max()), k


def test_free_end_and_yaw_dimension():
    """GIVEN a one-dimensional (yaw-like) path 0 -> 1 -> 0.5 over [0, 2] s with end="free"
    WHEN min_snap solves
    THEN the end velocity is left to the optimiser (not 0: with rest boundaries it would be)
    and the coefficients have one output dimension."""
    sp = min_snap([0, 1, 2], np.array([[0.0], [1.0], [0.5]]), end="free")
    assert sp.eval([2.0], 1)[0, 0] != pytest.approx(0.0, abs=1e-3)
    assert sp.a.shape[-1] == 1


def test_corridor_active_and_costlier():
    """GIVEN a path (0, 0) -> (1, 1) -> (2, 0) at z = 1 and a corridor box on the first
    segment capping y in [-0.05, 0.8] at its n_k = 5 interior sample times (the
    unconstrained path reaches y = 0.89 at the last of them, so the box is active; the
    second box is loose)
    WHEN min_snap solves with and without the corridor
    THEN the corridor plan costs more than the free one (it was active) and its y at the
    five sample times of segment 0 stays at or below 0.8 (1e-6)."""
    pts = np.array([[0, 0, 1.0], [1, 1, 1.0], [2, 0, 1.0]])
    free = min_snap([0, 2, 4], pts)
    box = [(np.array([-1, -1, 0.95]), np.array([3, 3, 1.05]))] * 2
    box[0] = (np.array([-1, -0.05, 0.95]), np.array([3, 0.8, 1.05]))
    tight = min_snap([0, 2, 4], pts, corridor=box, n_k=5)
    assert tight.cost > free.cost
    ts = np.linspace(0, 2, 7)[1:-1]
    assert tight.eval(ts)[:, 1].max() <= 0.8 + 1e-6


def test_infeasible_corridor_raises_typed_error():
    """GIVEN a corridor box at [5, 6]^3, far from the path (0, 0, 1) -> (2, 0, 1) it must hold
    WHEN min_snap solves
    THEN it raises PlanInfeasible carrying OSQP's status, which says infeasible (not a
    silently returned spline)."""
    pts = np.array([[0, 0, 1.0], [2, 0, 1.0]])
    box = [(np.array([5, 5, 5.0]), np.array([6, 6, 6.0]))]
    with pytest.raises(PlanInfeasible) as e:
        min_snap([0, 3], pts, corridor=box)
    assert "infeasible" in e.value.status


def test_refine_times_lowers_penalised_cost():
    """GIVEN three waypoints split badly in time (2 s for 0.2 m, then 2 s for 2.8 m) and a
    time weight of 1
    WHEN refine_times optimises the segment times
    THEN the penalised cost (eq. 12 cost + weight x total time) of its result is strictly
    below that of the given times."""
    pts = np.array([[0, 0, 1.0], [0.2, 0, 1.0], [3, 0, 1.0]])
    t = np.array([0, 2.0, 4.0])                               # badly split: 0.2 m vs 2.8 m
    w = 1.0
    t2, sp = refine_times(t, pts, w)
    assert sp.cost + w * (t2[-1] - t2[0]) < min_snap(t, pts).cost + w * (t[-1] - t[0])
