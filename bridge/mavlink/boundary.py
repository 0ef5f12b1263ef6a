"""The MAVLink boundary of the bridge: the one place where ENU/FLU becomes NED/FRD.

Everything inside microswarm is world ENU / body FLU (docs/conventions.md); MAVLink is
NED / FRD.  The frame change, fixed here once:

    position, velocity, acceleration  ENU -> NED : (x, y, z) -> (y, x, -z)        (matrix T)
    body vectors (rates)              FLU -> FRD : (x, y, z) -> (x, -y, -z)       (matrix F)
    attitude                          R_ned_frd = T R_enu_flu F

T = [[0,1,0],[1,0,0],[0,0,-1]] and F = diag(1,-1,-1) are both proper rotations (det +1; a
half turn about (1,1,0)/sqrt 2 and about x), so with quaternions q_ned_frd = q_T q q_F, and
each map is its own inverse (up to the quaternion's sign).

Encoding is :class:`GroupCodec`: a whole group's frames of a tick in one call of the C
codec that mavgen's headers make (``bridge/mavlink/codec``, byte for byte pymavlink's frames),
with two gap-free sequence streams per vehicle: the frames sent to it, and the frames
that only go to the flight log (DESIGN.md).
"""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

BASE_SYSTEM = 255
BASE_COMPONENT = 190
VEHICLE_COMPONENT = 1

_S = math.sqrt(0.5)
_Q_T = np.array([0.0, _S, _S, 0.0])   # ENU <-> NED, a half turn about (1, 1, 0)/sqrt 2
_Q_F = np.array([0.0, 1.0, 0.0, 0.0])  # FLU <-> FRD, a half turn about x
_FLU_FRD = np.array([1.0, -1.0, -1.0])
_ENU_NED_SIGN = np.array([1.0, 1.0, -1.0])


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """World vectors (..., 3) ENU -> NED: (x, y, z) -> (y, x, -z)."""
    v = np.asarray(v, float)
    return v[..., [1, 0, 2]] * _ENU_NED_SIGN


ned_to_enu = enu_to_ned  # the map is its own inverse


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """Body vectors (..., 3) FLU -> FRD: (x, y, z) -> (x, -y, -z)."""
    return np.asarray(v, float) * _FLU_FRD


frd_to_flu = flu_to_frd


def _positive_w(q: np.ndarray) -> np.ndarray:
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def quat_enu_flu_to_ned_frd(q: np.ndarray) -> np.ndarray:
    """Attitude quaternions (..., 4) [w, x, y, z] body FLU -> world ENU, to body FRD -> world
    NED: R_ned_frd = T R F.  Returned with w >= 0.

    q_T q q_F written out (q_T = (0, s, s, 0), q_F = (0, 1, 0, 0), s = sqrt 1/2) is
    -s (w + z, x + y, x - y, w - z): four sums instead of two general products, which
    matters on the 100 Hz path (tests/test_mavlink_boundary.py checks it against
    the matrices T R F)."""
    q = np.asarray(q, float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.stack([w + z, x + y, x - y, w - z], axis=-1) * _S
    return _positive_w(out)


quat_ned_frd_to_enu_flu = quat_enu_flu_to_ned_frd  # T^-1 = T, F^-1 = F


def time_boot_ms(t: float) -> int:
    """MAVLink's ``time_boot_ms`` of flight time t [s]: milliseconds, wrapping at 2^32."""
    return int(round(t * 1e3)) & 0xFFFFFFFF


class GroupCodec:
    """Everything a group node sends about its vehicles, a whole tick in one call.

    Over the C codec that mavgen's headers make (``bridge/mavlink/codec``: pymavlink's frames,
    byte for byte, tests/test_batch_codec.py).  Row i is ``sysids[i]``.  Two streams per vehicle, as DESIGN.md
    asks: the *link* stream (system 255, component 190) of the frames sent to the vehicle,
    gap-free as the vehicle sees it, and the *log* stream (system 255, component
    ``MAV_COMP_ID_LOG``) of the frames that only go to the flight log, so each
    (system, component) stream of a tlog has gap-free sequence numbers.  Inputs ENU/FLU
    numpy arrays; the frame change happens here, once per tick for the group.
    """

    LOG_COMPONENT = mavlink.MAV_COMP_ID_LOG

    def __init__(self, sysids, key: bytes | None = None, timestamp: int = 0):
        """``key``: sign the link stream with this MAVLink 2 key, from ``timestamp`` on
        (microswarm.signing); call :meth:`advance_signing` once a tick to keep it on the clock."""
        from microswarm.bridge.mavlink.codec import BatchCodec
        self.sysids = [int(s) for s in sysids]
        self.batch = BatchCodec(self.sysids, BASE_SYSTEM, BASE_COMPONENT, self.LOG_COMPONENT, key=key,
                                timestamp=timestamp)
        self.advance_signing = self.batch.advance_signing
        self._link, self._log = self.batch.mav_link, self.batch.mav_log
        self._hb = self._link.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                               mavlink.MAV_STATE_ACTIVE)

    def control(self, rows, time_boot_ms: int, quat_enu_flu, rates_flu, thrust, pos, vel, acc):
        """SET_ATTITUDE_TARGET (link) and POSITION_TARGET_LOCAL_NED (log) of the vehicles
        ``rows``: quat (k, 4) body FLU -> world ENU, rates (k, 3) FLU [rad/s], thrust (k,)
        normalised, the reference pos/vel/acc (k, 3) ENU.  Returns two lists of k frames."""
        return self.batch.control(rows, time_boot_ms, quat_enu_flu_to_ned_frd(quat_enu_flu), flu_to_frd(rates_flu),
                                  thrust, enu_to_ned(pos), enu_to_ned(vel), enu_to_ned(acc))

    def att_pos_mocap(self, rows, time_usec, pos_enu, quat_enu_flu, to_vehicle) -> list[bytes]:
        """ATT_POS_MOCAP of mocap samples: time_usec (k,) Unix [us], position (k, 3) ENU,
        attitude (k, 4); on the link stream where ``to_vehicle`` (k,) is set, else the log's."""
        return self.batch.att_pos_mocap(rows, time_usec, enu_to_ned(pos_enu), quat_enu_flu_to_ned_frd(quat_enu_flu),
                                        to_vehicle)

    def arm(self, row: int, armed: bool) -> bytes:
        """COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (param1 1 arm, 0 disarm), link stream."""
        return self.batch.pack_link(row, self._link.command_long_encode(
            self.sysids[row], VEHICLE_COMPONENT, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
            1.0 if armed else 0.0, 0, 0, 0, 0, 0, 0))

    def param_set(self, row: int, name: str, value: float) -> bytes:
        """PARAM_SET of one REAL32 onboard parameter (microswarm/onboard.toml), link stream."""
        return self.batch.pack_link(row, self._link.param_set_encode(
            self.sysids[row], VEHICLE_COMPONENT, name.encode(), float(value), mavlink.MAV_PARAM_TYPE_REAL32))

    def param_request_list(self, row: int) -> bytes:
        """PARAM_REQUEST_LIST: every parameter's PARAM_VALUE back, so the log records what flew."""
        return self.batch.pack_link(row, self._link.param_request_list_encode(self.sysids[row], VEHICLE_COMPONENT))

    def terminate(self, row: int) -> bytes:
        """COMMAND_LONG MAV_CMD_DO_FLIGHTTERMINATION (param1 1): motors off, latched."""
        return self.batch.pack_link(row, self._link.command_long_encode(
            self.sysids[row], VEHICLE_COMPONENT, mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1.0, 0, 0, 0, 0, 0, 0))

    def heartbeat(self, row: int) -> bytes:
        """The base station's HEARTBEAT (MAV_TYPE_GCS) to the vehicle, link stream."""
        return self.batch.pack_link(row, self._hb)

    def statustext(self, row: int, text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> bytes:
        """STATUSTEXT (log stream) recording a bridge event about the vehicle in its tlog."""
        prefix = f"v{self.sysids[row]}: "
        return self.batch.pack_log(row, self._log.statustext_encode(severity, (prefix + text)[:50].encode()))
