"""cffi binding of the mocap node's compiled per-frame arithmetic (``mocap/compiled/filters.h``).

The velocity filter's and the attitude-rate filter's updates, the node's check of a frame's
rows and the mocap client's wire poses, one C call each for a frame's rows: numpy's fixed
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
from cffi import FFI

from microswarm.cbinding import LazyLibrary, declarations

_DIR = Path(__file__).resolve().parent
LIBRARY = _DIR / "build" / "libmsmocap.so"
_HEADER = _DIR / "filters.h"


class MocapNotBuilt(RuntimeError):
    """The compiled mocap arithmetic is missing: run ``make codec`` (part of ``make setup``)."""


_ffi = FFI()
_ffi.cdef(declarations(_HEADER))
_library = LazyLibrary(_ffi, LIBRARY, MocapNotBuilt, "run `make codec` (or `make setup`)")
_f = _ffi.from_buffer
# resolved once: from_buffer given the ctype costs half of it given a name
_D, _I, _L, _B = (_ffi.typeof(t) for t in ("double[]", "intptr_t[]", "int64_t[]", "uint8_t[]"))
_ARRAY_TYPE = {np.dtype(np.float64): _D, np.dtype(np.intp): _I, np.dtype(np.int64): _L, np.dtype(np.uint8): _B}


def library():
    """The loaded library (raises MocapNotBuilt when it is not built)."""
    return _library.get()


class _State:
    """C views of an object's state arrays, taken again when one of the attributes is rebound
    (they must stay C-contiguous and writeable, of their dtype)."""

    def __init__(self, owner, names: tuple[str, ...]):
        self.owner, self.names = owner, names
        self._get = operator.attrgetter(*names)
        self.arrays: tuple = ()
        self.ptrs: tuple = ()

    def views(self) -> tuple:
        arrays = self._get(self.owner)
        if len(arrays) != len(self.arrays) or not all(map(operator.is_, arrays, self.arrays)):
            for name, a in zip(self.names, arrays):
                if not (isinstance(a, np.ndarray) and a.dtype in _ARRAY_TYPE and a.flags.c_contiguous
                        and a.flags.writeable):
                    raise ValueError(f"{name}: need a writeable C-contiguous array")
            self.ptrs = tuple(_f(_ARRAY_TYPE[a.dtype], a) for a in arrays)
            self.arrays = arrays
        return self.ptrs


class VelocityKernel:
    """VelocityFilter._update_unique (and the uniqueness test of its update) in one C call,
    on the filter's own state arrays."""

    NAMES = ("t", "p", "v", "P00", "P01", "P11", "samples", "late", "duplicates", "rejected")

    def __init__(self, vf):
        self._lib = _library.get()
        self._vf, self._state = vf, _State(vf, self.NAMES)
        self._mark = np.zeros(vf.n, np.uint8)
        self._c_mark = _f(_B, self._mark)

    def update(self, idx: np.ndarray, ts: np.ndarray, z: np.ndarray) -> bool:
        """Samples of vehicles idx (k,) intp at ts (k,), z (k, 3) float64; True when done, False
        (nothing changed) for what the reference must do: a vehicle twice, an index out of
        0..n-1, arrays not of k rows."""
        k = len(idx)
        if ts.shape != (k,) or z.shape != (k, 3):
            return False
        vf = self._vf
        if len(self._mark) != vf.n:
            return False
        idx, ts, z = (np.ascontiguousarray(idx, np.intp), np.ascontiguousarray(ts, np.float64),
                      np.ascontiguousarray(z, np.float64))
        r, qa = np.ascontiguousarray(vf.r, np.float64), np.ascontiguousarray(vf.qa, np.float64)
        rc = self._lib.ms_velocity_update(vf.n, k, _f(_I, idx), _f(_D, ts), _f(_D, z), _f(_D, r), _f(_D, qa),
                                          float(vf.vel0_var), *self._state.views(), self._c_mark)
        return rc == 0


class AttitudeKernel:
    """AttitudeRateFilter.update_quat in one C call, on the filter's own state arrays."""

    NAMES = ("t", "quat", "omega", "P", "ignored")

    def __init__(self, arf):
        self._lib = _library.get()
        self._arf, self._state = arf, _State(arf, self.NAMES)
        self._mark = np.zeros(arf.n, np.uint8)
        self._c_mark = _f(_B, self._mark)

    def update(self, idx: np.ndarray, ts: np.ndarray, q: np.ndarray) -> bool:
        """Attitudes q (k, 4) of vehicles idx (k,) at ts (k,); True when done, False (nothing
        changed) for a vehicle twice, an index out of range or arrays not of k rows."""
        k = len(idx)
        if ts.shape != (k,) or q.shape != (k, 4):
            return False
        arf = self._arf
        if len(self._mark) != arf.n:
            return False
        idx, ts, q = (np.ascontiguousarray(idx, np.intp), np.ascontiguousarray(ts, np.float64),
                      np.ascontiguousarray(q, np.float64))
        rc = self._lib.ms_attitude_update(arf.n, k, _f(_I, idx), _f(_D, ts), _f(_D, q), float(arf.r_att),
                                          float(arf.q), float(arf.max_dt), *self._state.views(), self._c_mark)
        return rc == 0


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
    bad = _library.get().ms_pose_check(k, _f(_D, pos), _f(_D, quat), _f(_D, q), _f(_B, good.view(np.uint8))) if k else 0
    return good, q, bad


class WirePoses:
    """ClientStream._poses' decoding of a frame's payload, for the bodies ``known`` (m,) taken in
    turn (indices into the frame's bodies): pos (m, 3), quat (m, 4) [w, x, y, z] unit, good
    (m,) bool, rows not good."""

    def __init__(self, bodies: int, known):
        self._lib = _library.get()
        self.bodies = int(bodies)
        self.known = np.ascontiguousarray(known, np.intp)
        if len(self.known) and (self.known.min() < 0 or self.known.max() >= self.bodies):
            raise ValueError(f"known bodies out of 0..{self.bodies - 1}")
        self._c_known = _f(_I, self.known)

    def __call__(self, payload: bytes, offset: int):
        """payload: bytes; the frame's float32 positions start at ``offset``, its quaternions
        12 * bodies bytes later (the length is the caller's to check)."""
        m = len(self.known)
        pos, quat, good = np.empty((m, 3)), np.empty((m, 4)), np.empty(m, np.bool_)
        buf = _f(_B, payload)
        bad = self._lib.ms_wire_poses(m, self._c_known, buf + offset, buf + offset + 12 * self.bodies,
                                      _f(_D, pos), _f(_D, quat), _f(_B, good.view(np.uint8))) if m else 0
        return pos, quat, good, bad
