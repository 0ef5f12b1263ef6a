"""A worker's tick records in batches (issue 24): the flight log keeps every record in one buffer
with its file's number and writes each file's records in order; received and mocap frames go in
with one C call per batch (batch_io.stamped).

References are independent of the code under test: tlog bytes built here with ``struct`` record
by record, read back with pymavlink.
"""
from __future__ import annotations

import dataclasses
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.links.batch_io import gather, stamped
from microswarm.bridge.logs.writer import FlightLog
from microswarm.bridge.mavlink.telemetry import GroupTelemetry

from tlogs import assert_written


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
        assert_written(d, log, want, count)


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


def _telemetry_state(tm) -> dict:
    """Everything a VehicleTelemetry holds (its counters, stream and states)."""
    d = {f.name: getattr(tm, f.name) for f in dataclasses.fields(tm) if f.name != "_alone"}
    d["acks"] = list(d["acks"])
    return d


def test_the_bad_counts_shortcut_gives_the_telemetry_of_the_full_count_on_random_streams():
    """GIVEN two GroupTelemetry of 6 vehicles, one updating its bad-frame counts only when their
    total moved (_update_bad), one made to recount every row fed every time (HEAD's way)
    WHEN both are fed the same 600 ticks of random datagrams: ATTITUDE_QUATERNION mostly, and
    HEARTBEATs of every state (terminated, failsafe, disarmed while armed), SYS_STATUS and
    COMMAND_ACKs; sequence gaps of 1 to 16 (now and then to 40), duplicates, reboots (a new
    random sequence), a second talker with the vehicle's system id, another system's frames,
    a corrupted byte, silences of 0.5 s, two frames in one datagram, now and then two datagrams
    swapped
    THEN after every tick each vehicle's whole telemetry state (frames, loss, sequence and
    candidate stream, pending report, states, acknowledgements, bad counts) and the frames
    handed back for the log (feed_records) are the same, and bad frames were counted."""
    rng = np.random.default_rng(24)
    n = 6
    sysids = list(range(1, n + 1))
    fast, ref = GroupTelemetry(sysids), GroupTelemetry(sysids)
    mavs = [mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in sysids]
    talkers = [mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in sysids]
    stranger = mavlink.MAVLink(None, srcSystem=77, srcComponent=1)
    quiet_until = np.zeros(n)
    for tick in range(600):
        now = 0.01 * tick
        rows, parts = [], []
        for row in range(n):
            if now < quiet_until[row]:
                continue
            if rng.random() < 0.003:
                quiet_until[row] = now + 0.5
            u = rng.random()
            mav = mavs[row]
            if u < 0.003:
                mav.seq = int(rng.integers(256))                    # a reboot
            elif u < 0.03:
                mav.seq = (mav.seq + int(rng.integers(1, 17 if rng.random() < 0.9 else 41))) % 256   # a gap
            elif u < 0.04:
                mav.seq = (mav.seq - 1) % 256                         # a duplicate
            frames = []
            for _ in range(int(rng.choice([0, 1, 1, 1, 2, 3]))):
                v = rng.random()
                if v < 0.08:            # flying, mostly; now and then any state (or none known)
                    armed, mode = ((mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 2) if rng.random() < 0.8 else
                                   (int(rng.choice([0, mavlink.MAV_MODE_FLAG_SAFETY_ARMED])), int(rng.integers(0, 8))))
                    msg = mav.heartbeat_encode(2, 0, armed, mode, 4)
                elif v < 0.12:
                    msg = mav.sys_status_encode(0, 0, 0, 0, 12000, -1, int(rng.integers(0, 100)), 0, 0, 0, 0, 0, 0)
                elif v < 0.15:
                    msg = mav.command_ack_encode(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 255, 190)
                else:
                    msg = mav.attitude_quaternion_encode(tick, 1.0, 0, 0, 0, 0, 0, 0)
                frames.append(msg.pack(mav))
                mav.seq = (mav.seq + 1) % 256
            if rng.random() < 0.03:                                   # a second talker, or another system
                other = talkers[row] if rng.random() < 0.7 else stranger
                m = (other.heartbeat_encode(2, 0, 0, int(rng.integers(0, 8)), 4) if rng.random() < 0.3 else
                     other.attitude_quaternion_encode(tick, 1.0, 0, 0, 0, 0, 0, 0))
                frames.insert(int(rng.integers(len(frames) + 1)), m.pack(other))
                other.seq = (other.seq + 1) % 256
            if frames and rng.random() < 0.02:                        # a corrupted byte
                k = int(rng.integers(len(frames)))
                f = bytearray(frames[k])
                f[int(rng.integers(len(f)))] ^= 0x5A
                frames[k] = bytes(f)
            while frames:
                k = 2 if len(frames) > 1 and rng.random() < 0.2 else 1
                rows.append(row)
                parts.append(b"".join(frames[:k]))
                frames = frames[k:]
        # rows interleaved at random, each row's datagrams in order (now and then two swapped)
        rows = np.array(rows, np.int32)
        order = np.empty(len(rows), np.intp)
        slots = rows[rng.permutation(len(rows))]
        for r in range(n):
            order[slots == r] = np.flatnonzero(rows == r)
        if len(order) > 1 and rng.random() < 0.05:
            k = int(rng.integers(len(order) - 1))
            order[k], order[k + 1] = order[k + 1], order[k]
        rows = rows[order]
        parts = [parts[k] for k in order.tolist()]
        lens = np.array([len(p) for p in parts], np.uint32)
        offs = (np.cumsum(lens) - lens).astype(np.uint32)
        data = b"".join(parts)
        ref._bad_total = -1                                           # recount: never the total seen
        a = fast.feed_records(rows, offs, lens, data, now, True)
        b = ref.feed_records(rows, offs, lens, data, now, True)
        assert a[0].tolist() == b[0].tolist()
        assert [a[1][x:x + m] for x, m in zip(a[2].tolist(), a[3].tolist())] == \
               [b[1][x:x + m] for x, m in zip(b[2].tolist(), b[3].tolist())]
        for va, vb in zip(fast.vehicles, ref.vehicles):
            assert _telemetry_state(va) == _telemetry_state(vb), (tick, va.sysid)
    assert sum(v.bad for v in ref.vehicles) > 10
    assert sum(v.out_of_sequence for v in ref.vehicles) > 0 and sum(v.refuted + v.unconfirmed for v in ref.vehicles) > 0


def test_each_mocap_sample_is_in_its_vehicles_tlog_once_with_the_tick_stamp(tmp_path):
    """GIVEN a worker's node of 6 vehicles over UDP, flying, poses moving on the bus every tick
    (vehicle 1's missing every 7th tick), its log written in the caller
    WHEN it ticks 60 times (the ATT_POS_MOCAP of each new sample logged in one batch a tick, a
    few a second sent to the vehicle instead and logged when sent)
    THEN pymavlink reads from each tlog one ATT_POS_MOCAP per sample (none twice, none of a tick
    without one, none but the last ticks' missing), its time and NED position those of the
    published pose, and its record stamped at the tick, not before the sample."""
    from test_hop_batch import _fly
    from tlogs import read_tlog
    ticks, n = 60, 6
    got, tlogs, summary, cols, node = _fly(tmp_path, "mocap", n, True, None, ticks=ticks)
    clock = node.clock
    for row, v in enumerate(node.vehicles):
        want = {}
        for k in range(ticks):
            if row == 0 and k % 7 == 0:
                continue
            t = 0.01 * (k + 1)
            want[int(clock.unix_usec(t - 0.004))] = (np.array(v.spec.start) + [0.0, 0.0, 0.5 + 0.002 * k], t)
        msgs = read_tlog(tmp_path / "mocap" / f"vehicle-{v.sysid}.tlog", ("ATT_POS_MOCAP",))
        seen = [m.time_usec for m in msgs]
        assert len(seen) == len(set(seen)) and set(seen) <= set(want)
        assert len(seen) >= len(want) - 2
        for m in msgs:
            p, t = want[m.time_usec]
            assert (m.x, m.y, m.z) == pytest.approx((p[1], p[0], -p[2]), abs=1e-6)
            assert m.time_usec / 1e6 <= m._timestamp <= m.time_usec / 1e6 + 0.03
