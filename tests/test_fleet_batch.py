"""The loopback's batched paths against the per-vehicle ones they replace, byte for byte.

- the firmware binding: a tick's deliveries in one C call (``FirmwareFleet.rx_many``), every
  vehicle's bytes in one (``tx_all``), the step on the plant's float64 arrays written into a
  buffer (``step(out=)``), against ``fw_rx`` per packet, ``fw_tx`` per vehicle and the float32
  ``fw_fleet_step`` that the binding called before;
- the loopback fleet: ``LoopbackFleet.advance_to`` against its loop as it was (per-vehicle calls),
  same seed, same radio traffic: the same plant state and the same bytes on the air;
- the NatNet server: frames packed in one numpy pass against the per-body ``struct`` packing it
  replaced (and read back field by field);
- the vehicles' UDP endpoints: every waiting datagram taken in one call, in order.

Frames to the vehicles are made by pymavlink (the base station is 255/190).
"""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from microswarm.airframe import GRAVITY, load_airframe
from microswarm.bridge.links.loopback import RadioMedium
from microswarm.clock import VirtualClock
from microswarm.mocap import natnet_server as nn
from microswarm.mocap.natnet_server import NatNetServer

fw = pytest.importorskip("microswarm.bridge.loopback.firmware")

AF = load_airframe()
SYSIDS = [3, 7, 8, 21, 200, 250]


def _fleet(sysids=SYSIDS):
    try:
        return fw.FirmwareFleet(sysids)
    except fw.FirmwareNotBuilt as exc:
        pytest.fail(str(exc))


class Traffic:
    """A base station's packets to the vehicles, drawn from a seeded generator: arm commands,
    attitude setpoints, a frame with a bad CRC, a frame cut in two packets, two frames in one
    packet, empty packets, bytes of garbage."""

    def __init__(self, sysids, seed):
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.sysids, self.rng = list(sysids), np.random.default_rng(seed)
        self.cut: list[tuple[int, bytes]] = []        # second halves, sent on the next tick

    def _frame(self, i: int, t_ms: int) -> bytes:
        sysid = self.sysids[i]
        kind = self.rng.integers(0, 4)
        if kind == 0:
            return self.mav.command_long_encode(sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                1, 0, 0, 0, 0, 0, 0).pack(self.mav)
        tilt = self.rng.normal(0.0, 0.05, 2)
        q = [math.cos(tilt[0]), math.sin(tilt[0]), 0.0, 0.0]
        return self.mav.set_attitude_target_encode(t_ms, sysid, 1, 0, q, 0.0, float(tilt[1]), 0.0,
                                                   float(self.rng.uniform(0.3, 0.7))).pack(self.mav)

    def packets(self, t_ms: int) -> list[tuple[int, bytes]]:
        out, self.cut = self.cut, []
        for _ in range(self.rng.integers(0, 2 * len(self.sysids))):
            i = int(self.rng.integers(0, len(self.sysids)))
            data = self._frame(i, t_ms)
            how = self.rng.integers(0, 8)
            if how == 1:                               # a bad CRC
                data = data[:-1] + bytes([data[-1] ^ 0x5A])
            elif how == 2:                             # cut: the rest comes as a packet of its own
                k = int(self.rng.integers(1, len(data)))
                data, rest = data[:k], data[k:]
                self.cut.append((i, rest))
            elif how == 3:
                data += self._frame(i, t_ms)
            elif how == 4:
                data = b""
            elif how == 5:
                data = self.rng.integers(0, 256, int(self.rng.integers(1, 40)), dtype=np.uint8).tobytes()
            out.append((i, data))
        return out


def test_batched_firmware_calls_match_the_per_vehicle_calls():
    """GIVEN twin firmware fleets of six vehicles (system ids up to 250) and 2 s of a base
    station's traffic at 600 Hz: arm commands, setpoints, bad CRCs, cut frames, two frames in a
    packet, empty packets, garbage; noisy IMU readings
    WHEN one twin takes each tick's packets one FFI call each (fw_rx), steps through the float32
    fw_fleet_step and is drained vehicle by vehicle (fw_tx), and the other takes them with one
    rx_many, steps with step(out=) on float64 and is drained with one tx_all, both drained at the
    same irregular times after a first 0.67 s without (long enough for their queues to overflow)
    THEN every tick's rotor commands are bit-equal, every drain gives the same bytes per vehicle,
    and the statuses end equal, with frames accepted, bad CRCs, resyncs and dropped telemetry
    counted (each path was exercised)."""
    ref, batched = _fleet(), _fleet()
    n = len(SYSIDS)
    traffic = Traffic(SYSIDS, seed=5)
    rng = np.random.default_rng(6)
    g32, a32, r32 = (np.zeros((n, k), np.float32) for k in (3, 3, 4))
    pg, pa, pr = (fw._ffi.from_buffer("float[]", x) for x in (g32, a32, r32))
    out = np.zeros((n, 4))
    drained = 0
    for tick in range(1200):
        packets = traffic.packets(tick * 5 // 3)
        frames_ref = sum(ref.rx(i, d) for i, d in packets)
        assert batched.rx_many(packets) == frames_ref
        gyro = rng.normal(0.0, 0.2, (n, 3))
        accel = rng.normal(0.0, 0.3, (n, 3)) + [0.0, 0.0, GRAVITY]
        g32[...], a32[...] = gyro, accel                        # the old binding's float32 buffers
        ref._lib.fw_fleet_step(ref._p, n, pg, pa, pr)
        got = batched.step(gyro, accel, out=out)
        assert got is out and np.array_equal(out, r32.astype(np.float64))
        if tick > 400 and rng.random() < 0.3:                # nothing drained for 0.67 s first
            assert batched.tx_all() == [ref.tx(i) for i in range(n)]
            drained += 1
    assert drained > 100
    statuses = [ref.status(i) for i in range(n)]
    assert [batched.status(i) for i in range(n)] == statuses
    total = {k: sum(s[k] for s in statuses) for k in ("rx_frames", "rx_bad_crc", "rx_resync", "tx_overflow")}
    assert all(v > 0 for v in total.values()), total


def test_tx_all_into_a_short_buffer_leaves_the_rest_queued():
    """GIVEN twin fleets of six vehicles, each with telemetry queued over 0.1 s
    WHEN one is drained through fw_fleet_tx into a 300-byte buffer, then vehicle by vehicle
    THEN the call fills the buffer with whole prefixes in vehicle order (end offsets rising to
    300, vehicles past the cut get nothing), and what it took plus what stayed queued is what the
    other twin's per-vehicle drain gives."""
    ref, cut = _fleet(), _fleet()
    n = len(SYSIDS)
    rest = np.tile([0.0, 0.0, GRAVITY], (n, 1))
    for _ in range(60):
        ref.step(np.zeros((n, 3)), rest)
        cut.step(np.zeros((n, 3)), rest)
    want = [ref.tx(i) for i in range(n)]
    assert sum(map(len, want)) > 300
    buf = np.zeros(300, np.uint8)
    end = np.zeros(n, np.int32)
    total = cut._lib.fw_fleet_tx(cut._p, n, fw._ffi.from_buffer("uint8_t[]", buf), len(buf),
                                 fw._ffi.from_buffer("int32_t[]", end))
    assert total == 300 and end[-1] == 300 and np.all(np.diff(end) >= 0)
    starts = np.concatenate([[0], end[:-1]])
    got = [buf[s:e].tobytes() + cut.tx(i) for i, (s, e) in enumerate(zip(starts, end))]
    assert got == want


def test_rx_many_refuses_a_vehicle_outside_the_fleet():
    """GIVEN a fleet of six vehicles
    WHEN rx_many is given no packets, then a list with index 6 in it
    THEN the first completes no frame, the second raises IndexError naming the index, as rx does."""
    fleet = _fleet()
    assert fleet.rx_many([]) == 0
    with pytest.raises(IndexError, match="vehicle index 6 outside 0..5"):
        fleet.rx_many([(0, b"\xfd"), (6, b"\xfd")])


def _advance_as_it_was(fleet, t):
    """LoopbackFleet.advance_to with one FFI call per delivered packet and per vehicle's
    telemetry, and the float32 step: the reference."""
    from microswarm.bridge.loopback.fleet import BATTERY_SAMPLE_EVERY, FW_RATE_HZ
    fwf = fleet.firmware
    if not hasattr(fwf, "_ref32"):
        bufs = [np.zeros((fleet.n, k), np.float32) for k in (3, 3, 4)]
        fwf._ref32 = bufs, [fw._ffi.from_buffer("float[]", b) for b in bufs]
    (g32, a32, r32), (pg, pa, pr) = fwf._ref32
    target = int(round(t * FW_RATE_HZ + 1e-9))
    while fleet.ticks < target:
        now = fleet.time
        for channel, data in fleet.medium.take_for_vehicles(now):
            i = fleet._vehicle_on.get(channel)
            if i is not None:
                fwf.rx(i, data)
        gyro, accel = fleet.imu.sample(fleet.plant)
        if fleet.plant.battery and fleet.ticks % BATTERY_SAMPLE_EVERY == 0:
            fwf.set_battery(fleet.plant.battery_voltage, fleet.plant.battery_current)
        g32[...], a32[...] = gyro, accel
        fwf._lib.fw_fleet_step(fwf._p, fleet.n, pg, pa, pr)
        fleet.plant.step(r32.astype(np.float64), fleet.dt)
        fleet.ticks += 1
        if fleet.ticks % fleet.mocap_every == 0:
            fleet.mocap.capture(fleet.time, fleet.plant)
        if fleet.ticks % fleet.tx_every == 0:
            now = fleet.time
            for i, channel in fleet.channel_of.items():
                data = fwf.tx(i)
                if data:
                    fleet.medium.from_vehicle(channel, data, now)


def test_loopback_fleet_flies_as_it_did_per_vehicle():
    """GIVEN twin loopback fleets of 12 vehicles (same seed, battery model on), each on a radio
    medium of 2 ms latency and 5 % loss (same seed), armed and sent level setpoints at 100 Hz
    with a vertical hold at 1 m, for 2 s
    WHEN one is advanced by LoopbackFleet.advance_to (batched calls) and the other by the
    per-vehicle loop it replaced
    THEN positions, attitudes, velocities, rotor speeds and battery charge are bit-equal at every
    10 ms, every mocap frame is equal, and the bytes the vehicles put on the air are the same."""
    from microswarm.bridge.loopback.fleet import LoopbackFleet
    from microswarm.bridge.mavlink.boundary import GroupCodec
    n = 12
    sysids = list(range(1, n + 1))
    starts = np.column_stack([0.4 * np.arange(n), np.zeros(n), np.zeros(n)])
    twins = []
    for _ in range(2):
        clock = VirtualClock()
        fleet = LoopbackFleet(AF, sysids, starts, np.random.default_rng(11), battery=True)
        medium = RadioMedium(clock, 0.002, 0.05, np.random.default_rng(12))
        fleet.attach(medium, {s: s for s in sysids})
        twins.append((fleet, medium, clock, GroupCodec(sysids)))
    heard = [[], []]
    hover = AF.hover_thrust_normalised
    for k in range(200):
        for j, (fleet, medium, clock, codec) in enumerate(twins):
            clock.sleep_until(k * 0.01)
            p = fleet.plant
            thrust = np.clip(hover * (1.0 + (12.0 * (1.0 - p.pos[:, 2]) - 6.0 * p.vel[:, 2]) / GRAVITY), 0, 1)
            rest = np.zeros((n, 3))
            frames, _ = codec.control(np.arange(n), 10 * k, np.tile([1.0, 0, 0, 0], (n, 1)), rest, thrust,
                                      rest, rest, rest)
            for i in range(n):
                if k % 50 == 0:
                    medium.transmit("m", sysids[i], codec.arm(i, True), None)
                medium.transmit("m", sysids[i], frames[i], None)
            if j == 0:
                fleet.advance_to((k + 1) * 0.01)
            else:
                _advance_as_it_was(fleet, (k + 1) * 0.01)
            clock.sleep_until((k + 1) * 0.01)
            heard[j] += medium.receive(sysids, clock.now())
        (a, *_), (b, *_) = twins
        for name in ("pos", "R", "vel", "omega", "rotor_speed", "battery_soc"):
            assert np.array_equal(getattr(a.plant, name), getattr(b.plant, name)), (k, name)
        for fa, fb in zip(a.mocap.ready(a.time), b.mocap.ready(b.time)):
            assert np.array_equal(fa.pos, fb.pos, equal_nan=True) and np.array_equal(fa.quat, fb.quat, equal_nan=True)
    assert heard[0] == heard[1] and len(heard[0]) > 1000
    assert twins[0][0].plant.pos[:, 2].min() > 0.5           # they took off: the full path ran
    assert {twins[0][0].firmware.status(i)["state_name"] for i in range(n)} == {"flying"}


# -- NatNet --------------------------------------------------------------------------------
def _frame_per_body(bodies, frame_number, t, poses, latency=0.0, marker_error=0.0) -> bytes:
    """NAT_FRAMEOFDATA as the server packed it before, body by body with struct: the reference."""
    rbs = []
    for i in sorted(set(bodies) | {int(k) for k in poses}):
        pose = poses.get(i)
        vals = [float(v) for v in (*pose[0], *pose[1])] if pose is not None else []
        if len(vals) == 7 and all(math.isfinite(v) for v in vals):
            x, y, z, qw, qx, qy, qz = vals
            rbs.append(struct.pack("<i3f4ffh", i, x, y, z, qx, qy, qz, qw, marker_error, 0x01))
        else:
            rbs.append(struct.pack("<i3f4ffh", i, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0x00))
    stamp = max(0, int(round(t * nn.CLOCK_HZ)))
    later = max(0, int(round((t + latency) * nn.CLOCK_HZ)))
    payload = b"".join([struct.pack("<iii", int(frame_number) & 0x7FFFFFFF, 0, 0), struct.pack("<i", len(rbs)),
                        *rbs, struct.pack("<iiii", 0, 0, 0, 0), struct.pack("<IId", 0, 0, float(t)),
                        struct.pack("<QQQ", stamp, later, later), struct.pack("<hi", 0, 0)])
    return struct.pack("<HH", nn.NAT_FRAMEOFDATA, len(payload)) + payload


def test_natnet_frames_are_packed_as_body_by_body():
    """GIVEN a NatNet server describing 250 bodies (ids 1..250) and 200 random frames: poses of a
    random subset, some with a NaN or an infinity, one of -0.0, bodies nobody described (ids 0,
    251, 1000), frame numbers past 2^31, latencies and marker errors
    WHEN each is packed by frame() (a dict of poses) and by frame_arrays() (the same as arrays)
    THEN both are the bytes of the per-body struct packing, and a frame read back with struct
    gives each tracked body its float32 pose in NatNet's qx qy qz qw order."""
    bodies = {i: f"vehicle{i}" for i in range(1, 251)}
    rng = np.random.default_rng(3)
    with NatNetServer(bodies, command_port=0) as srv:
        for f in range(200):
            ids = rng.choice(np.arange(1, 251), int(rng.integers(0, 251)), replace=False)
            if f % 5 == 0:
                ids = np.concatenate([ids, rng.choice([0, 251, 1000], int(rng.integers(1, 4)), replace=False)])
            pos = rng.normal(0.0, 3.0, (len(ids), 3))
            quat = rng.normal(0.0, 1.0, (len(ids), 4))
            quat /= np.linalg.norm(quat, axis=1, keepdims=True)
            if len(ids) > 3:
                pos[0, int(rng.integers(0, 3))] = np.nan
                quat[1, int(rng.integers(0, 4))] = np.inf
                pos[2, 0] = -0.0
            poses = {int(i): (pos[r], quat[r]) for r, i in enumerate(ids)}
            number, t = int(rng.integers(0, 2**32)), float(rng.uniform(0, 1e4))
            lat, err = float(rng.uniform(0, 0.02)), float(rng.uniform(0, 1e-3))
            want = _frame_per_body(bodies, number, t, poses, lat, err)
            assert srv.frame(number, t, poses, latency=lat, marker_error=err) == want
            assert srv.frame_arrays(number, t, ids, pos, quat, latency=lat, marker_error=err) == want
        # read back the last one
        nrb, = struct.unpack_from("<i", want, 16)
        got = {}
        for j in range(nrb):
            rid, x, y, z, qx, qy, qz, qw, e, params = struct.unpack_from("<i3f4ffh", want, 20 + 38 * j)
            got[rid] = ((x, y, z), (qw, qx, qy, qz), params)
        for r, i in enumerate(ids):
            if np.isfinite(pos[r]).all() and np.isfinite(quat[r]).all():
                p, q, params = got[int(i)]
                assert params == 1 and p == tuple(np.float32(pos[r]).tolist()) and q == tuple(np.float32(quat[r]).tolist())
            else:
                assert got[int(i)][2] == 0


def test_natnet_pose_too_large_for_float32_is_untracked():
    """GIVEN a server of two bodies
    WHEN body 1's x is 1e39 (finite as a double, beyond float32) and body 2's pose is ordinary
    THEN body 1 goes out untracked (the wire's float32 cannot carry it) and body 2 tracked."""
    with NatNetServer({1: "a", 2: "b"}, command_port=0) as srv:
        fr = srv.frame(1, 0.5, {1: ([1e39, 0, 0], [1, 0, 0, 0]), 2: ([1, 2, 3], [1, 0, 0, 0])})
    rb = [struct.unpack_from("<i3f4ffh", fr, 20 + 38 * j) for j in range(2)]
    assert rb[0] == (1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0)
    assert rb[1] == (2, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1)


# -- the vehicles' UDP endpoints -------------------------------------------------------------
def _udp_vehicles(sysids):
    import random
    from microswarm.bridge.loopback.udp_vehicles import UdpVehicles
    for _ in range(50):
        try:
            return UdpVehicles({s: s for s in sysids}, random.randint(20000, 60000 - 256))
        except OSError:
            continue
    pytest.fail("no free UDP ports")


def test_udp_vehicles_deliver_every_waiting_datagram_in_order_in_one_call():
    """GIVEN the UDP endpoints of vehicles 1, 2, 3 and a daemon socket that sent five datagrams
    to vehicle 1, one to vehicle 2 and none to vehicle 3
    WHEN take_for_vehicles is called, then again
    THEN the first call returns all six, each vehicle's in the order sent, and counts them; the
    second returns nothing."""
    import socket
    import time as _time
    io = _udp_vehicles([1, 2, 3])
    daemon = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        daemon.bind(("127.0.0.1", 0))
        port = {c: ep.address[1] for c, ep in io.endpoints.items()}
        for k in range(5):
            daemon.sendto(b"to1 %d" % k, ("127.0.0.1", port[1]))
        daemon.sendto(b"to2", ("127.0.0.1", port[2]))
        _time.sleep(0.05)
        got = io.take_for_vehicles(0.0)
        assert sorted(got) == sorted([(1, b"to1 %d" % k) for k in range(5)] + [(2, b"to2")])
        assert [d for c, d in got if c == 1] == [b"to1 %d" % k for k in range(5)]
        assert io.rx_datagrams == 6 and io.take_for_vehicles(0.0) == []
    finally:
        daemon.close()
        io.close()

