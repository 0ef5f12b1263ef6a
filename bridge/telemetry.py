"""What the bridge knows of each vehicle, from the vehicle's own telemetry.

Every byte a vehicle sends goes through its :class:`VehicleTelemetry`: pymavlink's
generated parser (one per vehicle, robust mode, so a malformed frame is counted and
dropped), loss counted from MAVLink sequence numbers, and the vehicle's firmware
state taken from its HEARTBEAT (``custom_mode``, the failsafe state of
``firmware_c``) and COMMAND_ACKs.  Nothing here is assumed from what was sent.
"""
from __future__ import annotations

import dataclasses

from pymavlink.dialects.v20 import common as mavlink

# firmware_c failsafe states, carried in HEARTBEAT.custom_mode
FW_STATES = ("disarmed", "armed", "flying", "failsafe", "terminated")


@dataclasses.dataclass
class VehicleTelemetry:
    sysid: int
    fw_state: str = "unknown"
    armed: bool = False
    last_frame: float | None = None
    battery_remaining: int = -1
    frames: int = 0
    lost: int = 0                            # from gaps in the vehicle's sequence numbers
    bad: int = 0                             # bytes or frames pymavlink could not parse
    acks: list = dataclasses.field(default_factory=list)   # (command, result, time)
    pending_arm: bool | None = None          # arm (True) or disarm (False) sent, not yet acknowledged
    _seq: int | None = None

    def __post_init__(self) -> None:
        self._parser = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self._parser.robust_parsing = True

    def feed(self, data: bytes, now: float) -> list:
        """Parse bytes from the vehicle; returns the frames (pymavlink messages) completed."""
        msgs = self._parser.parse_buffer(data) or []
        out = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad += 1
                continue
            if m.get_srcSystem() != self.sysid:
                self.bad += 1
                continue
            self._count_seq(m.get_seq())
            self.frames += 1
            self.last_frame = now
            self._apply(m, now)
            out.append(m)
        return out

    def _count_seq(self, seq: int) -> None:
        if self._seq is not None:
            gap = (seq - self._seq - 1) % 256
            if gap < 128:          # a larger jump is a reordering or a reboot, not loss
                self.lost += gap
        self._seq = seq

    def _apply(self, m, now: float) -> None:
        kind = m.get_type()
        if kind == "HEARTBEAT":
            self.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.fw_state = FW_STATES[m.custom_mode] if m.custom_mode < len(FW_STATES) else "unknown"
        elif kind == "SYS_STATUS":
            self.battery_remaining = m.battery_remaining
        elif kind == "COMMAND_ACK":
            self.acks.append((m.command, m.result, now))
            if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and m.result == mavlink.MAV_RESULT_ACCEPTED:
                if self.pending_arm is not None:   # the vehicle accepted what we asked for
                    self.armed = self.pending_arm
                    self.fw_state = "armed" if self.armed else "disarmed"
                    self.pending_arm = None

    def take_ack(self, command: int) -> int | None:
        """Result of the oldest unread COMMAND_ACK for ``command``, or None."""
        for k, (cmd, result, _) in enumerate(self.acks):
            if cmd == command:
                del self.acks[k]
                return result
        return None

    @property
    def loss_ratio(self) -> float:
        total = self.frames + self.lost
        return self.lost / total if total else 0.0
