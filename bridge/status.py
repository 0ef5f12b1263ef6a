"""Snapshots of a flight's state, for the dashboard, `ctl status` and replay.

Group nodes fill a :class:`GroupStatus` a few times a second (off the 100 Hz path);
the supervisor merges them into a :class:`FlightStatus`.  Plain data, picklable and
JSON-able (``as_dict``), so the same snapshot travels between processes, over the
command socket, and is rebuilt from a flight log by replay.
"""
from __future__ import annotations

import dataclasses


@dataclasses.dataclass
class VehicleStatus:
    sysid: int
    group: str
    radio_module: str
    channel: int
    state: str                       # disarmed, armed, taking off, flying, landing, failsafe, terminated, failed
    fw_state: str                    # the vehicle's own failsafe state from its HEARTBEAT
    pos: tuple[float, float, float] | None     # world ENU [m], from mocap; None before the first pose
    error_m: float | None            # |r - r_T| [m]
    setpoint_hz: float               # setpoints sent per second, over the last second
    telemetry_hz: float              # frames received per second, over the last second
    loss: float                      # telemetry loss ratio from MAVLink sequence numbers
    setpoint_age_ms: float | None    # age of the setpoint at its transmit slot [ms]
    battery: int                     # percent, -1 unknown
    link_lost: bool = False          # telemetry silent for 0.5 s
    tracking_lost: bool = False      # unseen by mocap for 100 ms
    # the reference it flies: {"t_set": flight time [s], "breaks": [...], "coeffs": [S][D+1][4]}
    # (x, y, z [m], yaw [rad]; bridge/operator/deconfliction.py reads it), None if not known
    reference: dict | None = None


@dataclasses.dataclass
class GroupStatus:
    name: str
    vehicles: list[VehicleStatus]
    formation_error_m: float | None  # |e_f|, eq. 10: mean position error of the group
    local_error_m: float | None      # max over vehicles of |e_lq| = |e_pq - e_f|, eq. 10
    tick_ms: float                   # median duration of this node's 100 Hz tick [ms]
    cpu_percent: float               # this node's CPU use
    t: float                         # flight time of the snapshot [s]
    latency_ms: dict = dataclasses.field(default_factory=dict)  # pose on the bus -> setpoint on the link: p50, p99
    node: str = ""                   # the node (worker) that hosts the group; tick_ms and cpu_percent are its


@dataclasses.dataclass
class Event:
    t: float                          # flight time [s]
    source: str                       # "vehicle 3", "group g1", "supervisor"
    text: str


@dataclasses.dataclass
class FlightStatus:
    t: float
    mocap_hz: float
    groups: list[GroupStatus]
    events: list[Event]               # in flight-time order; the daemon's carry the latest SNAPSHOT_EVENTS
    title: str = "microswarm"
    events_total: int | None = None   # events of the flight so far (None: len(events))

    def __post_init__(self) -> None:
        if self.events_total is None:
            self.events_total = len(self.events)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def vehicles(self) -> list[VehicleStatus]:
        return [v for g in self.groups for v in g.vehicles]
