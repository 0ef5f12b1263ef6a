"""Reads a flight log (DESIGN.md "Flight log") into per-vehicle numpy arrays, for report and replay.

Only the documented format is used: ``manifest.json`` and ``vehicle-<sysid>.tlog``, each
tlog record an 8-byte big-endian Unix time [us] and one MAVLink v2 frame.  The records are
found by one pass over the bytes; everything else is vectorised with numpy: the CRC of
every frame (MAVLink's CRC-16/MCRF4XX with the message's CRC_EXTRA) and the payloads of the
messages used, decoded with dtypes built from pymavlink's generated ``common`` codec
(payloads truncated by MAVLink v2 are padded with zeros first).  pymavlink's per-frame
parser costs ~30 us a frame; a 20-vehicle, 10-minute flight has about 4 million frames.

Damage is reported, never fatal:

- a file cut inside a record (a killed daemon): read up to the last whole record, and
  ``VehicleLog.cut`` says at which byte and flight time it ends;
- a frame with a bad CRC is skipped and counted (``bad_crc``); a record whose start
  marker is wrong starts a search for the next record that chains to a following one;
- a missing or unreadable tlog or manifest is named in ``FlightLogData.problems`` and the
  rest is read.  A manifest whose ``format`` is newer than :data:`READER_FORMAT` raises
  :class:`LogFormatError` (the command line exits 2).

Frames: MAVLink is NED; every position, velocity and acceleration here is world ENU and
every attitude body FLU -> world ENU, converted by the MAVLink boundary's functions
(``bridge/mavlink/boundary.py``), which this reader serves.  Times are Unix seconds
in the arrays; :attr:`FlightLogData.epoch` is the Unix time of flight time 0, so
``t - epoch`` is flight time [s].
"""
from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.mavlink.boundary import ned_to_enu, ned_yaw_to_enu, quat_ned_frd_to_enu_flu
from microswarm.errors import ConfigError

READER_FORMAT = 1                 # the newest manifest "format" this reader understands
BASE_SYSTEM = 255                 # the base station (DESIGN.md): frames the bridge wrote
MAGIC_V2 = 0xFD
_HEADER = 10                      # v2 header after the 8-byte stamp: magic .. msgid
_MIN_RECORD = 8 + _HEADER + 2     # stamp, header, CRC: a record with an empty payload
_SIGNATURE = 13
MAX_CLOCK_JUMP = 3600.0           # [s] a record this far from its neighbour is not a record


class LogFormatError(ConfigError):
    """The manifest is of a newer format than this reader (exit status 2)."""


# -- MAVLink payloads as numpy dtypes -------------------------------------------------

_STRUCT_TO_NUMPY = {"Q": "<u8", "q": "<i8", "d": "<f8", "f": "<f4", "I": "<u4", "i": "<i4",
                    "H": "<u2", "h": "<i2", "B": "u1", "b": "i1", "c": "S1"}


def payload_dtype(msg_class) -> np.dtype:
    """The wire layout of a pymavlink message class as a numpy structured dtype (little endian)."""
    fields = []
    codes = re.findall(r"(\d*)([a-zA-Z])", msg_class.unpacker.format.lstrip("<"))
    for name, (count, code) in zip(msg_class.ordered_fieldnames, codes):
        if code == "s":
            fields.append((name, f"S{count}"))
        elif count:
            fields.append((name, _STRUCT_TO_NUMPY[code], (int(count),)))
        else:
            fields.append((name, _STRUCT_TO_NUMPY[code]))
    dt = np.dtype(fields)
    assert dt.itemsize == msg_class.unpacker.size, msg_class.name
    return dt


MSG = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in (
    "ATT_POS_MOCAP", "POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET", "HEARTBEAT", "STATUSTEXT",
    "SYS_STATUS", "COMMAND_LONG", "COMMAND_ACK")}
_DTYPES = {mid: payload_dtype(mavlink.mavlink_map[mid]) for mid in MSG.values()}
# ardupilotmega.xml includes common.xml: an ArduPilot vehicle's own messages are frames too, not loss
_CRC_EXTRA = {mid: cls.crc_extra for mid, cls in ardupilotmega.mavlink_map.items()}


def message_name(msgid: int) -> str:
    """The ``common`` dialect's name of a message id (``MSG_<id>`` for one it does not hold)."""
    cls = mavlink.mavlink_map.get(int(msgid))
    return cls.msgname if cls is not None else f"MSG_{int(msgid)}"


def _crc_table() -> np.ndarray:
    """CRC-16/MCRF4XX (MAVLink's x25 accumulate) as a 256-entry table for one byte."""
    table = np.zeros(256, np.uint32)
    for b in range(256):
        tmp = b & 0xFF
        tmp ^= (tmp << 4) & 0xFF
        table[b] = ((tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return table


_CRC_TABLE = _crc_table()


def frame_crc(columns: np.ndarray, crc_extra: int) -> np.ndarray:
    """CRC of frames (n, k): the k bytes after the magic of each frame, then CRC_EXTRA."""
    crc = np.full(columns.shape[0], 0xFFFF, np.uint32)
    for c in range(columns.shape[1]):
        crc = (crc >> 8) ^ _CRC_TABLE[(crc ^ columns[:, c]) & 0xFF]
    return (crc >> 8) ^ _CRC_TABLE[(crc ^ crc_extra) & 0xFF]


# -- records --------------------------------------------------------------------------

def _record_length(buf: bytes, p: int) -> int:
    return 8 + _HEADER + buf[p + 9] + 2 + (_SIGNATURE if buf[p + 10] & 1 else 0)


def _stamp(buf: bytes, p: int) -> int:
    return int.from_bytes(buf[p:p + 8], "big")


def _chains(buf: bytes, q: int, n: int, near_us: int | None) -> bool:
    """Whether a record plausibly starts at q: magic, a stamp near ``near_us``, and the record
    after it starts with the magic too (or q's record reaches the end of the file)."""
    if q + _MIN_RECORD > n or buf[q + 8] != MAGIC_V2:
        return False
    if near_us is not None and abs(_stamp(buf, q) - near_us) > MAX_CLOCK_JUMP * 1e6:
        return False
    nxt = q + _record_length(buf, q)
    return nxt >= n or (nxt + 9 <= n and buf[nxt + 8] == MAGIC_V2)


def find_records(buf: bytes) -> tuple[np.ndarray, int, int]:
    """Start offsets of the records of a tlog, the records dropped while resynchronising (a
    damaged length), and the offset where the last whole record ends (len(buf) unless cut)."""
    n = len(buf)
    starts: list[int] = []
    append = starts.append
    p, dropped = 0, 0
    while p + _MIN_RECORD <= n:
        if buf[p + 8] == MAGIC_V2:
            length = 8 + _HEADER + buf[p + 9] + 2 + (_SIGNATURE if buf[p + 10] & 1 else 0)
            if p + length > n:
                break
            append(p)
            p += length
            continue
        # bad marker: the previous record's length byte or this record is damaged; search on
        # from just after the previous record's start (its CRC will reject it if it was damaged)
        origin = starts[-1] + 1 if starts else 0
        near = _stamp(buf, starts[-1]) if starts else None
        q = buf.find(bytes([MAGIC_V2]), origin + 8)
        while q != -1 and not _chains(buf, q - 8, n, near):
            q = buf.find(bytes([MAGIC_V2]), q + 1)
        if q == -1:
            dropped += 1
            p = n
            break
        q -= 8
        if starts and q < p:
            starts.pop()            # the previous "record" overlaps the next real one
        dropped += 1
        p = q
    return np.asarray(starts, np.int64), dropped, p


@dataclasses.dataclass
class Frames:
    """The whole frames of one tlog, header fields as arrays; ``data`` the file's bytes."""
    data: np.ndarray          # (bytes,) uint8
    start: np.ndarray         # (n,) record offsets
    t: np.ndarray             # (n,) record time [Unix s]
    msgid: np.ndarray
    length: np.ndarray        # payload bytes on the wire (v2 may truncate trailing zeros)
    sysid: np.ndarray
    seq: np.ndarray

    def select(self, msgid: int, sysid: int | None = None) -> np.ndarray:
        """Indices of the frames of one message type (and source system), in file order."""
        sel = self.msgid == msgid
        if sysid is not None:
            sel &= self.sysid == sysid
        return np.flatnonzero(sel)

    def payloads(self, idx: np.ndarray, msgid: int) -> np.ndarray:
        """Decoded payloads of frames ``idx``, all of message ``msgid``, as a structured array."""
        dt = _DTYPES.get(msgid) or _DTYPES.setdefault(msgid, payload_dtype(mavlink.mavlink_map[msgid]))
        raw = np.zeros((len(idx), dt.itemsize), np.uint8)
        lengths = self.length[idx]
        for L in np.unique(lengths):
            rows = np.flatnonzero(lengths == L)
            take = min(int(L), dt.itemsize)
            raw[rows, :take] = self.data[self.start[idx[rows], None] + 8 + _HEADER + np.arange(take)]
        return raw.view(dt).ravel()


def parse_frames(buf: bytes) -> tuple[Frames, dict]:
    """Every record of a tlog with a good CRC, and counts: records, bad_crc (bad CRC, damaged
    length or stamp), unknown (message ids not in ``common``), and ``cut`` (byte offset of the
    incomplete tail, or None)."""
    starts, dropped, end = find_records(buf)
    data = np.frombuffer(buf, np.uint8)
    at = starts[:, None]
    t = (data[at + np.arange(8)].astype(np.uint64) << (8 * np.arange(7, -1, -1, dtype=np.uint64))).sum(
        axis=1, dtype=np.uint64) * 1e-6 if len(starts) else np.zeros(0)
    length = data[starts + 9].astype(np.int64)
    msgid = (data[starts + 15].astype(np.int64) | data[starts + 16].astype(np.int64) << 8
             | data[starts + 17].astype(np.int64) << 16)
    good = np.zeros(len(starts), bool)
    unknown = 0
    keys = msgid * 256 + length
    for key in np.unique(keys):
        rows = np.flatnonzero(keys == key)
        mid, L = divmod(int(key), 256)
        if mid not in _CRC_EXTRA:
            unknown += len(rows)
            continue
        s = starts[rows]
        crc = frame_crc(data[s[:, None] + 9 + np.arange(_HEADER - 1 + L)], _CRC_EXTRA[mid])
        wire = data[s + 18 + L].astype(np.uint32) | data[s + 19 + L].astype(np.uint32) << 8
        good[rows] = crc == wire
    bad_crc = int(len(starts) - good.sum() - unknown) + dropped
    # a record stamp far from the flight's (a damaged stamp; the CRC does not cover it)
    if good.any():
        mid_t = np.median(t[good])
        wild = good & (np.abs(t - mid_t) > 7 * 86400)
        bad_crc += int(wild.sum())
        good &= ~wild
    idx = np.flatnonzero(good)
    frames = Frames(data, starts[idx], t[idx], msgid[idx], length[idx],
                    data[starts[idx] + 13].astype(np.int64), data[starts[idx] + 12].astype(np.int64))
    counts = {"records": int(len(starts)), "bad_crc": bad_crc, "unknown": unknown,
              "cut": int(end) if end < len(buf) else None, "bytes": len(buf)}
    return frames, counts


# -- per vehicle ----------------------------------------------------------------------

def _enu(x, y, z) -> np.ndarray:
    """NED components (n,) each -> ENU (n, 3) float64, by the MAVLink boundary's frame change."""
    return ned_to_enu(np.stack([x, y, z], axis=1).astype(np.float64)) if len(x) else np.zeros((0, 3))


@dataclasses.dataclass
class VehicleLog:
    """One vehicle's records.  Times [Unix s]; positions ENU [m], velocities [m/s], accelerations [m/s^2]."""
    sysid: int
    group: str
    radio_module: str = "?"
    channel: int = -1
    path: Path | None = None
    bytes: int = 0
    records: int = 0
    bad_crc: int = 0
    cut: int | None = None              # byte offset where the file stops inside a record
    problems: list = dataclasses.field(default_factory=list)
    # mocap samples used by the bridge: sample time (time_usec), record time, position, file order
    mocap_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    mocap_rec_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    mocap_pos: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    mocap_quat: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4)))  # [w x y z] FLU -> ENU
    mocap_usec: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))  # time_usec as sent
    mocap_order: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    # references, one per control tick: record time, time_boot_ms [s], pos, vel, acc
    ref_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    ref_boot: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    ref_pos: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    ref_vel: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    ref_acc: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    ref_yaw: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))       # psi_T ENU [rad], NaN: not logged
    ref_yaw_rate: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # [rad/s] about up
    # SET_ATTITUDE_TARGET as sent: record time (its transmit slot), time_boot_ms [s] (its tick), file order
    sp_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    sp_boot: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    sp_order: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    # HEARTBEATs from the vehicle: time, firmware state (custom_mode), armed flag
    hb_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    hb_state: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    hb_autopilot: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))   # MAV_AUTOPILOT
    # every frame from the vehicle (telemetry): time and MAVLink sequence number
    tm_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    tm_seq: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    batt_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    batt: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    events: list = dataclasses.field(default_factory=list)   # (record time [Unix s], text)
    commands_sent: int = 0
    acks: int = 0

    @property
    def end_t(self) -> float:
        """Time of the last record read [Unix s] (NaN for an empty log)."""
        ends = [a[-1] for a in (self.mocap_rec_t, self.ref_t, self.sp_t, self.tm_t) if len(a)]
        return max(ends) if ends else float("nan")

    def telemetry_lost(self) -> int:
        """Telemetry frames lost, from the gaps in the vehicle's sequence numbers (mod 256); a jump
        of 128 or more is a reordering or a reboot, not loss (as bridge/mavlink/telemetry.py counts)."""
        gaps = (np.diff(self.tm_seq) - 1) % 256
        return int(gaps[gaps < 128].sum())


def read_vehicle(path: Path, sysid: int, group: str, **spec) -> VehicleLog:
    """One vehicle's tlog; problems (missing, unreadable, cut, corrupt) go to ``problems``."""
    v = VehicleLog(sysid, group, path=path, **spec)
    try:
        buf = path.read_bytes()
    except FileNotFoundError:
        v.problems.append(f"{path.name}: missing")
        return v
    except OSError as exc:
        v.problems.append(f"{path.name}: unreadable ({exc.strerror})")
        return v
    fr, counts = parse_frames(buf)
    v.bytes, v.records, v.bad_crc = counts["bytes"], counts["records"], counts["bad_crc"]
    v.cut = counts["cut"]
    if v.bad_crc:
        v.problems.append(f"{path.name}: {v.bad_crc} corrupt frame(s) skipped (bad CRC or length)")
    if v.records == 0 and len(buf):
        v.problems.append(f"{path.name}: no MAVLink v2 record found in {len(buf)} bytes")

    def pick(name: str, system: int):
        i = fr.select(MSG[name], system)
        return i, fr.payloads(i, MSG[name])

    i, m = pick("ATT_POS_MOCAP", BASE_SYSTEM)
    v.mocap_t, v.mocap_rec_t, v.mocap_order = m["time_usec"] * 1e-6, fr.t[i], i
    v.mocap_pos = _enu(m["x"], m["y"], m["z"])
    v.mocap_quat = quat_ned_frd_to_enu_flu(m["q"].astype(np.float64)) if len(i) else np.zeros((0, 4))
    v.mocap_usec = m["time_usec"].astype(np.int64)
    i, m = pick("POSITION_TARGET_LOCAL_NED", BASE_SYSTEM)
    v.ref_t, v.ref_boot = fr.t[i], m["time_boot_ms"] * 1e-3
    v.ref_pos, v.ref_vel, v.ref_acc = (_enu(m[a], m[b], m[c]) for a, b, c in
                                       (("x", "y", "z"), ("vx", "vy", "vz"), ("afx", "afy", "afz")))
    no_yaw = (m["type_mask"] & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE) != 0     # logs from before yaw was
    v.ref_yaw = np.where(no_yaw, np.nan, ned_yaw_to_enu(m["yaw"].astype(np.float64)))
    v.ref_yaw_rate = np.where(no_yaw, np.nan, -m["yaw_rate"].astype(np.float64))
    i, m = pick("SET_ATTITUDE_TARGET", BASE_SYSTEM)
    v.sp_t, v.sp_boot, v.sp_order = fr.t[i], m["time_boot_ms"] * 1e-3, i
    i, m = pick("HEARTBEAT", sysid)
    v.hb_t, v.hb_state = fr.t[i], m["custom_mode"].astype(np.int64)
    v.hb_autopilot = m["autopilot"].astype(np.int64)
    i = np.flatnonzero(fr.sysid == sysid)
    v.tm_t, v.tm_seq = fr.t[i], fr.seq[i]
    i, m = pick("SYS_STATUS", sysid)
    v.batt_t, v.batt = fr.t[i], m["battery_remaining"].astype(np.int64)
    i, m = pick("STATUSTEXT", BASE_SYSTEM)
    prefix = f"v{sysid}: "
    for t, text in statustexts(fr.t[i], m):
        v.events.append((t, text[len(prefix):] if text.startswith(prefix) else text))
    v.commands_sent = len(fr.select(MSG["COMMAND_LONG"], BASE_SYSTEM))
    v.acks = len(fr.select(MSG["COMMAND_ACK"], sysid))
    if v.cut is not None:
        v.problems.append(f"{path.name}: cut at byte {v.cut} of {v.bytes}, inside a record; "
                          "read up to the last whole record")
    return v


def yaw_of(quat: np.ndarray) -> np.ndarray:
    """Headings [rad] ENU (about z up, from x) of attitudes (n, 4) [w, x, y, z] body FLU -> world ENU."""
    w, x, y, z = (quat[:, k] for k in range(4))
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def yaw_errors(v: VehicleLog) -> np.ndarray:
    """Flown minus reference heading [rad], wrapped to [-pi, pi), at each mocap sample of v: the
    reference of the last control tick at or before the sample, advanced by its yaw rate (NaN
    without one, or in a log that holds no yaw)."""
    out = np.full(len(v.mocap_t), np.nan)
    if not len(v.ref_t) or not len(v.mocap_t):
        return out
    j = np.searchsorted(v.ref_t, v.mocap_t + 1e-5, side="right") - 1    # record stamps are truncated to 1 us
    tick = float(np.median(np.diff(v.ref_t))) if len(v.ref_t) > 1 else 0.01
    ok = j >= 0
    dt = v.mocap_t[ok] - v.ref_t[j[ok]]
    ref = v.ref_yaw[j[ok]] + v.ref_yaw_rate[j[ok]] * dt
    err = np.mod(yaw_of(v.mocap_quat[ok]) - ref + np.pi, 2 * np.pi) - np.pi
    out[ok] = np.where(dt <= 1.5 * tick, err, np.nan)
    return out


STATUSTEXT_LEN = 50               # bytes of text in one STATUSTEXT


def statustexts(t: np.ndarray, m: np.ndarray) -> list[tuple[float, str]]:
    """Whole texts of STATUSTEXT payloads ``m`` recorded at times ``t`` [s], in order: a frame
    of id 0 is a text; frames of one id (not 0) are chunks joined in chunk_seq order, the text
    ending at a chunk shorter than 50 bytes (MAVLink 2), stamped with its first chunk's time.
    A text whose last chunk never came (a cut log) is kept with " [...]" after what came."""
    out, pending = [], {}
    for ti, raw, cid, seq in zip(t, m["text"], m["id"], m["chunk_seq"]):
        piece = raw.split(b"\0", 1)[0]
        cid, seq = int(cid), int(seq)
        if cid == 0:
            out.append((float(ti), piece.decode("utf-8", "replace")))
            continue
        if seq == 0 or cid not in pending:
            pending[cid] = (float(ti), {})
        pending[cid][1][seq] = piece
        if len(piece) < STATUSTEXT_LEN:                       # the last chunk
            t0, chunks = pending.pop(cid)
            out.append((t0, b"".join(chunks[k] for k in sorted(chunks)).decode("utf-8", "replace")))
    for t0, chunks in pending.values():
        out.append((t0, b"".join(chunks[k] for k in sorted(chunks)).decode("utf-8", "replace") + " [...]"))
    return sorted(out, key=lambda e: e[0])


@dataclasses.dataclass
class FlightLogData:
    """A whole flight log: the manifest (or what could be rebuilt of it) and every vehicle."""
    directory: Path
    manifest: dict
    vehicles: dict            # sysid -> VehicleLog, in the manifest's order
    problems: list            # one line per damaged or missing file
    epoch: float              # Unix time of flight time 0 [s]

    @property
    def groups(self) -> dict:
        """group name -> [sysid, ...] in the manifest's order."""
        out: dict = {}
        for s, v in self.vehicles.items():
            out.setdefault(v.group, []).append(s)
        return out

    @property
    def bytes(self) -> int:
        return sum(v.bytes for v in self.vehicles.values())

    @property
    def duration(self) -> float:
        """Flight time of the last record [s]."""
        ends = [v.end_t for v in self.vehicles.values() if v.end_t == v.end_t]
        return max(ends) - self.epoch if ends else 0.0

    def messages(self) -> list[str]:
        """The problems, with the flight time where each cut file ends."""
        out = list(self.problems)
        for v in self.vehicles.values():
            for line in v.problems:
                if "cut at byte" in line and v.end_t == v.end_t:
                    line += f", at flight time {v.end_t - self.epoch:.2f} s"
                out.append(line)
        return out


def read_manifest(directory: Path) -> tuple[dict, list]:
    """The manifest and problems; raises LogFormatError for a newer format."""
    path = directory / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
        if not isinstance(manifest, dict):
            raise ValueError("not a JSON object")
    except FileNotFoundError:
        return {}, [f"{path.name}: missing; vehicles taken from the vehicle-*.tlog files, groups unknown"]
    except (OSError, ValueError) as exc:
        return {}, [f"{path.name}: corrupt ({exc}); vehicles taken from the vehicle-*.tlog files, groups unknown"]
    fmt = manifest.get("format")
    if not isinstance(fmt, int):
        raise LogFormatError(str(path), "format", f"missing or not an integer ({fmt!r})")
    if fmt > READER_FORMAT:
        raise LogFormatError(str(path), "format", f"log format {fmt} is newer than this reader's ({READER_FORMAT}); "
                             "use a microswarm version that reads it")
    problems = []
    if "ended_at" not in manifest:     # the daemon was killed, or is still flying
        problems.append(f"{path.name}: no ended_at: the flight did not end normally (the daemon was killed or "
                        "is still running); the tlogs hold what was flushed")
    if manifest.get("log_incomplete"):
        problems.append(f"{path.name}: log_incomplete: {manifest['log_incomplete']}")
    return manifest, problems


def read_log(directory: str | Path) -> FlightLogData:
    """Read a flight log directory.  Blocks while reading (about 100 MB/s).

    Raises ConfigError when the directory does not exist and LogFormatError for a newer
    format; every other problem is listed in ``problems`` / ``VehicleLog.problems``.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise ConfigError(str(directory), "LOGDIR", "not a directory")
    manifest, problems = read_manifest(directory)
    specs = manifest.get("vehicles") or []
    if not specs:
        found = sorted(int(m.group(1)) for p in directory.glob("vehicle-*.tlog")
                       if (m := re.fullmatch(r"vehicle-(\d+)\.tlog", p.name)))
        specs = [{"sysid": s, "group": "?"} for s in found]
        if manifest:
            problems.append("manifest.json: no vehicles listed; taken from the vehicle-*.tlog files")
    vehicles = {}
    for s in specs:
        sysid = int(s["sysid"])
        vehicles[sysid] = read_vehicle(directory / f"vehicle-{sysid}.tlog", sysid, str(s.get("group", "?")),
                                       radio_module=str(s.get("radio_module", "?")), channel=int(s.get("channel", -1)))
    return FlightLogData(directory, manifest, vehicles, problems, _epoch(vehicles))


def _epoch(vehicles: dict) -> float:
    """Unix time of flight time 0: each reference record is stamped with the flight clock's
    Unix time and carries the flight time in time_boot_ms [ms]; their difference is the epoch."""
    diffs = [v.ref_t - v.ref_boot for v in vehicles.values() if len(v.ref_t)]
    if diffs:
        return float(np.median(np.concatenate(diffs)))
    starts = [a[0] for v in vehicles.values() for a in (v.tm_t, v.mocap_rec_t, v.sp_t) if len(a)]
    return min(starts) if starts else 0.0
