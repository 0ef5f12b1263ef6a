"""Marker-based pose fit (mocap/pose_fit.py) on simulated clouds (mocap/markers.py).

Errors are judged against the Cramer-Rao bound of a rigid fit with isotropic marker noise
sigma: small-rotation covariance sigma^2 (sum_j [c_j]x^T [c_j]x)^-1 with c_j the markers
about their centroid, position of the body origin sigma^2 / m I plus the rotation error's
lever arm from the centroid.
"""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from microswarm.rotations import exp_so3, hat, quat_to_rot
from microswarm.config import grid_layout
from microswarm.config import pattern_from_config
from microswarm.mocap.markers import MarkerCloudModel, MarkerMocapSource, MarkerNoise
from microswarm.mocap.pose_fit import (DEFAULT_PATTERN, FLIP, JUMP, TOO_FEW, PoseFitter, kabsch,
                                       rotation_angle)
from microswarm.errors import ConfigError

SIGMA = 0.4e-3     # [m] marker noise per axis


def crb(pattern, sigma):
    """(position RMS over 3 axes [m], attitude RMS angle [rad]) of an efficient rigid fit."""
    c = pattern - pattern.mean(axis=0)
    info = sum(hat(cj).T @ hat(cj) for cj in c) / sigma**2
    cov_th = np.linalg.inv(info)
    lever = hat(-pattern.mean(axis=0))                    # origin = centroid - R cbar
    cov_p = sigma**2 / len(pattern) * np.eye(3) + lever @ cov_th @ lever.T
    return np.sqrt(np.trace(cov_p)), np.sqrt(np.trace(cov_th))


def test_batched_kabsch_matches_scipy_align_vectors():
    """GIVEN noisy markers (1 mm) of 5 vehicles at attitudes about different, oblique axes (so a
    transposed R or a reflection cannot pass), offset randomly, one marker of one vehicle
    given zero weight
    WHEN the batched Kabsch fit is run on them
    THEN each vehicle's rotation equals scipy's Rotation.align_vectors on its weighted markers
    (to 1e-9), and every one is proper (det 1)."""
    rng = np.random.default_rng(0)
    r_true = exp_so3(rng.normal(size=(5, 3)))
    body = np.broadcast_to(DEFAULT_PATTERN, (5, 4, 3))
    world = np.einsum("nij,nmj->nmi", r_true, body) + rng.normal(size=(5, 1, 3)) + 1e-3 * rng.normal(size=(5, 4, 3))
    w = np.ones((5, 4))
    w[2, 1] = 0.0
    r, p = kabsch(body, world, w)
    for i in range(5):
        keep = w[i] > 0
        ref, _ = Rotation.align_vectors(world[i, keep] - world[i, keep].mean(0), body[i, keep] - body[i, keep].mean(0))
        assert np.allclose(r[i], ref.as_matrix(), atol=1e-9)
    assert np.allclose(np.linalg.det(r), 1.0)


def trajectory(t, starts, k):
    """Smooth flight of each vehicle: world ENU positions [m] and attitudes, up to 25 deg tilt
    and a full yaw turn over 4 s, different per vehicle."""
    n = len(starts)
    ph = np.arange(n)
    pos = starts + np.stack([0.05 * np.sin(1.5 * t + ph), 0.05 * np.cos(1.1 * t + ph), 0.03 * np.sin(2 * t + 0 * ph)], 1)
    rv = np.stack([0.4 * np.sin(2.0 * t + ph), 0.3 * np.cos(1.7 * t + ph), 1.5 * t + ph], 1)
    return pos, exp_so3(rv)


def test_swarm_of_identical_patterns_at_35_cm_with_noise_occlusion_and_ghosts():
    """GIVEN 25 vehicles with the same 4-marker pattern in the 35 cm grid, each tilting (up to
    25 deg) and turning, 0.4 mm marker noise, 8 % of markers occluded, 3 ghosts a frame (half
    of them within 4 cm of a vehicle) and label swaps; the fitter starts from the true first poses
    WHEN 3 s of frames at 100 Hz are fitted
    THEN every vehicle kept its own markers (max position error below 10 sigma: a fit near a
    neighbour would be off by cm), the position and attitude RMS are within 2x the Cramer-Rao
    bound of the pattern (occlusions make some fits 3-marker ones), over 95 % of fits are
    accepted (only those with too few markers refused: P(>= 2 of 4 occluded) = 3.4 %), no fit is
    refused as a jump or flip, and ghosts were dropped as outliers."""
    n = 25
    rng = np.random.default_rng(1)
    starts = np.array(grid_layout(n, 0.35)) + [0.0, 0.0, 1.0]
    noise = MarkerNoise(marker_std=SIGMA, occlusion_prob=0.08, ghost_rate=3.0, swap_prob=0.2)
    clouds = MarkerCloudModel(n, rng, DEFAULT_PATTERN, noise)
    fitter = PoseFitter(n)
    p0, r0 = trajectory(0.0, starts, 0)
    fitter.init_known(np.arange(n), p0, r0, 0.0)
    pe, ae, used = [], [], []
    for k in range(1, 301):                       # 3 s at 100 Hz
        t = 0.01 * k
        pos, R = trajectory(t, starts, k)
        res = fitter.fit(t, clouds.cloud(t, pos, R).points)
        v = res.valid
        pe.append(np.linalg.norm(res.pos[v] - pos[v], axis=1))
        ae.append(rotation_angle(quat_to_rot(res.quat[v]), R[v]))
        used.append(res.used[v])
    pe, ae, used = np.concatenate(pe), np.concatenate(ae), np.concatenate(used)
    p_crb, a_crb = crb(DEFAULT_PATTERN, SIGMA)
    p_rms, a_rms = np.sqrt(np.mean(pe**2)), np.sqrt(np.mean(ae**2))
    accepted = len(pe) / (300 * n)
    print(f"\n{n} identical patterns at 35 cm, sigma {1e3 * SIGMA:.1f} mm: position error RMS "
          f"{1e3 * p_rms:.3f} mm (CRB {1e3 * p_crb:.3f}, sigma/sqrt(m) per axis x sqrt(3) "
          f"{1e3 * SIGMA * np.sqrt(3 / 4):.3f}), max {1e3 * pe.max():.2f} mm; attitude RMS "
          f"{np.degrees(a_rms):.3f} deg (CRB {np.degrees(a_crb):.3f}); accepted {100 * accepted:.1f} %, "
          f"mean markers used {used.mean():.2f}; stats {fitter.stats}; label swaps {clouds.swaps}")
    # every vehicle kept its own markers (no fit near a neighbour: max error ~ noise),
    assert pe.max() < 10 * SIGMA
    # the errors are within 2x the bound for the pattern (occlusions make some fits 3-marker ones),
    assert p_rms < 2.0 * p_crb and a_rms < 2.0 * a_crb
    # and only fits with too few markers were refused (P(>= 2 of 4 occluded) = 3.4 %)
    assert accepted > 0.95
    assert fitter.stats["jump"] == fitter.stats["flip"] == 0 and fitter.stats["outliers"] > 0


def test_ghost_in_place_of_an_occluded_marker_is_rejected_as_outlier():
    """GIVEN one vehicle at a known pose whose marker 0 is occluded and a ghost 1.5 cm from where
    it should be (inside the 3 cm assignment gate, so the assignment takes it)
    WHEN the frame is fitted
    THEN the ghost is dropped by its residual (one outlier, one ghost) and the pose comes from the
    3 real markers, exact (noise-free) to 1e-9."""
    fitter = PoseFitter(1)
    fitter.init_known([0], [[0.0, 0.0, 1.0]], None, 0.0)
    pts = DEFAULT_PATTERN + [0.0, 0.0, 1.0]
    cloud = np.vstack([pts[1:], pts[0] + [0.0, 0.015, 0.0]])
    res = fitter.fit(0.01, cloud)
    assert res.valid[0] and res.used[0] == 3 and fitter.stats["outliers"] == 1
    assert np.allclose(res.pos[0], [0.0, 0.0, 1.0], atol=1e-9) and res.rms[0] < 1e-9 and res.ghosts == 1


def test_physically_impossible_jump_and_flip_are_rejected_and_counted():
    """GIVEN a vehicle tracked at rest, and a fitter whose gate (30 cm) lets the frames through, so
    that the motion limits must do the work: 5 m/s + 1 cm, and a rate limit lowered to
    5 rad/s + 0.05 rad so that the flip stays small enough for the assignment to match the
    markers correctly (a larger turn permutes them, and is then refused by its residual instead)
    WHEN the cloud is 10 cm away 10 ms later (10 m/s), then turned by 0.3 rad about z 20 ms after
    the last accepted fit (15 rad/s, over 5 rad/s * 0.02 s + 0.05 rad = 0.15 rad), then back at
    the true pose; and the same jump is given to a fitter with the default 3 cm gate
    THEN the jump is refused as JUMP (NaN pose) and the turn as FLIP, each counted; the state was
    not moved by them, so the true pose is accepted next; and with the default gate the jump
    finds no markers at all (TOO_FEW), also refused."""
    fitter = PoseFitter(1, gate=0.3, gate_max=0.3, w_max=5.0, margin_rad=0.05)
    fitter.init_known([0], [[0.0, 0.0, 1.0]], None, 0.0)
    at = lambda p, r=np.eye(3): DEFAULT_PATTERN @ r.T + p
    assert fitter.fit(0.01, at([0.0, 0.0, 1.0])).valid[0]
    # 10 cm away 10 ms later (10 m/s): rejected as a jump
    res = fitter.fit(0.02, at([0.1, 0.0, 1.0]))
    assert not res.valid[0] and res.status[0] == JUMP and np.isnan(res.pos[0]).all()
    # turned by 0.3 rad about z 20 ms after the last accepted fit (15 rad/s, over the
    # limit 5 rad/s * 0.02 s + 0.05 rad = 0.15 rad): rejected as a flip
    res = fitter.fit(0.03, at([0.0, 0.0, 1.0], exp_so3(np.array([[0.0, 0.0, 0.3]]))[0]))
    assert not res.valid[0] and res.status[0] == FLIP
    # the state was not moved by them: the true pose is accepted next
    assert fitter.fit(0.04, at([0.0, 0.0, 1.0])).valid[0]
    assert fitter.stats["jump"] == 1 and fitter.stats["flip"] == 1 and fitter.stats["rejected"] == 2
    # with the default 3 cm gate the same jump finds no markers at all: also refused
    tight = PoseFitter(1)
    tight.init_known([0], [[0.0, 0.0, 1.0]], None, 0.0)
    res = tight.fit(0.01, at([0.1, 0.0, 1.0]))
    assert res.status[0] == TOO_FEW and tight.stats["rejected"] == 1


def test_label_swap_between_neighbours_cannot_mislead_the_fit():
    """GIVEN two identical patterns 35 cm apart whose marker-1 labels are swapped (what a labelling
    system does when markers pass close); a fit that trusted the labels is checked to be off
    by more than 1 cm, so the fixture really misleads
    WHEN the fitter, which assigns points from the predicted poses and ignores labels, fits the frame
    THEN both poses are valid and within 3 sigma of the truth."""
    starts = np.array([[0.0, 0.0, 1.0], [0.35, 0.0, 1.0]])
    clouds = MarkerCloudModel(2, np.random.default_rng(4), DEFAULT_PATTERN,
                              MarkerNoise(marker_std=SIGMA, occlusion_prob=0.0, ghost_rate=0.0, swap_prob=0.0))
    frame = clouds.cloud(0.01, starts, np.tile(np.eye(3), (2, 1, 1)))
    lab = frame.labels.copy()
    a, b = [np.flatnonzero((lab[:, 0] == v) & (lab[:, 1] == 1))[0] for v in (0, 1)]
    lab[[a, b]] = lab[[b, a]]
    # a fit that trusted the labels would be off by centimetres ...
    by_label = np.stack([frame.points[np.lexsort((lab[:, 1], lab[:, 0]))][4 * v:4 * v + 4] for v in (0, 1)])
    r, p = kabsch(np.broadcast_to(DEFAULT_PATTERN, (2, 4, 3)), by_label, np.ones((2, 4)))
    assert np.linalg.norm(p - starts, axis=1).min() > 0.01
    # ... the fit, which assigns points from the predicted poses and ignores labels, is not
    fitter = PoseFitter(2)
    fitter.init_known([0, 1], starts, None, 0.0)
    res = fitter.fit(0.01, frame.points)
    assert res.valid.all() and np.linalg.norm(res.pos - starts, axis=1).max() < 3 * SIGMA


def test_brute_force_search_initialises_an_isolated_vehicle():
    """GIVEN an isolated vehicle at an unknown pose (tilted, yawed 2 rad), one marker occluded, a
    ghost near it and one far away; only a rough position (10 cm off) is known
    WHEN the brute-force search is run from that position; and a fitter initialised 12 cm off
    (nothing in its gate) fits the cloud at 0.1 s and again past reacquire_after
    THEN the search finds the pose from the 3 real markers (2 mm, 0.03 rad), and the lost vehicle
    is first refused (TOO_FEW) and then reacquired by the same search (counted), within 2 mm."""
    rng = np.random.default_rng(7)
    r = exp_so3(np.array([[0.3, -0.2, 2.0]]))[0]
    p = np.array([1.0, -0.5, 0.8])
    pts = (DEFAULT_PATTERN @ r.T + p + SIGMA * rng.normal(size=(4, 3)))[[0, 2, 3]]
    cloud = np.vstack([pts, p + [0.02, 0.01, -0.01], [2.0, 2.0, 0.1]])
    fitter = PoseFitter(1)
    found = fitter.search(0, cloud, p + [0.1, 0.0, 0.0])
    assert found is not None
    r_fit, p_fit, used = found
    assert used == 3 and np.linalg.norm(p_fit - p) < 2e-3 and rotation_angle(r_fit[None], r[None])[0] < 0.03
    # a vehicle lost for longer than reacquire_after is found again the same way
    fitter = PoseFitter(1, search_radius=0.25)
    fitter.init_known([0], [p + [0.0, 0.0, 0.12]], None, 0.0)       # wrong: nothing in its gate
    assert fitter.fit(0.1, cloud).status[0] == TOO_FEW
    res = fitter.fit(0.35, cloud)
    assert res.valid[0] and fitter.stats["reacquired"] == 1 and np.linalg.norm(res.pos[0] - p) < 2e-3


def test_marker_source_yields_mocap_batches_of_accepted_fits():
    """GIVEN the marker source on a static "plant" of 3 vehicles 35 cm apart, 0.4 mm marker noise
    WHEN 10 frames (10 ms apart) are captured and the source is polled at 105 ms
    THEN the 9 frames whose latency (8 ms) has passed come out as MocapBatch frames, in order,
    with (3, 3) positions and (3, 4) quaternions; at least 24 of their poses are valid, within
    3 mm of the truth, and the fit residuals are below 1.5 mm."""
    class Truth:
        pos = np.array([[0.0, 0.0, 0.0], [0.35, 0.0, 0.0], [0.0, 0.35, 0.0]])
        R = np.tile(np.eye(3), (3, 1, 1))
    src = MarkerMocapSource(3, np.random.default_rng(2), Truth.pos, noise=MarkerNoise(marker_std=SIGMA))
    for k in range(1, 11):
        src.capture(0.01 * k, Truth)
    out = src.ready(0.105)
    assert [round(b.t_sample, 3) for b in out] == [0.01 * k for k in range(1, 10)]
    assert all(b.pos.shape == (3, 3) and b.quat.shape == (3, 4) for b in out)
    good = np.concatenate([b.pos[b.valid] - Truth.pos[b.valid] for b in out])
    assert len(good) >= 24 and np.abs(good).max() < 3e-3
    assert src.quality.rms[src.quality.valid].max() < 1.5e-3


def test_pattern_from_config():
    """GIVEN the default 4-marker pattern, and bad ones: 2 markers, 3 collinear markers, a string,
    a NaN coordinate
    WHEN each is read as a marker pattern from the configuration
    THEN the default gives a (4, 3) array and each bad one raises ConfigError."""
    assert pattern_from_config(DEFAULT_PATTERN.tolist()).shape == (4, 3)
    for bad in ([[0, 0, 0], [1, 0, 0]], [[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], "abc", [[0, 0, float("nan")]] * 3):
        with pytest.raises(ConfigError):
            pattern_from_config(bad)
