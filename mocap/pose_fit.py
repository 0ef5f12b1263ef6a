"""Marker-based 6-D pose fit of many vehicles per frame (paper 6.1: the Vicon node fits a pose
to each subject's markers).

Each vehicle carries a marker pattern ``B (m, 3)``, body FLU [m] (origin at the vehicle's
reference point).  A frame is an unlabelled cloud ``X (k, 3)``, world ENU [m]: the markers of
every vehicle (some occluded) plus ghosts.  Per frame, for the vehicles being tracked:

1. **Predict** each vehicle's pose to the frame time from its last two accepted fits
   (constant velocity and constant rotation rate), and from it its markers' positions.
2. **Assign** cloud points to predicted markers *globally across all vehicles*: a minimum
   total squared-distance bipartite matching (scipy's sparse LAPJV,
   ``scipy.sparse.csgraph.min_weight_full_bipartite_matching``, the sparse form of
   ``linear_sum_assignment``) over the pairs within the gate (k-d tree), each predicted
   marker also having a private "unassigned" column of cost ``gate^2``.  Identical patterns on
   neighbouring vehicles are told apart by their predicted poses alone (no labels), so 35 cm
   spacing works as long as the prediction error stays well under the gap between
   neighbours' markers (~25 cm for 10 cm patterns).
3. **Fit** a rigid transform to each vehicle's assigned markers by weighted least squares
   (Kabsch/Umeyama without scale), batched over vehicles as one numpy SVD of (n, 3, 3);
   checked against ``scipy.spatial.transform.Rotation.align_vectors`` in the tests.
4. **Reject outliers**: while a vehicle's worst residual exceeds ``resid_gate`` (a ghost
   that took an occluded marker's place) and more than ``min_markers`` remain, that marker
   is dropped and the vehicle refitted (one wrong point spreads its error over the others,
   so markers are dropped one at a time, worst first).  The fit quality is the
   RMS residual [m] over the markers used and their count.
5. **Check**: fewer than ``min_markers`` markers, an RMS above ``rms_max``, a position step
   from the last accepted pose beyond ``v_max dt + margin_m`` or a rotation beyond
   ``w_max dt + margin_rad`` reject the vehicle's fit for this frame: counted in
   :attr:`PoseFitter.stats`, the vehicle left out of the frame's output, its state unchanged.

Initialisation: :meth:`PoseFitter.init_known` (e.g. the configured start positions, yaw 0),
or :meth:`PoseFitter.search`, a brute-force search over the point triples near a given
position whose distances match the pattern's (for an isolated vehicle).  A vehicle with no
accepted fit for ``reacquire_after`` [s] is searched for near its last position each frame.
"""
from __future__ import annotations

import dataclasses
import itertools

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from microswarm.rotations import exp_so3, rot_to_quat
from microswarm.rotations import _QI, _QJ, _QUAT_TO_R9

# The 75 g airframe's default pattern, body FLU [m]: four markers on the arms and the top,
# about 10 cm across (x 9.6 cm, y 7.1 cm).  Asymmetric on purpose: its six pairwise
# distances (4.9 to 9.9 cm) all differ by >= 9 mm, so no rotation maps the pattern onto
# itself and the brute-force search finds one triple match only.
DEFAULT_PATTERN = np.array([
    [0.058, 0.009, 0.012],
    [-0.024, 0.041, 0.014],
    [-0.038, -0.015, 0.012],
    [0.005, -0.030, 0.029],
])

OK, UNTRACKED, TOO_FEW, RESIDUAL, JUMP, FLIP = range(6)
STATUS_NAMES = ("ok", "untracked", "too_few_markers", "residual", "jump", "flip")


@dataclasses.dataclass
class FitResult:
    """One frame's fit, row i = vehicle i.  ``valid`` rows passed every check; the others are
    NaN in ``pos``/``quat`` and say why in ``status`` (STATUS_NAMES).  ``rms`` [m] and ``used``
    (markers) are the fit quality (NaN / 0 where no fit was made)."""

    t_sample: float
    pos: np.ndarray     # (n, 3) world ENU [m]
    quat: np.ndarray    # (n, 4) [w, x, y, z] body FLU -> world ENU
    valid: np.ndarray   # (n,) bool
    status: np.ndarray  # (n,) int
    rms: np.ndarray     # (n,) [m]
    used: np.ndarray    # (n,) int
    ghosts: int         # cloud points assigned to no vehicle


def kabsch(body, world, w):
    """Batched weighted rigid fit: rotations R (n, 3, 3) and translations p (n, 3) minimising
    sum_j w_j |R b_j + p - x_j|^2 per vehicle.  body (n, m, 3) [m], world (n, m, 3) [m] (rows of
    zero weight may hold anything finite), w (n, m) >= 0 with at least 3 non-collinear
    positive-weight rows per vehicle for a unique R.  (:func:`kabsch_q`, without the quaternion.)"""
    r, p, _ = kabsch_q(body, world, w)
    return r, p


# the 16 cofactor minors of a 4x4 matrix: minor (i, j) drops row j and column i (adjugate
# entry (i, j)), as row / column index arrays (4, 4, 3, 1) and (4, 4, 1, 3), and their signs
_KEEP = np.array([[k for k in range(4) if k != i] for i in range(4)])
_MIN_ROWS = np.broadcast_to(_KEEP[None, :, :, None], (4, 4, 3, 1))
_MIN_COLS = np.broadcast_to(_KEEP[:, None, None, :], (4, 4, 1, 3))
_MIN_SIGN = (-1.0) ** np.add.outer(np.arange(4), np.arange(4))
# Horn's N(H).reshape(16) = H.reshape(9) @ _H_TO_N, H = [[sxx, sxy, sxz], [syx, syy, syz], [szx, szy, szz]]:
# N = [[sxx+syy+szz, syz-szy, szx-sxz, sxy-syx], [syz-szy, sxx-syy-szz, sxy+syx, szx+sxz],
#      [szx-sxz, sxy+syx, syy-sxx-szz, syz+szy], [sxy-syx, szx+sxz, syz+szy, szz-sxx-syy]]
_H_TO_N = np.zeros((9, 16))
for _k, _terms in enumerate([
        "+xx+yy+zz", "+yz-zy", "+zx-xz", "+xy-yx", "+yz-zy", "+xx-yy-zz", "+xy+yx", "+zx+xz",
        "+zx-xz", "+xy+yx", "+yy-xx-zz", "+yz+zy", "+xy-yx", "+zx+xz", "+yz+zy", "+zz-xx-yy"]):
    for _sg, _a, _b in zip(_terms[0::3], _terms[1::3], _terms[2::3]):
        _H_TO_N["xyz".index(_a) * 3 + "xyz".index(_b), _k] = 1.0 if _sg == "+" else -1.0


def _det3(a):
    """Determinants of (..., 3, 3) matrices, closed form."""
    return (a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
            - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
            + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]))


def kabsch_q(body, world, w):
    """:func:`kabsch` plus the rotations as unit quaternions q (n, 4) [w, x, y, z], w >= 0.

    Horn's closed form instead of a per-vehicle SVD (the same optimum, the best *proper*
    rotation, as Kabsch with the det sign fix): with H = sum w (b - cb)(x - cx)^T, the optimal
    q is the eigenvector of the largest eigenvalue of Horn's symmetric traceless 4x4 matrix N(H).
    That eigenvalue is the largest root of N's characteristic polynomial
    l^4 - 2|H|^2 l^2 - 8 det(H) l + det(N) (all roots real), found by Newton's method from the
    upper bound sqrt(G_b G_x) (Cauchy-Schwarz; Theobald's QCP), which converges monotonically
    from above; the eigenvector is the largest column of adj(N - l I).  Vehicles where that
    breaks down (degenerate geometry: no well separated largest root) fall back to the SVD."""
    n = len(w)
    ws = w.sum(axis=1, keepdims=True)
    ws = np.where(ws > 0, ws, 1.0)
    cb = np.einsum("nm,nmi->ni", w, body) / ws
    cx = np.einsum("nm,nmi->ni", w, world) / ws
    db, dx = body - cb[:, None], world - cx[:, None]
    wdb = db * w[:, :, None]
    h = wdb.transpose(0, 2, 1) @ dx
    hf = h.reshape(n, 9)
    nm = (hf @ _H_TO_N).reshape(n, 4, 4)
    c2 = -2.0 * np.einsum("ni,ni->n", hf, hf)
    c1 = -8.0 * _det3(h)
    c0 = np.linalg.det(nm)
    gb = np.einsum("nmi,nmi->n", wdb, db)
    gx = np.einsum("nmi,nmi->n", dx * w[:, :, None], dx)
    lam = np.sqrt(gb * gx)
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(50):
            l2 = lam * lam
            step = (((l2 + c2) * l2 + c1 * lam + c0) / ((4.0 * l2 + 2.0 * c2) * lam + c1))
            lam -= step
            if not (np.abs(step) > 1e-15 * lam).any():   # NaN (degenerate) rows stop too
                break
    a = nm - lam[:, None, None] * np.eye(4)
    adj = _MIN_SIGN * _det3(a[:, _MIN_ROWS, _MIN_COLS])          # (n, 4, 4) adjugate, columns ~ q
    cn = np.einsum("nij,nij->nj", adj, adj)
    best = np.argmax(cn, axis=1)
    q = adj[np.arange(n), :, best]
    qn = np.sqrt(cn[np.arange(n), best])
    # a well separated root gives |adj| = prod over the others |l - l_k| ~ |H|^3
    scale = np.maximum(gb * gx, 1e-300) ** 1.5
    bad = ~(np.isfinite(qn) & (qn > 1e-6 * scale) & np.isfinite(lam))
    q = q / np.where(bad, 1.0, qn)[:, None]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q[bad] = (1.0, 0.0, 0.0, 0.0)
    r = ((q[:, _QI] * q[:, _QJ]) @ _QUAT_TO_R9).reshape(n, 3, 3)
    if bad.any():
        r[bad] = kabsch_svd(body[bad], world[bad], w[bad])[0]
        q[bad] = rot_to_quat(r[bad])
    return r, cx - np.einsum("nij,nj->ni", r, cb), q


def kabsch_svd(body, world, w):
    """Batched weighted rigid fit: rotations R (n, 3, 3) and translations p (n, 3) minimising
    sum_j w_j |R b_j + p - x_j|^2 per vehicle.  body (n, m, 3) [m], world (n, m, 3) [m] (rows of
    zero weight may hold anything finite), w (n, m) >= 0 with at least 3 non-collinear
    positive-weight rows per vehicle for a unique R."""
    ws = w.sum(axis=1, keepdims=True)
    ws = np.where(ws > 0, ws, 1.0)
    cb = np.einsum("nm,nmi->ni", w, body) / ws
    cx = np.einsum("nm,nmi->ni", w, world) / ws
    h = ((body - cb[:, None]) * w[:, :, None]).transpose(0, 2, 1) @ (world - cx[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.transpose(0, 2, 1) @ u.transpose(0, 2, 1)))
    d = np.where(d == 0, 1.0, d)
    vt[:, 2, :] *= d[:, None]                              # the proper rotation (det +1)
    r = vt.transpose(0, 2, 1) @ u.transpose(0, 2, 1)       # R = V diag(1, 1, d) U^T
    return r, cx - np.einsum("nij,nj->ni", r, cb)


def log_so3(r):
    """Rotation vectors [rad] (n, 3) of rotation matrices (n, 3, 3), as
    ``Rotation.from_matrix(r).as_rotvec()`` (angle in [0, pi]) but closed-form: with
    tr = trace and v = vee(r - r^T) = 2 sin(a) axis, [1 + tr, v] is 4 w q (Shepperd's w-pivot),
    so the rotation vector is 2 atan2(|v|, 1 + tr) v / |v|.  That pivot is well conditioned
    for angles below ~140 deg (1 + tr > 0.5); the rare larger angles go to scipy."""
    a = 1.0 + r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    v = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], 1)
    s = np.sqrt(np.einsum("ni,ni->n", v, v))
    big = a <= 0.5
    a_safe = np.where(big, 1.0, a)
    f = np.where(s > 0, 2.0 * np.arctan2(s, a_safe) / np.where(s > 0, s, 1.0), 2.0 / a_safe)
    out = f[:, None] * v
    if big.any():
        out[big] = Rotation.from_matrix(r[big]).as_rotvec()
    return out


def rotation_angle(ra, rb):
    """Angle [rad] of the rotation between (n, 3, 3) rotation stacks ra and rb."""
    c = (np.einsum("nij,nij->n", ra, rb) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


class PoseFitter:
    """Tracks n vehicles' poses from unlabelled marker clouds (module docstring).

    ``patterns``: (m, 3) one pattern for every vehicle, or (n, m, 3), body FLU [m].
    ``gate`` [m]: a cloud point may be assigned to a predicted marker no farther than this,
    plus ``gate_growth`` [m/s] times the time since the vehicle's last accepted fit, at most
    ``gate_max`` [m].  ``resid_gate`` [m]: outlier residual.  ``rms_max`` [m]: fit refused
    above it.  ``v_max`` [m/s], ``w_max`` [rad/s], ``margin_m`` [m], ``margin_rad`` [rad]:
    the physical plausibility limits.  Defaults: a 75 g quadrotor flies below 5 m/s and its
    gyro saturates at 2000 deg/s = 35 rad/s (airframe gyro_range).
    """

    def __init__(self, n: int, patterns=DEFAULT_PATTERN, *, gate: float = 0.03, gate_growth: float = 0.5,
                 gate_max: float = 0.10, resid_gate: float = 0.005, rms_max: float = 0.003,
                 min_markers: int = 3, v_max: float = 5.0, w_max: float = 35.0, margin_m: float = 0.01,
                 margin_rad: float = 0.1, reacquire_after: float = 0.2, search_radius: float = 0.15):
        pat = np.asarray(patterns, float)
        self.n = int(n)
        self.body = np.broadcast_to(pat, (self.n,) + pat.shape[-2:]).copy() if pat.ndim == 2 else pat.copy()
        if self.body.shape[0] != self.n or self.body.shape[2] != 3 or self.body.shape[1] < 3:
            raise ValueError(f"patterns must be (m, 3) or ({n}, m, 3) with m >= 3, not {pat.shape}")
        self.m = self.body.shape[1]
        self.gate, self.gate_growth, self.gate_max = gate, gate_growth, gate_max
        self.resid_gate, self.rms_max, self.min_markers = resid_gate, rms_max, min_markers
        self.v_max, self.w_max, self.margin_m, self.margin_rad = v_max, w_max, margin_m, margin_rad
        self.reacquire_after, self.search_radius = reacquire_after, search_radius
        self.tracked = np.zeros(self.n, bool)
        self.t = np.full(self.n, -np.inf)           # time of the last accepted fit [s]
        self.pos = np.zeros((self.n, 3))            # last accepted pose, world ENU [m]
        self.R = np.tile(np.eye(3), (self.n, 1, 1))
        self.vel = np.zeros((self.n, 3))            # from the last two accepted fits [m/s]
        self.omega = np.zeros((self.n, 3))          # world-frame rotation rate, same [rad/s]
        self.stats = dict(frames=0, fits=0, rejected=0, **{k: 0 for k in STATUS_NAMES[2:]},
                          outliers=0, ghosts=0, reacquired=0)

    # -- initialisation -------------------------------------------------------------------
    def init_known(self, idx, pos, R=None, t: float = -np.inf) -> None:
        """Start tracking vehicles idx at known poses: pos (k, 3) world ENU [m], R (k, 3, 3)
        body-to-world (default level, yaw 0), as of flight time t [s] (default: no time, so
        the first fit's step is not checked against v_max)."""
        idx = np.atleast_1d(np.asarray(idx, np.intp))
        self.pos[idx] = np.asarray(pos, float).reshape(-1, 3)
        self.R[idx] = np.eye(3) if R is None else np.asarray(R, float).reshape(-1, 3, 3)
        self.vel[idx] = self.omega[idx] = 0.0
        self.t[idx] = t
        self.tracked[idx] = True

    def search(self, i: int, cloud, near, radius: float | None = None, tol: float = 0.003):
        """Brute-force pose of vehicle i from the points of cloud (k, 3) [m] within radius [m]
        (default search_radius) of near (3,) [m]: every ordered point triple whose pairwise
        distances match those of a triple of the pattern within tol [m] is fitted, and the
        pose that explains most points (then the lowest RMS) wins.  Returns (R, p, used) or
        None.  Meant for an isolated vehicle (another identical pattern within radius makes
        the answer ambiguous).  Does not change the tracker."""
        x = np.asarray(cloud, float)
        x = x[np.isfinite(x).all(axis=1)]
        cand = x[np.linalg.norm(x - np.asarray(near, float), axis=1) <= (radius or self.search_radius)]
        if len(cand) < 3:
            return None
        body = self.body[i]
        dc = np.linalg.norm(cand[:, None] - cand[None], axis=2)
        db = np.linalg.norm(body[:, None] - body[None], axis=2)
        best = None
        for tri in itertools.combinations(range(self.m), 3):
            a, b, c = tri
            for p in itertools.permutations(range(len(cand)), 3):
                if (abs(dc[p[0], p[1]] - db[a, b]) > tol or abs(dc[p[0], p[2]] - db[a, c]) > tol
                        or abs(dc[p[1], p[2]] - db[b, c]) > tol):
                    continue
                r, t = kabsch(body[list(tri)][None], cand[list(p)][None], np.ones((1, 3)))
                pred = body @ r[0].T + t[0]
                d = np.linalg.norm(pred[:, None] - cand[None], axis=2).min(axis=1)
                inl = d <= self.resid_gate
                if inl.sum() < self.min_markers:
                    continue
                score = (int(inl.sum()), -float(np.sqrt(np.mean(d[inl] ** 2))))
                if best is None or score > best[0]:
                    best = (score, r[0], t[0])
        if best is None:
            return None
        return best[1], best[2], best[0][0]

    # -- per frame ------------------------------------------------------------------------
    def fit(self, t: float, cloud) -> FitResult:
        """Fit every tracked vehicle to the cloud (k, 3) world ENU [m] sampled at flight time
        t [s] (non-finite rows are ignored); accepted fits update the tracker.  Does not
        block; one vectorised pass over the vehicles (plus a search for each lost one)."""
        x = np.asarray(cloud, float).reshape(-1, 3)
        x = x[np.isfinite(x).all(axis=1)]
        n, m = self.n, self.m
        self.stats["frames"] += 1
        status = np.full(n, UNTRACKED)
        rms, used = np.full(n, np.nan), np.zeros(n, int)
        pos_out, quat_out = np.full((n, 3), np.nan), np.full((n, 4), np.nan)
        active = np.flatnonzero(self.tracked)
        taken = np.zeros(len(x), bool)
        if len(active) and len(x):
            # 1. predict (a vehicle without a time yet is predicted where it was put)
            dt = np.where(np.isfinite(self.t[active]), t - self.t[active], 0.0)
            dtc = np.clip(dt, 0.0, 0.1)[:, None]
            p_pred = self.pos[active] + dtc * self.vel[active]
            r_pred = exp_so3(dtc * self.omega[active]) @ self.R[active]
            markers = np.einsum("aij,amj->ami", r_pred, self.body[active]) + p_pred[:, None]
            gate = np.minimum(self.gate + self.gate_growth * np.maximum(dt, 0.0), self.gate_max)
            # 2. global assignment
            sel = self._assign(markers.reshape(-1, 3), np.repeat(gate, m), x)
            w = (sel >= 0).reshape(-1, m).astype(float)
            taken[sel[sel >= 0]] = True
            obs = x[np.maximum(sel, 0)].reshape(-1, m, 3)
            # 3-4. fit, drop outliers, fit again
            body = self.body[active]
            r, p, q = self._fit_once(body, obs, w)
            res = np.linalg.norm(np.einsum("aij,amj->ami", r, body) + p[:, None] - obs, axis=2)
            for _ in range(m - self.min_markers):   # drop the worst marker while it is an outlier
                worst = np.argmax(np.where(w > 0, res, -1.0), axis=1)
                v = np.flatnonzero(res[np.arange(len(w)), worst] * w[np.arange(len(w)), worst] > self.resid_gate)
                if len(v) == 0:
                    break
                self.stats["outliers"] += len(v)
                taken[sel.reshape(-1, m)[v, worst[v]]] = False
                w[v, worst[v]] = 0.0
                r[v], p[v], q[v] = self._fit_once(body[v], obs[v], w[v])
                res[v] = np.linalg.norm(np.einsum("aij,amj->ami", r[v], body[v]) + p[v, None] - obs[v], axis=2)
            k = w.sum(axis=1).astype(int)
            e = np.sqrt((w * res**2).sum(axis=1) / np.maximum(k, 1))
            # 5. checks
            st = np.full(len(active), OK)
            known = np.isfinite(self.t[active])
            step = np.linalg.norm(p - self.pos[active], axis=1)
            turn = rotation_angle(r, self.R[active])
            dtp = np.maximum(dt, 0.0)
            st[known & (turn > self.w_max * dtp + self.margin_rad)] = FLIP
            st[known & (step > self.v_max * dtp + self.margin_m)] = JUMP
            st[e > self.rms_max] = RESIDUAL
            st[k < self.min_markers] = TOO_FEW
            status[active], rms[active], used[active] = st, np.where(k > 0, e, np.nan), k
            ok = st == OK
            self._accept(active[ok], t, r[ok], p[ok])
            pos_out[active[ok]], quat_out[active[ok]] = p[ok], q[ok]
            for code in (TOO_FEW, RESIDUAL, JUMP, FLIP):
                self.stats[STATUS_NAMES[code]] += int((st == code).sum())
            self.stats["rejected"] += int((~ok).sum())
            self.stats["fits"] += int(ok.sum())
        # lost for long: search near the last position among the points nobody took
        lost = np.flatnonzero(self.tracked & (status != OK) & (t - self.t > self.reacquire_after)
                              & np.isfinite(self.t))
        for i in lost:
            found = self.search(i, x[~taken], self.pos[i])
            if found is not None:
                r, p, k = found
                self.init_known([i], p[None], r[None], t)
                status[i], used[i], rms[i] = OK, k, np.nan
                pos_out[i], quat_out[i] = p, rot_to_quat(r[None])[0]
                self.stats["reacquired"] += 1
        ghosts = int(len(x) - taken.sum())
        self.stats["ghosts"] += ghosts
        return FitResult(t, pos_out, quat_out, status == OK, status, rms, used, ghosts)

    def _fit_once(self, body, obs, w):
        """Kabsch (R, p, quaternion) where at least 3 markers are weighted; identity elsewhere
        (rejected later)."""
        enough = w.sum(axis=1) >= 3
        r = np.tile(np.eye(3), (len(w), 1, 1))
        p = np.zeros((len(w), 3))
        q = np.zeros((len(w), 4))
        q[:, 0] = 1.0
        if enough.all():
            return kabsch_q(body, obs, w)
        if enough.any():
            r[enough], p[enough], q[enough] = kabsch_q(body[enough], obs[enough], w[enough])
        return r, p, q

    @staticmethod
    def _assign(pred, gate, x):
        """Cloud row assigned to each predicted marker (N,), -1 for none: minimum total squared
        distance (for a complete matching invariant to a common translation, so a prediction
        error shifting the whole pattern cannot permute it), pairs within gate (N,) [m] only,
        each marker free to stay unassigned at cost gate^2.  A marker with one point in its gate that no other marker's gate holds is
        a component of its own and is matched directly (exactly what the matching would
        do); only the contested rest goes to the sparse LAPJV."""
        big, nx = len(pred), len(x)
        kq = min(8, nx)
        d, j = cKDTree(x, balanced_tree=False, compact_nodes=False).query(pred, k=kq, distance_upper_bound=float(gate.max()))
        d, j = d.reshape(big, kq), j.reshape(big, kq)
        ok = np.isfinite(d) & (d <= gate[:, None])
        out = np.full(big, -1)
        claims = np.bincount(j[ok], minlength=nx)
        single = ok.sum(axis=1) == 1
        sole = single & ok[:, 0] & (claims[np.minimum(j[:, 0], nx - 1)] == 1)
        out[sole] = j[sole, 0]
        rest = ok.any(axis=1) & ~sole
        if rest.any():
            r_idx = np.flatnonzero(rest)
            okr, jr, dr = ok[r_idx], j[r_idx], d[r_idx]
            cols_used, cols = np.unique(jr[okr], return_inverse=True)
            k = len(r_idx)
            rows = np.concatenate([np.nonzero(okr)[0], np.arange(k)])
            cols = np.concatenate([cols, len(cols_used) + np.arange(k)])
            cost = np.concatenate([dr[okr]**2 + 1e-12, gate[r_idx]**2 + 1e-12])   # zeros would be no edge
            a = csr_matrix((cost, (rows, cols)), shape=(k, len(cols_used) + k))
            rr, cc = min_weight_full_bipartite_matching(a)
            hit = cc < len(cols_used)
            out[r_idx[rr[hit]]] = cols_used[cc[hit]]
        return out

    def _accept(self, idx, t, r, p) -> None:
        """Accepted fits: rates from the step since the previous accepted fit, then the pose."""
        if len(idx) == 0:
            return
        dt = t - self.t[idx]
        has = np.isfinite(dt) & (dt > 1e-6) & (dt < 0.1)
        if has.any():
            i = idx[has]
            self.vel[i] = (p[has] - self.pos[i]) / dt[has, None]
            rel = r[has] @ self.R[i].transpose(0, 2, 1)
            self.omega[i] = log_so3(rel) / dt[has, None]
        self.vel[idx[~has]] = self.omega[idx[~has]] = 0.0
        self.pos[idx], self.R[idx], self.t[idx] = p, r, t
