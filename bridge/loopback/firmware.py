"""cffi binding of the C firmware's host fleet (``firmware_c/app/sim_api.h``).

The loopback plant steps the real firmware through this module: ``FirmwareFleet``
loads ``firmware_c/build/host/libmsfw.so`` in cffi ABI mode, declares the contract
header's text with ``ffi.cdef`` and passes numpy buffers to C without copies
(``ffi.from_buffer``). Python arrays are float64 (docs/conventions.md); this is the
boundary where they become float32 (the step rounds the plant's float64 in C). Frames:
body FLU, world ENU; SI units.  A tick is one C call for the whole fleet, and so are the
deliveries of a tick (``rx_many``) and the collection of every vehicle's bytes (``tx_all``).

``core()`` exposes single steps of the estimator, attitude controller and mixer
(``app/core_api.h``) for reference tests.

The firmware is compiled with one airframe's constants (its mixer inverts that airframe's
eq. 2).  The default build, ``build/host/libmsfw.so``, is micro75's; another airframe flies
its own build, ``build/airframe/<name>/libmsfw.so`` (:func:`build`, or ``make -C firmware_c
airframe AIRFRAME=FILE``), chosen by passing the airframe to :class:`FirmwareFleet`,
:func:`core` or :func:`built_airframe`.
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
from cffi import FFI

from microswarm.airframe import DEFAULT_AIRFRAME
from microswarm.cbinding import LazyLibrary, declarations
from microswarm.onboard import ONBOARD

_FW_DIR = Path(__file__).resolve().parents[2] / "firmware_c"
LIBRARY = _FW_DIR / "build" / "host" / "libmsfw.so"
AIRFRAME_BUILDS = _FW_DIR / "build" / "airframe"    # one folder per airframe (Makefile "airframe")
DEFAULT_NAME = DEFAULT_AIRFRAME.stem                 # the airframe of the default build
_SIM_API = _FW_DIR / "app" / "sim_api.h"
_CORE_API = _FW_DIR / "app" / "core_api.h"

STATES = ONBOARD.state_names  # fw_state 0..4, from microswarm/onboard.toml


class FirmwareNotBuilt(RuntimeError):
    """The firmware's host library is missing: run ``make setup`` (or ``make -C firmware_c host``)."""


_ffi = FFI()
_ffi.cdef(declarations(_SIM_API))
_ffi.cdef(declarations(_CORE_API))
_library = LazyLibrary(_ffi, LIBRARY, FirmwareNotBuilt, "run `make setup` (builds the firmware)")
_load = _library.get
_airframe_libraries: dict[str, LazyLibrary] = {}


def library_path(airframe=None) -> Path:
    """The host library built from ``airframe`` (None or the default airframe: LIBRARY)."""
    name = DEFAULT_NAME if airframe is None else airframe.name
    if name == DEFAULT_NAME:
        return LIBRARY
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name) or name.startswith("."):
        raise ValueError(f"airframe name {name!r} cannot name a build folder")
    return AIRFRAME_BUILDS / name / "libmsfw.so"


def _library_for(airframe) -> LazyLibrary:
    path = library_path(airframe)
    if path == LIBRARY:
        return _library
    lib = _airframe_libraries.get(airframe.name)
    if lib is None:
        lib = _airframe_libraries[airframe.name] = LazyLibrary(
            _ffi, path, FirmwareNotBuilt, f"run `make -C firmware_c airframe AIRFRAME={airframe.source}`")
    return lib


def build(airframe) -> Path:
    """Build (make: only what is out of date) the host library of ``airframe``; returns its path.
    The default build is ``make setup``'s and is left alone (other processes may have it loaded).
    Raises FirmwareNotBuilt with make's output when the build fails."""
    path = library_path(airframe)
    if path == LIBRARY:
        return path
    args = ["airframe", f"AIRFRAME={Path(airframe.source).resolve()}", f"AF_NAME={airframe.name}"]
    done = subprocess.run(["make", "-s", "-C", str(_FW_DIR), *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise FirmwareNotBuilt(f"building {path} failed:\n{done.stdout}{done.stderr}")
    return path


def _f32(a, shape):
    return np.ascontiguousarray(a, dtype=np.float32).reshape(shape)


class FirmwareFleet:
    """n firmware instances in one C memory block, stepped together at 600 Hz.

    Vehicle i (0-based) is MAVLink system ``sysids[i]``, component 1. Calls do not block.
    ``airframe``: the firmware built from that airframe (default: the default build).
    """

    def __init__(self, sysids, airframe=None):
        library = _library_for(airframe)
        self._lib = library.get()
        try:
            self._lib.fw_fleet_tx             # the newest entry point of sim_api.h
        except AttributeError:
            raise FirmwareNotBuilt(f"{library.path} predates app/sim_api.h: {library.hint}") from None
        ids = [int(s) for s in sysids]
        if not ids or any(not 1 <= s <= 255 for s in ids):
            raise ValueError(f"system ids must be 1..255, got {ids}")
        self.n = len(ids)
        self.sysids = tuple(ids)
        size = self._lib.fw_fleet_size(self.n)
        raw = np.zeros(size + 16, dtype=np.uint8)
        off = (-raw.ctypes.data) % 16            # the contract asks for 16-byte alignment
        self._mem = raw[off:off + size]
        self._raw = raw
        self._p = _ffi.from_buffer(self._mem)
        self._txbuf = np.zeros(4096, np.uint8)      # more than the firmware's queue (FW_TX_CAP, 1024)
        self._ptx = _ffi.from_buffer("uint8_t[]", self._txbuf)
        self._tx_all = np.zeros(self.n * len(self._txbuf), np.uint8)    # tx_all: every vehicle's at once
        self._ptx_all = _ffi.from_buffer("uint8_t[]", self._tx_all)
        self._tx_end = np.zeros(self.n, np.int32)
        self._ptx_end = _ffi.from_buffer("int32_t[]", self._tx_end)
        if self._lib.fw_fleet_init(self._p, self.n, bytes(ids)) != 0:
            raise RuntimeError("fw_fleet_init failed")

    def step(self, gyro, accel, out: np.ndarray | None = None) -> np.ndarray:
        """One 600 Hz tick of every vehicle, one C call.

        gyro (n, 3) [rad/s] and accel (n, 3) specific force [m/s^2], body FLU, rounded to
        float32 on the way in.  Returns the commanded rotor speeds (n, 4) [rad/s], float64:
        ``out`` (a C-contiguous float64 (n, 4) array, written in place) or a new array.
        """
        g = np.ascontiguousarray(gyro, dtype=np.float64).reshape(self.n, 3)
        a = np.ascontiguousarray(accel, dtype=np.float64).reshape(self.n, 3)
        if out is None:
            out = np.empty((self.n, 4))
        elif out.shape != (self.n, 4) or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous float64 ({self.n}, 4) array")
        self._lib.fw_fleet_step_f64(self._p, self.n, _ffi.from_buffer("double[]", g),
                                    _ffi.from_buffer("double[]", a), _ffi.from_buffer("double[]", out))
        return out

    def set_battery(self, volts, amps) -> None:
        """Every vehicle's battery reading (its ADC), kept until set again: terminal voltage
        (n,) [V] and current (n,) [A], NaN for not measured (the default).  SYS_STATUS then
        reports them and the charge they imply (firmware_c/core/battery.h)."""
        v = np.ascontiguousarray(np.broadcast_to(volts, (self.n,)), np.float32)
        a = np.ascontiguousarray(np.broadcast_to(amps, (self.n,)), np.float32)
        self._lib.fw_fleet_set_battery(self._p, self.n, _ffi.from_buffer("float[]", v), _ffi.from_buffer("float[]", a))

    def _check(self, i):
        if not 0 <= i < self.n:
            raise IndexError(f"vehicle index {i} outside 0..{self.n - 1}")

    def rx(self, i: int, data: bytes) -> int:
        """Feed bytes received by vehicle i's radio; returns the MAVLink frames completed."""
        self._check(i)
        data = bytes(data)
        return self._lib.fw_rx(self._p, i, data, len(data)) if data else 0

    def rx_many(self, packets) -> int:
        """Feed packets ``[(i, bytes), ...]`` (each as :meth:`rx` would, in order) in one C call;
        returns the MAVLink frames completed over all of them."""
        if not packets:
            return 0
        index = np.fromiter((i for i, _ in packets), np.int32, len(packets))
        if index.min() < 0 or index.max() >= self.n:
            bad = next(int(i) for i in index if not 0 <= i < self.n)
            raise IndexError(f"vehicle index {bad} outside 0..{self.n - 1}")
        data = [bytes(d) for _, d in packets]
        end = np.cumsum(np.fromiter(map(len, data), np.int64, len(data))).astype(np.int32)
        blob = b"".join(data)
        if len(blob) >= 2**31:
            raise ValueError("rx_many: 2 GiB or more in one call")
        return self._lib.fw_fleet_rx(self._p, len(data), _ffi.from_buffer("int32_t[]", index),
                                     _ffi.from_buffer("int32_t[]", end), blob)

    def rx_wired(self, i: int, data: bytes) -> int:
        """Feed bytes to vehicle i over its wire (the bench's UART, a byte stream: the only
        way a signing key is installed, SETUP_SIGNING); returns the MAVLink frames completed."""
        self._check(i)
        data = bytes(data)
        return self._lib.fw_rx_wired(self._p, i, data, len(data)) if data else 0

    def tx(self, i: int) -> bytes:
        """All bytes vehicle i has queued to send (MAVLink v2 frames), emptying its buffer."""
        self._check(i)
        n = len(self._txbuf)
        k = self._lib.fw_tx(self._p, i, self._ptx, n)
        if k < n:                       # always, while the buffer exceeds FW_TX_CAP: one copy
            return self._txbuf[:k].tobytes()
        out = bytearray(self._txbuf[:k])
        while k == n:
            k = self._lib.fw_tx(self._p, i, self._ptx, n)
            out += self._txbuf[:k]
        return bytes(out)

    def tx_all(self) -> list[bytes]:
        """What :meth:`tx` of every vehicle returns, in one C call: n byte strings (b"": nothing
        queued), each vehicle's buffer emptied."""
        total = self._lib.fw_fleet_tx(self._p, self.n, self._ptx_all, len(self._tx_all), self._ptx_end)
        blob = self._tx_all[:total].tobytes()
        out, start = [], 0
        for end in self._tx_end.tolist():
            out.append(blob[start:end])
            start = end
        if total == len(self._tx_all):          # the buffer filled: what stayed queued
            out = [b + self.tx(i) for i, b in enumerate(out)]
        return out

    def status(self, i: int) -> dict:
        """Vehicle i's fw_status_t as a dict (arrays as tuples; 'state_name' added)."""
        self._check(i)
        st = _ffi.new("fw_status_t *")
        self._lib.fw_status(self._p, i, st)
        out = {}
        for name, _ in _ffi.typeof("fw_status_t").fields:
            v = getattr(st, name)
            out[name] = tuple(v) if isinstance(v, _ffi.CData) else v
        out["state_name"] = STATES[out["state"]]
        return out

    def reset(self, i: int) -> None:
        """Re-initialise vehicle i (clears a latched termination), keeping its system id and
        its signing key and timestamp."""
        self._check(i)
        self._lib.fw_reset(self._p, i)

    def set_signing_key(self, key: bytes, timestamp: int, vehicles=None) -> None:
        """MAVLink 2 signing for ``vehicles`` (default every one): the 32-byte ``key`` and the
        timestamp to start from (units of 10 us since 2015-01-01, microswarm.signing)."""
        if len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        for i in range(self.n) if vehicles is None else vehicles:
            self._check(i)
            self._lib.fw_set_signing_key(self._p, i, bytes(key), int(timestamp))


class _Core:
    """Single core steps on float32 arrays (reference tests)."""

    def __init__(self, airframe=None):
        self._lib = _library_for(airframe).get()
        self._table = None          # param_table(), read on first use
        self._index: dict[str, int] = {}

    @staticmethod
    def _ptr(a):
        # a typed from_buffer keeps the array alive as long as the cdata (a cast would not)
        return _ffi.from_buffer("float[]", a)

    def param_table(self) -> list[dict]:
        """The firmware's parameter table in index order (core/params.c as compiled).

        Each entry: name, writable, default, min, max (for a read-only one min = max =
        its value), float32 values as Python floats.
        """
        out = []
        d, lo, hi = (_ffi.new("float *") for _ in range(3))
        for i in range(self._lib.fwc_param_count()):
            writable = bool(self._lib.fwc_param_info(i, d, lo, hi))
            out.append({"name": _ffi.string(self._lib.fwc_param_name(i)).decode(), "writable": writable,
                        "default": d[0], "min": lo[0], "max": hi[0]})
        return out

    def estimator_step(self, q, bias, initialised, gains, gyro, accel, q_mocap=None, dt=ONBOARD.tick_dt,
                       mocap_age=1e9):
        """Returns (q, bias, initialised, rates) after one tick; inputs are not modified.

        gains: parameter values by name overriding the firmware's defaults, e.g.
        ``{"EST_KP": 1.0, "EST_K_TILT": 0.0}`` (``None`` or ``{}``: the defaults of
        microswarm/onboard.toml, as a vehicle boots). The C side fills the estimator's gains
        from these parameters exactly as the vehicle does. A value outside its range raises
        ValueError, an unknown name KeyError.
        mocap_age [s]: time since the last mocap attitude before this tick.
        """
        if self._table is None:
            self._table = self.param_table()
            self._index = {p["name"]: i for i, p in enumerate(self._table)}
        values = np.array([p["default"] for p in self._table], np.float32)
        for name, v in (gains or {}).items():
            values[self._index[name]] = v
        q = _f32(q, 4).copy(); b = _f32(bias, 3).copy()
        flag = _ffi.new("int *", int(initialised))
        age = _ffi.new("float *", float(mocap_age))
        rates = np.zeros(3, np.float32)
        gy, ac = _f32(gyro, 3), _f32(accel, 3)
        qm = _ffi.NULL if q_mocap is None else self._ptr(_f32(q_mocap, 4))
        refused = self._lib.fwc_estimator_step(self._ptr(q), self._ptr(b), flag, age, self._ptr(values),
                                               self._ptr(gy), self._ptr(ac), qm, float(dt), self._ptr(rates))
        if refused >= 0:
            p = self._table[refused]
            raise ValueError(f"{p['name']} = {values[refused]} refused: outside [{p['min']}, {p['max']}] or not finite")
        return q, b, bool(flag[0]), rates

    def att_ctrl(self, q, w, q_des, w_des, kr, kw, rate_only=False):
        """eq. 6; returns (moments, e_R, e_w)."""
        m, er, ew = (np.zeros(3, np.float32) for _ in range(3))
        args = [_f32(q, 4), _f32(w, 3), _f32(q_des, 4), _f32(w_des, 3)]
        self._lib.fwc_att_ctrl(*(self._ptr(a) for a in args), int(rate_only),
                               self._ptr(_f32(kr, 3)), self._ptr(_f32(kw, 3)),
                               self._ptr(m), self._ptr(er), self._ptr(ew))
        return m, er, ew

    def mixer(self, thrust, moments):
        """Inverse of eq. 2 with saturation; returns (rotor speeds (4,), clipped)."""
        out = np.zeros(4, np.float32)
        clipped = self._lib.fwc_mixer(float(thrust), self._ptr(_f32(moments, 3)), self._ptr(out))
        return out, bool(clipped)


def core(airframe=None) -> _Core:
    """The core step functions of the built library (of ``airframe``'s build if given; raises
    FirmwareNotBuilt if missing)."""
    return _Core(airframe)


def built_airframe(airframe=None) -> dict[str, float]:
    """The airframe numbers the host firmware (``airframe``'s build if given) was built with
    (its read-only AF_* parameters)."""
    return {p["name"]: p["default"] for p in core(airframe).param_table() if p["name"].startswith("AF_")}


def check_airframe(af) -> None:
    """Refuse (ConfigError) an airframe the loopback firmware's mixer was not built from."""
    from microswarm.airframe import check_against_firmware
    check_against_firmware(af, built_airframe())
