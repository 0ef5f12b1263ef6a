"""MAVLink codec cost per vehicle: pymavlink (bridge/mavlink/boundary.py, bridge/mavlink/telemetry.py)
against the batched C codec (bridge/codec), at group sizes n.

Pack: one 100 Hz tick's SET_ATTITUDE_TARGET + POSITION_TARGET_LOCAL_NED for n vehicles,
from NED arrays shaped (n, ...).  pymavlink: each vehicle's two generated messages packed
on its link and log MAVLink objects (the group's arrays turned into lists once per tick,
inside the timing), what the bridge did before the batch codec; batch: one
BatchCodec.control call returning the two lists of bytes.
Parse: each vehicle's telemetry of one tick (HEARTBEAT, ATTITUDE_QUATERNION, SYS_STATUS:
what firmware_c sends), one chunk per vehicle.  pymavlink: one robust parser per
vehicle, parse_buffer per chunk; batch: one TelemetryParser.parse call.
Figures are medians over repeats of wall time, per vehicle (pack) or per frame (parse).

    .venv/bin/python tools/bench/codec_cost.py [--sizes 20,200,1000] [--repeats 30]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.mavlink.codec import BatchCodec, TelemetryParser


def _median_us(fn, repeats: int) -> float:
    fn()                                            # warm up (allocations, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(times)


def _tick(n: int, rng) -> tuple:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return (q, rng.normal(0, 0.5, (n, 3)), rng.uniform(0.3, 0.6, n),
            rng.normal(0, 2, (n, 3)), rng.normal(0, 0.5, (n, 3)), rng.normal(0, 0.2, (n, 3)))


def pack_cost(n: int, repeats: int) -> tuple[float, float]:
    """(pymavlink, batch) [us per vehicle] for one tick's two frames per vehicle."""
    rng = np.random.default_rng(n)
    sysids = [1 + i % 250 for i in range(n)]
    q, w, thrust, pos, vel, acc = _tick(n, rng)
    ms = 123456
    mavs = [(mavlink.MAVLink(None, srcSystem=255, srcComponent=190), mavlink.MAVLink(None, srcSystem=255, srcComponent=190))
            for _ in sysids]
    mask = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

    def pack(mav, msg):
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return buf

    def py():
        ql, wl, tl, pl, vl, al = q.tolist(), w.tolist(), thrust.tolist(), pos.tolist(), vel.tolist(), acc.tolist()
        return [(pack(link, link.set_attitude_target_encode(ms, s, 1, 0, ql[i], *wl[i], tl[i])),
                 pack(log, log.position_target_local_ned_encode(ms, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                                *pl[i], *vl[i], *al[i], 0.0, 0.0)))
                for i, (s, (link, log)) in enumerate(zip(sysids, mavs))]

    batch = BatchCodec(sysids)
    rows = np.arange(n, dtype=np.int32)

    def c():
        return batch.control(rows, ms, q, w, thrust, pos, vel, acc)

    a, b = py(), c()                                # the same bytes (both streams start at seq 0)
    assert [x[0] for x in a] == b[0] and [x[1] for x in a] == b[1]
    return _median_us(py, repeats) / n, _median_us(c, repeats) / n


def _telemetry(n: int, rng) -> list[tuple[int, bytes]]:
    chunks = []
    for i in range(n):
        mav = mavlink.MAVLink(None, srcSystem=1 + i % 250, srcComponent=1)
        mav.seq = int(rng.integers(0, 256))
        frames = [mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                                       mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 2, mavlink.MAV_STATE_ACTIVE),
                  mav.attitude_quaternion_encode(1000, *rng.normal(size=7).tolist()),
                  mav.sys_status_encode(0, 0, 0, 100, 3900, -1, 80, 0, 0, 0, 0, 0, 0)]
        buf = b""
        for m in frames:
            buf += m.pack(mav)
            mav.seq = (mav.seq + 1) % 256
        chunks.append((i, buf))
    return chunks


def parse_cost(n: int, repeats: int) -> tuple[float, float]:
    """(pymavlink, batch) [us per frame] for one chunk of 3 frames per vehicle."""
    chunks = _telemetry(n, np.random.default_rng(n))
    frames = 3 * n
    parsers = []
    for _ in range(n):
        p = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        p.robust_parsing = True
        parsers.append(p)

    def py():
        return [m for r, d in chunks for m in parsers[r].parse_buffer(d) or []]

    batch = TelemetryParser(n)

    def c():
        return batch.parse(chunks, datagrams=True)

    assert len(py()) == len(c()) == frames
    return _median_us(py, repeats) / frames, _median_us(c, repeats) / frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="20,200,1000")
    ap.add_argument("--repeats", type=int, default=30)
    a = ap.parse_args()
    out = {"pack_us_per_vehicle": {"pymavlink": {}, "batch": {}},
           "parse_us_per_frame": {"pymavlink": {}, "batch": {}}}
    for n in [int(x) for x in a.sizes.split(",")]:
        py, c = pack_cost(n, a.repeats)
        out["pack_us_per_vehicle"]["pymavlink"][n] = round(py, 3)
        out["pack_us_per_vehicle"]["batch"][n] = round(c, 3)
        print(f"{n:5d} vehicles  pack SET_ATTITUDE_TARGET + POSITION_TARGET_LOCAL_NED: "
              f"pymavlink {py:6.2f} us/vehicle, batch {c:5.2f} us/vehicle ({py / c:4.1f}x)")
        py, c = parse_cost(n, a.repeats)
        out["parse_us_per_frame"]["pymavlink"][n] = round(py, 3)
        out["parse_us_per_frame"]["batch"][n] = round(c, 3)
        print(f"{n:5d} vehicles  parse (3 frames per vehicle):                   "
              f"pymavlink {py:6.2f} us/frame,   batch {c:5.2f} us/frame   ({py / c:4.1f}x)")
    print(json.dumps({"bench": "codec_cost", **out}))


if __name__ == "__main__":
    main()
