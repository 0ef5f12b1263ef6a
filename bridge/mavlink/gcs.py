"""The MAVLink side of the ground-station endpoint (bridge/daemon/gcs.py).

What ground stations get, beside every vehicle's own frames passed on as they arrived:
- per vehicle, its mocap position and velocity as LOCAL_POSITION_NED, from the vehicle's
  system id and component MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY (197: an external position
  estimate, not the autopilot, so the vehicle's own sequence numbers stay its own);
- the daemon's HEARTBEAT (a MAV_TYPE_GCS component of system 255, component 190) and its
  events as STATUSTEXT;
- the answers to what they ask of the daemon: COMMAND_ACK and PARAM_ERROR sent as the
  vehicle (component 1), parameter values repeated from the vehicle's own PARAM_VALUEs.

What ground stations send is parsed here into requests for the daemon's command checks
(``command_request``) or answered; nothing from them reaches a vehicle as it was sent.
"""
from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.mavlink.boundary import BASE_COMPONENT, BASE_SYSTEM

POSITION_COMPONENT = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
VEHICLE_COMPONENT = 1
PARAM_VALUE_ID = mavlink.MAVLINK_MSG_ID_PARAM_VALUE

# a ground station's command -> the daemon request it stands for (docs/commands.md)
_COMMANDS = {mavlink.MAV_CMD_NAV_LAND: "land", mavlink.MAV_CMD_NAV_TAKEOFF: "takeoff",
             mavlink.MAV_CMD_DO_FLIGHTTERMINATION: "estop"}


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


def _pack(mav, msg) -> bytes:
    """``msg`` as a frame of ``mav``'s stream, its sequence number advanced (pymavlink's pack
    alone leaves it: every frame had seq 0, and tools counted 97.7 % loss)."""
    frame = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return frame


class GcsCodec:
    def __init__(self, sysids):
        self._daemon = mavlink.MAVLink(None, srcSystem=BASE_SYSTEM, srcComponent=BASE_COMPONENT)
        self._pos = {s: mavlink.MAVLink(None, srcSystem=s, srcComponent=POSITION_COMPONENT) for s in sysids}
        self._as_vehicle = {s: mavlink.MAVLink(None, srcSystem=s, srcComponent=VEHICLE_COMPONENT) for s in sysids}

    def heartbeat(self, active: bool) -> bytes:
        return _pack(self._daemon, self._daemon.heartbeat_encode(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink.MAV_STATE_ACTIVE if active else mavlink.MAV_STATE_STANDBY))

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_NOTICE) -> bytes:
        """One event as STATUSTEXT; a text longer than 50 bytes in chunks of one id (MAVLink 2)."""
        raw = text.encode("utf-8", "replace")[:50 * 8]
        if len(raw) <= 50:
            return _pack(self._daemon, self._daemon.statustext_encode(severity, raw))
        self._text_id = getattr(self, "_text_id", 0) % 65535 + 1
        return b"".join(_pack(self._daemon, self._daemon.statustext_encode(severity, raw[k:k + 50], self._text_id, n))
                        for n, k in enumerate(range(0, len(raw), 50)))

    def positions(self, sysids, time_boot_ms: int, pos_enu: np.ndarray, vel_enu: np.ndarray) -> bytes:
        """LOCAL_POSITION_NED of each vehicle (ENU -> NED: x_N = y_E, y_E = x_N, z_D = -z_U)."""
        out = bytearray()
        for s, p, v in zip(sysids, pos_enu, vel_enu):
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
                continue                          # a NaN never leaves the host
            mav = self._pos[s]
            out += _pack(mav, mav.local_position_ned_encode(time_boot_ms, float(p[1]), float(p[0]), float(-p[2]),
                                                            float(v[1]), float(v[0]), float(-v[2])))
        return bytes(out)

    def ack(self, sysid: int, command: int, result: int, to_system: int, to_component: int) -> bytes:
        mav = self._as_vehicle[sysid]
        return _pack(mav, mav.command_ack_encode(command, result, 0, 0, to_system, to_component))

    def param_error(self, sysid: int, name: bytes, error: int, to_system: int, to_component: int) -> bytes:
        mav = self._as_vehicle[sysid]
        return _pack(mav, mav.param_error_encode(to_system, to_component, name[:16], -1, error))

    def ftp_nak(self, sysid: int, request, to_system: int, to_component: int) -> bytes:
        """MAVLink FTP is not spoken: a NAK (UnknownCommand) for the request, as the vehicle
        would answer it, so a tool falls back at once (MAVProxy's parameter fetch waited 11 s)."""
        p = bytes(request.payload)
        seq = (p[0] | p[1] << 8) + 1
        out = bytearray(251)
        out[0], out[1], out[2], out[3], out[4], out[5], out[12] = seq & 0xFF, (seq >> 8) & 0xFF, p[2], 129, 1, p[3], 7
        mav = self._as_vehicle[sysid]
        return _pack(mav, mav.file_transfer_protocol_encode(0, to_system, to_component, list(out)))


class GcsParser:
    """A ground station's bytes -> pymavlink messages (a stream parser per peer)."""

    def __init__(self):
        self._mav = mavlink.MAVLink(None)
        self._mav.robust_parsing = True
        self.bad = 0

    def feed(self, data: bytes) -> list:
        out = []
        for m in self._mav.parse_buffer(data) or []:
            if isinstance(m, mavlink.MAVLink_bad_data):
                self.bad += 1
            else:
                out.append(m)
        return out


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
