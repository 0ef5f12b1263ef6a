"""ArduPilot vehicles: the base station's side of flying an ArduCopter under motion capture.

DESIGN.md "Autopilots": a vehicle with ``autopilot = "ardupilot"`` is flown in GUIDED_NOGPS
(custom mode 20) with the same SET_ATTITUDE_TARGET the group node sends every vehicle; what
ArduCopter needs besides, and microswarm's own firmware does not, is sequenced here, one
:class:`ArduPilotSession` per vehicle, each step an event (the flight's events, the vehicle's
tlog as STATUSTEXT):

1. on its first frames: its parameters are read (``PARAMS``: PARAM_REQUEST_READ, repeated
   until each PARAM_VALUE is back); its telemetry is asked for with SET_MESSAGE_INTERVAL
   (``STREAMS``: its stream rates are 0 by default, HEARTBEAT only), repeated until each
   message arrives, a refusal reported with its MAV_RESULT; the EKF origin is set
   (SET_GPS_GLOBAL_ORIGIN, ``EKF_ORIGIN``) and confirmed from its GPS_GLOBAL_ORIGIN;
2. ``GUID_OPTIONS`` bit 3 (SET_ATTITUDE_TARGET's thrust is thrust, 0..1, not a climb rate
   around 0.5): set by the daemon when clear, and confirmed from the PARAM_VALUE it answers.
   Our choice: set it rather than refuse, because nothing else makes the attitude setpoints
   mean what the position controller means, and the event names the parameter and both
   values (a lab that wants it set once puts it in ``params/indoor-mocap.parm``);
3. its fence: ArduCopter's own fence is a cylinder or polygon about home, not our room's
   box; the daemon does not write it: it says at start whether one is enabled (FENCE_ENABLE)
   and that the room's bounds are kept by the host (landing 5 cm beyond them).  Its own
   link-loss behaviour is said too (GUID_TIMEOUT, FS_GCS_ENABLE);
4. before arming (:meth:`before_arm`): GUIDED_NOGPS is asked for (MAV_CMD_DO_SET_MODE) until
   its HEARTBEAT says so, then its pre-arm checks are awaited (SYS_STATUS
   MAV_SYS_STATUS_PREARM_CHECK; SITL needs about 20 s after boot); only then may the node arm;
5. in flight: thrust normalised by its hover thrust (:func:`autopilot_thrust`:
   ``MOT_THST_HOVER`` read at start, then re-read every ``HOVER_REREAD`` s while it flies:
   ArduCopter learns it in flight, MOT_HOVER_LEARN), sent as the *vertical* part of the
   desired thrust because ArduCopter divides the throttle by the cosine of its tilt itself
   (angle boost); position gains for its slower attitude loop (``ATTITUDE_TC``, ``VERTICAL_TC``
   declared, PositionGains.for_attitude_lag);
   the mocap pose to its EKF as ATT_POS_MOCAP at ``MOCAP_HZ``, from before arming (its EKF
   needs a position to pass the pre-arm checks);
6. landing (:meth:`landed`): the node's landing reference flies it to the floor; there
   GUIDED_NOGPS with thrust-as-thrust never lets ArduCopter's land detector fire (a plain
   disarm is refused, MAV_RESULT_FAILED, forever), so LAND mode is set, and the node's
   plain disarm goes out once EXTENDED_SYS_STATE says it is on the ground (or it disarmed
   itself, as LAND does);
7. the e-stop is the node's MAV_CMD_DO_FLIGHTTERMINATION, which ArduCopter honours at once
   (measured on SITL: ACK ACCEPTED and "Disarming motors" in the same 10 ms; free fall from
   1 m in 0.45 s); the forced disarm (MAV_CMD_COMPONENT_ARM_DISARM param2 21196) does the same.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink   # a superset of common.xml

from microswarm.bridge.mavlink.boundary import VEHICLE_COMPONENT
from microswarm.bridge.mavlink.telemetry import VehicleTelemetry, copter_mode_name

GUIDED_NOGPS = 20                 # ArduCopter custom mode that takes SET_ATTITUDE_TARGET without GPS
LAND = 9                          # ArduCopter custom mode LAND
GUID_THRUST = 8                   # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust
FORCE_DISARM = 21196              # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in flight
PARAMS = ("MOT_THST_HOVER", "GUID_OPTIONS", "MOT_HOVER_LEARN", "ATC_INPUT_TC", "ATC_ANG_RLL_P", "FENCE_ENABLE",
          "GUID_TIMEOUT", "FS_GCS_ENABLE", "VISO_TYPE", "EK3_SRC1_POSXY", "EK3_SRC1_YAW")
STREAMS = {                       # message id -> rate [Hz] asked with SET_MESSAGE_INTERVAL
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0,            # battery, pre-arm health
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,    # landed state (its land detector)
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,             # its own attitude estimate, into the log
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 2.0,
}
STREAM_NAMES = {mavlink.MAVLINK_MSG_ID_SYS_STATUS: "SYS_STATUS",
                mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "EXTENDED_SYS_STATE",
                mavlink.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE", mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: "EKF_STATUS_REPORT"}
EKF_ORIGIN = (-353632610, 1491652299, 584000)   # lat, lon [degE7], alt [mm] AMSL: SITL's default home (CMAC);
                                                # with ExtNav yaw (EK3_SRC1_YAW 6) only a label of the room
MOCAP_HZ = 30.0                   # [Hz] ATT_POS_MOCAP to its EKF (ArduPilot asks 15..50 Hz of external navigation)
RETRY = 0.5                       # [s] between two requests not yet answered
SEND_BUDGET = 4                   # frames the session queues a tick at most (a slot carries 8 commands)
STREAM_RETRY = 1.0                # [s] between two asks for a stream or the origin (it starts them after its boot)
HOVER_REREAD = 2.0                # [s] MOT_THST_HOVER re-read while it flies
PREFLIGHT_TIMEOUT = 60.0          # [s] from the arm asked: mode and pre-arm checks, else not armed
MOTORS_AFTER_ARM = 2.5            # [s] ArduCopter spins its motors only this long after arming: its arming
                                  # delay (2 s, ARMING_DELAY_SEC) and spool-up (MOT_SPOOL_TIME 0.5 s); measured
                                  # on SITL: PWM 1000 for 1.9 s after "Arming motors", lift-off from 2.4 s
LAND_TIMEOUT = 10.0               # [s] in LAND mode without its land detector firing: disarm anyway (it refuses, counted)
ATTITUDE_TC = 0.25                # [s] ArduCopter's attitude response, declared: ATC_INPUT_TC 0.15 s of input
                                  # shaping plus its angle loop (about 0.1 s); see autopilot_gains
VERTICAL_TC = 0.1                 # [s] its thrust path: throttle filter and motor lag


def result_name(result: int) -> str:
    """MAV_RESULT's name (MAV_RESULT_FAILED) of a COMMAND_ACK result."""
    entry = mavlink.enums["MAV_RESULT"].get(int(result))
    return entry.name if entry is not None else f"MAV_RESULT {int(result)}"


def autopilot_thrust(thrust, quat, hover_own: float, hover_vehicle) -> np.ndarray:
    """ArduCopter's SET_ATTITUDE_TARGET thrust (0..1, GUID_OPTIONS bit 3) of the controller's
    ``thrust`` (k,) (u1 / max_thrust of the airframe, whose hover is ``hover_own``) at the desired
    attitudes ``quat`` (k, 4) [w, x, y, z] ENU/FLU: the vertical part of the desired thrust in
    weights (u1 R33 / m g), times the vehicle's hover thrust ``hover_vehicle`` (k,).  The
    vertical part only, because ArduCopter applies its own tilt compensation (angle boost,
    throttle / cos tilt): sending u1 would compensate twice."""
    q = np.asarray(quat, float)
    r33 = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2)          # b3_des . a3
    weights = np.asarray(thrust, float) / hover_own * np.maximum(r33, 0.0)
    return np.clip(weights * np.asarray(hover_vehicle, float), 0.0, 1.0)


@dataclasses.dataclass
class _Request:
    """A request repeated every RETRY until it is answered."""
    sent_at: float = -math.inf
    tries: int = 0

    def due(self, t: float, every: float = RETRY) -> bool:
        return t - self.sent_at >= every

    def sent(self, t: float) -> None:
        self.sent_at, self.tries = t, self.tries + 1


class ArduPilotSession:
    """The sequencing of one ArduPilot vehicle (module docstring), driven by its group node.

    ``tm`` is the vehicle's telemetry (its ``ap`` state parsed from the ardupilotmega dialect);
    ``send(msg)`` packs a pymavlink message on the vehicle's link stream and queues it for the
    vehicle; ``event(text)`` reports a step.  :meth:`tick` runs the connection steps every tick;
    the node asks :meth:`before_arm` while it wants the vehicle armed and :meth:`landed` at the
    end of a landing; :attr:`hover` is its hover thrust now."""

    def __init__(self, tm: VehicleTelemetry, send, event, hover_default: float = 0.5):
        assert tm.ap is not None, "an ArduPilot session needs the vehicle's ardupilotmega telemetry"
        self.tm, self.ap, self.sysid = tm, tm.ap, tm.sysid
        self._send, self._event = send, event
        self.hover = hover_default         # MOT_THST_HOVER once read
        self._hover_read_at = -math.inf
        self._heard = False
        self._params = {name: _Request() for name in PARAMS}
        self._streams = {msgid: _Request() for msgid in STREAMS}
        self._origin = _Request()
        self._guid = _Request()
        self._guid_done = False
        self._said_safety = False
        self._told: set[str] = set()      # one-off events already given
        self._arm_since: float | None = None
        self._arm_last: float = -math.inf
        self._mode_req = _Request()
        self._land_since: float | None = None
        self._refused: dict[int, int] = {}   # command -> refusals seen
        self._armed_since: float | None = None   # flight time its HEARTBEAT (or ack) first said armed
        self._budget = SEND_BUDGET

    # --- connection -----------------------------------------------------------------------
    @property
    def configured(self) -> bool:
        """Parameters read, thrust read as thrust, telemetry flowing, EKF origin set."""
        return (not self._params and not self._streams and self._guid_done and self.ap.origin is not None)

    def tick(self, t: float, flying: bool) -> None:
        """The connection steps (parameters, GUID_OPTIONS, streams, origin, safety statement) and,
        in flight, the hover thrust's re-read; sends what is due.  Never blocks."""
        self._budget = SEND_BUDGET
        if self.tm.last_frame is None:
            return
        if self.tm.armed and self._armed_since is None:
            self._armed_since = t
        elif not self.tm.armed:
            self._armed_since = None
        ap = self.ap
        if not self._heard:
            self._heard = True
            self._say(f"ArduPilot vehicle heard: ArduCopter mode {ap.mode_name}; reading its parameters")
        self._take_refusals()
        for name in [n for n in self._params if n in ap.params]:
            del self._params[name]
            if not self._params:
                self._said_params()
        for name, req in self._params.items():
            if req.due(t) and self._out(mavlink.MAVLink_param_request_read_message(
                    self.sysid, VEHICLE_COMPONENT, name.encode(), -1)):
                req.sent(t)
        for msgid in [m for m, _ in self._streams.items() if ap.counts[STREAM_NAMES[m]] > 0]:
            del self._streams[msgid]
            if not self._streams:
                self._say("telemetry streams flowing: " + ", ".join(f"{STREAM_NAMES[m]} {hz:g} Hz"
                                                                    for m, hz in STREAMS.items()))
        for msgid, req in self._streams.items():
            if req.due(t, STREAM_RETRY) and self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msgid,
                                                          1e6 / STREAMS[msgid]):
                req.sent(t)
        if ap.origin is None and self._origin.due(t, STREAM_RETRY) and self._budget >= 2:
            lat, lon, alt = EKF_ORIGIN
            self._out(mavlink.MAVLink_set_gps_global_origin_message(self.sysid, lat, lon, alt, 0))
            self._command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
            self._origin.sent(t)
        elif ap.origin is not None and "origin" not in self._told:
            self._told.add("origin")
            self._say(f"EKF origin set: {ap.origin[0] * 1e-7:.7f}, {ap.origin[1] * 1e-7:.7f}, "
                      f"{ap.origin[2] * 1e-3:.1f} m")
        self._guid_options(t)
        if flying and t - self._hover_read_at >= HOVER_REREAD and self._out(
                mavlink.MAVLink_param_request_read_message(self.sysid, VEHICLE_COMPONENT, b"MOT_THST_HOVER", -1)):
            self._hover_read_at = t
        hover = ap.params.get("MOT_THST_HOVER")
        if hover is not None and 0.05 <= hover[0] <= 0.95:
            self.hover = hover[0]

    def _said_params(self) -> None:
        p = {k: v for k, (v, _) in self.ap.params.items()}
        self._say("parameters read: " + ", ".join(f"{n} {p[n]:g}" for n in PARAMS[:5] if n in p))
        if p.get("EK3_SRC1_POSXY") != 6 or p.get("VISO_TYPE", 0) == 0:
            self._say(f"its EKF does not take the mocap position (VISO_TYPE {p.get('VISO_TYPE', 0):g}, "
                      f"EK3_SRC1_POSXY {p.get('EK3_SRC1_POSXY', 0):g}; params/indoor-mocap.parm sets 1 and 6)")
        fence = "none onboard (FENCE_ENABLE 0)" if not p.get("FENCE_ENABLE") else \
            "its own (FENCE_ENABLE 1, about home, left as set)"
        gcs = "none" if not p.get("FS_GCS_ENABLE") else f"FS_GCS_ENABLE {p['FS_GCS_ENABLE']:g}"
        self._say(f"fence: {fence}; the room's bounds are the host's (it lands a vehicle beyond them); "
                  f"setpoint timeout GUID_TIMEOUT {p.get('GUID_TIMEOUT', 3):g} s; its link-loss failsafe: {gcs}")

    def _guid_options(self, t: float) -> None:
        got = self.ap.params.get("GUID_OPTIONS")
        if got is None or self._guid_done:
            return
        value = int(got[0])
        if value & GUID_THRUST:
            self._guid_done = True
            if self._guid.tries:
                self._say(f"GUID_OPTIONS {value} confirmed: SET_ATTITUDE_TARGET thrust read as thrust")
            return
        if self._guid.due(t):
            if not self._guid.tries:
                self._say(f"GUID_OPTIONS {value}: its thrust would be read as a climb rate; setting "
                          f"{value | GUID_THRUST} (bit 3, thrust as thrust)")
            if self._out(mavlink.MAVLink_param_set_message(self.sysid, VEHICLE_COMPONENT, b"GUID_OPTIONS",
                                                           float(value | GUID_THRUST), mavlink.MAV_PARAM_TYPE_INT32)):
                self._guid.sent(t)

    # --- arming ---------------------------------------------------------------------------
    def before_arm(self, t: float) -> bool | None:
        """While the node wants the vehicle armed: None while getting it ready (configured,
        GUIDED_NOGPS confirmed from its HEARTBEAT, pre-arm checks passed), True once the node may
        send its arm, False after PREFLIGHT_TIMEOUT (an event says what was missing)."""
        if self._arm_since is None or t - self._arm_last > 1.0:      # a new arm request
            self._arm_since, self._mode_req = t, _Request()
            self._told -= {"mode", "prearm-wait", "prearm"}
        self._arm_last = t
        ap = self.ap
        if t - self._arm_since > PREFLIGHT_TIMEOUT:
            self._arm_since = None
            missing = self._missing()
            self._say(f"not armed: {missing} after {PREFLIGHT_TIMEOUT:g} s" + self.why())
            return False
        if not self.configured:
            return None
        if ap.mode != GUIDED_NOGPS:
            if self._mode_req.due(t):
                self._set_mode(GUIDED_NOGPS)
                self._mode_req.sent(t)
            return None
        if "mode" not in self._told:
            self._told.add("mode")
            self._say("GUIDED_NOGPS (mode 20) confirmed from its HEARTBEAT")
        if not ap.prearm_ok:
            if "prearm-wait" not in self._told:
                self._told.add("prearm-wait")
                self._say("waiting for its pre-arm checks" + self.why())
            return None
        if "prearm" not in self._told:
            self._told.add("prearm")
            self._say(f"pre-arm checks pass ({t - self._arm_since:.1f} s after the arm was asked): arming")
        return True

    def _missing(self) -> str:
        ap = self.ap
        if self._params:
            return f"parameters {', '.join(self._params)} unread"
        if self._streams:
            return f"no {', '.join(STREAM_NAMES[m] for m in self._streams)} though asked"
        if not self._guid_done:
            return "GUID_OPTIONS bit 3 not confirmed"
        if ap.origin is None:
            return "EKF origin not confirmed"
        if ap.mode != GUIDED_NOGPS:
            return f"still in {ap.mode_name}, not GUIDED_NOGPS"
        return "pre-arm checks failing"

    def why(self) -> str:
        """Its latest STATUSTEXT that explains a refusal, as ': "text"', or ''."""
        for _, _, text in reversed(self.ap.texts):
            if text.startswith(("PreArm", "Arm", "Disarm", "Fence", "EKF", "Mode", "Flight mode")):
                return f': "{text}"'
        return ""

    def takeoff_time(self, t: float) -> float:
        """When a take-off asked at flight time t may begin: once its motors spin
        (MOTORS_AFTER_ARM after it armed); the reference holds it on the floor until then."""
        armed = self._armed_since if self._armed_since is not None else t
        start = max(t, armed + MOTORS_AFTER_ARM)
        if start > t:
            self._say(f"take-off in {start - t:.1f} s: its motors spin {MOTORS_AFTER_ARM:g} s after arming "
                      "(arming delay and spool-up)")
        return start

    # --- landing --------------------------------------------------------------------------
    def landed(self, t: float) -> bool:
        """At the end of the node's landing (on the floor by mocap): LAND mode until its HEARTBEAT
        says so, then True once EXTENDED_SYS_STATE says on the ground (or it disarmed itself, or
        LAND_TIMEOUT passed): the node's plain disarm may go."""
        ap, tm = self.ap, self.tm
        if self._land_since is None:
            self._land_since, self._mode_req = t, _Request()
            self._say("on the floor: LAND mode, for its land detector")
        if not tm.armed:
            self._land_since = None
            return True
        if ap.mode != LAND and self._mode_req.due(t):
            self._set_mode(LAND)
            self._mode_req.sent(t)
        if ap.mode == LAND and ap.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND:
            self._say(f"landed by its land detector {t - self._land_since:.1f} s after LAND: disarming")
            self._land_since = None
            return True
        if t - self._land_since > LAND_TIMEOUT:
            self._say(f"its land detector did not fire within {LAND_TIMEOUT:g} s of LAND: disarming anyway")
            self._land_since = None
            return True
        return False

    # --- helpers --------------------------------------------------------------------------
    def _set_mode(self, mode: int) -> None:
        self._command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def _command(self, command: int, p1: float = 0, p2: float = 0) -> bool:
        return self._out(mavlink.MAVLink_command_long_message(self.sysid, VEHICLE_COMPONENT, command, 0,
                                                              p1, p2, 0, 0, 0, 0, 0))

    def _out(self, msg) -> bool:
        """Queue one frame for the vehicle if this tick's SEND_BUDGET allows; whether it did."""
        if self._budget <= 0:
            return False
        self._budget -= 1
        self._send(msg)
        return True

    def _take_refusals(self) -> None:
        """Report a refused mode change, stream or origin request with its MAV_RESULT (once per
        command and result, then counted)."""
        for command, what in ((mavlink.MAV_CMD_DO_SET_MODE, "mode change"),
                              (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, "SET_MESSAGE_INTERVAL"),
                              (mavlink.MAV_CMD_REQUEST_MESSAGE, "REQUEST_MESSAGE")):
            while (result := self.tm.take_ack(command)) is not None:
                if result in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS):
                    continue
                n = self._refused[command] = self._refused.get(command, 0) + 1
                if n == 1:
                    self._say(f"{what} refused ({result_name(result)})" + self.why())

    def _say(self, text: str) -> None:
        self._event(text)

    @property
    def mode_name(self) -> str:
        return copter_mode_name(self.ap.mode) if self.ap.mode is not None else "unknown"
