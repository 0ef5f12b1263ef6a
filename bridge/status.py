"""Snapshots of a flight's state, for the dashboard, `ctl status` and replay.

Group nodes fill a :class:`GroupStatus` a few times a second (off the 100 Hz path);
the supervisor merges them into a :class:`FlightStatus`.  Plain data, picklable and
JSON-able (``as_dict``), so the same snapshot travels between processes, over the
command socket, and is rebuilt from a flight log by replay.
"""
from __future__ import annotations

import dataclasses
import math
import re

import numpy as np

from microswarm.bridge.events import EventKind
from microswarm.sightings import vehicle_set

MERGE_WINDOW = 0.5   # [s] one text from several vehicles within this of the first: one line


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
    overruns: int = 0                # the node's tick overruns so far (real time; bridge/daemon/workers.py Overruns)
    overrunning: bool = False        # the node is in a spell of overruns now (one less than Overruns.QUIET ago)


@dataclasses.dataclass
class StatusColumns:
    """The snapshot of one node's groups as per-vehicle columns (numpy arrays, one row a vehicle,
    in group order): what a worker sends to the supervisor a few times a second.  Pickled it is
    a few arrays, not hundreds of dataclasses; :meth:`groups` makes the :class:`GroupStatus`
    the dashboard and ``ctl status`` read, :meth:`states` each vehicle's phase.

    ``groups``: per group ``(name, first row, end row)`` and the group's own figures as the
    keyword arguments of :class:`GroupStatus` (formation errors, tick, CPU, t, latency, node,
    overruns).  NaN stands for None in the float columns (``pos`` row, ``error_m``,
    ``setpoint_age_ms``).  ``references``: row -> reference, of the rows whose reference is sent
    (all of them, or those changed since the last snapshot that got through: the reader keeps
    the others, :meth:`merge_references`)."""

    groups: list                  # [(name, start, end, {GroupStatus fields but name and vehicles})]
    sysid: np.ndarray             # (n,) int
    radio_module: list            # (n,) str
    channel: np.ndarray           # (n,) int
    state: list                   # (n,) Phase
    fw_state: list                # (n,) str
    pos: np.ndarray               # (n, 3) float, NaN rows: not seen yet
    error_m: np.ndarray           # (n,) float, NaN: None
    setpoint_hz: np.ndarray       # (n,) float
    telemetry_hz: np.ndarray      # (n,) float
    loss: np.ndarray              # (n,) float
    setpoint_age_ms: np.ndarray   # (n,) float, NaN: None
    battery: np.ndarray           # (n,) int
    link_lost: np.ndarray         # (n,) bool
    tracking_lost: np.ndarray     # (n,) bool
    references: dict              # row -> its reference (dict or None), the rows sent

    def stamped(self, **fields) -> "StatusColumns":
        """A copy whose groups carry ``fields`` too (a worker's overrun count and spell)."""
        return dataclasses.replace(self, groups=[(g, a, b, {**kw, **fields}) for g, a, b, kw in self.groups])

    def states(self) -> dict:
        """sysid -> phase of every vehicle."""
        return dict(zip(self.sysid.tolist(), self.state))

    def merge_references(self, known: list | None) -> list:
        """Every row's reference: those sent, the others from ``known`` (the last ones, by row)."""
        refs = list(known) if known is not None and len(known) == len(self.sysid) else [None] * len(self.sysid)
        for row, ref in self.references.items():
            refs[row] = ref
        return refs

    def group_status(self, references: list | None = None) -> list[GroupStatus]:
        """As :class:`GroupStatus` of each group; ``references``: every row's (default: those sent)."""
        refs = references if references is not None else self.merge_references(None)
        sysid, channel = self.sysid.tolist(), self.channel.tolist()
        pos = [None if not math.isfinite(p[0]) else tuple(p) for p in self.pos.tolist()]
        err = [None if not math.isfinite(e) else e for e in self.error_m.tolist()]
        age = [None if not math.isfinite(a) else a for a in self.setpoint_age_ms.tolist()]
        sp, tel, loss = self.setpoint_hz.tolist(), self.telemetry_hz.tolist(), self.loss.tolist()
        battery, link, track = self.battery.tolist(), self.link_lost.tolist(), self.tracking_lost.tolist()
        out = []
        for name, start, end, kw in self.groups:
            out.append(GroupStatus(name, [VehicleStatus(
                sysid[i], name, self.radio_module[i], channel[i], self.state[i], self.fw_state[i], pos[i], err[i],
                sp[i], tel[i], loss[i], age[i], battery[i], link[i], track[i], refs[i]) for i in range(start, end)],
                **kw))
        return out


@dataclasses.dataclass
class Event:
    t: float                          # flight time [s]
    source: str                       # "vehicle 3", "group g1", "supervisor"
    text: str                         # for people; behaviour is decided by the kind
    kind: EventKind = EventKind.NOTE

    def __post_init__(self) -> None:
        if not isinstance(self.kind, EventKind):      # from JSON (the wire, a manifest): its value
            self.kind = EventKind(self.kind)

    @classmethod
    def of(cls, t: float, source: str, kind: EventKind, **fields) -> "Event":
        """An event of ``kind``, its text the kind's template filled with ``fields``."""
        return cls(t, source, kind.text(**fields), kind)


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


def merge_vehicle_events(events: list[Event], total: int | None = None,
                         window: float = MERGE_WINDOW) -> list[tuple[Event, int]]:
    """Events for a person to read: the same text from several vehicles (sources "vehicle N")
    within ``window`` [s] of the first of them becomes one event at that first time, its
    source the set of them (:func:`~microswarm.sightings.vehicle_set`: "vehicles 1-37, 40-250",
    "all 250 vehicles" of ``total``).  Other events are kept as they are.  Returns
    ``(event, how many events it stands for)`` in the order of the first of each; ``events``
    in flight-time order.  Pure; for the dashboard and the flight's summary."""
    out: list[list] = []                 # [event, sysids or None, count]
    open_rows: dict[str, int] = {}       # text -> index in out of the row still taking vehicles
    for e in events:
        m = re.fullmatch(r"vehicle (\d+)", e.source)
        k = open_rows.get(e.text) if m else None
        if k is not None and e.t - out[k][0].t <= window:
            out[k][1].add(int(m.group(1)))
            out[k][2] += 1
            continue
        if m:
            open_rows[e.text] = len(out)
        out.append([e, {int(m.group(1))} if m else None, 1])
    return [(e if ids is None or len(ids) == 1 else Event(e.t, vehicle_set(ids, total), e.text, e.kind), count)
            for e, ids, count in out]
