"""Mocap sources (mocap/sources.py): MotionCaptureSource end to end against the NatNet server
(libmotioncapture's OptiTrack backend, 127.0.0.1, random free ports), and LogReplaySource
on a tlog written here with pymavlink."""
from __future__ import annotations

import math
import struct
import time

import numpy as np
import pytest

from microswarm.rotations import quat_to_rot
from microswarm.clock import RealClock, VirtualClock
from microswarm.mocap.natnet_server import NatNetServer
from microswarm.bridge.logs.mocap_replay import LogReplaySource
from microswarm.mocap.sources import MocapConnectError, MotionCaptureSource, enu_to_system, system_to_enu
from test_natnet import POSES, Publisher, free_ports, quat_ypr

pytest.importorskip("motioncapture")

VEHICLES = {"vehicle1": 0, "vehicle2": 1}
SERVED = {1: "vehicle1", 2: "vehicle2", 9: "intruder"}


def _same_rotation(q, ref, atol=2e-6) -> bool:
    q, ref = np.asarray(q, float), np.asarray(ref, float)
    return bool(np.allclose(q, ref, atol=atol) or np.allclose(q, -ref, atol=atol))


def _wait(pred, timeout=10.0) -> bool:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            return False
        time.sleep(0.01)
    return True


def _collect(src, clock, k=5, timeout=10.0):
    frames = []
    _wait(lambda: frames.extend(src.ready(clock.now())) or len(frames) >= k, timeout)
    return frames


# -- the axis rule ------------------------------------------------------------------------
def test_axis_rule():
    """GIVEN a level body, a body yawed 30 deg about a y-up system's up axis (+y), and an
    attitude that is neither level nor a pure yaw (POSES[2])
    WHEN they are converted from the system's axes to ENU and back
    THEN the y-up position (1, 2, 3) is ENU (1, -3, 2) and level stays level, the y-up yaw is
    a 30 deg yaw about ENU z, the round trip returns the pose for both z-up and y-up (up to
    the quaternion's sign), and an "x" up axis raises ValueError."""
    p, q = system_to_enu([[1.0, 2.0, 3.0]], [1.0, 0.0, 0.0, 0.0], "y")
    assert np.allclose(p, [[1.0, -3.0, 2.0]]) and _same_rotation(q[0], [1, 0, 0, 0])   # level stays level
    # a body yawed by 30 deg about the y-up system's up axis (+y) is yawed 30 deg about ENU z
    half = math.radians(15)
    _, q = system_to_enu([[0, 0, 0]], [math.cos(half), 0.0, math.sin(half), 0.0], "y")
    assert _same_rotation(q[0], quat_ypr(math.radians(30), 0, 0))
    pos, quat = np.array([POSES[2][0]]), np.array([POSES[2][1]])
    for axis in ("z", "y"):
        back = system_to_enu(*enu_to_system(pos, quat, axis), axis)
        assert np.allclose(back[0], pos) and _same_rotation(back[1][0], quat[0])
    with pytest.raises(ValueError):
        system_to_enu(pos, quat, "x")


# -- MotionCaptureSource over NatNet ------------------------------------------------------
def test_source_end_to_end_names_frames_unknown():
    """GIVEN a NatNet server on 127.0.0.1 streaming rigid bodies 1, 2 and an "intruder" (9) that
    no vehicle is mapped to, read by MotionCaptureSource (libmotioncapture's OptiTrack client,
    z up, 4 ms latency)
    WHEN at least 5 frames are collected
    THEN every frame has rows for vehicles 0 and 1 only, with the served poses (to float32
    precision, quaternion up to sign), t_sample = t_arrival - 4 ms and arrival times in order;
    the intruder is named as unknown, counted in every frame and reported as an event; no
    coordinate is non-finite."""
    port = free_ports()
    poses = {1: POSES[1], 2: POSES[2], 9: POSES[3]}
    clock = RealClock()
    with NatNetServer(SERVED, command_port=port) as srv:
        pub = Publisher(srv, poses)
        try:
            with MotionCaptureSource("optitrack", "127.0.0.1", VEHICLES, clock, axis_up="z",
                                     connect_timeout=15.0, port_command=port, latency_s=0.004) as src:
                frames = _collect(src, clock)
                stats, unknown = dict(src.stats), set(src.unknown_names)
                events = list(src.events)
        finally:
            pub.stop()
    assert len(frames) >= 5, (stats, events, srv.stats)
    for fr in frames:
        assert list(fr.vehicle) == [0, 1] and fr.pos.shape == (2, 3) and fr.quat.shape == (2, 4)
        assert fr.t_sample == pytest.approx(fr.t_arrival - 0.004)
        for sid, row in ((1, 0), (2, 1)):
            assert np.allclose(fr.pos[row], POSES[sid][0], atol=1e-6)          # float32 precision
            assert _same_rotation(fr.quat[row], POSES[sid][1])
    assert all(b.t_arrival <= a.t_arrival for b, a in zip(frames, frames[1:]))
    assert unknown == {"intruder"} and stats["unknown"] >= stats["frames"] >= 5
    assert any(kind == "unknown" and "intruder" in text for _, kind, text in events)
    assert stats["nonfinite"] == 0


def test_source_y_up_system():
    """GIVEN a y-up system's stream: the poses of vehicles 1 and 2 written by the inverse rule
    WHEN a y-up MotionCaptureSource collects 3 frames
    THEN the last frame's poses are the original ENU ones."""
    port = free_ports()
    ys = {}
    for sid in (1, 2):
        p, q = enu_to_system(POSES[sid][0], POSES[sid][1], "y")
        ys[sid] = (p[0].tolist(), q[0].tolist())
    clock = RealClock()
    with NatNetServer(SERVED, command_port=port) as srv:
        pub = Publisher(srv, ys)
        try:
            with MotionCaptureSource("optitrack", "127.0.0.1", VEHICLES, clock, axis_up="y", connect_timeout=15.0,
                                     port_command=port) as src:
                frames = _collect(src, clock, k=3)
        finally:
            pub.stop()
    assert len(frames) >= 3
    fr = frames[-1]
    for sid, row in ((1, 0), (2, 1)):
        assert np.allclose(fr.pos[row], POSES[sid][0], atol=1e-6)
        assert _same_rotation(fr.quat[row], POSES[sid][1])


def test_source_stalls_and_resumes():
    """GIVEN a source with a 0.2 s stall timeout reading a publishing server
    WHEN the server stops publishing, then starts again
    THEN the source is stalled only once no frame has arrived for more than the timeout
    (measured from its own last arrival, a bound that holds on any machine), counts one stall,
    and resumes when frames come back, recording "stalled" before "resumed"."""
    port = free_ports()
    clock = RealClock()
    with NatNetServer(SERVED, command_port=port) as srv:
        pub = Publisher(srv, {1: POSES[1], 2: POSES[2]})
        with MotionCaptureSource("optitrack", "127.0.0.1", VEHICLES, clock, port_command=port, connect_timeout=15.0,
                                 stall_timeout=0.2) as src:
            assert _collect(src, clock, k=3)
            assert not src.stalled
            pub.stop()                                        # the server stops publishing
            assert _wait(lambda: src.stalled, timeout=10.0)
            # not before 0.2 s without a frame, counted from the source's own last arrival (the
            # publisher may have been starved before it stopped); no upper bound but the wait's
            assert clock.now() - src.last_arrival > 0.2
            assert src.stats["stalls"] == 1, list(src.events)
            pub = Publisher(srv, {1: POSES[1], 2: POSES[2]})  # and starts again
            assert _wait(lambda: not src.stalled, timeout=10.0)
            kinds = [k for _, k, _ in src.events]
            pub.stop()
    assert "stalled" in kinds and kinds.index("stalled") < kinds.index("resumed")


def test_source_rejects_nonfinite_poses():
    """GIVEN a server that streams NaN as the x of rigid body 1 with the tracking bit set
    WHEN the source collects frames
    THEN vehicle1's rows are rejected (only vehicle 2, row 1, is valid in every frame, row 0
    NaN) and every rejected pose is counted as non-finite."""
    port = free_ports()

    class NaNServer(NatNetServer):
        def frame(self, frame_number, t, poses, latency=0.0, marker_error=0.0):
            pkt = bytearray(super().frame(frame_number, t, poses, latency, marker_error))
            struct.pack_into("<f", pkt, 4 + 16 + 4, math.nan)   # x of the first rigid body (id 1)
            return bytes(pkt)

    clock = RealClock()
    with NaNServer(SERVED, command_port=port) as srv:
        pub = Publisher(srv, {1: POSES[1], 2: POSES[2]})
        try:
            with MotionCaptureSource("optitrack", "127.0.0.1", VEHICLES, clock, port_command=port) as src:
                frames = _collect(src, clock, k=3)
                stats = dict(src.stats)
        finally:
            pub.stop()
    assert frames and all(list(f.vehicle) == [1] for f in frames)      # vehicle1 rejected, vehicle2 kept
    assert np.isnan(frames[-1].pos[0]).all() and stats["nonfinite"] >= len(frames)


def test_source_connect_deadline():
    """GIVEN a port where nothing answers, and a motion-capture type that does not exist
    WHEN a source is opened on each with connect timeouts of 0.5 s and 5 s
    THEN each raises MocapConnectError: the first within a generous bound of its 0.5 s
    deadline, naming the system, the host, the timeout and the port; the second says
    "Unknown motion capture type"."""
    port = free_ports()                                                 # nothing answers here
    t0 = time.monotonic()
    with pytest.raises(MocapConnectError) as e:
        MotionCaptureSource("optitrack", "127.0.0.1", VEHICLES, RealClock(), connect_timeout=0.5,
                            port_command=port)
    assert time.monotonic() - t0 < 5.0        # 10x the deadline: only a wait that ignores it fails
    msg = str(e.value)
    assert "optitrack" in msg and "127.0.0.1" in msg and "0.5 s" in msg and str(port) in msg
    with pytest.raises(MocapConnectError, match="Unknown motion capture type"):
        MotionCaptureSource("no-such-system", "127.0.0.1", VEHICLES, RealClock(), connect_timeout=5.0)


def test_source_feeds_mocap_node():
    """GIVEN a MotionCaptureSource on a server publishing vehicles 1 and 2, under a MocapNode
    WHEN the node ticks on the real clock until it has 5 frames
    THEN it has at least 5 frames and two samples per frame."""
    from microswarm.mocap.node import MocapNode
    from microswarm.mocap.pose_bus import PoseBus
    port = free_ports()
    clock = RealClock()
    with NatNetServer(SERVED, command_port=port) as srv:
        pub = Publisher(srv, {1: POSES[1], 2: POSES[2]})
        try:
            with MotionCaptureSource("optitrack", "127.0.0.1", VEHICLES, clock, port_command=port) as src:
                node = MocapNode(src, 2, PoseBus(2))
                _wait(lambda: node.tick(clock.now()) or node.frames >= 5)
        finally:
            pub.stop()
    assert node.frames >= 5 and node.samples == 2 * node.frames


def test_client_stream_records_read_in_any_pieces():
    """GIVEN the client's byte stream written here by struct (independent of ClientStream): a
    pose record before any names, garbage, a names record with a rigid body nobody is mapped
    to, a frame header claiming 100 kB, a frame with a reported latency of 10 ms, a frame of
    the wrong length, a frame with no latency (NaN) whose first body has a NaN x, and a
    header of an unknown kind, pushed one byte at a time
    WHEN each complete record is fed to ClientStream (vehicles cf1 -> row 1, cf2 -> row 0)
    THEN two frames come out: the poses as written (float32 values; wire qx qy qz qw becomes
    w x y z), rows by name, the sample time the arrival less 10 ms, then less the configured
    4 ms; the unknown body is reported once and counted per frame; the early pose record, the
    long header (it does not hold back the frame behind it), the wrong-length frame, the run
    of garbage (once) and the header of an unknown kind are counted malformed; the NaN pose
    nonfinite."""
    from microswarm.mocap.sources import ClientStream

    def rec(kind, payload):
        return struct.pack("<2scI", b"MC", kind, len(payload)) + payload

    def poses(lat, rows):    # rows: (x, y, z, qx, qy, qz, qw) per body
        a = np.asarray(rows, np.float32)
        return rec(b"P", struct.pack("<d", lat) + a[:, :3].tobytes() + a[:, 3:].tobytes())

    body_a = (1.0, 2.0, 3.0, 0.0, 0.0, 0.6, 0.8)      # cf1
    body_b = (-1.5, 0.25, 1.0, 0.6, 0.0, 0.0, 0.8)    # ghost
    body_c = (0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 1.0)      # cf2
    corrupt = struct.pack("<2scI", b"MC", b"P", 100_000)   # a frame header of a wrong, long length
    stream = (poses(0.0, [body_a]) + b"garbage\n" + rec(b"J", b'{"names": ["cf1", "ghost", "cf2"]}') + corrupt
              + poses(0.010, [body_a, body_b, body_c]) + poses(0.0, [body_a, body_b])
              + poses(math.nan, [(math.nan,) + body_a[1:], body_b, body_c]) + b"MCX\x01\x00\x00\x00zzM")
    stats = dict(frames=0, bodies=0, unknown=0, nonfinite=0, dropped=0, malformed=0, stalls=0)
    events = []
    cs = ClientStream({"cf1": 1, "cf2": 0}, 2, "z", 0.004, stats, lambda kind, text: events.append((kind, text)))
    frames = []
    for k in range(len(stream)):
        cs.push(stream[k:k + 1])
        while (r := cs.next_record()) is not None:
            b = cs.feed(*r, 100.0)
            if b is not None:
                frames.append(b)
    assert len(frames) == 2
    first, second = frames
    assert first.valid.tolist() == [True, True] and first.t_sample == pytest.approx(100.0 - 0.010)
    assert np.allclose(first.pos, [body_c[:3], body_a[:3]]) and np.allclose(first.quat, [[1, 0, 0, 0], [0.8, 0, 0, 0.6]])
    assert second.valid.tolist() == [True, False] and second.t_sample == pytest.approx(100.0 - 0.004)
    assert np.allclose(second.pos[0], body_c[:3]) and np.isnan(second.pos[1]).all()
    assert [k for k, _ in events] == ["unknown"] and "ghost" in events[0][1]
    assert stats["frames"] == 2 and stats["unknown"] == 2 and stats["nonfinite"] == 1 and stats["bodies"] == 3
    assert stats["malformed"] == 5, stats       # early poses, garbage (once, read byte by byte), the long
                                                # header (the frame behind it is read), wrong length, unknown kind
    assert cs.pending < 7                         # fewer bytes than a header: not judged yet


# -- LogReplaySource ----------------------------------------------------------------------
def _write_tlog(path, samples):
    """samples: (time_usec, q_ned_frd [w x y z], pos_ned) -> ATT_POS_MOCAP records of system 255."""
    from pymavlink.dialects.v20 import common as mavlink
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    with open(path, "wb") as f:
        for u, q, p in samples:
            frame = mav.att_pos_mocap_encode(u, list(q), *p, [math.nan] + [0.0] * 20).pack(mav)
            f.write(struct.pack(">Q", u) + frame)


def test_log_replay_ned_to_enu(tmp_path):
    """GIVEN tlogs written with pymavlink: vehicle 3 at 1 m north, 2 m east, 0.5 m up heading east
    (NED yaw +90 deg), the same sample twice, then later samples; vehicle 5 pitched nose up
    (+90 deg about NED east, heading north), whose rotation catches any axis or sign slip
    WHEN a LogReplaySource on a VirtualClock started at 100 s replays them
    THEN the duplicate is merged (3 frames), frames come out when their time has come with
    t_sample on the replay clock, vehicle 3 is ENU (2, 1, 0.5) at yaw 0, vehicle 5's rotation
    is Rz(90 deg) Ry(-90 deg) in ENU, the replay ends (done, nothing more), and a single file
    maps its system id to row 0."""
    s = math.sqrt(0.5)
    u0 = 1_700_000_000_000_000
    # vehicle 3: 1 m north, 2 m east, 0.5 m up, heading east (NED yaw +90 deg) -> ENU (2, 1, 0.5), yaw 0
    _write_tlog(tmp_path / "vehicle-3.tlog", [
        (u0, (s, 0, 0, s), (1.0, 2.0, -0.5)),
        (u0, (s, 0, 0, s), (1.0, 2.0, -0.5)),          # the same sample twice (also sent to the vehicle)
        (u0 + 10_000, (s, 0, 0, s), (1.1, 2.0, -0.5)),
        (u0 + 20_000, (1.0, 0, 0, 0), (0.0, 0.0, -1.0)),
    ])
    # vehicle 5: pitch +90 deg about NED east from heading north: nose up, body x along -z_ned
    _write_tlog(tmp_path / "vehicle-5.tlog", [(u0 + 10_000, (s, 0, s, 0), (0.0, -3.0, -2.0))])
    clock = VirtualClock(start=100.0)
    src = LogReplaySource(tmp_path, {3: 0, 5: 1}, clock)
    assert len(src.frames) == 3
    f0, = src.ready(100.0)
    assert list(f0.vehicle) == [0] and f0.t_sample == 100.0
    assert np.allclose(f0.pos[0], [2.0, 1.0, 0.5]) and _same_rotation(f0.quat[0], [1, 0, 0, 0], 1e-6)
    f1, = src.ready(100.015)
    assert list(f1.vehicle) == [0, 1] and f1.t_sample == pytest.approx(100.01)
    assert np.allclose(f1.pos, [[2.0, 1.1, 0.5], [-3.0, 0.0, 2.0]])
    # nose up, belly north: body x -> up, body left (FLU y) -> west, body up (FLU z) -> south,
    # i.e. R = Rz(90 deg) Ry(-90 deg) in ENU (NED heading north is ENU yaw +90 deg)
    r = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    assert np.allclose(quat_to_rot(f1.quat[1:2])[0], r, atol=1e-6)
    assert _same_rotation(f1.quat[1], quat_ypr(math.pi / 2, -math.pi / 2, 0.0), 1e-6)
    f2, = src.ready(1000.0)
    assert np.allclose(f2.pos[0], [0.0, 0.0, 1.0]) and _same_rotation(f2.quat[0], quat_ypr(math.pi / 2, 0, 0), 1e-6)
    assert src.done and src.ready(2000.0) == []
    # one file, default mapping
    assert LogReplaySource(tmp_path / "vehicle-5.tlog", None, clock).sysid_to_index == {5: 0}


def test_source_arrival_flag_waits_as_an_event():
    """GIVEN the flag by which the reader thread wakes a MotionCaptureSource's wait() (one raw lock)
    WHEN it is waited on clear, set by another thread during a wait, waited on set, cleared, and
    set and cleared 5000 times each by two threads while a third waits
    THEN a wait on it clear returns False after its timeout, a wait returns True as soon as the other
    thread sets it, a wait on it set returns True at once (and leaves it set), a clear makes the
    next wait time out again, and the race raises nothing and leaves it as the last call does."""
    import threading
    from microswarm.mocap.sources import _Flag
    flag = _Flag()
    t0 = time.monotonic()
    assert not flag.wait(0.05) and time.monotonic() - t0 >= 0.05 and not flag.is_set()
    setter = threading.Timer(0.05, flag.set)
    t0 = time.monotonic()
    setter.start()
    assert flag.wait(5.0) and time.monotonic() - t0 < 2.0
    t0 = time.monotonic()
    assert flag.wait(5.0) and flag.wait(0.0) and flag.is_set() and time.monotonic() - t0 < 0.5
    flag.clear()
    flag.clear()                                              # twice: no error
    assert not flag.is_set() and not flag.wait(0.01)

    stop = threading.Event()
    waits = []
    waiter = threading.Thread(target=lambda: [waits.append(flag.wait(0.001)) for _ in iter(stop.is_set, True)])
    waiter.start()
    errors = []

    def hammer_with(f):
        try:
            for _ in range(5000):
                f()
        except Exception as exc:   # noqa: BLE001 - a double release would raise here, in the thread
            errors.append(exc)

    hammer = [threading.Thread(target=hammer_with, args=(f,)) for f in (flag.set, flag.clear)]
    for h in hammer:
        h.start()
    for h in hammer:
        h.join()
    stop.set()
    waiter.join()
    flag.set()
    assert flag.is_set() and flag.wait(0.0)
    flag.clear()
    assert not flag.is_set() and not flag.wait(0.0) and waits and not errors
