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
that only go to the flight log (DESIGN.md).  The functions here are the reference of the frame
change; the control tick's frames take it compiled with the packing (GroupCodec.control_rows,
batch_codec.h msc_pack_control_enu), tested to give the same bytes as these functions.
"""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

BASE_SYSTEM = 255
BASE_COMPONENT = 190
VEHICLE_COMPONENT = 1
STATUSTEXT_LEN = 50         # bytes of text in one STATUSTEXT
STATUSTEXT_CHUNKS = 20      # chunks of one text at most (999 bytes; the rest is cut)


def text_chunks(raw: bytes) -> list[bytes]:
    """A STATUSTEXT's text as MAVLink 2 sends it: one frame for up to 50 bytes, else chunks of
    50 bytes (one id, chunk_seq 0, 1, ...) whose last is shorter, an empty one after a full
    last chunk (it ends the text); at most STATUSTEXT_CHUNKS, so the text is cut at 999 bytes."""
    raw = raw[:STATUSTEXT_LEN * STATUSTEXT_CHUNKS - 1]
    if len(raw) <= STATUSTEXT_LEN:
        return [raw]
    chunks = [raw[k:k + STATUSTEXT_LEN] for k in range(0, len(raw), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append(b"")
    return chunks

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


def enu_yaw_to_ned(yaw: np.ndarray) -> np.ndarray:
    """Headings [rad] ENU (from x east towards y north, about up) -> NED (from north towards
    east, about down): pi/2 - yaw, wrapped to [-pi, pi)."""
    return np.mod(np.pi / 2 - np.asarray(yaw, float) + np.pi, 2 * np.pi) - np.pi


ned_yaw_to_enu = enu_yaw_to_ned  # the map is its own inverse (up to the wrap)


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
        self._text_id = 0               # the id of the last chunked STATUSTEXT
        self._hb = self._link.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                               mavlink.MAV_STATE_ACTIVE)

    def control(self, rows, time_boot_ms: int, quat_enu_flu, rates_flu, thrust, pos, vel, acc, yaw=None,
                yaw_rate=None, arrays: bool = False):
        """SET_ATTITUDE_TARGET (link) and POSITION_TARGET_LOCAL_NED (log) of the vehicles
        ``rows``: quat (k, 4) body FLU -> world ENU, rates (k, 3) FLU [rad/s], thrust (k,)
        normalised, the reference pos/vel/acc (k, 3) ENU and its yaw psi_T (k,) [rad] (from x
        towards y about z up) and yaw rate (k,) [rad/s] (None: logged as ignored).  Returns
        two lists of k frames (with ``arrays``: one buffer and offsets, BatchCodec.control)."""
        yaw_ned = None if yaw is None else enu_yaw_to_ned(yaw)
        rate_ned = None if yaw_rate is None else -np.asarray(yaw_rate, float)   # about down, not up
        return self.batch.control(rows, time_boot_ms, quat_enu_flu_to_ned_frd(quat_enu_flu), flu_to_frd(rates_flu),
                                  thrust, enu_to_ned(pos), enu_to_ned(vel), enu_to_ned(acc), yaw_ned, rate_ned,
                                  arrays)

    # a reference row of a FlatState's table (microswarm.trajectory: derivative k of (x, y, z, yaw)
    # at 4 k + column): position 0, velocity 4, acceleration 8, yaw 3, yaw rate 7
    REF_TABLE_AT = (0, 4, 8, 3, 7)

    def control_rows(self, rows, time_boot_ms: int, quat_enu_flu, rates_flu, thrust, ref_table, log: bool = True):
        """:meth:`control` (``arrays=True``) of the whole group's arrays as they are: quat (n, 4),
        rates (n, 3), thrust (n,) and the reference ``ref_table`` (n, N_DERIV, 4) (FlatState.table),
        of which the rows ``rows`` are sent.  The same frames, byte for byte: this module's maps
        (enu_to_ned, flu_to_frd, quat_enu_flu_to_ned_frd, enu_yaw_to_ned, the yaw rate negated)
        done in C with the packing, one call (BatchCodec.control_enu; tests/test_control_frames.py
        checks them against these functions).  ``log=False``: the setpoints now, the log frames
        by :meth:`control_log` (after the setpoints have gone)."""
        return self.batch.control_enu(rows, time_boot_ms, quat_enu_flu, rates_flu, thrust, ref_table,
                                      self.REF_TABLE_AT, log)

    def control_log(self):
        """The last ``control_rows(..., log=False)`` whole, its log frames packed now
        (BatchCodec.control_enu_log); None if none waits."""
        return self.batch.control_enu_log()

    def att_pos_mocap(self, rows, time_usec, pos_enu, quat_enu_flu, to_vehicle, arrays: bool = False):
        """ATT_POS_MOCAP of mocap samples: time_usec (k,) Unix [us], position (k, 3) ENU,
        attitude (k, 4); on the link stream where ``to_vehicle`` (k,) is set, else the log's
        (``arrays``: as BatchCodec.att_pos_mocap's, one buffer)."""
        return self.batch.att_pos_mocap(rows, time_usec, enu_to_ned(pos_enu), quat_enu_flu_to_ned_frd(quat_enu_flu),
                                        to_vehicle, arrays)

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

    def statustext(self, row: int, text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> list[bytes]:
        """STATUSTEXT frames (log stream) recording a bridge event about the vehicle in its tlog,
        each its own tlog record: one frame (id 0) for a text of up to 50 bytes, else chunks of
        50 bytes of one id (1..65535) with chunk_seq 0, 1, ..., as MAVLink 2 says; the last
        chunk is shorter than 50 bytes, an empty one after a full last chunk (it ends the text);
        a text is cut at 999 bytes (20 frames)."""
        chunks = text_chunks((f"v{self.sysids[row]}: " + text).encode("utf-8", "replace"))
        if len(chunks) == 1:
            return [self.batch.pack_log(row, self._log.statustext_encode(severity, chunks[0]))]
        self._text_id = self._text_id % 65535 + 1
        return [self.batch.pack_log(row, self._log.statustext_encode(severity, c, self._text_id, n))
                for n, c in enumerate(chunks)]
