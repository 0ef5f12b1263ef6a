"""The pose bus (mocap/pose_bus.py): shared memory, one writer, readers that never see a torn pose.

The writer here is another OS process publishing every slot in a tight loop, with
fields 0..13 of every slot (t_sample, raw, quat, pos, vel) all equal to one counter
value.  A torn slot is then easy to see: its fields are not all equal.  (flags and
t_pub are set by ``publish`` itself, so they cannot carry the counter.)

The companion test reads the same shared memory directly, bypassing the sequence
lock, under the same writer, and must see torn slots: that is what makes the first
test mean something (a bus without the lock would fail it).
"""
import multiprocessing as mp
import time
from multiprocessing import shared_memory

import numpy as np
import pytest

from microswarm.mocap.pose_bus import SLOT, PoseBus

N_SLOTS = 200          # a 200-vehicle bus (the benchmark's largest): 25.6 kB copied per publish,
#                        a long write window, so a reader without the lock overlaps it often
READ_SECONDS = 1.5     # [s] each reader reads for this long
TORN_DEADLINE = 5.0    # [s] the raw reader must have seen a torn slot by then
FIELDS = slice(0, 14)  # the counter-carrying fields of a slot


def _writer(name: str, n: int, started, stop, out) -> None:
    """Publish all n slots in a tight loop, every counter-carrying field = the counter."""
    bus = PoseBus(n, name)
    idx = np.arange(n)
    c = 0
    started.set()
    while not stop.is_set():
        c += 1
        v = float(c)
        bus.publish(idx, np.full(n, v), np.full((n, 3), v), np.full((n, 4), v), np.full((n, 3), v),
                    np.full((n, 3), v))
    out.put(c)
    bus.close()


def _seqlock_reader(name: str, n: int, seconds: float, out, as_slice: bool = False) -> None:
    """Read the whole bus through ``PoseBus.read`` for ``seconds`` (its slots by index, or as one
    slice: a worker's run of vehicles); report reads, torn slots, retries."""
    bus = PoseBus(n, name)
    idx = slice(0, n) if as_slice else np.arange(n)
    reads = torn = backwards = 0
    last = np.zeros(n)
    error = None
    t_end = time.monotonic() + seconds
    try:
        while time.monotonic() < t_end:
            p = bus.read(idx)
            rows = np.concatenate([p.t_sample[:, None], p.raw, p.quat, p.pos, p.vel], axis=1)
            seen = ~np.isnan(rows[:, 0])
            torn += int((rows[seen] != rows[seen, :1]).any(axis=1).sum())
            backwards += int((rows[seen, 0] < last[seen]).sum())     # a slot never goes back in time
            last[seen] = rows[seen, 0]
            reads += 1
    except Exception as exc:   # reported, not swallowed: e.g. a reader starved past max_tries
        error = repr(exc)
    out.put({"reads": reads, "torn": torn, "backwards": backwards, "retries": bus.retries,
             "last": float(last.max()), "error": error})
    bus.close()


def _raw_reader(name: str, n: int, deadline: float, out) -> None:
    """Copy the shared data array directly (no sequence lock) until a torn slot shows or the deadline."""
    shm = shared_memory.SharedMemory(name=name)
    data = np.ndarray((n, SLOT), np.float64, shm.buf, n * 8)
    reads = torn = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < deadline:
        copy = data.copy()
        reads += 1
        rows = copy[:, FIELDS]
        seen = ~np.isnan(rows[:, 0])
        torn = int((rows[seen] != rows[seen, :1]).any(axis=1).sum())
        if torn:
            break
    out.put({"reads": reads, "torn": torn, "after_s": time.monotonic() - t0})
    del data, rows, copy
    shm.close()


@pytest.fixture
def bus():
    b = PoseBus(N_SLOTS)
    yield b
    b.close()


def _start_writer(ctx, name):
    started, stop, out = ctx.Event(), ctx.Event(), ctx.Queue()
    w = ctx.Process(target=_writer, args=(name, N_SLOTS, started, stop, out), daemon=True)
    w.start()
    assert started.wait(10), "writer process did not start"
    return w, stop, out


def test_readers_never_see_a_torn_pose_under_a_full_rate_writer(bus):
    """GIVEN a writer process publishing all 200 slots as fast as it can, every counter-carrying
    field of a slot equal to one counter (a torn slot shows as unequal fields), 25.6 kB a
    publish so that writes are long and readers overlap them often
    WHEN two reader processes read the whole bus through the sequence lock for 1.5 s (one by
    slot indices, one as a slice)
    THEN no read slot is torn, no slot goes back in time and no reader gave up; and the test was
    not vacuous: each reader made over 100 reads, the lock had to re-read slots it caught
    mid-write, the writer published over 1000 times and the readers saw the counter move on."""
    ctx = mp.get_context("fork")
    w, stop, wout = _start_writer(ctx, bus.name)
    outs = [ctx.Queue() for _ in range(2)]
    readers = [ctx.Process(target=_seqlock_reader, args=(bus.name, N_SLOTS, READ_SECONDS, q, k == 1), daemon=True)
               for k, q in enumerate(outs)]
    for r in readers:
        r.start()
    results = [q.get(timeout=30) for q in outs]
    stop.set()
    writes = wout.get(timeout=10)
    for p in (*readers, w):
        p.join(timeout=10)
    for k, r in enumerate(results):
        print(f"reader {k}: {r['reads']} reads of {N_SLOTS} slots, {r['torn']} torn, "
              f"{r['retries']} slot re-reads by the sequence lock (writer: {writes} publishes)")
    for r in results:
        assert r["error"] is None, r["error"]
        assert r["torn"] == 0 and r["backwards"] == 0
        assert r["reads"] > 100
    # and the test was not vacuous: the writer really raced the readers (the lock had to
    # retry slots it caught mid-write) and the readers saw the counter move on
    assert sum(r["retries"] for r in results) > 0
    assert writes > 1000 and all(r["last"] > 1 for r in results)


def test_reading_the_raw_array_without_the_lock_does_see_torn_slots(bus):
    """GIVEN the same full-rate writer
    WHEN a reader copies the shared array directly, bypassing the sequence lock
    THEN within 5 s it sees a slot whose fields disagree: the failure the lock prevents, so
    that without the lock the previous test would fail."""
    ctx = mp.get_context("fork")
    w, stop, wout = _start_writer(ctx, bus.name)
    out = ctx.Queue()
    r = ctx.Process(target=_raw_reader, args=(bus.name, N_SLOTS, TORN_DEADLINE, out), daemon=True)
    r.start()
    res = out.get(timeout=30)
    stop.set()
    wout.get(timeout=10)
    for p in (r, w):
        p.join(timeout=10)
    print(f"raw reader: {res['torn']} torn slots in read {res['reads']}, after {1e3 * res['after_s']:.1f} ms")
    assert res["torn"] > 0, f"no torn slot in {res['reads']} unlocked reads within {TORN_DEADLINE} s"


def _attach_and_read(name: str, n: int, out) -> None:
    b = PoseBus(n, name)
    p = b.read([1, 0])
    out.put((p.t_sample.tolist(), p.pos.tolist(), p.quat.tolist(), p.valid.tolist(), p.tracking_lost.tolist()))
    b.close()   # an attached reader closes without unlinking


def test_attach_by_name_from_another_process_then_close_and_unlink():
    """GIVEN an owner bus of two slots whose every value differs between them (a reader that
    mixed up slots or fields returns the other vehicle's numbers), one valid and one lost
    WHEN a process started by spawn (nothing inherited) attaches by name, reads slots [1, 0]
    and closes; then a bus of 3 slots is attached to the 2-slot block; then the owner closes
    THEN the reader gets the owner's times, positions, quaternions and flags in the order it
    asked for; its close did not unlink the block (it attaches again); the too-large attach is
    refused; and after the owner's close the block is gone."""
    owner = PoseBus(2)
    owner.publish([0, 1], [1.5, 2.5], [[1, 2, 3], [4, 5, 6]], [[1, 0, 0, 0], [0, 0, 0, 1]],
                  [[1.1, 2.1, 3.1], [4.1, 5.1, 6.1]], [[0, 0, 0], [0, 0, 0]],
                  valid=[True, False], tracking_lost=[False, True])
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    p = ctx.Process(target=_attach_and_read, args=(owner.name, 2, out))
    p.start()
    t, pos, quat, valid, lost = out.get(timeout=60)
    p.join(timeout=30)
    assert t == [2.5, 1.5]
    assert pos == [[4.1, 5.1, 6.1], [1.1, 2.1, 3.1]]
    assert quat == [[0, 0, 0, 1], [1, 0, 0, 0]]
    assert valid == [False, True] and lost == [True, False]
    # the reader's exit did not unlink the block: the owner's bus is still attachable
    again = PoseBus(2, owner.name)
    assert again.read([0]).t_sample[0] == 1.5
    again.close()
    # a reader asking for more slots than the block holds is refused
    with pytest.raises(ValueError, match="fewer than 3 slots"):
        PoseBus(3, owner.name)
    # the owner's close unlinks the block
    name = owner.name
    owner.close()
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=name)


def test_a_new_bus_reads_as_invalid_and_pickles_by_name():
    """GIVEN a fresh bus of 3 slots and a copy made by pickling it
    WHEN it is read before any publish, then slot 2 is published and read through the copy
    THEN nothing is valid at first and times are NaN (a reader must not fly on zeros), and the
    copy, which carries only the name, sees the publish in the same memory."""
    with PoseBus(3) as b:
        p = b.read([0, 1, 2])
        assert not p.valid.any() and np.isnan(p.t_sample).all()
        # pickling carries only the name: the copy attaches to the same memory
        import pickle
        c = pickle.loads(pickle.dumps(b))
        b.publish([2], [0.25], [[1, 1, 1]], [[1, 0, 0, 0]], [[1, 1, 1]], [[0, 0, 0]])
        assert c.read([2]).t_sample[0] == 0.25 and c.read([2]).valid[0]
        c.close()


def test_a_slice_reads_the_same_slots_as_their_indices():
    """GIVEN a bus of 6 slots, each published with its own time, position, attitude and velocity
    WHEN slots 2..4 are read as the slice 2:5 and as the indices [2, 3, 4]
    THEN both reads give the same rows, in order, and those are the slots published (not the
    bus's first three: a slice that ignored its start would fail)."""
    with PoseBus(6) as b:
        k = np.arange(6, dtype=float)
        b.publish(np.arange(6), 0.1 * k, k[:, None] + [0, 10, 20], np.tile([1.0, 0, 0, 0], (6, 1)),
                  k[:, None] * [1, 1, 1], -k[:, None] * [1, 0, 0])
        a, s = b.read([2, 3, 4]), b.read(slice(2, 5))
        for name in ("t_sample", "raw", "quat", "pos", "vel", "valid", "tracking_lost", "t_pub"):
            np.testing.assert_array_equal(getattr(s, name), getattr(a, name), err_msg=name)
        np.testing.assert_array_equal(s.t_sample, 0.1 * np.arange(2, 5))
        np.testing.assert_array_equal(s.raw[:, 1], [12, 13, 14])
