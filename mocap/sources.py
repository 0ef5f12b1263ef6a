"""Mocap sources for the MocapNode: real systems through ``motioncapture``, and flight-log replay.

Both follow the node's source interface (mocap/node.py): ``ready(t)`` hands over the frames
that have arrived, each a :class:`~microswarm.bridge.loopback.sensors.MocapBatch` with
``t_sample`` [s, flight clock], ``pos (n, 3)`` world ENU [m], ``quat (n, 4)`` [w, x, y, z]
body FLU -> world ENU, ``valid (n,)`` (the rows of the vehicles absent from the frame are NaN).

:class:`MotionCaptureSource` is the one boundary where a mocap system's frame becomes ENU.
Axis rule (``axis_up``):

- ``"z"``: the system's frame is taken as ENU as it is (x east, y north, z up); this is
  Motive's "Up Axis: Z" and what ``microswarm sim``'s NatNet server streams.
- ``"y"``: a right-handed y-up frame (Motive's default "Up Axis: Y") is turned by +90 deg
  about x: ``(x, y, z)_sys -> (x, -z, y)_ENU``.  Rigid-body local axes are y-up in such a
  system too (a body created level has the identity orientation), so orientations are
  conjugated, ``R_enu = M R_sys M^T`` with ``M = [[1,0,0],[0,0,-1],[0,1,0]]``, and a level
  vehicle stays level.  The room's x axis is east either way (a calibration choice).
"""
from __future__ import annotations

import collections
import json
import math
import os
import select
import struct
import subprocess
import sys
import threading
import time
from typing import Mapping

import numpy as np

from microswarm import scheduling
from microswarm.mocap import compiled as _compiled
from microswarm.mocap.frame import MocapBatch
from microswarm.rotations import quat_multiply
from microswarm.errors import ConfigError, LinkError

_S = math.sqrt(0.5)
_Q_YUP = np.array([_S, _S, 0.0, 0.0])        # +90 deg about x: y-up system -> z-up (ENU)
_Q_YUP_INV = _Q_YUP * [1.0, -1.0, -1.0, -1.0]
AXES_UP = ("z", "y")


class MocapError(Exception):
    """A mocap source failed at run time."""


class MocapConnectError(MocapError, LinkError):
    """The mocap system did not answer within the connect deadline, or refused the connection."""


def system_to_enu(pos, quat, axis_up: str = "z") -> tuple[np.ndarray, np.ndarray]:
    """Positions (k, 3) [m] and quaternions (k, 4) [w, x, y, z] in a mocap system's frame ->
    world ENU / body FLU, by the axis rule of the module docstring."""
    pos, quat = np.asarray(pos, float).reshape(-1, 3), np.asarray(quat, float).reshape(-1, 4)
    if axis_up == "z":
        return pos.copy(), quat.copy()
    if axis_up == "y":
        return (np.stack([pos[:, 0], -pos[:, 2], pos[:, 1]], axis=1),
                quat_multiply(quat_multiply(_Q_YUP, quat), _Q_YUP_INV))
    raise ValueError(f"axis_up must be one of {AXES_UP}, not {axis_up!r}")


def enu_to_system(pos, quat, axis_up: str = "z") -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`system_to_enu` (for simulators and tests)."""
    pos, quat = np.asarray(pos, float).reshape(-1, 3), np.asarray(quat, float).reshape(-1, 4)
    if axis_up == "z":
        return pos.copy(), quat.copy()
    if axis_up == "y":
        return (np.stack([pos[:, 0], pos[:, 2], -pos[:, 1]], axis=1),
                quat_multiply(quat_multiply(_Q_YUP_INV, quat), _Q_YUP))
    raise ValueError(f"axis_up must be one of {AXES_UP}, not {axis_up!r}")


# The motioncapture client runs in a child process: its connect() blocks without a timeout
# and holds the GIL (the pybind11 binding releases it only in waitForNextFrame), and a thread
# blocked in waitForNextFrame cannot be stopped.  The child writes records (ClientStream) on a
# private copy of stdout; its fd 1 goes to stderr, where libmotioncapture prints.  Per frame
# it does no per-body Python beyond the binding's attribute reads (no bulk accessor in
# motioncapture 1.1), each by the binding's property getter called directly (no attribute
# lookup): positions are float32 arrays, joined as buffers; rotations are read once a body and
# their four floats gathered a component at a time into one float32 array.  The bodies are
# views of the binding's map, which each access of ``rigidBodies`` rebuilds: it is read once
# a frame.
_WORKER = r"""
import ctypes, json, os, signal, struct, sys
from itertools import chain
from operator import attrgetter
try:   # die with the daemon (even killed by SIGKILL): waitForNextFrame would block forever
    ctypes.CDLL(None).prctl(1, signal.SIGKILL)        # PR_SET_PDEATHSIG
except (OSError, AttributeError):
    pass
out = os.fdopen(os.dup(1), "wb")
os.dup2(2, 1)
HEAD, LAT = struct.Struct("<2sBI"), struct.Struct("<d")  # REC_HEAD below; a frame's latency
def record(kind, *parts):
    out.write(b"".join((HEAD.pack(b"MC", kind, sum(map(len, parts))),) + parts)); out.flush()
def say(obj):
    record(74, json.dumps(obj).encode())                # "J": a control message
try:
    import numpy   # pybind11 converts positions through numpy: import it now, not at the first frame
    import motioncapture
    mc = motioncapture.connect(sys.argv[1], json.loads(sys.argv[2]))
except Exception as e:
    say({"error": f"{type(e).__name__}: {e}"}); sys.exit(3)
say({"connected": True})
def getter(cls, name):     # the binding's property getter itself (an attrgetter if it has none)
    prop = getattr(cls, name, None)
    return prop.fget if isinstance(prop, property) else attrgetter(name)
BODIES = getter(type(mc), "rigidBodies")
POS, ROT = getter(motioncapture.RigidBody, "position"), getter(motioncapture.RigidBody, "rotation")
XYZW = [getter(motioncapture.Quaternion, c) for c in "xyzw"]
has_latency = hasattr(mc, "latency")   # libmotioncapture's C++ API has latency(); the binding of 1.1 not
f32 = None
names, count = None, 0
while True:
    mc.waitForNextFrame()
    bodies = BODIES(mc)                       # a dict name -> body, built anew by each access
    count += 1
    if names is None or count % 100 == 0 or len(bodies) != len(names) or list(bodies) != names:
        names = list(bodies)
        say({"names": names})
    rbs = bodies.values()
    if f32 is None and rbs:
        f32 = all(p.dtype == numpy.float32 and p.shape == (3,) for p in map(POS, rbs))
    lat = float("nan")
    if has_latency:
        try:
            lat = sum(float(l.value) for l in mc.latency)
        except Exception:
            pass
    pos = b"".join(map(POS, rbs)) if f32 else numpy.array(list(map(POS, rbs)), numpy.float32).tobytes()
    rots = list(map(ROT, rbs))
    k = len(rots)                             # qx of every body, then qy, qz, qw; sent body by body
    quat = numpy.fromiter(chain.from_iterable(map(c, rots) for c in XYZW), numpy.float32, 4 * k)
    record(80, LAT.pack(lat), pos, quat.reshape(4, k).T.tobytes())   # "P": poses
"""

REC_HEAD = struct.Struct("<2sBI")    # magic b"MC", kind, payload bytes
MAGIC, CONTROL, POSES = b"MC", ord("J"), ord("P")
_WXYZ = [3, 0, 1, 2]                 # the wire's qx qy qz qw as w x y z
MAX_RECORD = 1 << 20                 # [bytes] longer is no record of ours: 250 names or poses are < 100 kB


class ClientStream:
    """The mocap client's byte stream: records of a 7-byte header (b"MC", kind, uint32 payload
    bytes, little-endian) and a payload.  Kind "J": a JSON object, ``{"connected": true}``,
    ``{"error": text}`` or ``{"names": [...]}``, which maps the rigid bodies of the frames
    that follow to vehicle rows (unknown names reported once).  Kind "P": a frame, float64
    latency [s] (NaN: none reported), then float32 x y z of each body, then float32 qx qy qz
    qw of each (the system's frame, the order of the last names); it becomes a
    :class:`MocapBatch` in ENU.  Whatever the stream holds, it is used or counted in
    ``stats`` (malformed, unknown, nonfinite), never raised: the client is another process,
    and its output is input.  A header without the magic, of an unknown kind or too long is
    counted malformed (once per run of such bytes) and skipped to the next magic, and so is
    a frame header whose length is not that of the last names' bodies (a corrupt length
    would otherwise hold back the frames behind it); records are to be fed in turn, as
    :meth:`next_record` hands them out.  The child
    sends names when the set of bodies changes and every 100 frames (the same names again
    change nothing).  ``on_event(kind, text)`` reports what a user should see.  ``compiled``:
    a frame's poses are decoded in one C call (``mocap/compiled``, ``ms_wire_poses``; MocapNotBuilt
    here if it is missing), else by the numpy reference in :meth:`_poses`; the two are equal."""

    def __init__(self, vehicles: Mapping[str, int], n: int, axis_up: str, latency_s: float, stats: dict,
                 on_event, compiled: bool = True):
        self.vehicles, self.n, self.axis_up, self.latency_s = vehicles, n, axis_up, latency_s
        self.stats, self.on_event = stats, on_event
        self._compiled = compiled
        if compiled:
            _compiled.library()
        self._wire = None                       # the compiled decoder of the last names' frames
        self._every = np.ones(n, bool)          # valid of a frame of every vehicle, shared (read only)
        self._every.flags.writeable = False
        self._names_last: list | None = None    # the last names record as sent
        self.unknown_names: set[str] = set()
        self._bodies: int | None = None        # rigid bodies per frame, from the last names
        self._known = self._rows = np.zeros(0, np.intp)   # bodies of vehicles, by row; their rows
        self._complete = False                  # the known bodies are every row 0..n-1 once
        self._in_order = False                  # ... and every body is known, in row order
        self._unknown = 0
        self._buf = bytearray()
        self._skipping = False                  # in garbage, looking for the next magic

    # -- the byte stream -------------------------------------------------------------------
    def push(self, data: bytes) -> None:
        """Bytes read from the client, in order."""
        self._buf += data

    @property
    def pending(self) -> int:
        """Bytes pushed that are not yet a complete record."""
        return len(self._buf)

    def next_record(self) -> tuple[int, bytes] | None:
        """The next complete record (kind, payload), or None until more bytes arrive (feed
        each before asking for the next: a names record sets the length of the frames)."""
        buf = self._buf
        while len(buf) >= REC_HEAD.size:
            magic, kind, size = REC_HEAD.unpack_from(buf)
            if magic != MAGIC or kind not in (CONTROL, POSES) or size > MAX_RECORD or (
                    kind == POSES and self._bodies is not None and size != 8 + 28 * self._bodies):
                if not self._skipping:                # one count per run of garbage, however it is read
                    self.stats["malformed"] += 1
                    self._skipping = True
                at = buf.find(MAGIC, 1)
                if at < 0:                                          # keep a last b"M": a magic may follow
                    at = len(buf) - 1 if buf.endswith(MAGIC[:1]) else len(buf)
                del buf[:at]
                continue
            self._skipping = False
            end = REC_HEAD.size + size
            if len(buf) < end:
                return None
            payload = bytes(buf[REC_HEAD.size:end])
            del buf[:end]
            return kind, payload
        return None

    def control(self, payload: bytes) -> dict | None:
        """A control record's JSON object, or None (counted malformed)."""
        try:
            msg = json.loads(payload)
            if not isinstance(msg, dict):
                raise ValueError("not an object")
            return msg
        except ValueError:          # also UnicodeDecodeError
            self.stats["malformed"] += 1
            return None

    def feed(self, kind: int, payload: bytes, t_arrival: float) -> MocapBatch | None:
        """A record: names are taken in, a frame returned if it has at least one vehicle in it,
        else None.  A frame counts in ``stats['frames']`` even when every body in it is unknown
        or not finite; anything malformed counts in ``stats['malformed']``."""
        try:
            if kind == POSES:
                return self._poses(payload, t_arrival)
            msg = self.control(payload)
            if msg is not None and "names" in msg:
                self._names(msg["names"])
        except (TypeError, ValueError, IndexError, OverflowError):
            self.stats["malformed"] += 1
        return None

    def _names(self, names: list) -> None:
        if not isinstance(names, list):
            raise TypeError("names must be a list")
        if names == self._names_last:           # the child's periodic repeat: nothing to redo
            return
        self._names_last = None                 # (set again below once taken in)
        sent = list(names)
        names = [str(n) for n in names]
        rows = [self.vehicles.get(n) for n in names]
        for name, idx in zip(names, rows):
            if idx is None and name not in self.unknown_names:
                self.unknown_names.add(name)
                self.on_event("unknown", f"rigid body {name!r} is not mapped to a vehicle: ignored")
        known = np.array([k for k, idx in enumerate(rows) if idx is not None], np.intp)
        order = np.argsort([idx for idx in rows if idx is not None], kind="stable")
        self._known = known[order]                                  # taken in row order
        self._rows = np.array([rows[k] for k in self._known], np.intp)
        self._unknown = len(rows) - len(known)
        self._bodies = len(rows)
        self._complete = len(self._rows) == self.n and bool((self._rows == np.arange(self.n)).all())
        self._in_order = len(rows) == len(self._known) and bool((self._known == np.arange(len(rows))).all())
        self._wire = _compiled.WirePoses(len(rows), self._known) if self._compiled else None
        self._names_last = sent

    def _poses(self, payload: bytes, t_arrival: float) -> MocapBatch | None:
        """A frame's bodies in the order of the last names: match to vehicles, reject
        non-finite poses, convert to ENU (one numpy pass over the frame's bodies)."""
        if self._bodies is None:
            raise ValueError("poses before the names of the rigid bodies")
        k = self._bodies
        if len(payload) != 8 + 28 * k:
            raise ValueError(f"{len(payload)} bytes of poses for {k} rigid bodies")
        (lat,) = struct.unpack_from("<d", payload)
        if self._wire is not None:                    # the reference below, in one C call
            pos, quat, good, bad = self._wire(payload, 8)
        else:
            pos = np.frombuffer(payload, np.float32, 3 * k, 8).reshape(k, 3)
            quat = np.frombuffer(payload, np.float32, 4 * k, 8 + 12 * k).reshape(k, 4)
            if self._in_order:                        # the bodies are the rows: no gather
                pos, quat = pos.astype(float), quat[:, _WXYZ].astype(float)
            else:
                known = self._known
                pos, quat = pos[known].astype(float), quat[known[:, None], _WXYZ].astype(float)
            with np.errstate(all="ignore"):
                qn = np.sqrt(np.einsum("ij,ij->i", quat, quat))
                good = np.isfinite(pos).all(axis=1) & np.isfinite(qn) & (qn >= 1e-6)
                quat /= qn[:, None]                   # (the rows not good are dropped below)
            bad = len(good) - int(np.count_nonzero(good))
        self.stats["unknown"] += self._unknown
        self.stats["nonfinite"] += bad
        self.stats["frames"] += 1
        rows = self._rows
        if bad:
            rows, pos, quat = rows[good], pos[good], quat[good]
        if not len(rows):
            return None
        if self.axis_up != "z":
            pos, quat = system_to_enu(pos, quat, self.axis_up)
        t_sample = t_arrival - (lat if math.isfinite(lat) and 0 <= lat < 1.0 else self.latency_s)
        self.stats["bodies"] += len(rows)
        if self._complete and not bad:                # every vehicle, in row order: the frame's arrays
            return MocapBatch(t_sample=t_sample, t_arrival=t_arrival, pos=pos, quat=quat, valid=self._every)
        batch = MocapBatch(t_sample=t_sample, t_arrival=t_arrival,
                           pos=np.full((self.n, 3), np.nan), quat=np.full((self.n, 4), np.nan),
                           valid=np.zeros(self.n, bool))
        batch.pos[rows], batch.quat[rows], batch.valid[rows] = pos, quat, True
        return batch


class _Flag:
    """threading.Event's set, clear, is_set and wait on one raw lock, held while the flag is
    clear: a wait is one lock acquire, a set one release (Event's Condition, a new waiter lock
    a wait, cost a third of the reader's CPU a frame at 100 Hz)."""

    def __init__(self):
        self._free = threading.Lock()       # held while clear
        self._free.acquire()
        self._set = False
        self._guard = threading.Lock()      # set and clear, one at a time

    def is_set(self) -> bool:
        return self._set

    def set(self) -> None:
        with self._guard:
            if not self._set:
                self._set = True
                self._free.release()

    def clear(self) -> None:
        with self._guard:
            if self._set:
                self._free.acquire()        # free while set (or a wait holds it for an instant)
                self._set = False

    def wait(self, timeout: float) -> bool:
        """True once the flag is set, at most timeout [s] from now; False if it was not."""
        if not self._free.acquire(timeout=max(0.0, timeout)):
            return False
        self._free.release()
        return True


class MotionCaptureSource:
    """Rigid bodies of a mocap system through libmotioncapture (``motioncapture`` package).

    ``system_type``: "vicon", "optitrack", "qualisys", "vrpn", ... as libmotioncapture
    names them; ``hostname`` and ``**options`` (e.g. ``port_command=1510`` for OptiTrack)
    go to ``motioncapture.connect`` as strings.  ``vehicles`` maps rigid-body names to
    vehicle indices (rows of the frames, 0..n-1; ``n`` defaults to the largest index + 1).
    ``clock`` (microswarm.clock.Clock, real time for a real system) stamps arrivals;
    ``t_sample = t_arrival - latency`` with the system's reported latency if it reports one,
    else ``latency_s`` [s].  ``connect_timeout`` [s] bounds the connection;
    ``stall_timeout`` [s] without a frame (before the first frame: the larger of it and
    ``connect_timeout``) sets :attr:`stalled` and records an event; the next frame clears it.

    Frames are queued (at most ``queue_size``, oldest dropped and counted) by a reader
    thread.  :attr:`stats` counts frames, rigid bodies, unknown names, non-finite poses,
    drops, malformed records and stalls; :attr:`events` holds ``(t, kind, text)``.
    """

    def __init__(self, system_type: str, hostname: str, vehicles: Mapping[str, int], clock,
                 axis_up: str = "z", connect_timeout: float = 5.0, *, n: int | None = None,
                 latency_s: float = 0.0, stall_timeout: float = 0.5, queue_size: int = 256,
                 **options):
        if axis_up not in AXES_UP:
            raise ConfigError(None, "mocap.axis_up", f"must be one of {AXES_UP}, not {axis_up!r}")
        if not vehicles:
            raise ConfigError(None, "mocap.vehicles", "no rigid body is mapped to a vehicle")
        self.system_type, self.hostname, self.axis_up = str(system_type), str(hostname), axis_up
        self.vehicles = {str(k): int(v) for k, v in vehicles.items()}
        self.n = int(n) if n is not None else max(self.vehicles.values()) + 1
        if min(self.vehicles.values()) < 0 or max(self.vehicles.values()) >= self.n:
            raise ConfigError(None, "mocap.vehicles", f"vehicle indices must be in 0..{self.n - 1}")
        self.clock, self.latency_s = clock, float(latency_s)
        self.connect_timeout, self.stall_timeout = float(connect_timeout), float(stall_timeout)
        self.options = {"hostname": self.hostname,
                        **{k: (str(v).lower() if isinstance(v, bool) else str(v)) for k, v in options.items()}}
        self.stats = dict(frames=0, bodies=0, unknown=0, nonfinite=0, dropped=0, malformed=0, stalls=0)
        self.events: collections.deque = collections.deque(maxlen=1000)
        self.stalled = False
        self.last_arrival = -math.inf
        self._queue: collections.deque[MocapBatch] = collections.deque()
        self._queue_size = int(queue_size)
        self._lock = threading.Lock()          # the queue
        self._state_lock = threading.Lock()    # stalled / last_arrival
        self._stop = threading.Event()
        self._arrived = _Flag()                # set when a frame is queued: wait() returns at once
        self.stream = ClientStream(self.vehicles, self.n, axis_up, self.latency_s, self.stats, self._event)
        self.unknown_names = self.stream.unknown_names
        self._proc: subprocess.Popen | None = None
        self._poll, self._poll_fd = None, None      # a poll object of the child's stdout
        self._chunk = bytearray(1 << 20)            # what one read takes at most
        self._chunk_view = memoryview(self._chunk)
        self._eof = False
        self._thread: threading.Thread | None = None
        self.connect()

    # -- connection -----------------------------------------------------------------------
    def connect(self) -> None:
        """Start the client and wait for its connection, at most ``connect_timeout`` [s]."""
        what = f"{self.system_type} mocap at {self.hostname} ({self.options})"
        self._poll_fd = None
        self._proc = subprocess.Popen([sys.executable, "-c", _WORKER, self.system_type, json.dumps(self.options)],
                                      stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.DEVNULL)
        scheduling.share_realtime(self._proc.pid)      # on the pose's path: the daemon's priority, if it has one
        # the network wait is in real time whatever the flight clock does
        deadline = time.monotonic() + self.connect_timeout
        while True:
            rec = self._read_record(deadline - time.monotonic())
            if rec is None:
                code = self._proc.poll()
                self._kill()
                if code is None:
                    raise MocapConnectError(f"{what}: no answer within {self.connect_timeout:g} s")
                raise MocapConnectError(f"{what}: client exited with status {code} before connecting")
            kind, payload = rec
            msg = self.stream.control(payload) if kind == CONTROL else None
            if msg is None:
                continue
            if "error" in msg:
                self._kill()
                raise MocapConnectError(f"{what}: {msg['error']}")
            if msg.get("connected"):
                break
        self.last_arrival = self.clock.now()
        self._thread = threading.Thread(target=self._run, name="mocap-source", daemon=True)
        self._thread.start()

    def _read_record(self, timeout: float) -> tuple[int, bytes] | None:
        """One record from the child within timeout [s]; None on timeout or end of file
        (then :attr:`_eof` is set)."""
        fd = self._proc.stdout.fileno()
        if self._poll_fd != fd:                  # one poll object and read buffer per child
            self._poll, self._poll_fd = select.poll(), fd
            self._poll.register(fd, select.POLLIN)
        while (rec := self.stream.next_record()) is None:
            if timeout <= 0 or self._eof:
                return None
            t0 = time.monotonic()
            r = self._poll.poll(min(timeout, 0.05) * 1e3)
            timeout -= time.monotonic() - t0
            if self._stop.is_set():
                return None
            if r:
                got = os.readv(fd, [self._chunk])   # into the buffer kept (os.read maps 1 MB each time)
                if not got:
                    self._eof = True
                    return None
                self.stream.push(self._chunk_view[:got])
        return rec

    # -- reader thread --------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            rec = self._read_record(0.05)
            if rec is None:
                if self._stop.is_set():
                    return
                if self._eof:
                    try:                           # the child closed its stdout: it exits
                        self._proc.wait(timeout=1.0)
                    except subprocess.TimeoutExpired:
                        pass
                    self._event("exited", f"mocap client exited with status {self._proc.returncode}")
                    self.stalled = True
                    return
                self._check_stall(self.clock.now())
                continue
            now = self.clock.now()
            kind, payload = rec
            frames = self.stats["frames"]
            batch = self.stream.feed(kind, payload, now)
            if self.stats["frames"] != frames:           # a frame: the stream is alive
                self._arrival(now)
            if batch is not None:
                self._queue_batch(batch)

    def _arrival(self, t_arrival: float) -> None:
        with self._state_lock:
            self.last_arrival = t_arrival
            resumed, self.stalled = self.stalled, False
        if resumed:
            self._event("resumed", "mocap frames arrive again")

    def _queue_batch(self, batch: MocapBatch) -> None:
        with self._lock:
            if len(self._queue) >= self._queue_size:
                self._queue.popleft()
                self.stats["dropped"] += 1
            self._queue.append(batch)
        self._arrived.set()

    def _check_stall(self, now: float) -> None:
        with self._state_lock:   # called by the reader thread and by ready()
            limit = self.stall_timeout if self.stats["frames"] else max(self.stall_timeout, self.connect_timeout)
            if self.stalled or now - self.last_arrival <= limit:
                return
            self.stalled = True
            self.stats["stalls"] += 1
        self._event("stalled", f"no mocap frame for {now - self.last_arrival:.3f} s "
                               f"(timeout {self.stall_timeout:g} s)")

    def _event(self, kind: str, text: str) -> None:
        self.events.append((self.clock.now(), kind, text))

    # -- source interface -----------------------------------------------------------------
    def wait(self, timeout: float) -> bool:
        """Block until a frame has arrived that ``ready`` has not yet handed out, at most
        ``timeout`` [s] of real time; True if one has.  The daemon's loop wakes on this."""
        return self._arrived.wait(max(0.0, timeout))

    def ready(self, t: float) -> list[MocapBatch]:
        """The frames that have arrived (oldest first), each once; also checks for a stall at t [s]."""
        with self._lock:
            self._arrived.clear()
            out = list(self._queue)
            self._queue.clear()
        if self._thread is not None and self._thread.is_alive():
            self._check_stall(t)
        return out

    def close(self) -> None:
        """Stop the reader thread and the client process (bounded: about 1 s at worst)."""
        self._stop.set()
        self._kill()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def _kill(self) -> None:
        p = self._proc
        if p is None:
            return
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=0.5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=0.5)
        if p.stdout is not None:
            p.stdout.close()

    def __enter__(self) -> "MotionCaptureSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
