"""cffi binding of the mocap node's compiled per-frame arithmetic (``mocap/compiled/filters.h``).

The velocity filter's and the attitude-rate filter's updates, the node's check of a frame's
rows (and the node's usual frame, every vehicle: check and both filters in one call) and the
mocap client's wire poses, one C call each for a frame's rows: numpy's fixed
cost of their ~150 calls was most of the supervisor's CPU per mocap frame (issue 24).  Each is
its numpy reference compiled (``mocap/velocity.py``, ``mocap/node.py``, ``mocap/sources.py``
keep the references; tests/test_mocap_compiled.py checks them against each other).  The
library is ``mocap/compiled/build/libmsmocap.so`` (``make codec``, part of ``make setup``),
loaded in cffi ABI mode like the bridge's.  A kernel handles only what the C side is written
for (distinct indices in range, arrays of the frame's shape) and says so; the callers run the
numpy reference for anything else.
"""
from __future__ import annotations

import operator
from pathlib import Path

import numpy as np

from microswarm.cbinding import compiled_library

_DIR = Path(__file__).resolve().parent
LIBRARY = _DIR / "build" / "libmsmocap.so"
_HEADER = _DIR / "filters.h"


class MocapNotBuilt(RuntimeError):
    """The compiled mocap arithmetic is missing: run ``make codec`` (part of ``make setup``)."""


_ffi, _library = compiled_library([_HEADER], LIBRARY, MocapNotBuilt)
_f = _ffi._backend.from_buffer     # ffi.from_buffer without its Python frame: (ctype, buffer)
# resolved once: from_buffer given the ctype costs half of it given a name
_D, _I, _L, _B, _U = (_ffi.typeof(t) for t in ("double[]", "intptr_t[]", "int64_t[]", "uint8_t[]", "uint64_t[]"))
_ARRAY_TYPE = {np.dtype(np.float64): _D, np.dtype(np.intp): _I, np.dtype(np.int64): _L, np.dtype(np.uint8): _B}


def library():
    """The loaded library (raises MocapNotBuilt when it is not built)."""
    return _library.get()


class _Views:
    """C views of an object's arrays (attribute names, dotted for an attribute's own; each
    C-contiguous, writeable, of its dtype, of ``width`` entries a vehicle, or of -width
    entries), taken again when one of the attributes is rebound."""

    def __init__(self, owner, widths: dict[str, int]):
        self.owner, self.widths, self.n = owner, widths, owner.n
        self._get = operator.attrgetter(*widths)
        self.arrays: tuple = ()
        self.ptrs: tuple = ()

    def changed(self) -> bool:
        """True (and the views taken again) when an attribute was rebound since the last call."""
        arrays = self._get(self.owner)
        if self.arrays and all(map(operator.is_, arrays, self.arrays)):
            return False
        n = self.n
        for (name, width), a in zip(self.widths.items(), arrays):
            if not (isinstance(a, np.ndarray) and a.dtype in _ARRAY_TYPE and a.flags.c_contiguous
                    and a.flags.writeable and a.size == (n * width if width > 0 else -width)):
                raise ValueError(f"{name}: need a writeable C-contiguous array of {n} x {width} (-: in all)")
        self.ptrs = tuple(_f(_ARRAY_TYPE[a.dtype], a) for a in arrays)
        self.arrays = arrays
        return True


class _StateStruct:
    """A filter's C state struct (filters.h), its pointers at the filter's arrays (the fields
    of the same names) and its scalars copied from the filter at each use (fields: attributes)."""

    def __init__(self, ctype: str, owner, widths: dict[str, int], scalars: dict[str, str]):
        self.owner, self.scalars, self.n = owner, scalars, owner.n
        self.c = _ffi.new(ctype + " *")
        self._views = _Views(owner, widths)
        self._names = tuple(widths)
        get = operator.attrgetter(*scalars.values())
        self._scalars = get if len(scalars) > 1 else lambda owner: (get(owner),)   # a tuple of their values
        self._values: tuple | None = None        # the scalars as last copied

    def get(self):
        c = self.c
        if self._views.changed():
            for name, ptr in zip(self._names, self._views.ptrs):
                setattr(c, name, ptr)
            c.n = self.n
        values = self._scalars(self.owner)
        if values != self._values:               # (NaN: copied each time)
            for field, value in zip(self.scalars, values):
                setattr(c, field, float(value))
            self._values = values
        return c


def _rows(k: int, **arrays) -> tuple | None:
    """The arrays as C-contiguous (intp for idx, else float64), or None when one has not k rows
    of its width (idx (k,), ts (k,), z (k, 3), q (k, 4))."""
    width = dict(idx=None, ts=None, z=3, q=4)
    out = []
    for name, a in arrays.items():
        if a.shape != ((k,) if width[name] is None else (k, width[name])):
            return None
        out.append(np.ascontiguousarray(a, np.intp if name == "idx" else np.float64))
    return tuple(out)


class VelocityKernel:
    """VelocityFilter._update_unique (and the uniqueness test of its update) in one C call,
    on the filter's own state arrays (ms_velocity_state)."""

    NAMES = ("t", "p", "v", "P00", "P01", "P11", "samples", "late", "duplicates", "rejected")

    def __init__(self, vf):
        self._lib = _library.get()
        widths = dict(r=-3, qa=-3) | {name: 1 if name in ("t", "samples", "late", "duplicates", "rejected") else 3
                                    for name in self.NAMES}
        self._vf, self._n = vf, vf.n
        self.state = _StateStruct("ms_velocity_state", vf, widths, dict(vel0_var="vel0_var"))
        self._mark = np.zeros(vf.n, np.uint8)
        self._c_mark = _f(_B, self._mark)

    def update(self, idx: np.ndarray, ts: np.ndarray, z: np.ndarray) -> bool:
        """Samples of vehicles idx (k,) intp at ts (k,), z (k, 3) float64; True when done, False
        (nothing changed) for what the reference must do: a vehicle twice, an index out of
        0..n-1, arrays not of k rows."""
        got = _rows(len(idx), idx=idx, ts=ts, z=z)
        if got is None or self._vf.n != self._n:
            return False
        idx, ts, z = got
        return self._lib.ms_velocity_update(self.state.get(), len(idx), _f(_I, idx), _f(_D, ts), _f(_D, z),
                                            self._c_mark) == 0


class AttitudeKernel:
    """AttitudeRateFilter.update_quat in one C call, on the filter's own state arrays
    (ms_attitude_state)."""

    NAMES = ("t", "quat", "omega", "P", "ignored")

    def __init__(self, arf):
        self._lib = _library.get()
        self._arf, self._n = arf, arf.n
        self.state = _StateStruct("ms_attitude_state", arf, dict(t=1, quat=4, omega=3, P=3, ignored=1),
                                  dict(r_att="r_att", q_alpha="q", max_dt="max_dt"))
        self._mark = np.zeros(arf.n, np.uint8)
        self._c_mark = _f(_B, self._mark)

    def update(self, idx: np.ndarray, ts: np.ndarray, q: np.ndarray) -> bool:
        """Attitudes q (k, 4) of vehicles idx (k,) at ts (k,); True when done, False (nothing
        changed) for a vehicle twice, an index out of range or arrays not of k rows."""
        got = _rows(len(idx), idx=idx, ts=ts, q=q)
        if got is None or self._arf.n != self._n:
            return False
        idx, ts, q = got
        return self._lib.ms_attitude_update(self.state.get(), len(idx), _f(_I, idx), _f(_D, ts), _f(_D, q),
                                            self._c_mark) == 0


class FrameKernel:
    """MocapNode's usual frame (every vehicle, in row order) checked and taken in by both
    filters in one C call (ms_frame_every): the node's filters must be compiled.  When the node
    publishes the frame's slots whole to a bus that shows its block (PoseBus.shared), the call
    writes them there itself, under the bus's sequence locks (:attr:`on_bus`)."""

    def __init__(self, node):
        self._lib = _library.get()
        self.node, self.n = node, node.n
        self._rows = np.empty((node.n, 16))                 # the frame's pose-bus slots
        self._q, self._good = np.empty((node.n, 4)), np.empty(node.n, np.bool_)   # and its unit quaternions
        self._c_out = (_f(_D, self._q), _f(_B, self._good))
        self._c_rows = _f(_D, self._rows)
        # the node's arrays a frame writes: its last raw positions and attitudes, its sightings
        self._views = _Views(node, {"_raw": 3, "_quat": 4, "sightings.last": 1})
        self.on_bus = False          # the last frame's slots went onto the node's bus in the call

    def every(self, t_sample: float, pos, quat):
        """(rows not good, good (n,) bool, quat / |quat| (n, 4), bus rows (n, 16)) of a frame
        pos (n, 3), quat (n, 4) at t_sample; when every row is good (0), both filters, the node's
        raw and quat rows and its sightings have taken the frame in, and the bus rows hold its
        slots (PoseBus.publish_rows; valid, published now), unless the call wrote them onto the
        node's bus itself (then :attr:`on_bus`, and the rows are not written).  The buffers of
        good, quat and the bus rows are the kernel's, reused by the next frame.  None: not done
        (nothing changed)."""
        n, node = self.n, self.node
        vel, att = node.filter._kernel, node.rates._kernel        # (the node's filters as they are now)
        pos, quat = np.ascontiguousarray(pos, np.float64), np.ascontiguousarray(quat, np.float64)
        if pos.shape != (n, 3) or quat.shape != (n, 4) or node.n != n or vel is None or att is None:
            return None
        self._views.changed()
        rows, seq = self._c_rows, _ffi.NULL
        if node._whole_bus:          # (data (n, 16) float64, seq (n,) uint64) of an open PoseBus, else None
            data, locks = getattr(node.bus, "shared", (None, None))
            if data is not None and len(locks) == n:
                rows, seq = _f(_D, data), _f(_U, locks)
        bad = self._lib.ms_frame_every(vel.state.get(), att.state.get(), t_sample, _f(_D, pos), _f(_D, quat),
                                       *self._c_out, *self._views.ptrs, rows, seq)
        self.on_bus = bad == 0 and seq != _ffi.NULL
        return None if bad < 0 else (bad, self._good, self._q, self._rows)


def relative_rotvec(q0, q1) -> np.ndarray:
    """``mocap.velocity.relative_rotvec`` compiled: rotation vectors (k, 3) from unit q0 to q1 (k, 4)."""
    q0, q1 = np.ascontiguousarray(q0, np.float64), np.ascontiguousarray(q1, np.float64)
    if q0.ndim != 2 or q0.shape[1] != 4 or q1.shape != q0.shape:
        raise ValueError(f"q0 {q0.shape}, q1 {q1.shape}: expected two (k, 4)")
    out = np.empty((len(q0), 3))
    if len(out):
        _library.get().ms_relative_rotvec(len(q0), _f(_D, q0), _f(_D, q1), _f(_D, out))
    return out


def pose_check(pos: np.ndarray, quat: np.ndarray):
    """(good (k,) bool, quat / |quat| (k, 4), rows not good) of a frame's rows pos (k, 3),
    quat (k, 4): finite, and |quat| > 1e-6 (MocapNode._check's rule)."""
    pos, quat = np.ascontiguousarray(pos, np.float64), np.ascontiguousarray(quat, np.float64)
    k = len(pos)
    if pos.shape != (k, 3) or quat.shape != (k, 4):
        raise ValueError(f"pos {pos.shape}, quat {quat.shape}: expected (k, 3), (k, 4)")
    good = np.empty(k, np.bool_)
    q = np.empty((k, 4))
    bad = _library.get().ms_pose_check(k, _f(_D, pos), _f(_D, quat), _f(_D, q), _f(_B, good)) if k else 0
    return good, q, bad


class WirePoses:
    """ClientStream._poses' decoding of a frame's payload, for the bodies ``known`` (m,) taken in
    turn (indices into the frame's bodies): pos (m, 3), quat (m, 4) [w, x, y, z] unit, good
    (m,) bool (the decoder's buffer, written again by its next call), rows not good."""

    def __init__(self, bodies: int, known):
        self._lib = _library.get()
        self.bodies = int(bodies)
        self.known = np.ascontiguousarray(known, np.intp)
        if len(self.known) and (self.known.min() < 0 or self.known.max() >= self.bodies):
            raise ValueError(f"known bodies out of 0..{self.bodies - 1}")
        self._c_known = _f(_I, self.known)
        self._good = np.empty(len(self.known), np.bool_)
        self._c_good = _f(_B, self._good)

    def __call__(self, payload: bytes, offset: int):
        """payload: bytes; the frame's float32 positions start at ``offset``, its quaternions
        12 * bodies bytes later (the length is the caller's to check)."""
        m = len(self.known)
        pos, quat = np.empty((m, 3)), np.empty((m, 4))
        buf = _f(_B, payload)
        bad = self._lib.ms_wire_poses(m, self._c_known, buf + offset, buf + offset + 12 * self.bodies,
                                      _f(_D, pos), _f(_D, quat), self._c_good) if m else 0
        return pos, quat, self._good, bad
