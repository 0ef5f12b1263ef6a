"""cffi binding of the batched host MAVLink codec (``bridge/mavlink/codec/batch_codec.h``).

``BatchCodec`` packs a group's 100 Hz frames in one C call, the same bytes as
pymavlink's ``*_encode(...).pack(mav)`` (used through ``bridge/mavlink_boundary.GroupCodec``);
``TelemetryParser`` parses a group's received bytes in one call, each vehicle with its
own mavgen parser state, and returns the frames as a numpy structured array plus
their raw bytes; ``RxBook`` does the sequence and loss bookkeeping of those frames
(``rx_book.h``; bridge/mavlink/telemetry.py's GroupTelemetry drives it).  The library is ``bridge/mavlink/codec/build/libmscodec.so`` (``make codec``,
part of ``make setup``), loaded in cffi ABI mode like ``bridge/loopback/firmware.py``.

Rows are vehicle indexes 0..n-1 (the order of ``sysids``); a batch names its rows in
``rows`` and gives its inputs as arrays shaped ``(k, ...)`` in the same order.  Inputs
are NED / FRD (the caller converts: mavlink_boundary), float64, stored as float32 rounded
to nearest as ``struct.pack('<f')`` does; NaN passes through unchanged (the caller
guards against it), a finite value beyond float32's range becomes inf (pymavlink
raises OverflowError instead).  Nothing blocks.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from microswarm.cbinding import KeptViews, compiled_library
from pymavlink.dialects.v20 import common as mavlink

_DIR = Path(__file__).resolve().parent
LIBRARY = _DIR / "build" / "libmscodec.so"
_HEADER = _DIR / "batch_codec.h"
_BOOK_HEADER = _DIR / "rx_book.h"


class CodecNotBuilt(RuntimeError):
    """The codec library is missing: run ``make codec`` (part of ``make setup``)."""


_ffi, _library = compiled_library([_HEADER, _BOOK_HEADER], LIBRARY, CodecNotBuilt)
_load = _library.get


_C = _ffi.dlopen(None)   # the header's enum constants are on any library cffi opens
# the types from_buffer is given, resolved once (its cost halves)
_DOUBLES, _BYTES, _INT32 = _ffi.typeof("double[]"), _ffi.typeof("uint8_t[]"), _ffi.typeof("int32_t[]")
_UINT32, _UINT16 = _ffi.typeof("uint32_t[]"), _ffi.typeof("uint16_t[]")


def _constant(name: str) -> int:
    return int(getattr(_C, name))


FRAME_MAX = _constant("MSC_FRAME_MAX")
FRAME_MIN = _constant("MSC_FRAME_MIN")
_CONTROL_MAX = _constant("MSC_SAT_FRAME_MAX") + _constant("MSC_PTL_FRAME_MAX")
_CONTROL_LINK, _CONTROL_LOG = _constant("MSC_CONTROL_LINK"), _constant("MSC_CONTROL_LOG")
_CONTROL_BOTH = _CONTROL_LINK | _CONTROL_LOG
_MOCAP_MAX = _constant("MSC_APM_FRAME_MAX")
_ERR_ROW, _ERR_CAPACITY = _constant("MSC_ERR_ROW"), _constant("MSC_ERR_CAPACITY")
COUNTS = ("frames", "bad_crc", "unknown_id", "bad_bytes", "bad_signature")   # columns of TelemetryParser.counts
assert [_constant(f"MSC_RX_{c.upper()}") for c in COUNTS] == list(range(len(COUNTS)))

_NP_TYPES = {"uint8_t": np.uint8, "int8_t": np.int8, "uint16_t": np.uint16, "int32_t": np.int32,
             "uint32_t": np.uint32}


def _record_dtype() -> np.dtype:
    """msc_rx_record_t as a numpy dtype, field offsets taken from cffi (not restated)."""
    t = _ffi.typeof("msc_rx_record_t")
    names = [name for name, _ in t.fields]
    return np.dtype({"names": names,
                     "formats": [_NP_TYPES[f.type.cname] for _, f in t.fields],
                     "offsets": [f.offset for _, f in t.fields],
                     "itemsize": _ffi.sizeof(t)})


RECORD = _record_dtype()


def _check(ret: int, what: str) -> int:
    if ret == _ERR_ROW:
        raise IndexError(f"{what}: a row is outside 0..n-1")
    if ret == _ERR_CAPACITY:
        raise RuntimeError(f"{what}: output buffer too small (a bug in this binding)")
    return ret


def _f64(a, shape) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).reshape(shape)


def _grow(buf: np.ndarray, size: int) -> np.ndarray:
    return buf if buf.size >= size else np.empty(max(size, 2 * buf.size), buf.dtype)


def _split(out: np.ndarray, nbytes: int, off: np.ndarray, length: np.ndarray, m: int) -> list[bytes]:
    """The m frames in out (back to back) as bytes objects: one copy out of numpy, then slices."""
    buf = out[:nbytes].tobytes()
    start = off[:m].tolist()
    end = (off[:m] + length[:m]).tolist()
    return [buf[a:b] for a, b in zip(start, end)]


class BatchCodec:
    """The sending side of n vehicles (row i is system ``sysids[i]``, component 1), in batches.

    ``link_seq`` and ``log_seq`` are the rows' next MAVLink sequence numbers (numpy uint8,
    shape (n,)) of each vehicle's two streams (mavlink_boundary.GroupCodec): the link (frames
    sent to the vehicle, component ``link_component``) and the log (frames that only go
    to the flight log, component ``log_component``).  C reads and advances them in place;
    Python may read and write them too (``codec.link_seq[i] = s``), but never rebind
    them.  ``pack_link`` / ``pack_log`` pack any pymavlink message on the same counters
    (COMMAND_LONG, HEARTBEAT, STATUSTEXT).
    """

    def __init__(self, sysids, src_system: int = 255, link_component: int = 190, log_component: int = 190,
                 key: bytes | None = None, timestamp: int = 0):
        """``key``: the 32-byte MAVLink 2 signing key of the link stream (None: unsigned), and
        ``timestamp`` the signing timestamp to start from (10 us since 2015,
        microswarm.signing.timestamp_now); the log stream is never signed."""
        lib = _load()
        if key is not None and len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        ids = [int(s) for s in sysids]
        if not ids or any(not 1 <= s <= 255 for s in ids):
            raise ValueError(f"system ids must be 1..255, got {ids}")
        for name, v in (("src_system", src_system), ("link_component", link_component),
                        ("log_component", log_component)):
            if not 0 <= int(v) <= 255:
                raise ValueError(f"{name} must be 0..255, got {v}")
        self._lib = lib
        self.n = len(ids)
        self.sysids = np.array(ids, np.uint8)
        self._link_seq = np.zeros(self.n, np.uint8)
        self._log_seq = np.zeros(self.n, np.uint8)
        self.sign_ts = np.full(self.n, int(timestamp), np.uint64)   # each row's signing timestamp
        self._key = _ffi.new("uint8_t[32]", bytes(key)) if key is not None else _ffi.NULL
        self._keep = [_ffi.from_buffer("uint8_t[]", a) for a in (self.sysids, self._link_seq, self._log_seq)]
        self._keep.append(_ffi.from_buffer("uint64_t[]", self.sign_ts))
        self._tx = _ffi.new("msc_tx_t *", {
            "n": self.n, "sysid": self._keep[0], "link_seq": self._keep[1], "log_seq": self._keep[2],
            "src_system": int(src_system), "link_component": int(link_component),
            "log_component": int(log_component), "key": self._key, "sign_ts": self._keep[3]})
        self._out = np.empty(self.n * _CONTROL_MAX, np.uint8)
        self._off = np.empty(2 * self.n, np.uint32)
        self._len = np.empty(2 * self.n, np.uint16)
        self._c_out = None                    # C views of the three (_buffers)
        self._ref_at: dict = {}               # control_enu's layouts, as C arrays
        self._enu_view = KeptViews(_ffi, _DOUBLES)   # the C views of control_enu's inputs lately
        self._log_due = None                  # a control_enu(log=False)'s rows etc., for control_enu_log
        self.mav_link = mavlink.MAVLink(None, srcSystem=int(src_system), srcComponent=int(link_component))
        self.signed = key is not None
        if self.signed:                       # pymavlink's signing, on the rows' timestamps (pack_link)
            self.mav_link.signing.secret_key = bytes(key)
            self.mav_link.signing.sign_outgoing = True
            self.mav_link.signing.link_id = 0
        self.mav_log = mavlink.MAVLink(None, srcSystem=int(src_system), srcComponent=int(log_component))

    @property
    def link_seq(self) -> np.ndarray:
        """(n,) uint8: next sequence number of each row's link stream (shared with C, in place)."""
        return self._link_seq

    @property
    def log_seq(self) -> np.ndarray:
        """(n,) uint8: next sequence number of each row's log stream (shared with C, in place)."""
        return self._log_seq

    def _rows(self, rows) -> np.ndarray:
        return np.ascontiguousarray(rows, dtype=np.int32).reshape(-1)

    def _buffers(self, frames: int, nbytes: int) -> None:
        out, off, length = self._out, self._off, self._len
        self._out = _grow(self._out, nbytes)
        self._off = _grow(self._off, frames)
        self._len = _grow(self._len, frames)
        if self._out is not out or self._off is not off or self._len is not length or self._c_out is None:
            fb = _ffi.from_buffer             # their C views, made again only when they grow
            self._c_out, self._c_off, self._c_len = fb(_BYTES, self._out), fb(_UINT32, self._off), fb(_UINT16, self._len)

    def control(self, rows, time_boot_ms: int, q, rates, thrust, pos, vel, acc, yaw=None,
                yaw_rate=None, arrays: bool = False):
        """One control tick of the vehicles ``rows`` (k of them): for each, SET_ATTITUDE_TARGET
        (link stream, type_mask 0, to the row's system, component 1) and
        POSITION_TARGET_LOCAL_NED (log stream, MAV_FRAME_LOCAL_NED; yaw (k,) [rad] and yaw_rate
        (k,) [rad/s] NED, from north towards east, or None: yaw and yaw rate 0 and ignored).

        time_boot_ms [ms] uint32, one for all; q (k, 4) [w, x, y, z] body FRD -> world NED;
        rates (k, 3) body FRD [rad/s]; thrust (k,) normalised; pos (k, 3) [m], vel (k, 3)
        [m/s], acc (k, 3) [m/s^2] NED.  Returns (setpoints, log_frames), k bytes each, in
        the order of rows; each row's two sequence numbers advance by one per frame.  With
        ``arrays``, instead ``(data, off, length)``, no bytes object per frame: row j's
        setpoint is ``data[off[j, 0]:off[j, 0] + length[j, 0]]``, its log frame column 1 (off,
        length (k, 2) int64).  Raises IndexError for a row outside 0..n-1 (nothing packed,
        nothing advanced).
        """
        rows = self._rows(rows)
        k = rows.size
        if k == 0:
            return (b"", np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64)) if arrays else ([], [])
        q, rates, pos, vel, acc = _f64(q, (k, 4)), _f64(rates, (k, 3)), _f64(pos, (k, 3)), \
            _f64(vel, (k, 3)), _f64(acc, (k, 3))
        thrust = _f64(thrust, (k,))
        self._buffers(2 * k, k * _CONTROL_MAX)
        fb = _ffi.from_buffer
        if yaw is None or yaw_rate is None:
            yaw_p = yaw_rate_p = _ffi.NULL
        else:
            yaw, yaw_rate = _f64(yaw, (k,)), _f64(yaw_rate, (k,))
            yaw_p, yaw_rate_p = fb("double[]", yaw), fb("double[]", yaw_rate)
        nbytes = _check(self._lib.msc_pack_control(
            self._tx, k, fb("int32_t[]", rows), int(time_boot_ms),
            fb("double[]", q), fb("double[]", rates), fb("double[]", thrust),
            fb("double[]", pos), fb("double[]", vel), fb("double[]", acc), yaw_p, yaw_rate_p,
            fb("uint8_t[]", self._out), self._out.size, fb("uint32_t[]", self._off),
            fb("uint16_t[]", self._len)), "control")
        if arrays:
            return (self._out[:nbytes].tobytes(), self._off[:2 * k].reshape(k, 2).astype(np.int64),
                    self._len[:2 * k].reshape(k, 2).astype(np.int64))
        frames = _split(self._out, nbytes, self._off, self._len, 2 * k)
        return frames[0::2], frames[1::2]

    def control_enu(self, rows, time_boot_ms: int, q, rates, thrust, ref, ref_at, log: bool = True):
        """:meth:`control` (``arrays=True``) of ENU / FLU inputs indexed by row, the frame change
        in C (batch_codec.h, msc_pack_control_enu: bridge/mavlink/boundary.py's maps, to the bit).
        q (n, 4) [w, x, y, z] body FLU -> world ENU, rates (n, 3) FLU, thrust (n,): every row's,
        only ``rows`` packed; ``ref`` (n, ...) float64 C-contiguous holds each row's reference,
        ``ref_at`` (pos, vel, acc, yaw, yaw_rate) the offsets [doubles] of its ENU position,
        velocity, acceleration (3 each), yaw and yaw rate (ENU, about up) in the row (yaw None:
        both ignored).  Returns ``(data, off, length)`` as :meth:`control`.

        ``log=False``: the setpoints only (column 0 of off and length; column 1 is -1), so that
        they can go before the log frames are made; :meth:`control_enu_log` then packs the log
        frames of the same rows from the same ``ref`` (which must hold its values until then)
        and returns the whole: the bytes and sequence numbers one call would have given, so
        long as nothing else is packed on the log stream in between."""
        rows = self._rows(rows)
        k = rows.size
        self._log_due = None
        if k == 0:
            return b"", np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64)
        n = self.n
        q, rates, thrust = _f64(q, (n, 4)), _f64(rates, (n, 3)), _f64(thrust, (n,))
        ref = np.ascontiguousarray(ref, np.float64)
        stride = ref.size // n if ref.shape[:1] == (n,) else 0
        at = self._ref_at.get((ref_at, stride))
        if at is None:                    # a layout checked once
            need = [a + 3 for a in ref_at[:3]] + [a + 1 for a in ref_at[3:] if a is not None]
            if not stride or ref.size != n * stride or min(a for a in ref_at if a is not None) < 0 or max(need) > stride:
                raise ValueError(f"ref: shape {ref.shape} does not hold {ref_at} for {n} rows")
            c_at = [-1 if a is None else int(a) for a in ref_at]
            if ref_at[3] is None or ref_at[4] is None:
                c_at[3] = c_at[4] = -1
            at = self._ref_at[(ref_at, stride)] = _ffi.new("int32_t[5]", c_at)
        self._buffers(2 * k, k * _CONTROL_MAX)
        view = self._enu_view
        c_rows = _ffi.from_buffer(_INT32, rows)
        parts = _CONTROL_BOTH if log else _CONTROL_LINK
        nbytes = _check(self._lib.msc_pack_control_enu(
            self._tx, k, c_rows, int(time_boot_ms), view(q), view(rates), view(thrust), view(ref), stride, at,
            parts, self._c_out, self._out.size, 0, self._c_off, self._c_len), "control_enu")
        off = self._off[:2 * k].reshape(k, 2).astype(np.int64)
        length = self._len[:2 * k].reshape(k, 2).astype(np.int64)
        data = self._out[:nbytes].tobytes()
        if not log:
            off[:, 1] = length[:, 1] = -1
            self._log_due = (rows, int(time_boot_ms), ref, stride, at, data, off, length)
        return data, off, length

    def control_enu_log(self):
        """The log frames of the last ``control_enu(..., log=False)``, packed now: returns its
        ``(data, off, length)`` whole (its setpoints as they went, then the log frames), as a
        ``log=True`` call would have; None if no such call waits.  ``off`` and ``length`` are
        that call's arrays, their column 1 filled in."""
        due, self._log_due = self._log_due, None
        if due is None:
            return None
        rows, ms, ref, stride, at, sent, off, length = due
        k, start = rows.size, len(sent)
        self._buffers(2 * k, start + k * _CONTROL_MAX)
        nbytes = _check(self._lib.msc_pack_control_enu(
            self._tx, k, _ffi.from_buffer(_INT32, rows), ms, _ffi.NULL, _ffi.NULL, _ffi.NULL, self._enu_view(ref),
            stride, at, _CONTROL_LOG, self._c_out, self._out.size, start, self._c_off, self._c_len), "control_enu")
        off[:, 1] = self._off[1:2 * k:2]
        length[:, 1] = self._len[1:2 * k:2]
        return sent + self._out[start:start + nbytes].tobytes(), off, length

    def att_pos_mocap(self, rows, time_usec, pos, q, to_vehicle=False, arrays: bool = False):
        """ATT_POS_MOCAP for the vehicles ``rows`` (k): time_usec (k,) [us] uint64 (the
        sample's Unix time), pos (k, 3) NED [m], q (k, 4) [w, x, y, z] body FRD -> world
        NED, covariance unknown.  to_vehicle (bool, or (k,) bools): the frame goes on the
        row's link stream (sent to the vehicle) if true, else on its log stream.  Returns
        k frames in the order of rows; with ``arrays``, ``(data, off, length)``, frame j the bytes
        ``data[off[j]:off[j] + length[j]]``.  Raises IndexError as ``control``.
        """
        rows = self._rows(rows)
        k = rows.size
        if k == 0:
            return (b"", np.zeros(0, np.int64), np.zeros(0, np.int64)) if arrays else []
        usec = np.ascontiguousarray(np.broadcast_to(np.asarray(time_usec, dtype=np.uint64), (k,)))
        flags = np.ascontiguousarray(np.broadcast_to(np.asarray(to_vehicle, dtype=bool), (k,)), dtype=np.uint8)
        pos, q = _f64(pos, (k, 3)), _f64(q, (k, 4))
        self._buffers(k, k * _MOCAP_MAX)
        fb = _ffi.from_buffer
        nbytes = _check(self._lib.msc_pack_att_pos_mocap(
            self._tx, k, fb("int32_t[]", rows), fb("uint8_t[]", flags), fb("uint64_t[]", usec),
            fb("double[]", pos), fb("double[]", q), fb("uint8_t[]", self._out), self._out.size,
            fb("uint32_t[]", self._off), fb("uint16_t[]", self._len)), "att_pos_mocap")
        if arrays:
            return self._out[:nbytes].tobytes(), self._off[:k].astype(np.int64), self._len[:k].astype(np.int64)
        return _split(self._out, nbytes, self._off, self._len, k)

    def pack_link(self, row: int, msg) -> bytes:
        """Pack a pymavlink message on row's link stream (its sequence number, then +1; signed
        on the row's timestamp when the codec has a key)."""
        if not self.signed:
            return self._pack(self.mav_link, self._link_seq, row, msg)
        self.mav_link.signing.timestamp = int(self.sign_ts[row])
        buf = self._pack(self.mav_link, self._link_seq, row, msg)
        self.sign_ts[row] = self.mav_link.signing.timestamp
        return buf

    def advance_signing(self, timestamp: int) -> None:
        """Bring every row's signing timestamp up to ``timestamp`` (the clock now): a
        timestamp only moves forward, by one per frame and to the clock."""
        np.maximum(self.sign_ts, np.uint64(timestamp), out=self.sign_ts)

    def pack_log(self, row: int, msg) -> bytes:
        """Pack a pymavlink message on row's log stream (its sequence number, then +1)."""
        return self._pack(self.mav_log, self._log_seq, row, msg)

    @staticmethod
    def _pack(mav, seq: np.ndarray, row: int, msg) -> bytes:
        mav.seq = int(seq[row])
        buf = msg.pack(mav)
        seq[row] = (mav.seq + 1) % 256
        return buf


@dataclasses.dataclass(frozen=True)
class RxFrames:
    """The frames one ``TelemetryParser.parse`` call completed, in arrival order.

    ``records`` is a numpy structured array (dtype ``RECORD``, msc_rx_record_t): row,
    msgid, seq, sysid, compid, offset, length, and the decoded fields the bridge uses
    (HEARTBEAT type, autopilot, base_mode, custom_mode, system_status; SYS_STATUS
    battery_remaining, voltage_battery; COMMAND_ACK command, result, target_system,
    target_component; 0 in the records of other messages).  ``raw`` holds every frame's
    bytes as received, back to back: frame i is ``raw[offset[i]:offset[i] + length[i]]``.
    """
    records: np.ndarray
    raw: bytes

    def __len__(self) -> int:
        return len(self.records)

    def frame(self, i: int) -> bytes:
        """The raw bytes of frame i (header to CRC, and signature if signed)."""
        r = self.records[i]
        o = int(r["offset"])
        return self.raw[o:o + int(r["length"])]

    def frames(self) -> list[bytes]:
        """The raw bytes of every frame."""
        start = self.records["offset"].astype(np.int64)
        end = start + self.records["length"]
        return [self.raw[a:b] for a, b in zip(start.tolist(), end.tolist())]


class TelemetryParser:
    """n persistent MAVLink parsers (mavgen's, one per row), fed in batches.

    ``counts`` (n, 5) uint32 accumulates per row, in the columns of ``COUNTS``: good frames,
    bad CRCs (frames of a known id), frames of an id not in common.xml, and bad bytes
    (not in any frame: garbage between frames, a frame whose header has unknown
    incompat_flags, a partial frame dropped at a datagram's end).  A bad frame is dropped
    whole and never returned.  The same frames as pymavlink's robust parser, except that
    pymavlink returns unknown ids as MAVLink_unknown (batch_codec.c lists the differences).
    """

    def __init__(self, n: int, key: bytes | None = None, timestamp: int = 0):
        """``key``: accept only frames signed with this 32-byte key and newer than their
        sender's last; ``timestamp``: nothing older than this is accepted (10 us since 2015)."""
        self._lib = _load()
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        if key is not None and len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        self.n = int(n)
        size = self._lib.msc_parser_size(self.n)
        raw = np.zeros(size + 16, dtype=np.uint8)
        off = (-raw.ctypes.data) % 16                      # the header asks for 8-byte alignment
        self._mem = raw[off:off + size]
        self._p = _ffi.cast("msc_parser_t *", _ffi.from_buffer(self._mem))
        self._lib.msc_parser_init(self._p, self.n)
        if key is not None:
            self._lib.msc_parser_set_key(self._p, bytes(key), int(timestamp))
        self.counts = np.zeros((self.n, len(COUNTS)), np.uint32)
        self._pcounts = _ffi.from_buffer("uint32_t[]", self.counts)
        self._rec = np.empty(0, np.uint8)
        self._raw = np.empty(0, np.uint8)

    frames = property(lambda self: self.counts[:, 0], doc="(n,) good frames returned")
    bad_crc = property(lambda self: self.counts[:, 1], doc="(n,) frames of a known id with a bad CRC")
    unknown_id = property(lambda self: self.counts[:, 2], doc="(n,) frames of an id not in common.xml")
    bad_bytes = property(lambda self: self.counts[:, 3], doc="(n,) bytes outside any frame")
    bad_signature = property(lambda self: self.counts[:, 4], doc="(n,) with a key: unsigned, badly signed or replayed frames")

    def reset(self, row: int) -> None:
        """Forget row's partial frame, if any (its bytes are not counted: see parse's datagrams)."""
        if not 0 <= row < self.n:
            raise IndexError(f"row {row} outside 0..{self.n - 1}")
        self._lib.msc_parser_reset(self._p, row)

    def pending(self, row: int) -> int:
        """Bytes of row's partial frame the parser holds (0 between frames)."""
        if not 0 <= row < self.n:
            raise IndexError(f"row {row} outside 0..{self.n - 1}")
        return self._lib.msc_parser_pending(self._p, row)

    def parse(self, chunks, datagrams: bool = False) -> RxFrames:
        """Feed chunks, a sequence of (row, bytes) in arrival order, each to its row's parser.

        datagrams: each chunk is one whole datagram (UDP, one radio packet): a frame left
        incomplete at its end is dropped and its bytes counted as bad, so that a broken
        header cannot swallow the frames of the next datagrams.  Without it, frames may
        span chunks (a byte stream).  Returns the completed good frames.  Raises
        IndexError for a row outside 0..n-1 (nothing consumed).
        """
        k = len(chunks)
        if k == 0:
            return RxFrames(np.empty(0, RECORD), b"")
        rows = np.fromiter((r for r, _ in chunks), np.int32, count=k)
        parts = [b for _, b in chunks]
        lens = np.fromiter(map(len, parts), np.uint32, count=k)
        offs = np.zeros(k, np.uint32)
        np.cumsum(lens[:-1], out=offs[1:])
        return self._parse(k, rows, offs, lens, b"".join(parts), datagrams)

    def parse_arrays(self, rows, offs, lens, data: bytes, datagrams: bool = False) -> RxFrames:
        """As :meth:`parse`, the chunks given as arrays: chunk k is ``data[offs[k]:offs[k] + lens[k]]``
        for row ``rows[k]`` (a link's receive buffer as it is, no list of bytes).  Raises
        ValueError for a chunk outside ``data``."""
        k = len(rows)
        if k == 0:
            return RxFrames(np.empty(0, RECORD), b"")
        rows = np.ascontiguousarray(rows, np.int32)
        offs = np.ascontiguousarray(offs, np.uint32)
        lens = np.ascontiguousarray(lens, np.uint32)
        if len(offs) != k or len(lens) != k or int((offs.astype(np.int64) + lens).max()) > len(data):
            raise ValueError("parse_arrays: a chunk lies outside data")
        return self._parse(k, rows, offs, lens, data, datagrams)

    def _parse(self, k: int, rows, offs, lens, data: bytes, datagrams: bool) -> RxFrames:
        raw_cap = int(lens.sum()) + FRAME_MAX * k
        rec_cap = raw_cap // FRAME_MIN + 1
        self._raw = _grow(self._raw, raw_cap)
        self._rec = _grow(self._rec, rec_cap * RECORD.itemsize)
        used = _ffi.new("size_t *")
        fb = _ffi.from_buffer
        m = _check(self._lib.msc_parse(
            self._p, k, fb("int32_t[]", rows), fb("uint32_t[]", offs), fb("uint32_t[]", lens),
            fb("uint8_t[]", data) if data else _ffi.NULL, 1 if datagrams else 0,
            _ffi.cast("msc_rx_record_t *", fb(self._rec)), rec_cap,
            fb("uint8_t[]", self._raw), self._raw.size, used, self._pcounts), "parse")
        records = self._rec[:m * RECORD.itemsize].view(RECORD).copy()
        return RxFrames(records, self._raw[:used[0]].tobytes())


BOOK_DONE, BOOK_STATEFUL, BOOK_SWITCH = _constant("MSC_BOOK_DONE"), _constant("MSC_BOOK_STATEFUL"), \
    _constant("MSC_BOOK_SWITCH")
assert tuple(_constant(f"MSC_BOOK_{m}") for m in ("HEARTBEAT", "SYS_STATUS", "COMMAND_ACK")) == \
    (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_COMMAND_ACK)
_INT64 = _ffi.typeof("int64_t[]")
_C_TYPES = {np.int32: _INT32, np.int64: _INT64, np.float64: _DOUBLES, np.uint8: _BYTES}


class RxBook:
    """Each row's stream bookkeeping (``rx_book.h``'s msc_book_t) as numpy arrays shared with C:
    read and write them in place, never rebind them.  ``seq``, ``cand_seq`` and ``pending`` -1
    are "none"; ``pend_armed``, ``pend_since``, ``cand_base``, ``cand_custom`` and ``cand_time``
    are the caller's alone (C never reads them).

    A tick: :meth:`start` with the parser's records, then :meth:`feed` from 0, and again from
    j + 1 after the caller has taken record j, until ``tick.stop`` is ``BOOK_DONE``; then
    :meth:`good`, :meth:`batteries`, :meth:`confirm_rows` and ``tick.bad``."""

    _SHARED = (("seq", np.int32, -1), ("seq_time", np.float64, -1e300), ("frames", np.int64, 0),
               ("lost", np.int64, 0), ("out_of_sequence", np.int64, 0), ("refuted", np.int64, 0),
               ("foreign", np.int64, 0), ("cand_seq", np.int32, -1), ("cand_run", np.int32, 0),
               ("cand_first", np.int32, 0), ("cand_heard", np.uint8, 0), ("pending", np.int32, -1),
               ("pending_frames", np.int64, 0))
    _OWN = (("pend_armed", np.uint8, 0), ("pend_since", np.float64, 0.0), ("cand_base", np.int32, 0),
            ("cand_custom", np.int64, 0), ("cand_time", np.float64, 0.0))

    def __init__(self, sysids, in_sequence_gap: int, stream_switch: int, stream_silence: float,
                 counts: np.ndarray):
        """``counts``: the rows' TelemetryParser.counts, read for the tick's total of bad frames."""
        self._lib = _load()
        ids = [int(s) for s in sysids]
        if not ids or any(not 0 <= s <= 255 for s in ids):
            raise ValueError(f"system ids must be 0..255, got {ids}")
        self.n = len(ids)
        self.sysid = np.array(ids, np.uint8)
        for name, dtype, none in self._SHARED + self._OWN:
            setattr(self, name, np.full(self.n, none, dtype))
        if counts.shape != (len(ids), len(COUNTS)) or counts.dtype != np.uint32 or not counts.flags.c_contiguous:
            raise ValueError(f"counts: ({len(ids)}, {len(COUNTS)}) uint32, C-contiguous (TelemetryParser.counts)")
        self._counts = counts
        self._keep = {"sysid": _ffi.from_buffer("uint8_t[]", self.sysid), "counts": _ffi.from_buffer(_UINT32, counts)}
        for name, dtype, _ in self._SHARED:
            self._keep[name] = _ffi.from_buffer(_C_TYPES[dtype], getattr(self, name))
        self._b = _ffi.new("msc_book_t *", dict(n=self.n, in_sequence_gap=int(in_sequence_gap),
                                                 stream_switch=int(stream_switch),
                                                 stream_silence=float(stream_silence), **self._keep))
        self._t = _ffi.new("msc_book_tick_t *")
        self._feed = self._lib.msc_book_feed
        self._records = None                # the tick's, which C reads
        self._good = np.empty((3, 0), np.int64)   # the tick's good rows, offsets, lengths (cap),
        self._rows = np.empty(0, np.int32)        # confirm_rows (cap), then battery (2 cap)

    @property
    def tick(self):
        """The tick's msc_book_tick_t: after :meth:`feed`, ``stop`` (why it returned: BOOK_DONE,
        BOOK_STATEFUL or BOOK_SWITCH) and, with BOOK_STATEFUL, ``in_sequence`` (the record
        continued its row's stream)."""
        return self._t

    def start(self, records: np.ndarray) -> None:
        """A tick's records (dtype RECORD, C-contiguous), kept until the next start."""
        if records.dtype != RECORD or not records.flags.c_contiguous:
            raise ValueError("records: a C-contiguous array of dtype RECORD")
        m, t = len(records), self._t
        if m > t.cap:                       # the tick's outputs, grown (their C views made again)
            cap = max(m, 2 * t.cap)
            self._good, self._rows = np.empty((3, cap), np.int64), np.empty(3 * cap, np.int32)
            g, r = _ffi.from_buffer(_INT64, self._good), _ffi.from_buffer(_INT32, self._rows)
            t.good_row, t.good_off, t.good_len, t.confirm_rows, t.battery = g, g + cap, g + 2 * cap, r, r + cap
            t.cap = cap
        self._records = records
        t.rec = _ffi.cast("msc_rx_record_t *", _ffi.from_buffer(records))
        t.m = m
        t.good = t.batteries = t.confirm = 0

    def feed(self, j: int, now: float) -> int:
        """Take the tick's records from j on; returns the index it stopped at (len(records) when done)."""
        got = self._feed(self._b, self._t, j, now)
        if got < 0:
            _check(got, "RxBook.feed")
        return got

    def good(self):
        """(rows, offset, length) int64 of the records of the rows' own systems taken this tick
        (new arrays)."""
        g = self._good[:, :self._t.good].copy()
        return g[0], g[1], g[2]

    def confirm_rows(self) -> list[int]:
        """When done: the rows of the tick's records with a report pending, each once."""
        return self._rows[:self._t.confirm].tolist()

    def batteries(self) -> list[int]:
        """row, battery_remaining, row, ... of the SYS_STATUS records taken this tick, in order."""
        cap = self._t.cap
        return self._rows[cap:cap + 2 * self._t.batteries].tolist()
