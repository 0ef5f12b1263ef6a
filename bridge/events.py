"""The kinds of a flight's events: what decides behaviour is the kind, the text is for people.

Each :class:`EventKind` has a text template (``str.format`` fields) and two flags:
``failsafe``, an event that means a failsafe, not the scenario, ended a vehicle's flight
(``fly`` exits 1 and names it), and ``warning``, an event an operator should look at
(the dashboard shows failsafes red and warnings yellow).  Nothing parses an event's text
to decide anything; a flight log's events carry their kind by value (``"left_room"``).
"""
from __future__ import annotations

import enum


class EventKind(str, enum.Enum):
    """An event's kind; its value is the name the manifest writes (``"mocap_disarm"``)."""

    def __new__(cls, value: str, template: str, failsafe: bool = False, warning: bool = False):
        obj = str.__new__(cls, value)
        obj._value_ = value
        obj.template, obj.failsafe, obj.warning = template, failsafe, warning or failsafe
        return obj

    def __str__(self) -> str:
        return self._value_

    def text(self, **fields) -> str:
        """The text for people: the template filled with ``fields``."""
        return self.template.format(**fields)

    # --- any source: a text with no kind of its own (replay, older logs) -------------------
    NOTE = "note", "{text}"

    # --- a vehicle (the group node) -------------------------------------------------------
    GOTO_REFUSED = ("goto_refused", "goto refused: ({x:.2f}, {y:.2f}, {z:.2f}) m is outside the room or below "
                    "{min_height} m "
                    "(land to go down)", False, True)
    COMMAND_REFUSED = "command_refused", "{command} refused by the node: {error}", False, True
    ESTOP_SENT = "estop_sent", "emergency stop: flight termination sent", True
    TERMINATION_ACKNOWLEDGED = "termination_acknowledged", "flight termination acknowledged"
    TERMINATION_NOT_ACKNOWLEDGED = ("termination_not_acknowledged",
                                    "flight termination not acknowledged within {within} s", False, True)
    ARMED_IDLE_DISARMED = "armed_idle_disarmed", "disarmed: not taken off within {delay:g} s of arming"
    VEHICLE_FAILSAFE = "vehicle_failsafe", "vehicle reports failsafe", True
    VEHICLE_TERMINATED = "vehicle_terminated", "vehicle reports terminated", False, True
    VEHICLE_DISARMED_ITSELF = ("vehicle_disarmed_itself", "the vehicle disarmed itself while {phase} (its own "
                               "failsafe: no setpoints "
                               "reached it)", True)
    LINK_LOST = "link_lost", "link lost: no telemetry for {after} s", False, True
    LINK_BACK = "link_back", "link back"
    MOCAP_LOST = "mocap_lost", "unseen by mocap for {ms:.0f} ms: level, descending", False, True
    MOCAP_LOST_BEFORE_LIFT_OFF = ("mocap_lost_before_lift_off", "unseen by mocap for {ms:.0f} ms before lift-off: "
                                  "idling", False, True)
    MOCAP_DISARM = "mocap_disarm", "unseen by mocap for {after} s: disarming", True
    MOCAP_BACK = "mocap_back", "mocap back after {ms:.0f} ms"
    MOCAP_BACK_RESUMED = "mocap_back_resumed", "mocap back after {ms:.0f} ms: {phase}"
    LEFT_ROOM = "left_room", "left the room's bounds: landing", True
    BATTERY_LOW = "battery_low", "battery low: {charge} % left (at or below {limit} %), landing", True
    SETPOINT_NOT_FINITE = "setpoint_not_finite", "setpoint not finite: level, descending until it is", True
    STUCK_ON_FLOOR = ("stuck_on_floor", "stuck on the floor: {for_s:.1f} s within {cm:.0f} cm of it with its "
                      "reference {up:.2f} m up "
                      "(tilted {tilt:.0f} deg): motors idle, disarming", True)
    ARM_REFUSED = "arm_refused", "{what} refused ({result}){why}", False, True
    NOT_ARMED_NO_POSE = "not_armed_no_pose", "not armed: no mocap pose", False, True
    NOT_ARMED_STALE_POSE = "not_armed_stale_pose", "not armed: its mocap pose is {age:.1f} s old", False, True
    NO_ACKNOWLEDGEMENT = "no_acknowledgement", "no acknowledgement after {tries} {what} commands", False, True
    REFUSED_AFTER_RETRIES = ("refused_after_retries", "not {what}ed: {tries} {what} commands, refused ({result})",
                             False, True)
    AUTOPILOT_STEP = "autopilot_step", "{text}"      # an ArduPilot vehicle's connection steps (mavlink/ardupilot.py)

    # --- the supervisor and the workers ---------------------------------------------------
    WORKER_DIED = "worker_died", "worker process died: landing the vehicles of {groups}", True
    WORKER_DIED_UNREPORTED = ("worker_died_unreported", "worker process died before its final report (exit code "
                              "{code}): its vehicles' "
                              "figures are from its last status", True)
    WORKER_JOINED = "worker_joined", "joined from {host} (pid {pid}) for {groups}{clock}"
    WORKER_LOST = ("worker_lost", "worker on {host} lost (its session ended): {groups} left to the vehicles' "
                   "onboard failsafe "
                   "(level, descend, motors off)", True)
    TICK_OVERRUNS = "tick_overruns", "{text}", False, True      # bridge/daemon/workers.py Overruns
    LOG_FAILURE = "log_failure", "{text}", False, True        # the flight log could not be written
    FLIGHT_FAILED = "flight_failed", "{why}", False, True    # the scenario or a watchdog ended it (exit 1: ended_by)
    ESTOP_ALL = "estop_all", "emergency stop ({why}): every vehicle", True
    READMITTED = "readmitted", "groups {groups} readmitted by the operator"
    RADIO_COLLISIONS = ("radio_collisions", "radio collisions on channel {channel} (modules {modules}): {count} so far",
                        False, True)
    MOCAP = "mocap", "{what}: {text}", False, True      # the mocap node and its source (mocap/node.py kinds)

    # --- the operator's side --------------------------------------------------------------
    OPERATOR_REQUEST = "operator_request", "{request}: {result}"   # bridge/operator/audit.py
    FORCED_MOVE = "forced_move", "{conflict}: flown, as forced", False, True   # bridge/operator/deconfliction.py
    GCS_NOT_DONE = "gcs_not_done", "{command}: {vehicles} not {done} (answered FAILED)", False, True
    GCS_DROPPED = ("gcs_dropped", "{dropped} datagrams or commands dropped over the rate limits or unsigned "
                   "({total} in all{worst})",
                   False, True)


def repeats_suffix(repeats: int, since: float | None) -> str:
    """What a told event adds for the repeats counted since the last one told (RepeatFilter)."""
    return f" (and {repeats} more since t = {since:.1f} s)" if repeats else ""
