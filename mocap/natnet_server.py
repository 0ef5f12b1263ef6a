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
``natnet`` package's unicast clients listen) and to its host at the data port (where
libmotioncapture's unicast client binds); to the former only once the client's handshake
is over (see :meth:`NatNetServer.destinations`).  Nothing is multicast.

Wire format: little-endian, packed; every packet is ``uint16 message id, uint16 payload
bytes`` then the payload.  Frame of data as in NatNet 3.0/3.1 (the only versions served).

Frames: positions [m] and orientations are sent as given; microswarm publishes world ENU
(x east, y north, z up) directly, i.e. a Motive stream with "Up Axis: Z".  Quaternions are
given [w, x, y, z] (docs/conventions.md) and sent as NatNet orders them, qx qy qz qw.
"""
from __future__ import annotations

import math
import selectors
import socket
import struct
import threading
import time
from typing import Mapping, Sequence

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


HANDSHAKE_S = 1.0   # [s] after a client's first request, frames go to its command address anyway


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
    server info and is where frames go on each client's host; the server does not bind it.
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
        self._last_frame: bytes | None = None
        self._t0 = time.monotonic()
        self.stats = {"requests": 0, "unrecognized": 0, "frames": 0, "sends": 0, "send_errors": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="natnet-server", daemon=True)
        self._thread.start()

    # -- packets --------------------------------------------------------------------------
    def server_info(self) -> bytes:
        """NAT_SERVERINFO (sSender_Server of NatNet 3): char[256] app name, uint8[4] app
        version, uint8[4] NatNet version, uint64 clock [ticks/s], uint16 data port,
        uint8 multicast (0), uint8[4] multicast group (0.0.0.0)."""
        name = APP_NAME.encode().ljust(256, b"\0")
        return _packet(NAT_SERVERINFO, name + bytes(APP_VERSION) + bytes(self.version)
                       + struct.pack("<QHB4s", CLOCK_HZ, self.data_port, 0, bytes(4)))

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
        (ticks of CLOCK_HZ), so a client reads ``latency`` from them."""
        rbs = []
        for i in sorted(set(self.bodies) | {int(k) for k in poses}):
            pose = poses.get(i)
            vals = [float(v) for v in (*pose[0], *pose[1])] if pose is not None else []
            if len(vals) == 7 and all(math.isfinite(v) for v in vals):
                x, y, z, qw, qx, qy, qz = vals
                rbs.append(_RIGID_BODY.pack(i, x, y, z, qx, qy, qz, qw, marker_error, 0x01))
            else:
                rbs.append(_RIGID_BODY.pack(i, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0x00))
        stamp = max(0, int(round(t * CLOCK_HZ)))
        later = max(0, int(round((t + latency) * CLOCK_HZ)))
        payload = b"".join([
            struct.pack("<iii", int(frame_number) & 0x7FFFFFFF, 0, 0),   # frame, marker sets, other markers
            struct.pack("<i", len(rbs)), *rbs,
            struct.pack("<iiii", 0, 0, 0, 0),    # skeletons, labeled markers, force plates, devices
            struct.pack("<IId", 0, 0, float(t)),  # timecode, subframe, timestamp [s]
            struct.pack("<QQQ", stamp, later, later),
            struct.pack("<hi", 0, 0),             # frame params, end-of-data tag
        ])
        return _packet(NAT_FRAMEOFDATA, payload)

    # -- API ------------------------------------------------------------------------------
    @property
    def clients(self) -> list[tuple[str, int]]:
        """Command-socket addresses (host, port) of the clients heard so far."""
        with self._lock:
            return list(self._clients)

    def destinations(self) -> list[tuple[str, int]]:
        """Where a frame goes: each client host's data port, and each client's command address
        once its handshake is over (it asked for the model definitions, or HANDSHAKE_S has
        passed since it first wrote): a frame arriving on the command socket while a client
        waits there for its MODELDEF reply can cost it the rigid bodies' names for good
        (seen with libmotioncapture: every body then named '')."""
        now = time.monotonic()
        with self._lock:
            addrs = list(self._clients)
            streaming = [a for a in addrs if now >= self._streams_at.get(a, 0.0)]
        dest = dict.fromkeys(streaming)
        dest.update(dict.fromkeys((h, self.data_port) for h, _ in addrs))
        return list(dest)

    def publish(self, frame_number: int, t: float, poses: Mapping[int, tuple],
                latency: float = 0.0, marker_error: float = 0.0) -> int:
        """Send one frame (see :meth:`frame`) to every destination; returns how many were sent
        to.  Never blocks beyond the socket send; an unreachable client is counted, not raised."""
        if self._stop.is_set():
            raise NatNetClosedError("publish() on a closed NatNetServer")
        pkt = self.frame(frame_number, t, poses, latency, marker_error)
        self._last_frame = pkt
        self.stats["frames"] += 1
        sent = 0
        for addr in self.destinations():
            try:
                self._sock.sendto(pkt, addr)
                sent += 1
            except OSError:
                self.stats["send_errors"] += 1
        self.stats["sends"] += sent
        return sent

    def close(self) -> None:
        """Stop the command thread and close the socket (bounded: ~2 poll periods)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=1.0)
        self._sock.close()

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
                self._clients.pop(addr, None)
                self._streams_at.pop(addr, None)
                return
            now = time.monotonic()
            self._clients[addr] = now
            self._streams_at.setdefault(addr, now + HANDSHAKE_S)
        if message_id == NAT_CONNECT:
            reply = self.server_info()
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
