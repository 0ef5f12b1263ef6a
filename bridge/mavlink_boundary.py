"""The MAVLink boundary of the bridge: the one place where ENU/FLU becomes NED/FRD.

Everything inside microswarm is world ENU / body FLU (docs/conventions.md); MAVLink is
NED / FRD.  The frame change, fixed here once:

    position, velocity, acceleration  ENU -> NED : (x, y, z) -> (y, x, -z)        (matrix T)
    body vectors (rates)              FLU -> FRD : (x, y, z) -> (x, -y, -z)       (matrix F)
    attitude                          R_ned_frd = T R_enu_flu F
    yaw (heading from north, to east) psi_ned = pi/2 - psi_enu, psi_ned' = -psi_enu'

T = [[0,1,0],[1,0,0],[0,0,-1]] and F = diag(1,-1,-1) are both proper rotations (det +1; a
half turn about (1,1,0)/sqrt 2 and about x), so with quaternions q_ned_frd = q_T q q_F, and
each map is its own inverse (up to the quaternion's sign).

Encoding uses pymavlink's generated codec (``pymavlink.dialects.v20.common``), one
``MAVLink`` object per vehicle link so that every vehicle sees its own gap-free sequence
numbers, and a separate one per vehicle for the frames that only go to the flight log
(system 255, component 190; DESIGN.md).
"""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

_UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20   # MAVLink: NaN in the first element = unknown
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


def yaw_enu_to_ned(yaw: np.ndarray) -> np.ndarray:
    """Yaw [rad] from ENU's x towards y, to NED heading from north towards east, in (-pi, pi]."""
    y = 0.5 * np.pi - np.asarray(yaw, float)
    return np.pi - np.mod(np.pi - y, 2.0 * np.pi)


yaw_ned_to_enu = yaw_enu_to_ned


def _codec(src_system: int = BASE_SYSTEM, src_component: int = BASE_COMPONENT) -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)


def _pack(mav: mavlink.MAVLink, msg) -> bytes:
    """Pack msg with mav's sequence number and advance it (MAVLink.send without the file)."""
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return buf


_PT_NO_YAW = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def _ms(t: float) -> int:
    return int(round(t * 1e3)) & 0xFFFFFFFF


class VehicleCodec:
    """Everything the bridge sends about one vehicle (system sysid, component 1), row by row.

    Two pymavlink codecs: ``link`` for the frames sent to the vehicle (SET_ATTITUDE_TARGET,
    COMMAND_LONG), so that the vehicle sees gap-free sequence numbers, and ``log`` for the
    frames that go only to the flight log (POSITION_TARGET_LOCAL_NED, ATT_POS_MOCAP).
    ``clock`` (microswarm.clock.Clock) gives time_boot_ms (flight clock) and the Unix time of
    ATT_POS_MOCAP's time_usec.  Inputs in ENU/FLU; nothing blocks.
    """

    def __init__(self, sysid: int, clock):
        self.sysid = int(sysid)
        self.clock = clock
        self.link = _codec()
        self.log = _codec()
        # the 100 Hz frames: one preallocated pymavlink message each, refilled and packed
        # with its own pack() (the same bytes as *_encode(...).pack(), without building
        # a message object per frame)
        self._sat = mavlink.MAVLink_set_attitude_target_message(
            0, self.sysid, VEHICLE_COMPONENT, 0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0)
        self._ptl = mavlink.MAVLink_position_target_local_ned_message(
            0, mavlink.MAV_FRAME_LOCAL_NED, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._apm = mavlink.MAVLink_att_pos_mocap_message(0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, _UNKNOWN_COVARIANCE)

    def set_attitude_target(self, quat_enu_flu, body_rates_flu, thrust: float) -> bytes:
        """SET_ATTITUDE_TARGET, type_mask 0: quat [w, x, y, z] FLU->ENU, rates FLU [rad/s],
        thrust normalised [0, 1]."""
        return self.set_attitude_target_ned(quat_enu_flu_to_ned_frd(np.asarray(quat_enu_flu, float)).tolist(),
                                            flu_to_frd(body_rates_flu).tolist(), thrust)

    def set_attitude_target_ned(self, q_ned_frd, rates_frd, thrust: float, ms: int | None = None) -> bytes:
        """The same, from values already in NED/FRD (lists; the group node converts a whole
        group in one numpy pass with the functions above, per-row numpy costs ~40 us).
        ``ms``: time_boot_ms if already known (one per tick), else from the clock now."""
        m, mav = self._sat, self.link
        m.time_boot_ms = _ms(self.clock.now()) if ms is None else ms
        m.q = q_ned_frd
        m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate = rates_frd
        m.thrust = float(thrust)
        buf = m.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return buf

    def control_frames(self, q_ned_frd, rates_frd, thrust: float, pos, vel, acc, ms: int) -> tuple[bytes, bytes]:
        """One control tick's two frames at time_boot_ms ms (the group node's per-vehicle
        loop): SET_ATTITUDE_TARGET (link) and POSITION_TARGET_LOCAL_NED (log, yaw unused)."""
        return (self.set_attitude_target_ned(q_ned_frd, rates_frd, thrust, ms),
                self.position_target_ned_ms(pos, vel, acc, ms))

    def arm(self, armed: bool) -> bytes:
        """COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (param1 1 arm, 0 disarm)."""
        return _pack(self.link, self.link.command_long_encode(
            self.sysid, VEHICLE_COMPONENT, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
            1.0 if armed else 0.0, 0, 0, 0, 0, 0, 0))

    def heartbeat(self) -> bytes:
        """The base station's HEARTBEAT (MAV_TYPE_GCS) to this vehicle: it tells the vehicle,
        and a UDP vehicle that answers its last sender, that the base station is there."""
        return _pack(self.link, self.link.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                           0, 0, mavlink.MAV_STATE_ACTIVE))

    def terminate(self) -> bytes:
        """COMMAND_LONG MAV_CMD_DO_FLIGHTTERMINATION (param1 1): motors off, latched."""
        return _pack(self.link, self.link.command_long_encode(
            self.sysid, VEHICLE_COMPONENT, mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1.0, 0, 0, 0, 0, 0, 0))

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> bytes:
        """STATUSTEXT (log codec) recording a bridge event about this vehicle in its tlog."""
        prefix = f"v{self.sysid}: "
        return _pack(self.log, self.log.statustext_encode(severity, (prefix + text)[:50].encode()))

    def position_target(self, pos, vel, acc, yaw: float | None = None, yaw_rate: float = 0.0) -> bytes:
        """POSITION_TARGET_LOCAL_NED (log): reference pos [m], vel [m/s], acc [m/s^2] ENU, yaw
        [rad] ENU (None: yaw and yaw rate flagged as unused)."""
        mask = 0 if yaw is not None else _PT_NO_YAW
        yn = float(yaw_enu_to_ned(yaw)) if yaw is not None else 0.0
        return self.position_target_ned(enu_to_ned(pos).tolist(), enu_to_ned(vel).tolist(),
                                        enu_to_ned(acc).tolist(), yn, -float(yaw_rate), mask)

    def position_target_ned(self, pos, vel, acc, yaw: float = 0.0, yaw_rate: float = 0.0,
                            mask: int = _PT_NO_YAW) -> bytes:
        """POSITION_TARGET_LOCAL_NED from NED lists (see set_attitude_target_ned)."""
        return self.position_target_ned_ms(pos, vel, acc, _ms(self.clock.now()), yaw, yaw_rate, mask)

    def position_target_ned_ms(self, pos, vel, acc, ms: int, yaw: float = 0.0, yaw_rate: float = 0.0,
                               mask: int = _PT_NO_YAW) -> bytes:
        """POSITION_TARGET_LOCAL_NED with time_boot_ms given (the group node: one per tick)."""
        m, mav = self._ptl, self.log
        m.time_boot_ms, m.type_mask = ms, mask
        m.x, m.y, m.z = pos
        m.vx, m.vy, m.vz = vel
        m.afx, m.afy, m.afz = acc
        m.yaw, m.yaw_rate = yaw, yaw_rate
        buf = m.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return buf

    def att_pos_mocap(self, t_sample: float, pos_enu, quat_enu_flu, to_vehicle: bool = False) -> bytes:
        """ATT_POS_MOCAP: mocap sample of flight time t_sample [s] (time_usec: its Unix time
        [us]), position ENU [m], attitude [w, x, y, z] FLU->ENU; covariance unknown.  On the
        link codec when the frame is also sent to the vehicle, else on the log codec."""
        return self.att_pos_mocap_ned(t_sample, enu_to_ned(pos_enu).tolist(),
                                      quat_enu_flu_to_ned_frd(np.asarray(quat_enu_flu, float)).tolist(), to_vehicle)

    def att_pos_mocap_ned(self, t_sample: float, pos_ned, q_ned_frd, to_vehicle: bool = False) -> bytes:
        """ATT_POS_MOCAP from NED lists (see set_attitude_target_ned)."""
        return self.att_pos_mocap_ned_usec(int(round(self.clock.unix_time(t_sample) * 1e6)), pos_ned, q_ned_frd,
                                           to_vehicle)

    def att_pos_mocap_ned_usec(self, time_usec: int, pos_ned, q_ned_frd, to_vehicle: bool = False) -> bytes:
        """ATT_POS_MOCAP with time_usec given (the group node converts a group's times at once)."""
        mav = self.link if to_vehicle else self.log
        m = self._apm
        m.time_usec, m.q = time_usec, q_ned_frd
        m.x, m.y, m.z = pos_ned
        buf = m.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return buf


class GroupCodec:
    """Everything a group node sends about its vehicles, a whole tick in one call.

    The batched counterpart of :class:`VehicleCodec` (the same frames, byte for byte:
    tests/test_batch_codec.py), over the C codec that mavgen's headers make
    (``bridge/codec``).  Row i is ``sysids[i]``.  Two streams per vehicle, as DESIGN.md
    asks: the *link* stream (system 255, component 190) of the frames sent to the vehicle,
    gap-free as the vehicle sees it, and the *log* stream (system 255, component
    ``MAV_COMP_ID_LOG``) of the frames that only go to the flight log, so each
    (system, component) stream of a tlog has gap-free sequence numbers.  Inputs ENU/FLU
    numpy arrays; the frame change happens here, once per tick for the group.
    """

    LOG_COMPONENT = mavlink.MAV_COMP_ID_LOG

    def __init__(self, sysids):
        from microswarm.bridge.codec import BatchCodec
        self.sysids = [int(s) for s in sysids]
        self.batch = BatchCodec(self.sysids, BASE_SYSTEM, BASE_COMPONENT, self.LOG_COMPONENT)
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
