"""The NatNet server (mocap/natnet_server.py) read by two independent clients, on 127.0.0.1 only.

- ``motioncapture`` (libmotioncapture's OptiTrack backend), in a child process: its
  ``connect`` holds the GIL and has no timeout, so a hang must not take pytest with it;
- the ``natnet`` package's ``NatNetClient`` in unicast mode, in this process;
- plus the byte layouts parsed here with struct, and the command-port behaviour.

Ports are drawn at random and checked free (command and data port) for each test.
"""
from __future__ import annotations

import json
import math
import random
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from microswarm.mocap import natnet_server as nn
from microswarm.mocap.natnet_server import NatNetBindError, NatNetClosedError, NatNetServer

BODIES = {1: "vehicle1", 2: "vehicle2", 3: "vehicle3"}


def quat_ypr(yaw: float, pitch: float, roll: float) -> list[float]:
    """[w, x, y, z] of R = Rz(yaw) Ry(pitch) Rx(roll) [rad] (body FLU -> world ENU)."""
    cy, sy, cp, sp, cr, sr = (f(a / 2) for a in (yaw, pitch, roll) for f in (math.cos, math.sin))
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


# Yawed, tilted poses [m], [w, x, y, z]: an axis or component-order mix-up changes them.
POSES = {
    1: ([1.25, -0.5, 1.0], quat_ypr(math.radians(45), 0.0, 0.0)),
    2: ([-0.75, 2.0, 0.35], quat_ypr(math.radians(30), math.radians(-10), math.radians(20))),
    3: ([0.1, 0.2, 0.3], quat_ypr(math.radians(-120), math.radians(5), math.radians(-15))),
}


def free_ports(data_ports: int = 1) -> int:
    """A random command port on 127.0.0.1 whose next ``data_ports`` ports are free too (UDP)."""
    for _ in range(200):
        port = random.randint(20000, 60000)
        socks = []
        try:
            for p in range(port, port + 1 + data_ports):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return port
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free UDP port pair on 127.0.0.1")


class Publisher:
    """Publishes POSES at ~100 Hz from a thread until stopped (the simulator's role)."""

    def __init__(self, server: NatNetServer, poses=POSES, latency=0.004):
        self.server, self.poses, self.latency = server, poses, latency
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        k = 0
        while not self._stop.is_set():
            self.server.publish(k, 0.01 * k, self.poses, latency=self.latency)
            k += 1
            time.sleep(0.01)

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=1.0)


def _f32(v) -> np.ndarray:
    return np.asarray(v, np.float32).astype(float)


# -- byte layouts -------------------------------------------------------------------------
def test_packet_layouts():
    """GIVEN a server of three named bodies and a frame with body 1 tracked, yawed 45 deg
    (qw and qz differ and are non-zero: a w-first order on the wire shows), bodies 2, 3 not in it
    WHEN its SERVERINFO, MODELDEF and FRAMEOFDATA packets are parsed here with struct
    THEN every field is at its NatNet 3.1 offset: app name, version 3.1, clock rate, data port
    (command + 1), one 24-byte rigid-body description per body with the right id and name and
    nothing after them, the tracked body at its float32 pose with the quaternion as qx qy qz qw
    and its marker error, the others untracked, and the 4 ms latency read back from the
    mid-exposure and data-received stamps."""
    with NatNetServer(BODIES, command_port=free_ports()) as srv:
        info = srv.server_info()
        mid, size = struct.unpack_from("<HH", info)
        assert (mid, size, len(info)) == (nn.NAT_SERVERINFO, 279, 283)
        assert info[4:14] == b"microswarm" and info[14:260].strip(b"\0") == b""
        assert tuple(info[264:268]) == (3, 1, 0, 0)
        freq, data_port, mcast, group = struct.unpack_from("<QHB4s", info, 268)
        assert (freq, data_port, mcast, group) == (nn.CLOCK_HZ, srv.command_port + 1, 0, bytes(4))

        md = srv.model_definitions()
        mid, size = struct.unpack_from("<HH", md)
        assert mid == nn.NAT_MODELDEF and size == len(md) - 4
        count, = struct.unpack_from("<i", md, 4)
        off, names = 8, {}
        for _ in range(count):
            typ, = struct.unpack_from("<i", md, off)
            end = md.index(b"\0", off + 4)
            name = md[off + 4:end].decode()
            rid, parent, ox, oy, oz, nmark = struct.unpack_from("<ii3fi", md, end + 1)
            assert (typ, parent, ox, oy, oz, nmark) == (1, -1, 0.0, 0.0, 0.0, 0)
            names[rid] = name
            off = end + 1 + 24
        assert names == BODIES and off == len(md)

        fr = srv.frame(42, 1.5, {1: POSES[1]}, latency=0.004, marker_error=0.0002)
        mid, size = struct.unpack_from("<HH", fr)
        assert mid == nn.NAT_FRAMEOFDATA and size == len(fr) - 4
        number, nsets, nother, nrb = struct.unpack_from("<iiii", fr, 4)
        assert (number, nsets, nother, nrb) == (42, 0, 0, 3)
        rb = [struct.unpack_from("<i3f4ffh", fr, 20 + 38 * j) for j in range(3)]
        (p, q) = POSES[1]
        assert rb[0][0] == 1 and np.allclose(rb[0][1:4], p, atol=1e-6)
        assert np.allclose(rb[0][4:8], [q[1], q[2], q[3], q[0]], atol=1e-7)   # qx qy qz qw
        assert math.isclose(rb[0][8], 0.0002, rel_tol=1e-6) and rb[0][9] == 1
        assert [r[9] for r in rb[1:]] == [0, 0]                                # untracked
        off = 20 + 38 * 3
        assert struct.unpack_from("<iiii", fr, off) == (0, 0, 0, 0)
        tc, sub, ts, mid_exp, recv, tx, params, eod = struct.unpack_from("<IIdQQQhi", fr, off + 16)
        assert (tc, sub, ts, params, eod) == (0, 0, 1.5, 0, 0)
        assert (recv - mid_exp) / nn.CLOCK_HZ == pytest.approx(0.004) and tx == recv
        assert off + 16 + struct.calcsize("<IIdQQQhi") == len(fr)


def test_command_port_requests():
    """GIVEN a running server and one client socket on 127.0.0.1 that talks to its command port
    WHEN the client connects, asks for an unknown request, the model definitions and a frame,
    sends a keep-alive and then disconnects
    THEN each request gets its reply (unknown -> UNRECOGNIZED_REQUEST, counted once); frames go
    to the client's command socket only after its handshake (model definitions asked for),
    to its host's data port always; the last frame is returned on request, a keep-alive gets
    no reply, and after the disconnect the client is forgotten and a publish reaches nobody."""
    port = free_ports()
    with NatNetServer(BODIES, command_port=port) as srv, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
        c.bind(("127.0.0.1", 0))
        c.settimeout(1.0)

        def ask(mid, body=b""):
            c.sendto(struct.pack("<HH", mid, len(body)) + body, ("127.0.0.1", port))
            return c.recvfrom(65535)[0]

        assert struct.unpack_from("<H", ask(nn.NAT_CONNECT, b"Ping\0"))[0] == nn.NAT_SERVERINFO
        assert ask(nn.NAT_REQUEST, b"TimelinePlay\0") == struct.pack("<HH", nn.NAT_UNRECOGNIZED_REQUEST, 0)
        # before its handshake is over (model definitions asked for), no frame comes to the
        # client's command socket, where it waits for replies; only to its host's data port
        assert set(srv.destinations()) == {("127.0.0.1", srv.data_port)}
        assert struct.unpack_from("<H", ask(nn.NAT_REQUEST_MODELDEF))[0] == nn.NAT_MODELDEF
        t0 = time.monotonic()        # the server thread marks the handshake done right after its reply
        while c.getsockname() not in srv.destinations() and time.monotonic() - t0 < 1.0:
            time.sleep(0.001)
        srv.publish(7, 0.07, POSES)
        assert c.recvfrom(65535)[0] == srv.frame(7, 0.07, POSES)           # frames come to the client
        assert ask(nn.NAT_REQUEST_FRAMEOFDATA) == srv.frame(7, 0.07, POSES)
        c.sendto(struct.pack("<HH", nn.NAT_KEEPALIVE, 0), ("127.0.0.1", port))
        with pytest.raises(socket.timeout):
            c.settimeout(0.2)
            c.recvfrom(65535)                                               # no reply to keep-alive
        assert srv.clients == [c.getsockname()]
        assert set(srv.destinations()) == {c.getsockname(), ("127.0.0.1", srv.data_port)}
        c.sendto(struct.pack("<HH", nn.NAT_DISCONNECT, 0), ("127.0.0.1", port))
        t0 = time.monotonic()
        while srv.clients and time.monotonic() - t0 < 1.0:
            time.sleep(0.01)
        assert srv.clients == [] and srv.publish(8, 0.08, POSES) == 0
        assert srv.stats["unrecognized"] == 1


def test_errors_and_bounded_close():
    """GIVEN a server bound to a command port
    WHEN a second server asks for the same port, the first one is closed, a publish follows,
    and servers with an unsupported NatNet version (4.1) or an empty body name are made
    THEN the bind error names the port; close returns with the command thread stopped (not
    merely left behind by a timed-out join) and the port free to bind again; a publish on a
    closed server raises NatNetClosedError; the bad version and the bad name raise ValueError."""
    port = free_ports()
    srv = NatNetServer(BODIES, command_port=port)
    with pytest.raises(NatNetBindError, match=str(port)):
        NatNetServer(BODIES, command_port=port)
    srv.close()
    # bounded close, judged by its effect: the command thread ended (close joins it with a
    # 1 s timeout) and the socket is released, so the same port binds again
    assert not srv._thread.is_alive()
    NatNetServer(BODIES, command_port=port).close()
    with pytest.raises(NatNetClosedError):
        srv.publish(0, 0.0, POSES)
    with pytest.raises(ValueError, match="version"):
        NatNetServer(BODIES, command_port=free_ports(), version=(4, 1, 0, 0))
    with pytest.raises(ValueError, match="name"):
        NatNetServer({1: ""}, command_port=free_ports())


# -- libmotioncapture ---------------------------------------------------------------------
_MC_CLIENT = r"""
import json, sys, motioncapture
mc = motioncapture.connect("optitrack", {"hostname": "127.0.0.1", "port_command": sys.argv[1]})
for _ in range(5):
    mc.waitForNextFrame()
    print(json.dumps({n: [list(map(float, rb.position)),
                          [rb.rotation.w, rb.rotation.x, rb.rotation.y, rb.rotation.z]]
                      for n, rb in mc.rigidBodies.items()}), flush=True)
"""


def test_motioncapture_optitrack_reads_server():
    """GIVEN the server publishing the three yawed and tilted POSES at ~100 Hz (different per body,
    so a body or axis mix-up shows), and libmotioncapture's OptiTrack client in a child
    process (its connect has no timeout: a hang ends in the subprocess timeout, not pytest's)
    WHEN the client reads five frames
    THEN every frame names the three bodies and carries each one's position and quaternion
    exactly as float32 (NatNet's qx qy qz qw turned back into w x y z)."""
    pytest.importorskip("motioncapture")
    port = free_ports()
    with NatNetServer(BODIES, command_port=port) as srv:
        pub = Publisher(srv)
        try:
            proc = subprocess.run([sys.executable, "-c", _MC_CLIENT, str(port)],
                                  capture_output=True, text=True, timeout=30)
        finally:
            pub.stop()
    frames = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert proc.returncode == 0 and len(frames) == 5, proc.stdout + proc.stderr
    for fr in frames:
        assert set(fr) == set(BODIES.values())
        for i, name in BODIES.items():
            p, q = fr[name]
            assert np.array_equal(p, _f32(POSES[i][0]))          # float32 on the wire, exactly
            assert np.array_equal(q, _f32(POSES[i][1]))


_MC_COUNTING = r"""
import sys, time, motioncapture
mc = motioncapture.connect("optitrack", {"hostname": "127.0.0.1", "port_command": sys.argv[1]})
gap, last = 0.0, None
for k in range(int(sys.argv[2])):
    mc.waitForNextFrame()
    now = time.monotonic()
    if k == 0:
        print("first", sorted(mc.rigidBodies), flush=True)
    else:
        gap = max(gap, now - last)
    last = now
print("done", sorted(mc.rigidBodies), "gap", gap, flush=True)
"""


def test_two_motioncapture_clients_on_one_host_each_get_every_frame():
    """GIVEN the server publishing at ~100 Hz, and libmotioncapture client A reading 400 frames
    (4 s) and timing the longest gap between two of them
    WHEN, once A has its first frame, a second, passive libmotioncapture client B on the same
    host connects and reads 200 frames (2 s: a user's viewer beside the daemon)
    THEN both finish with every body named, and A's longest gap stays under 0.5 s: each was
    announced its own data port (A the data port, B the next), where before B bound the same
    port and took A's stream for as long as it ran (the daemon's vehicles were disarmed by
    the mocap failsafe 0.9 s later)."""
    pytest.importorskip("motioncapture")
    port = free_ports(data_ports=2)
    with NatNetServer(BODIES, command_port=port) as srv:
        pub = Publisher(srv)
        try:
            a = subprocess.Popen([sys.executable, "-c", _MC_COUNTING, str(port), "400"],
                                 stdout=subprocess.PIPE, text=True)
            first = ""
            t0 = time.monotonic()
            while not first.startswith("first") and time.monotonic() - t0 < 20:
                first = a.stdout.readline()
            b = subprocess.run([sys.executable, "-c", _MC_COUNTING, str(port), "200"],
                               capture_output=True, text=True, timeout=30)
            try:
                out_a = first + a.communicate(timeout=30)[0]
            finally:
                a.kill()
        finally:
            pub.stop()
    names = str(sorted(BODIES.values()))
    assert a.returncode == 0 and f"done {names}" in out_a, out_a
    assert b.returncode == 0 and f"done {names}" in b.stdout, b.stdout + b.stderr
    assert float(out_a.split("gap")[-1]) < 0.5, out_a


def test_a_data_port_nobody_listens_on_is_taken_back():
    """GIVEN two raw clients on one host that connect (A first) and never listen on the data
    ports they are announced
    WHEN frames are published at ~100 Hz for RECLAIM_S and a little more
    THEN A was announced the data port and B the next one (in their SERVERINFO bytes); both
    ports refused frames (ICMP port unreachable) and were taken back, so a third client that
    connects afterwards is announced the data port again; the refusals are counted, not raised."""
    port = free_ports(data_ports=2)
    with NatNetServer(BODIES, command_port=port) as srv:
        socks = []

        def connect() -> int:
            c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            c.bind(("127.0.0.1", 0))
            c.settimeout(1.0)
            socks.append(c)
            c.sendto(struct.pack("<HH", nn.NAT_CONNECT, 0), ("127.0.0.1", port))
            info = c.recvfrom(65535)[0]
            return struct.unpack_from("<QHB4s", info, 268)[1]

        try:
            assert [connect(), connect()] == [port + 1, port + 2]
            t0 = time.monotonic()
            k = 0
            while srv.stats["reclaimed"] < 2 and time.monotonic() - t0 < 3 * nn.RECLAIM_S:
                srv.publish(k, 0.01 * k, POSES)
                k += 1
                time.sleep(0.01)
            assert srv.stats["reclaimed"] == 2 and srv.stats["refused"] > 0
            assert time.monotonic() - t0 >= nn.RECLAIM_S
            assert connect() == port + 1
        finally:
            for c in socks:
                c.close()


# -- the natnet package -------------------------------------------------------------------
def test_natnet_package_client_reads_server():
    """GIVEN the server with three bodies described, of which only bodies 1 and 2 are published
    (body 3 must come out untracked), with 4 ms latency
    WHEN the ``natnet`` package's NatNetClient connects in unicast, asks for the model
    definitions and receives at least five frames
    THEN it sees application "microswarm" and protocol 3.1, the described names, bodies 1 and
    2 tracked at their float32 poses in NatNet order qx qy qz qw, body 3 not tracked, the
    4 ms latency from the stamps, and the frame timestamp 10 ms per frame number."""
    natnet = pytest.importorskip("natnet")
    port = free_ports()
    with NatNetServer(BODIES, command_port=port) as srv:
        client = natnet.NatNetClient(server_ip_address="127.0.0.1", local_ip_address="127.0.0.1",
                                     command_port=port, data_port=port + 1, use_multicast=False)
        frames, descs = [], []
        client.on_data_frame_received_event.handlers.append(frames.append)
        client.on_data_description_received_event.handlers.append(descs.append)
        client.connect(timeout=10.0)
        try:
            assert client.server_info.application_name == "microswarm"
            assert client.protocol_version == natnet.Version(3, 1, 0, 0)
            client.request_modeldef()
            client.run_async()
            pub = Publisher(srv, poses={1: POSES[1], 2: POSES[2]}, latency=0.004)
            t0 = time.monotonic()
            while (len(frames) < 5 or not descs) and time.monotonic() - t0 < 3.0:
                time.sleep(0.02)
            pub.stop()
        finally:
            client.shutdown()
    assert descs and {d.id_num: d.name for d in descs[0].rigid_bodies} == BODIES
    assert len(frames) >= 5
    fr = frames[-1]
    rbs = {rb.id_num: rb for rb in fr.rigid_bodies}
    for i in (1, 2):
        p, q = POSES[i]
        assert rbs[i].tracking_valid and np.array_equal(rbs[i].pos, _f32(p))
        assert np.array_equal(rbs[i].rot, _f32([q[1], q[2], q[3], q[0]]))   # NatNet order qx qy qz qw
    assert not rbs[3].tracking_valid                                        # described, not published
    s = fr.suffix
    assert (s.stamp_data_received - s.stamp_camera_mid_exposure) / nn.CLOCK_HZ == pytest.approx(0.004)
    assert s.timestamp == pytest.approx(fr.prefix.frame_number * 0.01)
