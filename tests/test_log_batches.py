"""A worker's tick records in batches (issue 24): the flight log keeps every record in one buffer
with its file's number and writes each file's records in order; received and mocap frames go in
with one C call per batch (batch_io.stamped).

References are independent of the code under test: tlog bytes built here with ``struct`` record
by record, read back with pymavlink.
"""
from __future__ import annotations

import struct

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.links.batch_io import gather, stamped
from microswarm.bridge.logs.writer import FlightLog


def _frames(rng, n: int, sysid: int = 7) -> list[bytes]:
    """n pymavlink-packed frames of varied lengths."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    out = []
    for k in range(n):
        msg = (mav.attitude_quaternion_encode(k, 1, 0, 0, 0, 0, 0, 0) if k % 3 else
               mav.statustext_encode(6, b"x" * int(rng.integers(1, 50))))
        out.append(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
    return out


def test_records_of_single_calls_and_of_batches_reach_each_tlog_in_the_order_given(tmp_path):
    """GIVEN a worker's flight log of 5 vehicles, written behind by its thread, and one written in
    the caller
    WHEN records go in one at a time (record(), the buffer's +=) and in batches of many vehicles
    (append() of a stamped() buffer, vehicles in random order, some twice), interleaved, flushed
    every few steps, then the log is closed
    THEN each tlog's bytes are exactly its records in the order given (stamp built here with
    struct), pymavlink reads every frame back, and the bytes written are counted."""
    rng = np.random.default_rng(5)
    sysids = [3, 4, 9, 11, 12]
    for background in (True, False):
        d = tmp_path / ("behind" if background else "inline")
        log = FlightLog(d, None, sysids, background=background)
        files = log.files(sysids)
        want = {s: b"" for s in sysids}
        count = {s: 0 for s in sysids}
        frames = _frames(rng, 400)
        k = 0
        for step in range(60):
            usec = 1_700_000_000_000_000 + 10_000 * step
            stamp = struct.pack(">Q", usec)
            kind = step % 3
            if kind == 0:                         # single records
                for _ in range(int(rng.integers(0, 4))):
                    s = sysids[int(rng.integers(len(sysids)))]
                    if rng.random() < 0.5:
                        log.record(s, usec / 1e6, frames[k])
                        want[s] += struct.pack(">Q", int(usec / 1e6 * 1e6)) + frames[k]
                    else:
                        buf = log.buffer(s)
                        buf += stamp
                        buf += frames[k]
                        want[s] += stamp + frames[k]
                    count[s] += 1
                    k = (k + 1) % len(frames)
            else:                                 # a batch of many vehicles, some twice
                who = rng.integers(0, len(sysids), int(rng.integers(0, 9)))
                batch = [frames[(k + j) % len(frames)] for j in range(len(who))]
                k = (k + len(who)) % len(frames)
                length = np.array([len(f) for f in batch], np.int64)
                data, end = stamped(stamp, b"".join(batch), np.cumsum(length) - length, length)
                log.append(files[who], data, end)
                for j, f in zip(who.tolist(), batch):
                    want[sysids[j]] += stamp + f
                    count[sysids[j]] += 1
            if step % 7 == 6:
                log.flush()
        log.close()
        assert log.write_error is None
        assert log.bytes_written == sum(map(len, want.values()))
        for s, data in want.items():
            path = d / f"vehicle-{s}.tlog"
            assert path.read_bytes() == data
            m = mavutil.mavlink_connection(str(path), dialect="common")
            assert sum(1 for _ in iter(lambda: m.recv_match(), None)) == count[s]


def test_stamped_and_gather_are_the_pieces_of_python_slicing():
    """GIVEN frames of varied lengths in one buffer, some of length 0
    WHEN stamped() puts a stamp before each, and gather() takes pieces in a random order
    THEN the bytes are those of Python's slicing and joining, the ends the running lengths, and a
    frame outside the buffer is a ValueError, not a read past it."""
    rng = np.random.default_rng(1)
    data = rng.integers(0, 256, 2000, dtype=np.uint8).tobytes()
    off = rng.integers(0, 1900, 50)
    length = rng.integers(0, 100, 50)
    length[::7] = 0
    stamp = b"12345678"
    buf, end = stamped(stamp, data, off, length)
    want = [stamp + data[o:o + n] for o, n in zip(off.tolist(), length.tolist())]
    assert bytes(buf) == b"".join(want)
    assert end.tolist() == np.cumsum([len(w) for w in want]).tolist()
    order = rng.permutation(50)
    assert bytes(gather(data, off[order], length[order])) == b"".join(
        data[o:o + n] for o, n in zip(off[order].tolist(), length[order].tolist()))
    assert bytes(stamped(stamp, b"", [], [])[0]) == b""
    for bad in (([1990], [20]), ([-1], [5])):
        with pytest.raises(ValueError):
            stamped(stamp, data, np.array(bad[0]), np.array(bad[1]))
        with pytest.raises(ValueError):
            gather(data, np.array(bad[0]), np.array(bad[1]))
