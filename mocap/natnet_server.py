"""A minimal OptiTrack NatNet server (unicast), so that real NatNet clients read simulated poses.

``microswarm sim`` serves its vehicles' rigid bodies with it (DESIGN.md, "Mocap from the
simulator"); the tests read it with ``motioncapture`` (libmotioncapture) and the ``natnet``
package.  The subset implemented (docs/natnet.md has the byte layouts):

    command port, from clients          reply
    NAT_CONNECT (0)                     NAT_SERVERINFO (1): app name, versions, clock, data port
    NAT_REQUEST_MODELDEF (4)            NAT_MODELDEF (5): one rigid-body description per body
    NAT_REQUEST_FRAMEOFDATA (6)         NAT_FRAMEOFDATA (7): the last published frame
    NAT_KEEPALIVE (10)                  none (the client is remembered)
    NAT_DISCONNECT (9)                  none (the client is forgotten)
    anything else                       NAT_UNRECOGNIZED_REQUEST (100), empty

:meth:`NatNetServer.publish` sends NAT_FRAMEOFDATA, unicast, to every client that has sent
anything to the command port: to the address it sent from (where the NatNet SDK's and the
``natnet`` package's unicast clients listen) and to its host at the data port its server
info announced (where libmotioncapture's unicast client binds); to the former only once the
client's handshake is over (see :meth:`NatNetServer.destinations`).  Each client of a host
is announced its own data port (the data port, then the next free ones), so that clients
on one machine each get every frame, as with Motive's unicast; a data port that refuses
frames for RECLAIM_S is taken back.  Nothing is multicast.

Wire format: little-endian, packed; every packet is ``uint16 message id, uint16 payload
bytes`` then the payload.  Frame of data as in NatNet 3.0/3.1 (the only versions served).

Frames: positions [m] and orientations are sent as given; microswarm publishes world ENU
(x east, y north, z up) directly, i.e. a Motive stream with "Up Axis: Z".  Quaternions are
given [w, x, y, z] (docs/conventions.md) and sent as NatNet orders them, qx qy qz qw.
"""
from __future__ import annotations

import selectors
import socket
import struct
import threading
import time
from typing import Mapping, Sequence

import numpy as np

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

DATASET_RIGIDBODY = 1          # data description type of a rigid body
CLOCK_HZ = 10_000_000          # ticks per second of the high-resolution stamps (as Windows' QPC)
APP_NAME = "microswarm"
APP_VERSION = (0, 1, 0, 0)
MAX_NAME = 255                 # NatNet names are C strings in 256-byte fields
SUPPORTED_VERSIONS = ((3, 0), (3, 1))
_POLL_S = 0.05                 # [s] how often the loop checks for close()

_HEADER = struct.Struct("<HH")
_RIGID_BODY = struct.Struct("<i3f4ffh")   # id, x y z, qx qy qz qw, mean marker error, params
# the same layout as a numpy record (packed, little-endian): a frame's bodies packed in one pass
_RIGID_BODY_DTYPE = np.dtype([("id", "<i4"), ("pos", "<f4", 3), ("quat", "<f4", 4), ("error", "<f4"),
                              ("params", "<i2")])
assert _RIGID_BODY_DTYPE.itemsize == _RIGID_BODY.size
_FRAME_TAIL = struct.Struct("<iiiiIIdQQQhi")   # skeletons .. devices, timecode, subframe, timestamp,
                                               # 3 stamps, frame params, end-of-data tag
_INT32 = (-2**31, 2**31 - 1)


HANDSHAKE_S = 1.0   # [s] after a client's first request, frames go to its command address anyway
RECLAIM_S = 2.0     # [s] of refused frames (ICMP port unreachable) after which a data port is taken back
REFUSAL_GAP_S = 0.5  # [s] refusals further apart than this do not make one streak
MAX_CLIENTS = 64    # clients remembered; beyond, the one heard from longest ago is forgotten


class NatNetError(Exception):
    """Base of the server's errors."""


class NatNetBindError(NatNetError):
    """The command port could not be bound (in use, or a bad address)."""


class NatNetClosedError(NatNetError):
    """publish() on a server that is closed."""


def _packet(message_id: int, payload: bytes = b"") -> bytes:
    if len(payload) > 0xFFFF:
        raise NatNetError(f"NatNet packet of {len(payload)} bytes exceeds the 16-bit size field")
    return _HEADER.pack(message_id, len(payload)) + payload


def _cstring(name: str) -> bytes:
    return name.encode() + b"\0"


class NatNetServer:
    """NatNet server for rigid bodies ``{id: name}`` on ``host`` (unicast).

    ``command_port`` is bound on ``host`` (0: any free port, read back from
    :attr:`command_port`); ``data_port`` (default command_port + 1) is announced in the
    server info to a host's first client, data_port + 1 to its second at the same time, and
    so on: frames go to each client's host at the port it was announced,
    each through its own connected socket so that a port nobody listens on is seen (ICMP
    port unreachable) and taken back after RECLAIM_S; the server does not bind them.
    ``version`` is the NatNet protocol version served (3.0 or 3.1).  A context manager;
    :meth:`close` stops the thread within about 0.1 s.
    """

    def __init__(self, bodies: Mapping[int, str], host: str = "127.0.0.1", command_port: int = 1510,
                 data_port: int | None = None, version: Sequence[int] = (3, 1, 0, 0)):
        version = tuple(int(v) for v in version) + (0,) * (4 - len(version))
        if version[:2] not in SUPPORTED_VERSIONS:
            raise ValueError(f"NatNet version {version} not served (supported: 3.0, 3.1)")
        self.bodies = {int(i): str(n) for i, n in bodies.items()}
        for i, name in self.bodies.items():
            if not name or len(name.encode()) > MAX_NAME or "\0" in name:
                raise ValueError(f"rigid body {i}: name {name!r} must be 1..{MAX_NAME} bytes, no NUL")
            if not _INT32[0] <= i <= _INT32[1]:
                raise ValueError(f"rigid body id {i} does not fit NatNet's int32")
        self._ids = np.array(sorted(self.bodies), np.int64)            # described bodies, in frame order
        self._untracked = np.zeros(len(self._ids), _RIGID_BODY_DTYPE)  # each one untracked: zeros, qw 1
        self._untracked["id"] = self._ids
        self._untracked["quat"][:, 3] = 1.0
        self.host, self.version = host, version
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, int(command_port)))
        except OSError as e:
            self._sock.close()
            raise NatNetBindError(f"NatNet command port {host}:{command_port}: {e.strerror or e}") from e
        self.command_port = self._sock.getsockname()[1]
        self.data_port = self.command_port + 1 if data_port is None else int(data_port)
        self._lock = threading.Lock()
        self._clients: dict[tuple[str, int], float] = {}   # command address -> last heard [s, monotonic]
        self._streams_at: dict[tuple[str, int], float] = {}  # command address -> when frames may go to it
        self._data_ports: dict[tuple[str, int], int] = {}    # command address -> its announced data port
        self._data_socks: dict[tuple[str, int], socket.socket] = {}  # (host, data port) -> connected socket
        self._refused: dict[tuple[str, int], tuple[float, float]] = {}  # (host, port) -> (streak start, last)
        self._reclaimed: set[tuple[str, int]] = set()        # clients whose data port refused frames
        self._last_frame: bytes | None = None
        self._t0 = time.monotonic()
        self.stats = {"requests": 0, "unrecognized": 0, "frames": 0, "sends": 0, "send_errors": 0,
                      "refused": 0, "reclaimed": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="natnet-server", daemon=True)
        self._thread.start()

    # -- packets --------------------------------------------------------------------------
    def server_info(self, data_port: int | None = None) -> bytes:
        """NAT_SERVERINFO (sSender_Server of NatNet 3): char[256] app name, uint8[4] app
        version, uint8[4] NatNet version, uint64 clock [ticks/s], uint16 data port (``data_port``,
        default :attr:`data_port`), uint8 multicast (0), uint8[4] multicast group (0.0.0.0)."""
        name = APP_NAME.encode().ljust(256, b"\0")
        port = self.data_port if data_port is None else data_port
        return _packet(NAT_SERVERINFO, name + bytes(APP_VERSION) + bytes(self.version)
                       + struct.pack("<QHB4s", CLOCK_HZ, port, 0, bytes(4)))

    def model_definitions(self) -> bytes:
        """NAT_MODELDEF: int32 dataset count, then per rigid body: int32 type (1), name C
        string, int32 id, int32 parent id (-1), float32[3] pivot offset (0), int32 marker
        count (0; NatNet 3 carries markers in the description)."""
        out = [struct.pack("<i", len(self.bodies))]
        for i, name in sorted(self.bodies.items()):
            out.append(struct.pack("<i", DATASET_RIGIDBODY) + _cstring(name)
                       + struct.pack("<ii3fi", i, -1, 0.0, 0.0, 0.0, 0))
        return _packet(NAT_MODELDEF, b"".join(out))

    def frame(self, frame_number: int, t: float, poses: Mapping[int, tuple],
              latency: float = 0.0, marker_error: float = 0.0) -> bytes:
        """NAT_FRAMEOFDATA (NatNet 3.x) of every body: those in ``poses`` (id -> (pos [x, y,
        z] m, quat [w, x, y, z])) tracked, finite ones only; the others untracked (zeros,
        tracking-valid bit clear).  ``t`` [s] is the frame's timestamp; the camera
        mid-exposure stamp is t and the data-received and transmit stamps t + latency [s]
        (ticks of CLOCK_HZ), so a client reads ``latency`` from them.  The same packet as
        :meth:`frame_arrays` of the poses."""
        ids = sorted({int(k) for k in poses})
        pose7 = np.full((len(ids), 7), np.nan)
        for row, i in enumerate(ids):
            pose = poses.get(i)
            vals = [float(v) for v in (*pose[0], *pose[1])] if pose is not None else []
            if len(vals) == 7:
                pose7[row] = vals
        return self.frame_arrays(frame_number, t, ids, pose7[:, :3], pose7[:, 3:], latency, marker_error)

    def frame_arrays(self, frame_number: int, t: float, ids, pos, quat,
                     latency: float = 0.0, marker_error: float = 0.0) -> bytes:
        """:meth:`frame` of the poses of bodies ``ids`` (k,) (distinct): ``pos`` (k, 3) [m],
        ``quat`` (k, 4) [w, x, y, z], packed in one numpy pass.  A row is tracked if its seven
        values are finite as float32 (the wire's); bodies described but not in ``ids`` are
        untracked; ids not described are added, in id order, as NatNet frames list them."""
        ids = np.asarray(ids, np.int64).reshape(-1)
        k = len(ids)
        pos = np.asarray(pos, np.float64).reshape(k, 3)
        quat = np.asarray(quat, np.float64).reshape(k, 4)
        at = np.searchsorted(self._ids, ids)
        described = at < len(self._ids)
        described[described] = self._ids[at[described]] == ids[described]
        if described.all():
            rbs = self._untracked.copy()
        else:                                    # bodies nobody described: in id order among the rest
            if ids.min() < _INT32[0] or ids.max() > _INT32[1]:
                raise ValueError("rigid body ids must fit NatNet's int32")
            every = np.union1d(self._ids, ids)
            rbs = np.zeros(len(every), _RIGID_BODY_DTYPE)
            rbs["id"] = every
            rbs["quat"][:, 3] = 1.0
            at = np.searchsorted(every, ids)
        with np.errstate(over="ignore", invalid="ignore"):   # too large for float32: inf, untracked
            p32 = pos.astype(np.float32)
            q32 = quat[:, [1, 2, 3, 0]].astype(np.float32)  # NatNet's order: qx qy qz qw
            err = np.float32(marker_error)
        tracked = np.isfinite(p32).all(axis=1) & np.isfinite(q32).all(axis=1)
        rows = at[tracked]
        rbs["pos"][rows] = p32[tracked]
        rbs["quat"][rows] = q32[tracked]
        rbs["error"][rows] = err
        rbs["params"][rows] = 0x01
        stamp = max(0, int(round(t * CLOCK_HZ)))
        later = max(0, int(round((t + latency) * CLOCK_HZ)))
        payload = b"".join([
            struct.pack("<iiii", int(frame_number) & 0x7FFFFFFF, 0, 0, len(rbs)),  # frame, marker sets,
            rbs.tobytes(),                                                       # other markers, bodies
            _FRAME_TAIL.pack(0, 0, 0, 0, 0, 0, float(t), stamp, later, later, 0, 0),
        ])
        return _packet(NAT_FRAMEOFDATA, payload)

    # -- API ------------------------------------------------------------------------------
    @property
    def clients(self) -> list[tuple[str, int]]:
        """Command-socket addresses (host, port) of the clients heard so far."""
        with self._lock:
            return list(self._clients)

    def destinations(self) -> list[tuple[str, int]]:
        """Where a frame goes: each client's command address once its handshake is over (it
        asked for the model definitions, or HANDSHAKE_S has passed since it first wrote): a
        frame arriving on the command socket while a client waits there for its MODELDEF
        reply can cost it the rigid bodies' names for good (seen with libmotioncapture:
        every body then named ''); and each client's host at the data port it was announced."""
        return self._command_destinations() + self._data_destinations()

    def _command_destinations(self) -> list[tuple[str, int]]:
        now = time.monotonic()
        with self._lock:
            return [a for a in self._clients if now >= self._streams_at.get(a, 0.0)]

    def _data_destinations(self) -> list[tuple[str, int]]:
        with self._lock:
            return list(dict.fromkeys((a[0], p) for a, p in self._data_ports.items()))

    def _assign_data_port(self, addr: tuple[str, int]) -> int:
        """The lowest port from :attr:`data_port` up that no other client of addr's host holds
        (nor the command port itself, on the server's host); called with the lock held."""
        if addr in self._data_ports or addr in self._reclaimed:
            return self._data_ports.get(addr, self.data_port)
        taken = {p for a, p in self._data_ports.items() if a[0] == addr[0]}
        if addr[0] == self.host:
            taken.add(self.command_port)
        port = self.data_port
        while port in taken:
            port += 1
        if port > 0xFFFF:              # a data port at the top of the range: the clients share it
            port = self.data_port
        self._data_ports[addr] = port
        return port

    def _forget(self, addr: tuple[str, int]) -> None:
        """Drop a client (lock held); its data port goes back to its host's pool (its socket
        is closed by the next publish, the only user of the data sockets)."""
        self._clients.pop(addr, None)
        self._streams_at.pop(addr, None)
        self._data_ports.pop(addr, None)
        self._reclaimed.discard(addr)

    def _close_data_sock(self, dest: tuple[str, int]) -> None:
        sock = self._data_socks.pop(dest, None)
        self._refused.pop(dest, None)
        if sock is not None:
            sock.close()

    def _send_data(self, pkt: bytes, dest: tuple[str, int], now: float) -> bool:
        """Send a frame to a data port through its own connected socket; a refusal (the
        ICMP port unreachable of an earlier frame, reported on this one) extends the port's
        refusal streak, and a streak of RECLAIM_S takes the port back from its clients."""
        sock = self._data_socks.get(dest)
        try:
            if sock is None:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._data_socks[dest] = sock
                sock.connect(dest)
            sock.send(pkt)
            return True
        except ConnectionRefusedError:
            self.stats["refused"] += 1
            start, last = self._refused.get(dest, (now, now))
            if now - last > REFUSAL_GAP_S:
                start = now
            self._refused[dest] = (start, now)
            if now - start >= RECLAIM_S:
                with self._lock:
                    for a in [a for a, p in self._data_ports.items() if (a[0], p) == dest]:
                        del self._data_ports[a]
                        self._reclaimed.add(a)       # not given a port again: it does not listen
                self._close_data_sock(dest)
                self.stats["reclaimed"] += 1
        except OSError:
            self.stats["send_errors"] += 1
        return False

    def publish(self, frame_number: int, t: float, poses: Mapping[int, tuple],
                latency: float = 0.0, marker_error: float = 0.0) -> int:
        """Send one frame (see :meth:`frame`) to every destination; returns how many were sent
        to.  Never blocks beyond the socket send; an unreachable client is counted, not raised."""
        if self._stop.is_set():
            raise NatNetClosedError("publish() on a closed NatNetServer")
        return self._send_frame(self.frame(frame_number, t, poses, latency, marker_error))

    def publish_arrays(self, frame_number: int, t: float, ids, pos, quat,
                       latency: float = 0.0, marker_error: float = 0.0) -> int:
        """:meth:`publish` of the frame :meth:`frame_arrays` packs (no per-body Python)."""
        if self._stop.is_set():
            raise NatNetClosedError("publish() on a closed NatNetServer")
        return self._send_frame(self.frame_arrays(frame_number, t, ids, pos, quat, latency, marker_error))

    def _send_frame(self, pkt: bytes) -> int:
        self._last_frame = pkt
        self.stats["frames"] += 1
        sent = 0
        for addr in self._command_destinations():
            try:
                self._sock.sendto(pkt, addr)
                sent += 1
            except OSError:
                self.stats["send_errors"] += 1
        now = time.monotonic()
        data = self._data_destinations()
        for dest in data:
            sent += self._send_data(pkt, dest, now)
        for dest in set(self._data_socks) - set(data):     # clients gone: their sockets
            self._close_data_sock(dest)
        self.stats["sends"] += sent
        return sent

    def close(self) -> None:
        """Stop the command thread and close the socket (bounded: ~2 poll periods)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=1.0)
        self._sock.close()
        for dest in list(self._data_socks):
            self._close_data_sock(dest)

    def __enter__(self) -> "NatNetServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- command loop ---------------------------------------------------------------------
    def _serve(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._sock, selectors.EVENT_READ)
        try:
            while not self._stop.is_set():
                if not sel.select(_POLL_S):
                    continue
                try:
                    data, addr = self._sock.recvfrom(65535)
                except OSError:       # e.g. ICMP port unreachable reported on Windows; closed socket
                    continue
                self._handle(data, addr)
        finally:
            sel.close()

    def _handle(self, data: bytes, addr: tuple[str, int]) -> None:
        if len(data) < 4:
            return                    # not a NatNet packet: ignored
        message_id, _size = _HEADER.unpack_from(data)
        self.stats["requests"] += 1
        with self._lock:
            if message_id == NAT_DISCONNECT:
                self._forget(addr)
                return
            now = time.monotonic()
            if addr not in self._clients and len(self._clients) >= MAX_CLIENTS:
                self._forget(min(self._clients, key=self._clients.get))
            self._clients[addr] = now
            self._streams_at.setdefault(addr, now + HANDSHAKE_S)
            port = self._assign_data_port(addr)
        if message_id == NAT_CONNECT:
            reply = self.server_info(port)
        elif message_id == NAT_REQUEST_MODELDEF:
            reply = self.model_definitions()
        elif message_id == NAT_REQUEST_FRAMEOFDATA:
            reply = self._last_frame or self.frame(0, time.monotonic() - self._t0, {})
        elif message_id == NAT_KEEPALIVE:
            return
        else:
            self.stats["unrecognized"] += 1
            reply = _packet(NAT_UNRECOGNIZED_REQUEST)
        try:
            self._sock.sendto(reply, addr)
        except OSError:
            self.stats["send_errors"] += 1
        if message_id == NAT_REQUEST_MODELDEF:
            with self._lock:       # the handshake is done (its reply sent first): frames may follow
                self._streams_at[addr] = time.monotonic()
