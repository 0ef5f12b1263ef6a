"""The MAVLink side of the ground-station endpoint (bridge/daemon/gcs.py).

What ground stations get, beside every vehicle's own frames passed on as they arrived:
- per vehicle, from its system id and a component of the daemon's own,
  MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY (197: an external position estimate, not the
  autopilot, so the vehicle's own sequence numbers stay its own and every stream is
  gapless): its mocap position and velocity as LOCAL_POSITION_NED, the answers to what a
  ground station asks of the daemon (PARAM_ERROR, FTP NAK, and a COMMAND_ACK no frame of
  the vehicle carried within half a second: see below) and the daemon's
  events about that vehicle as STATUSTEXT (MAVProxy and MAVSDK show a vehicle's texts, not
  system 255's);
- the daemon's HEARTBEAT (a MAV_TYPE_GCS component of system 255, component 190);
- in the vehicle's own stream (its system id, component 1): the COMMAND_ACKs of commands
  (MAVLink's command protocol: the commanded component answers, and MAVSDK takes an ACK only
  from the component it commanded) and the vehicle's PARAM_VALUEs repeated on request.  Each
  takes the place of one of the vehicle's ATTITUDE_QUATERNIONs (50 Hz), with its sequence
  number (``in_place``), so that the vehicle's stream stays gapless and in order (a frame
  repeated with its old sequence number counted as 255 lost, and, signed, was dropped as a
  replay).
With a signing key every frame the daemon makes is signed (MAVLink 2 signing, link id 1).

What ground stations send is cut into frames here without pymavlink (``frames``: a flood of
garbage or of frames nobody answers costs a scan, not a parse); only the frames the daemon
answers are decoded, and a command's signature is checked (``Verifier``) before it can
become a request for the daemon's command checks (``command_request``); nothing from a
ground station reaches a vehicle as it was sent.
"""
from __future__ import annotations

import hashlib
import hmac
import re

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.mavlink.boundary import BASE_COMPONENT, BASE_SYSTEM, VEHICLE_COMPONENT, text_chunks
from microswarm.signing import SIGNING_SLACK, timestamp_now

DAEMON_COMPONENT = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY   # the daemon's frames on a vehicle's system id
POSITION_COMPONENT = DAEMON_COMPONENT
PARAM_VALUE_ID = mavlink.MAVLINK_MSG_ID_PARAM_VALUE
REPLACEABLE_ID = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION   # a vehicle's 50 Hz sample: one in 50 may carry a frame of ours
SIGNING_LINK_ID = 1          # the daemon's link id towards ground stations (the vehicles' links use 0)

# the frames a ground station sends that the daemon answers or counts; any other is skipped unparsed
COMMAND_IDS = frozenset({mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT})
REQUEST_IDS = frozenset({mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
                         mavlink.MAVLINK_MSG_ID_PARAM_SET, mavlink.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL})
SETPOINT_IDS = frozenset({mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
                          mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT, mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL,
                          mavlink.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE, mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET})

# a ground station's command -> the daemon request it stands for (docs/commands.md)
# (DO_LAND_START as a command: "land now", by the mission's landing if it had one; MAVProxy's `land`)
_COMMANDS = {mavlink.MAV_CMD_NAV_LAND: "land", mavlink.MAV_CMD_DO_LAND_START: "land",
             mavlink.MAV_CMD_NAV_TAKEOFF: "takeoff", mavlink.MAV_CMD_DO_FLIGHTTERMINATION: "estop"}


def split_frames(data: bytes) -> list[tuple[int, int, bytes]]:
    """(sysid, msgid, frame) of each MAVLink 2 frame in ``data`` (concatenated whole frames,
    as a group node taps them); stops at anything that is not one."""
    out, k, n = [], 0, len(data)
    while k + 12 <= n and data[k] == 0xFD:
        size = 12 + data[k + 1] + (13 if data[k + 2] & mavlink.MAVLINK_IFLAG_SIGNED else 0)
        if k + size > n:
            break
        out.append((data[k + 5], data[k + 7] | data[k + 8] << 8 | data[k + 9] << 16, bytes(data[k:k + size])))
        k += size
    return out


def frames(data: bytes, limit: int = 64) -> tuple[list[tuple[int, bytes]], int, int]:
    """The whole MAVLink 2 frames in ``data`` (one datagram, or a TCP stream's buffer) as
    (msgid, frame), at most ``limit``; returns them, the count of bytes skipped that started
    no frame, and where the unread rest begins (a frame cut by the end of ``data``).  No CRC
    is checked here: that is done for the frames that are decoded (``decode``)."""
    out, k, n, skipped = [], 0, len(data), 0
    while k < n and len(out) < limit:
        start = data.find(b"\xfd", k)
        if start < 0:
            skipped += n - k
            return out, skipped, n
        skipped += start - k
        if start + 12 > n:
            return out, skipped, start
        size = 12 + data[start + 1] + (13 if data[start + 2] & mavlink.MAVLINK_IFLAG_SIGNED else 0)
        if start + size > n:
            return out, skipped, start
        out.append((data[start + 7] | data[start + 8] << 8 | data[start + 9] << 16, bytes(data[start:start + size])))
        k = start + size
    return out, skipped, k


def target_of(frame: bytes) -> int:
    """The target system of a COMMAND_LONG / COMMAND_INT frame, from its payload (0 where
    MAVLink 2 trimmed the trailing zeros): byte 30 of both (seven 4-byte fields, then the
    command's 2 bytes)."""
    at = 10 + 30
    return frame[at] if at < 10 + frame[1] else 0


class Verifier:
    """MAVLink 2 signatures of ground stations' frames, checked against one key.

    A frame is taken when its signature matches and its timestamp is newer than the last one
    taken from its stream (link id, system, component), or, for a stream not heard before, at
    most a minute behind the newest timestamp seen (MAVLink's rule).  The signature is checked
    first, so that a stranger's frame with a forged timestamp far in the future cannot shut
    out the real stream (pymavlink notes the stream's timestamp before it checks the signature)."""

    def __init__(self, key: bytes):
        self.key = key
        self.streams: dict[tuple[int, int, int], int] = {}
        self.newest = timestamp_now()
        self.refused = {"unsigned": 0, "bad signature": 0, "replayed": 0}

    def accept(self, frame: bytes) -> bool:
        if not frame[2] & mavlink.MAVLINK_IFLAG_SIGNED or len(frame) < 25:
            self.refused["unsigned"] += 1
            return False
        sig = frame[-13:]
        if not hmac.compare_digest(hashlib.sha256(self.key + frame[:-6]).digest()[:6], sig[7:]):
            self.refused["bad signature"] += 1
            return False
        stamp = int.from_bytes(sig[1:7], "little")
        stream = (sig[0], frame[5], frame[6])
        last = self.streams.get(stream)
        self.newest = max(self.newest, timestamp_now())
        if (last is not None and stamp <= last) or (last is None and stamp + SIGNING_SLACK < self.newest):
            self.refused["replayed"] += 1
            return False
        self.streams[stream] = stamp
        if len(self.streams) > 1024:                 # bounded: streams come and go
            self.streams.pop(next(iter(self.streams)))
        self.newest = max(self.newest, stamp)
        return True


def vehicles_of_event(source: str, text: str, sysids) -> list[int]:
    """The vehicles an event is about: its source's ("vehicle 3"), else the system ids its text
    names after "vehicle"/"vehicles" ("vehicles 1, 2 and 3", ranges "vehicles 1-37, 40-250":
    microswarm.sightings.vehicle_set), else every vehicle (an event of the whole flight, or
    a set too large to name: "all 250 vehicles")."""
    known = set(sysids)
    m = re.fullmatch(r"vehicle (\d+)", source)
    if m and int(m.group(1)) in known:
        return [int(m.group(1))]
    named = set()
    for grp in re.findall(r"vehicles? ((?:\d+(?:-\d+)?(?:, | and )?)+)", text):
        for a, b in re.findall(r"(\d+)(?:-(\d+))?", grp):
            lo, hi = int(a), int(b or a)
            named |= {s for s in known if lo <= s <= hi}      # a range is read within the known ids
    return sorted(named) or sorted(known)


def _pack(mav, msg) -> bytes:
    """``msg`` as a frame of ``mav``'s stream, its sequence number advanced (pymavlink's pack
    alone leaves it: every frame had seq 0, and tools counted 97.7 % loss)."""
    frame = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return frame


class GcsCodec:
    """The frames the daemon makes for ground stations, each (system, component) stream with
    its own sequence numbers; signed when ``key`` is given."""

    def __init__(self, sysids, key: bytes | None = None):
        self._daemon = self._stream(BASE_SYSTEM, BASE_COMPONENT, key)
        self._own = {s: self._stream(s, DAEMON_COMPONENT, key) for s in sysids}
        self._vehicle = {s: self._stream(s, VEHICLE_COMPONENT, key) for s in sysids}
        self._text_id = 0

    @staticmethod
    def _stream(system: int, component: int, key: bytes | None):
        mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
        if key is not None:
            mav.signing.secret_key, mav.signing.sign_outgoing = key, True
            mav.signing.link_id, mav.signing.timestamp = SIGNING_LINK_ID, timestamp_now()
        return mav

    def heartbeat(self, active: bool) -> bytes:
        return _pack(self._daemon, self._daemon.heartbeat_encode(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink.MAV_STATE_ACTIVE if active else mavlink.MAV_STATE_STANDBY))

    def statustext(self, sysid: int | None, text: str, severity: int = mavlink.MAV_SEVERITY_NOTICE) -> bytes:
        """One event as STATUSTEXT from vehicle ``sysid``'s daemon component (None: from the
        daemon, 255/190); a text longer than 50 bytes in chunks of one id, as MAVLink 2 says
        (the last chunk shorter than 50 bytes, or an empty one after a full last chunk)."""
        mav = self._daemon if sysid is None else self._own[sysid]
        chunks = text_chunks(text.encode("utf-8", "replace"))
        if len(chunks) == 1:
            return _pack(mav, mav.statustext_encode(severity, chunks[0]))
        self._text_id = self._text_id % 65535 + 1
        return b"".join(_pack(mav, mav.statustext_encode(severity, c, self._text_id, n)) for n, c in enumerate(chunks))

    def positions(self, sysids, time_boot_ms: int, pos_enu: np.ndarray, vel_enu: np.ndarray) -> bytes:
        """LOCAL_POSITION_NED of each vehicle (ENU -> NED: x_N = y_E, y_E = x_N, z_D = -z_U)."""
        out = bytearray()
        for s, p, v in zip(sysids, pos_enu, vel_enu):
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
                continue                          # a NaN never leaves the host
            mav = self._own[s]
            out += _pack(mav, mav.local_position_ned_encode(time_boot_ms, float(p[1]), float(p[0]), float(-p[2]),
                                                            float(v[1]), float(v[0]), float(-v[2])))
        return bytes(out)

    def ack(self, sysid: int, command: int, result: int, to_system: int, to_component: int) -> bytes:
        """A COMMAND_ACK from vehicle ``sysid``'s daemon component (where no frame of the
        vehicle can carry it in its place: ``in_place``)."""
        return self.own(sysid, ack_message(command, result, to_system, to_component))

    def own(self, sysid: int, msg) -> bytes:
        """``msg`` from vehicle ``sysid``'s daemon component."""
        return _pack(self._own[sysid], msg)

    def in_place(self, sysid: int, msg, seq: int) -> bytes:
        """``msg`` in vehicle ``sysid``'s own stream (component 1) with ``seq``, the sequence
        number of the vehicle's frame it replaces (signed, with the daemon's link id)."""
        mav = self._vehicle[sysid]
        mav.seq = seq
        return msg.pack(mav)

    def param_error(self, sysid: int, name: bytes, error: int, to_system: int, to_component: int) -> bytes:
        mav = self._own[sysid]
        return _pack(mav, mav.param_error_encode(to_system, to_component, name[:16], -1, error))

    def ftp_nak(self, sysid: int, request, to_system: int, to_component: int) -> bytes:
        """MAVLink FTP is not spoken: a NAK (UnknownCommand) for the request, so a tool falls
        back at once (MAVProxy's parameter fetch waited 11 s)."""
        p = bytes(request.payload)
        seq = (p[0] | p[1] << 8) + 1
        out = bytearray(251)
        out[0], out[1], out[2], out[3], out[4], out[5], out[12] = seq & 0xFF, (seq >> 8) & 0xFF, p[2], 129, 1, p[3], 7
        mav = self._own[sysid]
        return _pack(mav, mav.file_transfer_protocol_encode(0, to_system, to_component, list(out)))


def ack_message(command: int, result: int, to_system: int, to_component: int):
    return mavlink.MAVLink_command_ack_message(command, result, 0, 0, to_system, to_component)


def decode(frame: bytes):
    """One frame of ``frames`` as a pymavlink message (its CRC checked), or None."""
    mav = mavlink.MAVLink(None)
    try:
        return mav.decode(bytearray(frame))
    except Exception:                             # noqa: BLE001 - a bad frame is counted by the caller
        return None


def command_request(msg, sysids) -> tuple[dict | None, list[int], int]:
    """A COMMAND_LONG / COMMAND_INT -> (the daemon request it stands for, or None if it has
    none; the vehicles it targets; its command id)."""
    target = msg.target_system
    vehicles = sorted(sysids) if target == 0 else [target] if target in sysids else []
    command = msg.command
    if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
        kind = "arm" if msg.param1 > 0.5 else "disarm"
    else:
        kind = _COMMANDS.get(command)
    if kind is None or not vehicles:
        return None, vehicles, command
    request = {"cmd": kind, "target": {"vehicles": vehicles}}
    height = getattr(msg, "param7", 0.0) if msg.get_type() == "COMMAND_LONG" else msg.z
    if kind == "takeoff" and np.isfinite(height) and height > 0:
        request["height"] = float(height)
    return request, vehicles, command
