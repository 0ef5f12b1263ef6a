"""A flight as Foxglove shows it: the topics, schemas and 3D scene shared by ``microswarm export
--mcap`` (``bridge/logs/mcap_export.py``) and ``fly --foxglove`` (``bridge/daemon/foxglove_live.py``).

Foxglove's well-known schemas (protobuf, from foxglove-sdk) where one fits, JSON with a JSON
schema for the MAVLink-shaped channels.  World frame ``world``: ENU, metres, z up, as the
flight code; each vehicle's frame ``vehicle<k>``: FLU.

Topics:

- ``/room`` SceneUpdate: the room's edges and the obstacles (boxes), once.
- ``/scene`` SceneUpdate, ``SCENE_HZ``: each vehicle as a box at its mocap pose (coloured by its
  state), its reference as a sphere, its trail (the last ``TRAIL_S`` of poses), its label.
- ``/vehicle<k>/pose`` PoseInFrame: each mocap sample the bridge used.
- ``/vehicle<k>/reference`` PoseInFrame: each control tick's reference position.
- ``/vehicle<k>/setpoint`` JSON: each SET_ATTITUDE_TARGET sent (attitude ENU/FLU, thrust).
- ``/vehicle<k>/telemetry`` JSON: each frame the vehicle sent (MAVLink fields as sent).
- ``/vehicle<k>/state`` JSON: each HEARTBEAT of the vehicle: the firmware state and armed flag.
- ``/events`` Log: the daemon's events (STATUSTEXT), named by vehicle.
"""
from __future__ import annotations

import numpy as np
from foxglove import Channel, Context
from foxglove.channels import LogChannel, PoseInFrameChannel, SceneUpdateChannel
from foxglove.messages import (Color, CubePrimitive, LinePrimitive, LinePrimitiveLineType, Log, LogLevel, Point3,
                               Pose, PoseInFrame, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive,
                               TextPrimitive, Timestamp, Vector3)

WORLD = "world"
SCENE_HZ = 10.0              # [Hz] of flight time: /scene updates
TRAIL_S = 3.0                # [s] of poses drawn behind each vehicle
VEHICLE_SIZE = (0.12, 0.12, 0.04)   # [m] the box drawn for a vehicle (the paper's 75 g vehicle spans ~0.12 m)
REFERENCE_DIAMETER = 0.05    # [m]
ROOM_COLOUR = Color(r=0.6, g=0.6, b=0.6, a=1.0)
OBSTACLE_COLOUR = Color(r=0.8, g=0.3, b=0.2, a=0.5)
REFERENCE_COLOUR = Color(r=0.2, g=0.8, b=0.2, a=0.8)
# vehicle box colour by state: flying green-blue, on the ground grey, failing red
STATE_COLOURS = {"flying": (0.1, 0.5, 0.9), "taking off": (0.3, 0.7, 0.9), "landing": (0.3, 0.7, 0.9),
                 "armed": (0.9, 0.7, 0.1), "disarmed": (0.5, 0.5, 0.5), "failsafe": (0.9, 0.1, 0.1),
                 "terminated": (0.9, 0.1, 0.1), "failed": (0.9, 0.1, 0.1)}
NO_POSE = (0.1, 0.5, 0.9)

SETPOINT_SCHEMA = {"type": "object", "title": "microswarm.Setpoint", "properties": {
    "t": {"type": "number", "description": "flight time of the control tick [s]"},
    "q": {"type": "array", "items": {"type": "number"}, "description": "desired attitude [w,x,y,z] body FLU -> ENU"},
    "body_rates": {"type": "array", "items": {"type": "number"}, "description": "FRD [rad/s] as sent"},
    "thrust": {"type": "number", "description": "collective thrust, 0..1"},
    "type_mask": {"type": "integer"}}}
TELEMETRY_SCHEMA = {"type": "object", "title": "microswarm.Telemetry", "properties": {
    "msg": {"type": "string", "description": "MAVLink message name"},
    "seq": {"type": "integer", "description": "MAVLink sequence number"}},
    "description": "one frame from the vehicle, its fields as sent (MAVLink NED/FRD); live: the daemon's "
                   "per-vehicle figures (msg = 'status')"}
STATE_SCHEMA = {"type": "object", "title": "microswarm.State", "properties": {
    "state": {"type": "string", "description": "the vehicle's firmware state (HEARTBEAT custom_mode); live: the "
              "daemon's phase"},
    "armed": {"type": "boolean"}}}


def timestamp(t_unix: float) -> Timestamp:
    sec = int(np.floor(t_unix))
    return Timestamp(sec, int(round((t_unix - sec) * 1e9)) % 1_000_000_000)


def ns(t_unix: float) -> int:
    """Unix time [s] as MCAP's log time [ns]."""
    return int(round(t_unix * 1e9))


def pose(p, q=(1.0, 0.0, 0.0, 0.0)) -> Pose:
    """A Pose from an ENU position [m] and a quaternion [w, x, y, z]."""
    return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3])))


def pose_in_world(t_unix: float, p, q=(1.0, 0.0, 0.0, 0.0)) -> PoseInFrame:
    return PoseInFrame(timestamp=timestamp(t_unix), frame_id=WORLD, pose=pose(p, q))


def log_level(severity: int) -> LogLevel:
    """MAVLink MAV_SEVERITY (0 emergency .. 7 debug) as Foxglove's log level."""
    if severity <= 2:
        return LogLevel.Fatal
    return {3: LogLevel.Error, 4: LogLevel.Warning, 5: LogLevel.Info, 6: LogLevel.Info}.get(severity, LogLevel.Debug)


def event_log(t_unix: float, source: str, text: str, level: LogLevel = LogLevel.Info) -> Log:
    return Log(timestamp=timestamp(t_unix), level=level, message=text, name=source)


def _box_edges(lo, hi) -> list[Point3]:
    """The 12 edges of an axis-aligned box as a LINE_LIST (24 points)."""
    c = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    pairs = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
    return [Point3(x=float(c[i][0]), y=float(c[i][1]), z=float(c[i][2])) for a, b in pairs for i in (a, b)]


def room_update(t_unix: float, room_min, room_max, obstacles=()) -> SceneUpdate:
    """The room's edges and the obstacles [(lo, hi)] ENU [m] as one SceneUpdate."""
    ts = timestamp(t_unix)
    entities = [SceneEntity(timestamp=ts, frame_id=WORLD, id="room", lines=[LinePrimitive(
        type=LinePrimitiveLineType.LineList, thickness=0.01, points=_box_edges(room_min, room_max),
        color=ROOM_COLOUR)])]
    for k, (lo, hi) in enumerate(obstacles):
        centre = (np.asarray(lo, float) + np.asarray(hi, float)) / 2
        size = np.asarray(hi, float) - np.asarray(lo, float)
        entities.append(SceneEntity(timestamp=ts, frame_id=WORLD, id=f"obstacle{k + 1}", cubes=[CubePrimitive(
            pose=pose(centre), size=Vector3(x=float(size[0]), y=float(size[1]), z=float(size[2])),
            color=OBSTACLE_COLOUR)]))
    return SceneUpdate(entities=entities)


def vehicles_update(t_unix: float, sysids, pos, quat, ref, trails, states) -> SceneUpdate:
    """The vehicles at one instant: ``pos`` (n, 3) ENU [m] (NaN: unseen), ``quat`` (n, 4)
    [w, x, y, z], ``ref`` (n, 3) (NaN: none), ``trails`` [(m, 3)], ``states`` [str or None]."""
    ts = timestamp(t_unix)
    out = []
    for k, s in enumerate(sysids):
        seen = bool(np.isfinite(pos[k]).all())
        r, g, b = STATE_COLOURS.get(states[k], NO_POSE) if states[k] else NO_POSE
        colour = Color(r=r, g=g, b=b, a=1.0)
        ent = {"cubes": [], "spheres": [], "lines": [], "texts": []}
        if seen:
            ent["cubes"].append(CubePrimitive(pose=pose(pos[k], quat[k]), color=colour, size=Vector3(
                x=VEHICLE_SIZE[0], y=VEHICLE_SIZE[1], z=VEHICLE_SIZE[2])))
            ent["texts"].append(TextPrimitive(pose=pose(pos[k] + np.array([0.0, 0.0, 0.08])), billboard=True,
                                              font_size=14.0, scale_invariant=True, color=colour, text=str(s)))
        if np.isfinite(ref[k]).all():
            d = REFERENCE_DIAMETER
            ent["spheres"].append(SpherePrimitive(pose=pose(ref[k]), size=Vector3(x=d, y=d, z=d),
                                                  color=REFERENCE_COLOUR))
        tr = trails[k]
        if len(tr) > 1:
            ent["lines"].append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.005,
                                              color=Color(r=r, g=g, b=b, a=0.6),
                                              points=[Point3(x=float(a), y=float(b_), z=float(c)) for a, b_, c in tr]))
        out.append(SceneEntity(timestamp=ts, frame_id=WORLD, id=f"vehicle{s}", **ent))
    return SceneUpdate(entities=out)


class Topics:
    """The flight's channels on one foxglove Context (an MCAP file's or a WebSocket server's)."""

    def __init__(self, context: Context, sysids):
        self.room = SceneUpdateChannel("/room", context=context)
        self.scene = SceneUpdateChannel("/scene", context=context)
        self.events = LogChannel("/events", context=context)
        self.pose, self.reference, self.setpoint, self.telemetry, self.state = {}, {}, {}, {}, {}
        for s in sysids:
            self.pose[s] = PoseInFrameChannel(f"/vehicle{s}/pose", context=context)
            self.reference[s] = PoseInFrameChannel(f"/vehicle{s}/reference", context=context)
            self.setpoint[s] = Channel(f"/vehicle{s}/setpoint", schema=SETPOINT_SCHEMA, context=context)
            self.telemetry[s] = Channel(f"/vehicle{s}/telemetry", schema=TELEMETRY_SCHEMA, context=context)
            self.state[s] = Channel(f"/vehicle{s}/state", schema=STATE_SCHEMA, context=context)

    def close(self) -> None:
        for ch in [self.room, self.scene, self.events, *self.pose.values(), *self.reference.values(),
                   *self.setpoint.values(), *self.telemetry.values(), *self.state.values()]:
            ch.close()
