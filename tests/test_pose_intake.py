"""The compiled pose intake (bridge/control/compiled/intake.h: GroupNode._poses in one C call)
against the node's numpy path, its reference: the same state written, bit for bit, from pose
buses holding random slots (valid, invalid, stale, NaN, never written), and a slot the mocap
node is writing left alone and read again the bus's way."""
import threading

import numpy as np
import pytest

from microswarm.bridge.control.compiled import PoseIntake
from microswarm.mocap.pose_bus import SLOT, TRACKING_LOST, VALID
from tests.support.nodes import air_node

STATE = ("pos", "vel", "R", "seen", "pose_pub")


def _slots(rng, n: int, t: float) -> np.ndarray:
    """(n, SLOT) bus rows: most valid samples a few ms before t, some invalid, stale (older than
    what a node has seen), NaN-filled (a slot never written) or with NaN fields."""
    rows = np.empty((n, SLOT))
    rows[:, 0] = t - rng.uniform(0.0, 0.006, n)
    rows[:, 1:4] = rng.normal(size=(n, 3))
    rows[:, 4:8] = rng.normal(size=(n, 4))
    rows[:, 8:11] = rows[:, 1:4] + rng.normal(scale=1e-3, size=(n, 3))
    rows[:, 11:14] = rng.normal(scale=0.5, size=(n, 3))
    rows[:, 14] = rng.choice([VALID, VALID, VALID | TRACKING_LOST, 0, TRACKING_LOST], n)
    rows[:, 15] = 1000.0 + t + rng.uniform(0, 1e-3, n)
    kind = rng.integers(0, 8, n)
    rows[kind == 0, 0] = t - 1.0                   # stale: before what was seen
    rows[kind == 1] = np.nan                       # never written
    rows[kind == 2, 4:8] = np.nan                  # NaN attitude
    rows[kind == 3, 11] = np.inf                   # a velocity filter gone wild
    rows[kind == 4, 0] = np.nan                    # no sample time
    return rows


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")   # the reference on NaN flags
def test_compiled_intake_writes_what_the_numpy_path_writes(seed):
    """GIVEN two nodes of 23 vehicles, one taking poses in C, one by its numpy path, fed the same
    pose bus rows tick after tick (random valid, invalid, stale, NaN and never-written slots;
    some ticks only part of the swarm published)
    WHEN each takes the tick's poses
    THEN every state array (predicted positions, velocities, attitude matrices, sample and
    publication times) and the samples kept for the log are the same bit for bit, NaN for NaN."""
    rng = np.random.default_rng(seed)
    (a, _, bus_a, _, _), (b, _, bus_b, _, _) = air_node(["microswarm"] * 23), air_node(["microswarm"] * 23)
    try:
        assert a._intake is not None
        b._intake = None                               # the reference: the numpy path
        rows = np.full((23, SLOT), np.nan)
        for k in range(60):
            t = 0.01 * (k + 1)
            part = rng.random(23) < (1.0 if k % 3 else 0.6)   # this tick's publication
            rows[part] = _slots(rng, int(part.sum()), t)[:]
            for bus in (bus_a, bus_b):
                bus.publish_rows(rows)
            a._poses(t + 0.002)
            b._poses(t + 0.002)
            for name in STATE:
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"tick {k}: {name}")
            assert (a._fresh is None) == (b._fresh is None), k
            if a._fresh is not None:
                for x, y in zip(a._fresh, b._fresh):
                    np.testing.assert_array_equal(x, y, err_msg=f"tick {k}: kept samples")
    finally:
        bus_a.close()
        bus_b.close()


def test_a_slot_being_written_is_left_alone_then_read_once_whole():
    """GIVEN a node whose pose bus has vehicle 3's slot mid-write (its sequence counter odd) while
    the other vehicles' poses are new
    WHEN the intake runs alone, and then the node takes its poses while the writer finishes the
    slot 20 ms later
    THEN the intake flags slot 3 as torn and writes nothing of it, and the node waits for the
    writer and takes vehicle 3's finished pose (not a mix of old and new)."""
    node, _, bus, _, _ = air_node(["microswarm"] * 6)
    try:
        rng = np.random.default_rng(7)
        rows = _slots(rng, 6, 0.5)
        rows[:, 14] = VALID
        rows[:, 0] = 0.499
        data, seq = bus.shared
        bus.publish_rows(rows)
        seq[3] += np.uint64(1)                       # the writer starts on slot 3 ...
        data[3, 1:4] = 9.0                           # ... half of its new pose written
        intake = node._intake
        before = node.pos[3].copy()
        assert intake(0.5) == 5
        assert intake.torn.tolist() == [0, 0, 0, 1, 0, 0] and intake.fresh[3] == 0
        np.testing.assert_array_equal(node.pos[3], before)
        node.seen[:] = -np.inf                       # the same slots again, through the node

        def finish():
            data[3, 0], data[3, 8:11], data[3, 11:14] = 0.4995, 7.0, 0.0
            seq[3] += np.uint64(1)
        timer = threading.Timer(0.02, finish)
        timer.start()
        node._poses(0.5)
        timer.join()
        np.testing.assert_array_equal(node.pos[3], [7.0, 7.0, 7.0])
        assert node.seen[3] == 0.4995
        idx, t_sample, raw, _ = node._fresh
        assert idx.tolist() == list(range(6)) and t_sample[3] == 0.4995 and raw[3].tolist() == [9.0, 9.0, 9.0]
    finally:
        bus.close()


def test_the_intake_refuses_arrays_it_cannot_write_in_place():
    """GIVEN a pose bus of 4 slots
    WHEN an intake is made over slots beyond it, or with a state array of another shape or dtype
    THEN it raises ValueError naming what is wrong (C would write past the arrays)."""
    data, seq = np.zeros((4, SLOT)), np.zeros(4, np.uint64)
    ok = dict(seen=np.zeros(2), pos=np.zeros((2, 3)), vel=np.zeros((2, 3)), R=np.zeros((2, 3, 3)), pub=np.zeros(2))
    PoseIntake(data, seq, 2, 2, **ok)
    with pytest.raises(ValueError, match="slots 3..4"):
        PoseIntake(data, seq, 3, 2, **ok)
    with pytest.raises(ValueError, match="R:"):
        PoseIntake(data, seq, 0, 2, **{**ok, "R": np.zeros((2, 9))})
    with pytest.raises(ValueError, match="seen:"):
        PoseIntake(data, seq, 0, 2, **{**ok, "seen": np.zeros(2, np.float32)})
