"""cffi binding of the compiled position controller (``bridge/control/compiled/position.h``).

``PositionKernel`` runs ``PositionController.update`` (paper eq. 5 with the Mellinger & Kumar
feed-forward, documented with its numpy reference in ``bridge/control/position.py``) for a
group in one C call: numpy's fixed cost of its ~40 calls was 300 us a tick at 20 vehicles.
``PositionKernel.control`` is the group node's control tick: the same controller, the reference as
its table, and per vehicle the finiteness check and the host failsafe attitude (failsafe.py).
``ReferenceKernel`` samples a group's piecewise-polynomial references at one time in one call
(``reference.h``; ``bridge/control/reference.py``'s ReferenceBatch, whose numpy path is its reference).
``matrix_from_quat`` and ``quat_from_matrix`` are ``microswarm.rotations``' in one call each.
``PoseIntake`` takes a group's poses of a tick from the pose bus in one call (``intake.h``;
``GroupNode._poses``' numpy path is its reference).
The library is ``bridge/control/compiled/build/libmscontrol.so`` (``make codec``, part of
``make setup``), loaded in cffi ABI mode like the codec.  Arrays are float64; inputs of another
dtype or layout are copied, a wrong shape raises ValueError (C reads exactly the shapes given).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from microswarm.cbinding import KeptViews, compiled_library

_DIR = Path(__file__).resolve().parent
LIBRARY = _DIR / "build" / "libmscontrol.so"
_HEADER = _DIR / "position.h"
_REFERENCE_HEADER = _DIR / "reference.h"
_INTAKE_HEADER = _DIR / "intake.h"


class ControlNotBuilt(RuntimeError):
    """The compiled controller is missing: run ``make codec`` (part of ``make setup``)."""


_ffi, _library = compiled_library([_HEADER, _REFERENCE_HEADER, _INTAKE_HEADER], LIBRARY, ControlNotBuilt)
_f = _ffi.from_buffer
_DOUBLES, _BYTES = _ffi.typeof("double[]"), _ffi.typeof("uint8_t[]")   # resolved once: from_buffer's cost halves
_C = _ffi.dlopen(None)   # the header's enum constants are on any library cffi opens
REF_STRIDE = int(_C.MS_REF_STRIDE)   # doubles of a vehicle's reference table (N_DERIV x 4)
BUS_SLOT, BUS_VALID, SAMPLE = int(_C.MS_BUS_SLOT), int(_C.MS_BUS_VALID), int(_C.MS_SAMPLE)   # intake.h


def _f64(a, shape: tuple, name: str) -> np.ndarray:
    a = np.ascontiguousarray(a, np.float64)
    if a.shape != shape:
        raise ValueError(f"{name}: shape {a.shape}, expected {shape}")
    return a


def matrix_from_quat(q) -> np.ndarray:
    """Quaternions (..., 4) [w, x, y, z] (normalised here) -> rotation matrices (..., 3, 3), as
    ``microswarm.rotations.matrix_from_quat``."""
    q = np.ascontiguousarray(q, np.float64)
    if q.ndim < 1 or q.shape[-1] != 4:
        raise ValueError(f"q: shape {q.shape}, expected (..., 4)")
    R = np.empty(q.shape[:-1] + (3, 3))
    n = q.size // 4
    if n:
        _library.get().ms_matrix_from_quat(n, _f(_DOUBLES, q), _f(_DOUBLES, R))
    return R


def quat_from_matrix(R) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) [w, x, y, z], w >= 0, as
    ``microswarm.rotations.quat_from_matrix`` (Shepperd's method)."""
    R = np.ascontiguousarray(R, np.float64)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"R: shape {R.shape}, expected (..., 3, 3)")
    q = np.empty(R.shape[:-2] + (4,))
    n = q.size // 4
    if n:
        _library.get().ms_quat_from_matrix(n, _f(_DOUBLES, R), _f(_DOUBLES, q))
    return q


class PoseIntake:
    """A group node's pose intake (``intake.h``): slots ``slot0 .. slot0 + n - 1`` of a pose bus's
    ``data`` (N, BUS_SLOT) float64 and ``seq`` (N,) uint64 arrays, into the node's own arrays,
    written in place: ``seen`` (n,), ``pos``, ``vel`` (n, 3), ``R`` (n, 3, 3), ``pub`` (n,), all
    C-contiguous float64 that live as long as this object (their pointers are made once).
    After a call, ``fresh`` and ``torn`` (n,) uint8 say which rows were fresh and which slots
    were being written (left alone), and ``sample`` (n, SAMPLE) holds each fresh row's
    (t_sample, raw, quat)."""

    def __init__(self, data: np.ndarray, seq: np.ndarray, slot0: int, n: int, seen, pos, vel, R, pub):
        if data.dtype != np.float64 or data.ndim != 2 or data.shape[1] != BUS_SLOT or not data.flags.c_contiguous:
            raise ValueError(f"data: {data.dtype} {data.shape}, expected C-contiguous float64 (N, {BUS_SLOT})")
        if seq.dtype != np.uint64 or seq.shape != data.shape[:1]:
            raise ValueError(f"seq: {seq.dtype} {seq.shape}, expected uint64 ({len(data)},)")
        if not 0 <= slot0 <= slot0 + n <= len(data):
            raise ValueError(f"slots {slot0}..{slot0 + n - 1} are not on a bus of {len(data)}")
        for name, a, shape in (("seen", seen, (n,)), ("pos", pos, (n, 3)), ("vel", vel, (n, 3)),
                               ("R", R, (n, 3, 3)), ("pub", pub, (n,))):
            if a.dtype != np.float64 or a.shape != shape or not a.flags.c_contiguous:
                raise ValueError(f"{name}: {a.dtype} {a.shape}, expected C-contiguous float64 {shape}")
        self.n, self.slot0 = int(n), int(slot0)
        self.sample = np.zeros((n, SAMPLE))
        self.fresh = np.zeros(n, np.uint8)
        self.torn = np.zeros(n, np.uint8)
        f = _ffi.from_buffer
        self._args = (f(_DOUBLES, data), f("uint64_t[]", seq), f(_DOUBLES, seen), f(_DOUBLES, pos),
                      f(_DOUBLES, vel), f(_DOUBLES, R), f(_DOUBLES, pub), f(_DOUBLES, self.sample),
                      f(_BYTES, self.fresh), f(_BYTES, self.torn))
        self._lib = _library.get()

    def __call__(self, t: float) -> int:
        """Take the tick's poses at flight time t [s]; returns the count of fresh rows."""
        data, seq, seen, pos, vel, R, pub, sample, fresh, torn = self._args
        return self._lib.ms_take_poses(self.n, data, seq, self.slot0, float(t), seen, pos, vel, R, pub, sample,
                                       fresh, torn)


class PositionKernel:
    """The per-row gains and constants of one group's controller, held as C sees them.

    kp, kv, ki, i_max (n, 3), i_on (n, 3) bool, tan_max_tilt (n,); mass [kg], g [m/s^2],
    max_thrust [N]; drag: feed the drag at v_T forward with drag_linear, drag_rotor [N s/m].
    Raises ControlNotBuilt here, at construction, when the library is missing.
    """

    def __init__(self, n: int, kp, kv, ki, i_max, i_on, tan_max_tilt, mass: float, g: float,
                 max_thrust: float, drag: bool, drag_linear: float, drag_rotor: float):
        self._lib = _library.get()
        self.n = n = int(n)
        self._fixed = (_f64(kp, (n, 3), "kp"), _f64(kv, (n, 3), "kv"), _f64(ki, (n, 3), "ki"),
                       _f64(i_max, (n, 3), "i_max"), np.ascontiguousarray(i_on, np.uint8),
                       _f64(tan_max_tilt, (n,), "tan_max_tilt"))
        if self._fixed[4].shape != (n, 3):
            raise ValueError(f"i_on: shape {self._fixed[4].shape}, expected {(n, 3)}")
        self._c_fixed = tuple(_f(_BYTES if a.dtype == np.uint8 else _DOUBLES, a) for a in self._fixed)
        self._scalars = (float(mass), float(g), float(max_thrust))
        self._drag = (1 if drag else 0, float(drag_linear), float(drag_rotor))
        self._integral = None          # the integral array last seen, and its C view
        self._c_integral = None
        self._out = None               # control's output arrays and their C views (made at its first call)
        self._views = KeptViews(_ffi, _DOUBLES)   # the C views of the arrays control was given lately

    def update(self, pos, vel, R, ref_pos, ref_vel, ref_acc, ref_jerk, yaw, yaw_rate, dt: float,
               integral: np.ndarray):
        """One tick (position.h, ms_position_update); ``integral`` (n, 3) float64 C-contiguous
        is updated in place.  Returns fresh arrays (quat (n, 4), thrust (n,), body_rates (n, 3),
        R_des (n, 3, 3), saturated (n,) bool)."""
        n = self.n
        v3 = (n, 3)
        if integral is not self._integral:
            self._bind_integral(integral)
        # the outputs in one block (one allocation, one C view), contiguous views of it
        block = np.empty(17 * n)
        saturated = np.zeros(n, np.bool_)
        out = _f(_DOUBLES, block)
        d = _DOUBLES
        self._lib.ms_position_update(
            n, _f(d, _f64(pos, v3, "pos")), _f(d, _f64(vel, v3, "vel")), _f(d, _f64(R, (n, 3, 3), "R")),
            _f(d, _f64(ref_pos, v3, "ref.pos")), _f(d, _f64(ref_vel, v3, "ref.vel")),
            _f(d, _f64(ref_acc, v3, "ref.acc")), _f(d, _f64(ref_jerk, v3, "ref.jerk")),
            _f(d, _f64(yaw, (n,), "ref.yaw")), _f(d, _f64(yaw_rate, (n,), "ref.yaw_rate")),
            *self._c_fixed, *self._scalars, float(dt), *self._drag, self._c_integral,
            out, out + 4 * n, out + 5 * n, out + 8 * n, _f(_BYTES, saturated))
        return (block[:4 * n].reshape(n, 4), block[4 * n:5 * n], block[5 * n:8 * n].reshape(n, 3),
                block[8 * n:].reshape(n, 3, 3), saturated)

    def control(self, pos, vel, R, ref_table, dt: float, integral: np.ndarray, level, descend,
                failsafe_thrust: float):
        """The group node's tick (position.h, ms_control_update): :meth:`update` with the
        reference as its table ``ref_table`` (n, N_DERIV, 4) (microswarm.trajectory.FlatState.table),
        then the finiteness of each row and the host failsafe attitude where ``level`` (n,) bool
        or the row is not finite (level at R's heading, zero rates, ``failsafe_thrust`` where
        ``descend`` (n,) bool, else 0).  Returns (quat (n, 4), thrust (n,), body_rates (n, 3),
        finite (n,) bool): arrays of the kernel's own, rewritten by the next call."""
        n = self.n
        if integral is not self._integral:
            self._bind_integral(integral)
        if ref_table.shape != (n, REF_STRIDE // 4, 4):
            raise ValueError(f"ref_table: shape {ref_table.shape}, expected {(n, REF_STRIDE // 4, 4)}")
        # the node passes the same state arrays and two reference tables tick after tick: their C
        # views are made once (_view); the outputs are the kernel's own block, rewritten each call
        if self._out is None:
            block, flags = np.empty(17 * n), np.zeros(2 * n, np.bool_)       # ..., saturated, finite
            out, fl = _f(_DOUBLES, block), _f(_BYTES, flags)
            self._out = ((block[:4 * n].reshape(n, 4), block[4 * n:5 * n], block[5 * n:8 * n].reshape(n, 3), flags[n:]),
                         (out, out + 4 * n, out + 5 * n, out + 8 * n, fl, fl + n))
        views, c_out = self._out
        self._lib.ms_control_update(
            n, self._view(pos, (n, 3), "pos"), self._view(vel, (n, 3), "vel"), self._view(R, (n, 3, 3), "R"),
            self._view(ref_table, ref_table.shape, "ref_table"), *self._c_fixed, *self._scalars, float(dt),
            *self._drag, _f(_BYTES, _bool8(level, n, "level")), _f(_BYTES, _bool8(descend, n, "descend")),
            float(failsafe_thrust), self._c_integral, *c_out)
        return views

    def _view(self, a, shape: tuple, name: str):
        """The C view of input ``a`` (float64 of ``shape``): kept for the arrays passed lately
        (KeptViews), made anew on a C-contiguous copy for any other layout."""
        c = _f64(a, shape, name)
        return self._views(a) if c is a else _f(_DOUBLES, c)

    def _bind_integral(self, integral) -> None:
        v3 = (self.n, 3)
        if not (isinstance(integral, np.ndarray) and integral.dtype == np.float64
                and integral.shape == v3 and integral.flags.c_contiguous and integral.flags.writeable):
            raise ValueError(f"integral: need a writeable C-contiguous float64 array {v3}")
        self._integral, self._c_integral = integral, _f(_DOUBLES, integral)


def _bool8(a, n: int, name: str) -> np.ndarray:
    """A (n,) mask as C's uint8_t (a bool array is viewed, not copied)."""
    a = np.asarray(a)
    if a.shape != (n,):
        raise ValueError(f"{name}: shape {a.shape}, expected {(n,)}")
    return np.ascontiguousarray(a.view(np.uint8) if a.dtype == np.bool_ else a != 0, np.uint8)


class ReferenceKernel:
    """The stacked references of m trajectories as C samples them (reference.h): table
    (m, S, N_DERIV, D1, 4), breaks (m, S + 1), nseg (m,) segments each; ``dest`` (m,) the row of
    the output each fills (None: row r).  The arrays are kept (not copied) and must not change."""

    MAX_D1 = 64

    def __init__(self, table: np.ndarray, breaks: np.ndarray, nseg: np.ndarray, dest=None):
        self._lib = _library.get()
        m, S, nd, D1, cols = table.shape
        if breaks.shape != (m, S + 1) or nseg.shape != (m,) or cols != 4 or D1 > self.MAX_D1 or nd * cols != REF_STRIDE:
            raise ValueError(f"reference table {table.shape}, breaks {breaks.shape}, nseg {nseg.shape} do not fit")
        self._keep = (np.ascontiguousarray(table, np.float64), np.ascontiguousarray(breaks, np.float64),
                      np.ascontiguousarray(nseg, np.int64),
                      None if dest is None else np.ascontiguousarray(dest, np.int64))
        self.m, self._S, self._D1 = m, S, D1
        self._c = (_f(_DOUBLES, self._keep[0]), _f(_DOUBLES, self._keep[1]), _ffi.from_buffer("int64_t[]", self._keep[2]))
        self._c_dest = _ffi.NULL if dest is None else _ffi.from_buffer("int64_t[]", self._keep[3])
        self._rows = m if dest is None else int(self._keep[3].max()) + 1 if m else 0
        self._outs = KeptViews(_ffi, _DOUBLES, keep=4)   # the C views of the tables filled lately

    def sample(self, t: float, out: np.ndarray) -> None:
        """Fill ``out`` (n, N_DERIV, 4) float64 C-contiguous (its rows ``dest``) at flight time t [s]."""
        if not (out.dtype == np.float64 and out.flags.c_contiguous and out.ndim == 3 and out.shape[0] >= self._rows
                and out.shape[1] * out.shape[2] == REF_STRIDE):
            raise ValueError(f"out: need a C-contiguous float64 array (>= {self._rows}, 5, 4), got {out.shape}")
        self._lib.ms_reference_sample(self.m, self._S, self._D1, *self._c, float(t), self._c_dest, self._outs(out))
