"""cffi binding of the supervision's quiet check (``bridge/supervision/compiled/quiet.h``).

``QuietCheck`` says in one C call whether a steady hover's tick is quiet: whether none of the
conditions that :func:`~microswarm.bridge.supervision.rules._quiet` reads could make a rule
fire (its Python, over :func:`~microswarm.bridge.supervision.conditions.measure`'s lazy
conditions, is the reference; tests/test_supervision_differential.py checks the two agree).
The group node asks it before measuring: a quiet tick then needs no Conditions at all.
The library is ``bridge/supervision/compiled/build/libmssupervision.so`` (``make codec``, part
of ``make setup``), loaded in cffi ABI mode like the codec.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from microswarm.bridge.supervision import conditions, limits, rules
from microswarm.cbinding import KeptViews, compiled_library

_DIR = Path(__file__).resolve().parent
LIBRARY = _DIR / "build" / "libmssupervision.so"
_HEADER = _DIR / "quiet.h"


class SupervisionNotBuilt(RuntimeError):
    """The compiled quiet check is missing: run ``make codec`` (part of ``make setup``)."""


_ffi, _library = compiled_library([_HEADER], LIBRARY, SupervisionNotBuilt)


class QuietCheck:
    """``check(t, state, unseen, columns, pos, battery_limit)``: True when the tick at flight time
    t is quiet for ``state`` (a State that :func:`rules.steady` finds steady: the caller asks
    that first), the vehicles unseen for ``unseen`` (n,) [s], their telemetry's ``columns`` (a
    compiled GroupTelemetry: fw_code, last_frame, battery) and poses ``pos`` (n, 3) [m]."""

    def __init__(self, walls) -> None:
        lib = self._lib = _library.get()        # the header's enum constants are on it too
        lo, hi = walls
        self._walls = np.concatenate([lo, hi]).astype(np.float64)
        limit = np.zeros(int(lib.MS_QUIET_LIMITS))
        limit[int(lib.MS_QUIET_MOCAP_FAILSAFE)] = limits.MOCAP_FAILSAFE
        limit[int(lib.MS_QUIET_MOCAP_DISARM)] = limits.MOCAP_DISARM
        limit[int(lib.MS_QUIET_LINK_LOST)] = limits.LINK_LOST
        limit[int(lib.MS_QUIET_ON_GROUND_Z)] = limits.ON_GROUND_Z
        self._limit = limit
        self._fw_alarm = conditions.FW_ALARM.astype(np.uint8)
        self._flying = rules.IN_FLYING.astype(np.uint8)
        f = _ffi.from_buffer
        self._c_walls, self._c_limit = f("double[]", self._walls), f("double[]", self._limit)
        self._c_alarm, self._c_flying = f("uint8_t[]", self._fw_alarm), f("uint8_t[]", self._flying)
        self._doubles = KeptViews(_ffi, _ffi.typeof("double[]"))
        self._int64 = KeptViews(_ffi, _ffi.typeof("int64_t[]"))
        self._intp = KeptViews(_ffi, _ffi.typeof("intptr_t[]"))

    def __call__(self, t: float, state, unseen, columns, pos, battery_limit: int) -> bool:
        n = len(state.phase)
        d, i64 = self._doubles, self._int64
        rows = (unseen, columns.last_frame, state.floor_z)
        if any(a.dtype != np.float64 or a.shape != (n,) or not a.flags.c_contiguous for a in rows) \
                or pos.dtype != np.float64 or pos.shape != (n, 3) or not pos.flags.c_contiguous \
                or any(a.dtype != np.int64 or a.shape != (n,) or not a.flags.c_contiguous
                       for a in (columns.fw_code, columns.battery)) \
                or state.phase.dtype != np.intp or not state.phase.flags.c_contiguous:
            return False                    # not the layout C reads: the rules decide (slower, as right)
        return bool(self._lib.ms_supervision_quiet(
            n, float(t), d(unseen), i64(columns.fw_code), self._c_alarm, len(self._fw_alarm), d(columns.last_frame),
            int(conditions.link_grace(t)), i64(columns.battery), int(battery_limit), d(pos),
            self._intp(state.phase), self._c_flying, len(self._flying), d(state.floor_z), self._c_walls, self._c_limit))
