"""The command schema: one JSON request line -> a validated request (docs/commands.md).

An incoming JSON object becomes the command dict the group nodes take
(``GroupNode.command``), or a request the server answers itself (``status``, ``ping``,
``shutdown``; ``plan`` is loaded here and becomes a ``trajectory`` command).  Every error
is one sentence that names the field and what is wrong (:class:`CommandError`).

What can be known here is checked: a position inside the room (when the room is given),
vehicles and groups that exist in this flight, finite numbers.  Whether a command
*applies* to a vehicle is its flight phase's (``bridge/phases.py``).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys

import numpy as np

from microswarm.bridge.commands import BY_NAME, MIN_FLIGHT_HEIGHT, Command, FollowTrajectory
from microswarm.bridge.control import reference as ref_mod
from microswarm.errors import ConfigError
from microswarm.trajectory import PiecewisePolynomial, sequence

NODE_COMMANDS = ("arm", "disarm", "takeoff", "land", "goto", "hold", "trajectory", "estop")
SERVER_REQUESTS = ("status", "ping", "shutdown", "plan", "readmit")
REQUESTS = NODE_COMMANDS + SERVER_REQUESTS

STATUS_EVENTS = 20           # events in a status reply unless the request asks for another number
START_TOLERANCE = 0.3        # [m] a trajectory must start this close to its vehicle's position
ROOM_CHECK_RATE = 50.0       # [Hz] a trajectory is sampled this often to check it stays in the room
SYSID_RANGE = (1, 250)
MAX_DISTANCE = 1000.0        # [m] any coordinate or offset of a command (no room is larger)
MIN_DURATION, MAX_DURATION = 0.01, 1e4   # [s] a move's or trajectory's duration (0 for a goto: a step)


class CommandError(ValueError):
    """A request the daemon refuses; the message is the reply's ``error`` text."""


@dataclasses.dataclass
class Request:
    """A validated request.  ``command`` is the typed node command (``bridge/commands.py``)
    for a node command, None for a request the server answers itself; ``args`` holds that
    request's fields."""

    kind: str
    command: Command | None
    id: object = None
    args: dict = dataclasses.field(default_factory=dict)


_FIELDS = {   # allowed fields besides "cmd", "target" and "id"
    "arm": (), "disarm": (), "hold": (), "estop": (), "ping": (), "shutdown": (),
    # "force": fly it even where it would bring two vehicles within the safety distance (an event says so)
    "takeoff": ("height", "duration", "force"),
    "land": ("duration", "force"),
    "goto": ("position", "offset", "duration", "force"),
    "trajectory": ("trajectory", "trajectories", "relative", "force"),
    "plan": ("path", "force"),
    "status": ("events",),
    "readmit": ("groups",),
}
_TARGETED = NODE_COMMANDS + ("plan",)


def parse_line(line: bytes | str) -> dict:
    """One request line -> its JSON object; raises CommandError for malformed JSON (also an
    integer too long to convert or nesting past the parser's depth) or anything but an object."""
    if isinstance(line, bytes):
        try:
            line = line.decode("utf-8")
        except UnicodeDecodeError:
            raise CommandError("request is not UTF-8 text") from None
    try:
        obj = json.loads(line)
    except json.JSONDecodeError as e:
        raise CommandError(f"malformed JSON: {e.msg} at column {e.colno}") from None
    except ValueError as e:      # an integer past sys.get_int_max_str_digits() (CVE-2020-10735's limit)
        why = (f"an integer longer than {sys.get_int_max_str_digits()} digits" if "digits" in str(e) else str(e))
        raise CommandError(f"malformed request: {why}") from None
    except RecursionError:       # json's C scanner stops at the recursion limit, ~1000 levels in: cheap
        raise CommandError("malformed request: JSON nested too deeply (the parser stops near "
                           f"{sys.getrecursionlimit()} levels)") from None
    if not isinstance(obj, dict):
        raise CommandError(f"a request is a JSON object, got {type(obj).__name__}")
    return obj


def validate_request(obj: dict, room_min=None, room_max=None, vehicles=None, groups=None) -> Request:
    """Check one request object and build what the daemon acts on.

    room_min, room_max: the room's corners, world ENU [m] (None: positions are only
    checked to be finite); vehicles: the system ids in this flight (None: not checked);
    groups: the flight's layout {group: [sysid, ...]} (None: not checked).  Raises CommandError with the reply text.
    A ``plan`` request is checked here (its path) but loaded by :func:`plan_command`.
    """
    rid = obj.get("id")
    if isinstance(rid, bool) or not isinstance(rid, (str, int, float, type(None))):
        raise CommandError("field 'id' must be a string or a number")
    kind = obj.get("cmd")
    if kind is None:
        raise CommandError(f"missing field 'cmd' (one of: {', '.join(REQUESTS)})")
    if not isinstance(kind, str) or kind not in REQUESTS:
        raise CommandError(f"unknown command {kind!r} (known: {', '.join(REQUESTS)})")
    allowed = set(_FIELDS[kind]) | {"cmd", "id"} | ({"target"} if kind in _TARGETED else set())
    extra = sorted(set(obj) - allowed)
    if extra:
        raise CommandError(f"{kind}: unknown field {extra[0]!r} (allowed: {', '.join(sorted(allowed - {'cmd', 'id'})) or 'none'})")
    room = None
    if room_min is not None and room_max is not None:
        room = (np.asarray(room_min, float), np.asarray(room_max, float))
    if kind not in _TARGETED:
        args = {}
        if kind == "status":
            args["events"] = _count(obj, "events", STATUS_EVENTS)
        if kind == "readmit":
            names = obj.get("groups")
            if (not isinstance(names, list) or not names or len(names) > 250
                    or not all(isinstance(g, str) and 0 < len(g) <= 64 for g in names)):
                raise CommandError("readmit: 'groups' must be a list of group names")
            if groups is not None and (unknown := [g for g in names if g not in groups]):
                raise CommandError(f"readmit: no group {unknown[0]!r} in this flight")
            args["groups"] = names
        return Request(kind, None, rid, args)
    cmd: dict = {"cmd": kind, "target": validate_target(obj.get("target", "all"), vehicles, groups)}
    force = obj.get("force", False)
    if not isinstance(force, bool):
        raise CommandError(f"{kind}: 'force' must be true or false")
    if kind == "takeoff":
        if "height" in obj:
            h = _number(obj, "height")
            if not h > 0:
                raise CommandError(f"takeoff: 'height' must be above the floor (> 0 m), got {h}")
            if room is not None and not room[0][2] < h <= room[1][2]:
                raise CommandError(f"takeoff: 'height' {h} m is outside the room "
                                   f"(z from {room[0][2]:g} to {room[1][2]:g} m)")
            cmd["height"] = h
        _duration(obj, cmd)
    elif kind == "land":
        _duration(obj, cmd)
    elif kind == "goto":
        has_p, has_o = obj.get("position") is not None, obj.get("offset") is not None
        if has_p == has_o:
            raise CommandError("goto: give exactly one of 'position' [x, y, z] or 'offset' [dx, dy, dz]")
        if has_p:
            p = _vec3(obj, "position")
            _inside(p, room, "goto: 'position'")
            if room is not None and p[2] < room[0][2] + MIN_FLIGHT_HEIGHT:     # the node would refuse it
                raise CommandError(f"goto: 'position' {fmt_vec(p)} is below {MIN_FLIGHT_HEIGHT:g} m above the floor "
                                   "(land to go down)")
            cmd["position"], cmd["offset"] = p, None
        else:
            cmd["position"], cmd["offset"] = None, _vec3(obj, "offset")
        cmd["duration"] = 0.0
        _duration(obj, cmd)
    elif kind == "trajectory":
        relative = obj.get("relative", True)
        if not isinstance(relative, bool):
            raise CommandError("trajectory: 'relative' must be true or false")
        has_one, has_many = "trajectory" in obj, "trajectories" in obj
        if has_one == has_many:
            raise CommandError("trajectory: give exactly one of 'trajectory' (for every target) "
                               "or 'trajectories' ({\"<sysid>\": trajectory, ...})")
        if has_one:
            tr = trajectory_from_json(obj["trajectory"], "trajectory")
            check_trajectory(tr, room, "trajectory")
            cmd["trajectory"] = tr
        else:
            many = obj["trajectories"]
            if not isinstance(many, dict) or not many:
                raise CommandError("trajectory: 'trajectories' must be a non-empty object {\"<sysid>\": trajectory}")
            trajs = {}
            for key, value in many.items():
                sysid = _sysid_key(key)
                if vehicles is not None and sysid not in vehicles:
                    raise CommandError(f"trajectory: no vehicle {sysid} in this flight")
                trajs[str(sysid)] = trajectory_from_json(value, f"trajectories.{key}")
                check_trajectory(trajs[str(sysid)], room, f"trajectories.{key}")
            if relative:
                trajs = common_start(trajs)
            cmd["trajectories"] = trajs
            # the nodes look up every targeted vehicle in "trajectories": target only those
            named = targeted_vehicles(cmd["target"], [int(k) for k in trajs], vehicles, groups)
            if not named:
                raise CommandError(f"trajectory: no vehicle of 'trajectories' is in target {json.dumps(obj.get('target', 'all'))}")
            cmd["target"] = {"vehicles": named}
        cmd["relative"] = relative
    elif kind == "plan":
        path = obj.get("path")
        if not isinstance(path, str) or not path:
            raise CommandError("plan: field 'path' must be the path of a PLAN.json")
        if not os.path.isabs(path):
            raise CommandError(f"plan: 'path' must be absolute (the daemon's directory is not yours): {path!r}")
        return Request(kind, None, rid, {"path": path, "target": cmd["target"], "force": force})
    return Request(kind, typed(cmd), rid, {"force": force})


def validate_target(target, vehicles=None, groups=None):
    """ "all" | {"group": name} | {"vehicles": [sysid, ...]} -> the same, checked."""
    if target == "all":
        return "all"
    if not isinstance(target, dict) or len(target) != 1 or not ({"group", "vehicles"} & set(target)):
        raise CommandError('bad target: must be "all", {"group": NAME} or {"vehicles": [SYSID, ...]}, '
                           f"got {json.dumps(target)}")
    if "group" in target:
        g = target["group"]
        if not isinstance(g, str) or not g:
            raise CommandError("bad target: 'group' must be a group name")
        if groups is not None and g not in groups:
            raise CommandError(f"bad target: no group {g!r} in this flight (groups: {', '.join(sorted(groups))})")
        return {"group": g}
    vs = target["vehicles"]
    if not isinstance(vs, list) or not vs:
        raise CommandError("bad target: 'vehicles' must be a non-empty list of system ids")
    out = []
    for s in vs:
        if not isinstance(s, int) or isinstance(s, bool) or not SYSID_RANGE[0] <= s <= SYSID_RANGE[1]:
            raise CommandError(f"bad target: vehicle {json.dumps(s)} is not a system id "
                               f"({SYSID_RANGE[0]}..{SYSID_RANGE[1]})")
        if vehicles is not None and s not in vehicles:
            raise CommandError(f"bad target: no vehicle {s} in this flight (vehicles: {_ids(vehicles)})")
        if s not in out:
            out.append(s)
    return {"vehicles": out}


def trajectory_from_json(doc, where: str = "trajectory") -> PiecewisePolynomial:
    """A trajectory in the layout of a PLAN.json vehicle: {"breaks": [S+1 times, s],
    "coeffs": {"x": [[D+1 per segment]], "y": ..., "z": ...} [m], "yaw_coeffs":
    [[...]] [rad] (optional)}, powers of (t - breaks[s]), highest first."""
    if not isinstance(doc, dict):
        raise CommandError(f"{where}: a trajectory is an object with 'breaks' and 'coeffs'")
    extra = sorted(set(doc) - {"breaks", "coeffs", "yaw_coeffs", "sysid"})
    if extra:
        raise CommandError(f"{where}: unknown field {extra[0]!r} (allowed: breaks, coeffs, yaw_coeffs)")
    try:
        breaks = np.asarray(doc["breaks"], float)
        c = doc["coeffs"]
        coeffs = np.stack([np.asarray(c[ax], float) for ax in "xyz"], axis=-1)
        yaw = np.asarray(doc["yaw_coeffs"], float) if doc.get("yaw_coeffs") is not None else None
        if not (np.all(np.isfinite(coeffs)) and (yaw is None or np.all(np.isfinite(yaw)))):
            raise ValueError("coefficients must be finite numbers")
        return PiecewisePolynomial(breaks, coeffs, yaw)
    except KeyError as e:
        raise CommandError(f"{where}: missing field {e.args[0]!r}") from None
    except (ValueError, TypeError) as e:
        raise CommandError(f"{where}: malformed trajectory: {e}") from None


def trajectory_to_json(tr: PiecewisePolynomial) -> dict:
    """The inverse of :func:`trajectory_from_json` (for clients and tests)."""
    return {"breaks": tr.breaks.tolist(),
            "coeffs": {ax: tr.coeffs[:, :, i].tolist() for i, ax in enumerate("xyz")},
            "yaw_coeffs": tr.coeffs[:, :, 3].tolist()}


def common_start(trajs: dict) -> dict:
    """Trajectories that all start at the earliest start: one starting later holds its
    start state until then.  The nodes shift each trajectory of a relative command to
    start now, so without this a team plan's time separation would be lost."""
    t0 = min(tr.t_start for tr in trajs.values())
    out = {}
    for key, tr in trajs.items():
        if tr.t_start > t0:
            s = tr.sample(tr.t_start)
            tr = sequence(ref_mod.hold(s.pos, float(s.yaw), t0=t0), tr)
        out[key] = tr
    return out


def plan_command(path: str, target, vehicles=None, groups_of=None, room_min=None, room_max=None,
                 separation: float | None = None) -> FollowTrajectory:
    """Load PLAN.json at path (the planner, ``microswarm.planner.plan``) into a
    "trajectory" command for the plan's vehicles that the target names.

    groups_of: {group: [sysid, ...]} of this flight (to resolve a group target).
    separation: see :func:`check_separation` (None: not checked).
    Raises CommandError (planner missing, unreadable or failed plan, vehicles not in
    this flight, a trajectory leaving the room, two vehicles too close)."""
    try:
        from microswarm.planner.plan import load_plan
        from microswarm.planner.errors import PlanError
    except ImportError as e:
        raise CommandError(f"plan: the planner is not available in this daemon ({e})") from None
    try:
        plan = load_plan(path)
        refs = plan.references()
    except ConfigError as e:
        raise CommandError(f"plan: {e}") from None
    except PlanError as e:
        raise CommandError(f"plan: {path}: refused, {e}") from None
    missing = sorted(s for s in refs if vehicles is not None and s not in vehicles)
    if missing:
        raise CommandError(f"plan: {path}: vehicle {missing[0]} is not in this flight (vehicles: {_ids(vehicles)})")
    named = targeted_vehicles(target, list(refs), vehicles, groups_of)
    if not named:
        raise CommandError(f"plan: {path}: no vehicle of the plan is in target {json.dumps(target)}")
    room = (np.asarray(room_min, float), np.asarray(room_max, float)) if room_min is not None and room_max is not None else None
    for s in named:
        check_trajectory(refs[s], room, f"plan: {path}: vehicle {s}")
    check_separation({s: refs[s] for s in named}, separation, f"plan: {path}")
    # common start over the whole plan, so that flying part of a team keeps its timing
    trajs = common_start({str(s): refs[s] for s in refs})
    return FollowTrajectory(target={"vehicles": named}, trajectories={s: trajs[str(s)] for s in named},
                            relative=True)


def typed(cmd: dict) -> Command:
    """A checked command dict ({"cmd": kind, "target": ..., fields}) as its typed value
    (``bridge/commands.py``): trajectories by integer system id, vectors as tuples."""
    fields = {k: v for k, v in cmd.items() if k != "cmd"}
    if fields.get("trajectories") is not None:
        fields["trajectories"] = {int(k): tr for k, tr in fields["trajectories"].items()}
    for key in ("position", "offset"):
        if fields.get(key) is not None:
            fields[key] = tuple(float(x) for x in fields[key])
    return BY_NAME[cmd["cmd"]](**fields)


def targeted_vehicles(target, sysids, vehicles, groups_of) -> list[int]:
    """The sysids (in their order) that the target names."""
    if target == "all":
        return list(sysids)
    if "vehicles" in target:
        return [s for s in sysids if s in target["vehicles"]]
    if not isinstance(groups_of, dict):
        raise CommandError("a group target needs the flight's groups, which are not known here")
    members = set(groups_of.get(target["group"], ()))
    return [s for s in sysids if s in members]


def _number(obj, key) -> float:
    x = obj[key]
    if not isinstance(x, (int, float)) or isinstance(x, bool) or not math.isfinite(x):
        raise CommandError(f"{obj['cmd']}: '{key}' must be a finite number, got {json.dumps(x)}")
    return float(x)


def _duration(obj, cmd) -> None:
    """A duration of 0 (a step, for goto) or between MIN_DURATION and MAX_DURATION [s]: a
    shorter move is a step the controller cannot follow, and 1e-300 s divides to infinity."""
    if "duration" in obj:
        d = _number(obj, "duration")
        if not (d == 0 or MIN_DURATION <= d <= MAX_DURATION):
            raise CommandError(f"{obj['cmd']}: 'duration' must be 0 or {MIN_DURATION:g} .. {MAX_DURATION:g} s, got {d:g}")
        cmd["duration"] = d


def _count(obj, key, default) -> int:
    x = obj.get(key, default)
    if not isinstance(x, int) or isinstance(x, bool) or x < 0:
        raise CommandError(f"{obj['cmd']}: '{key}' must be a whole number >= 0, got {json.dumps(x)}")
    return x


def _vec3(obj, key) -> list[float]:
    """3 finite numbers [m], each within MAX_DISTANCE (no room is larger; float32 packs them)."""
    v = obj[key]
    if (not isinstance(v, list) or len(v) != 3
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                       and abs(x) <= MAX_DISTANCE for x in v)):
        raise CommandError(f"{obj['cmd']}: '{key}' must be 3 finite numbers within ±{MAX_DISTANCE:g} m, "
                           f"got {json.dumps(v)}")
    return [float(x) for x in v]


def _inside(p, room, what) -> None:
    if room is None:
        return
    lo, hi = room
    if np.any(np.asarray(p) < lo) or np.any(np.asarray(p) > hi):
        raise CommandError(f"{what} {fmt_vec(p)} is outside the room {fmt_vec(lo)} .. {fmt_vec(hi)}")


def check_trajectory(tr, room, what) -> None:
    """Sample the trajectory at ROOM_CHECK_RATE and refuse it if any of its states is not
    finite or beyond MAX_DISTANCE (a huge coefficient overflows to inf, then NaN), or it
    leaves the room (when known)."""
    if not tr.duration <= MAX_DURATION:
        raise CommandError(f"{what} lasts {tr.duration:g} s, more than {MAX_DURATION:g} s")
    with np.errstate(all="ignore"):
        finite = bool(np.isfinite(tr.table).all())
    if not finite:
        raise CommandError(f"{what}: a coefficient is not finite, or so large that its derivatives overflow")
    n = max(2, int(math.ceil(tr.duration * ROOM_CHECK_RATE)) + 1)
    ts = np.linspace(tr.t_start, tr.t_end, n)
    with np.errstate(all="ignore"):
        s = tr.sample(ts)
        states = np.concatenate([s.pos, s.vel, s.acc, s.jerk, s.snap], axis=1)
    wild = ~np.isfinite(states).all(axis=1) | (np.abs(s.pos) > MAX_DISTANCE).any(axis=1)
    if wild.any():
        k = np.flatnonzero(wild)[0]
        raise CommandError(f"{what} is not a flyable trajectory at t = {ts[k]:.2f} s (its state there is not finite "
                           f"or beyond {MAX_DISTANCE:g} m)")
    if room is None:
        return
    pos = s.pos
    bad = np.flatnonzero(((pos < room[0]) | (pos > room[1])).any(axis=1))
    if len(bad):
        k = bad[0]
        raise CommandError(f"{what} leaves the room at t = {ts[k]:.2f} s, position {fmt_vec(pos[k])} "
                           f"(room {fmt_vec(room[0])} .. {fmt_vec(room[1])})")
    low = np.flatnonzero(pos[:, 2] < room[0][2] + MIN_FLIGHT_HEIGHT)
    if len(low):
        k = low[0]
        raise CommandError(f"{what} goes below {MIN_FLIGHT_HEIGHT:g} m above the floor at t = {ts[k]:.2f} s, "
                           f"position {fmt_vec(pos[k])} (land to go down)")


def check_separation(trajs: dict, distance: float | None, what: str) -> None:
    """Refuse trajectories flown together, {sysid: trajectory} on one clock, if two of
    their vehicles come within ``distance`` [m] of each other in x and in y at once (the
    horizontal box of eq. 15; pass the airframe's tip-to-tip span: rotors touching),
    sampled at ROOM_CHECK_RATE over their common span (a vehicle holds its start before
    its trajectory and its end after).  A plan's own check is not trusted: its file may
    say anything about itself."""
    if distance is None or len(trajs) < 2:
        return
    ids = sorted(trajs)
    t0 = min(trajs[s].t_start for s in ids)
    t1 = max(trajs[s].t_end for s in ids)
    ts = np.linspace(t0, t1, max(2, int(math.ceil((t1 - t0) * ROOM_CHECK_RATE)) + 1))
    xy = np.stack([np.asarray(trajs[s].sample(ts).pos)[:, :2] for s in ids])     # (n, m, 2)
    for i in range(len(ids) - 1):
        close = (np.abs(xy[i + 1:] - xy[i]) < distance).all(axis=2)               # (n - i - 1, m)
        if close.any():
            j, k = np.unravel_index(np.argmax(close), close.shape)
            a, b = ids[i], ids[i + 1 + j]
            raise CommandError(f"{what}: vehicles {a} and {b} come within {distance:g} m of each other at "
                               f"t = {ts[k]:.2f} s ({fmt_vec(trajs[a].sample(ts[k]).pos)} and "
                               f"{fmt_vec(trajs[b].sample(ts[k]).pos)}): their rotors would touch")


def _sysid_key(key) -> int:
    try:
        s = int(key)
    except ValueError:
        s = None
    if s is None or str(s) != key or not SYSID_RANGE[0] <= s <= SYSID_RANGE[1]:
        raise CommandError(f"trajectory: key {key!r} of 'trajectories' is not a system id "
                           f"({SYSID_RANGE[0]}..{SYSID_RANGE[1]})")
    return s


def fmt_vec(p) -> str:
    return "(" + ", ".join(f"{float(x):.2f}" for x in p) + ")"


def _ids(vehicles) -> str:
    vs = sorted(vehicles)
    return ", ".join(map(str, vs)) if len(vs) <= 12 else f"{vs[0]}..{vs[-1]} ({len(vs)})"


def jsonable(obj):
    """obj with numpy scalars and arrays as plain JSON values and non-finite floats as
    null (strict JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def encode(obj) -> bytes:
    """One reply or request line."""
    return json.dumps(jsonable(obj), allow_nan=False, separators=(",", ":")).encode() + b"\n"
