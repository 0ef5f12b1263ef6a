"""Scenario TOML files (DESIGN.md "Plans", extra keys in the README "Planning" section).

World ENU [m], times [s].  Every error names the file and the key (ConfigError).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from microswarm.errors import ConfigError, read_toml

from . import formations

TOP = {"duration", "room", "vehicle", "vehicles", "goals", "obstacles", "options", "groups",
       "regions", "formation", "team"}
OPTIONS = {"derivative": 4, "degree": 7, "segments": 4, "n_k": 5, "time_limit": 60.0, "gap": 0.01,
           "backend": "bnb", "solver": "auto", "max_refinements": 6, "check_rate": 200.0,
           "tolerance": 0.001, "margin": 0.02, "chords": "obstacles", "verbose": False}


@dataclasses.dataclass
class Vehicle:
    id: int
    start: np.ndarray
    goal: np.ndarray | None
    waypoints: list            # [(t, p (3,))]


@dataclasses.dataclass
class Group:
    name: str
    vehicles: list[int]
    offsets: np.ndarray        # (n, 3) [m] from the group centre
    start: np.ndarray
    goal: np.ndarray | None


@dataclasses.dataclass
class Scenario:
    file: str
    duration: float
    room: tuple
    prism: np.ndarray
    safety: float
    vehicles: list[Vehicle]
    goals: np.ndarray | None
    obstacles: list
    options: dict
    groups: list[Group]
    regions: list
    team: dict | None


def _vec(file, key, v, n=3) -> np.ndarray:
    try:
        a = np.asarray(v, float)
    except (TypeError, ValueError):
        raise ConfigError(file, key, f"expected {n} numbers, got {v!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ConfigError(file, key, f"expected {n} numbers, got {v!r}")
    return a


def _box(file, key, d):
    if not isinstance(d, dict) or set(d) != {"min", "max"}:
        raise ConfigError(file, key, "needs exactly min and max")
    lo, hi = _vec(file, f"{key}.min", d["min"]), _vec(file, f"{key}.max", d["max"])
    if np.any(lo >= hi):
        raise ConfigError(file, key, "min must be below max on every axis")
    return lo, hi


def _req(file, d, key, where):
    if key not in d:
        raise ConfigError(file, f"{where}{key}", "missing")
    return d[key]


def load_scenario(path) -> Scenario:
    """Parse and validate a scenario file; raises ConfigError(file, key, problem)."""
    file = str(path)
    doc = read_toml(file, "scenario")
    for k in doc:
        if k not in TOP:
            raise ConfigError(file, k, "unknown key")
    opts = dict(OPTIONS)
    for k, v in doc.get("options", {}).items():
        if k not in OPTIONS:
            raise ConfigError(file, f"options.{k}", "unknown option")
        if type(v) is not type(OPTIONS[k]) and not (isinstance(OPTIONS[k], float) and isinstance(v, int)):
            raise ConfigError(file, f"options.{k}", f"expected {type(OPTIONS[k]).__name__}, got {v!r}")
        opts[k] = v
    if not 1 <= opts["derivative"] <= 4:
        raise ConfigError(file, "options.derivative", "k_r must be 1..4")
    if opts["degree"] < 7:
        raise ConfigError(file, "options.degree", "must be >= 7")
    for k, allowed in (("chords", ("all", "obstacles", "none")), ("backend", ("bnb", "scip"))):
        if opts[k] not in allowed:
            raise ConfigError(file, f"options.{k}", f"must be one of {', '.join(allowed)}, got {opts[k]!r}")
    if opts["check_rate"] < 100:
        raise ConfigError(file, "options.check_rate", "must be >= 100 Hz")
    room = _box(file, "room", _req(file, doc, "room", ""))
    veh = _req(file, doc, "vehicle", "")
    prism = _vec(file, "vehicle.prism", _req(file, veh, "prism", "vehicle."))
    safety = float(_req(file, veh, "safety_distance", "vehicle."))
    team = doc.get("team")
    duration = float(doc["duration"]) if "duration" in doc else None
    if team is None and (duration is None or duration <= 0):
        raise ConfigError(file, "duration", "missing or not positive")
    vehicles = []
    for i, v in enumerate(doc.get("vehicles", [])):
        w = f"vehicles[{i}]."
        for k in v:
            if k not in {"id", "start", "goal", "waypoints"}:
                raise ConfigError(file, w + k, "unknown key")
        wps = []
        for j, wp in enumerate(v.get("waypoints", [])):
            t = float(_req(file, wp, "t", f"{w}waypoints[{j}]."))
            if not 0 < t < (duration or np.inf):
                raise ConfigError(file, f"{w}waypoints[{j}].t", "must lie strictly inside (0, duration)")
            wps.append((t, _vec(file, f"{w}waypoints[{j}].p", _req(file, wp, "p", f"{w}waypoints[{j}]."))))
        vehicles.append(Vehicle(int(_req(file, v, "id", w)), _vec(file, w + "start", _req(file, v, "start", w)),
                                _vec(file, w + "goal", v["goal"]) if "goal" in v else None, wps))
    groups = []
    for i, g in enumerate(doc.get("groups", [])):
        w = f"groups[{i}]."
        offs = np.asarray(_req(file, g, "offsets", w), float)
        ids = [int(x) for x in _req(file, g, "vehicles", w)]
        if offs.shape != (len(ids), 3):
            raise ConfigError(file, w + "offsets", "need one [dx, dy, dz] per vehicle")
        groups.append(Group(str(g.get("name", i)), ids, offs, _vec(file, w + "start", _req(file, g, "start", w)),
                            _vec(file, w + "goal", g["goal"]) if "goal" in g else None))
    goals = None
    if "goals" in doc:
        goals = np.asarray(_req(file, doc["goals"], "positions", "goals."), float)
        if goals.ndim != 2 or goals.shape[1] != 3:
            raise ConfigError(file, "goals.positions", "expected a list of [x, y, z]")
    if "formation" in doc:                   # vehicles and goals generated from two shapes
        f = doc["formation"]
        n = int(_req(file, f, "n", "formation."))
        pts = {}
        for end in ("start", "goal"):
            spec = dict(_req(file, f, end, "formation."))
            shape = spec.pop("shape", None)
            if shape not in formations.SHAPES:
                raise ConfigError(file, f"formation.{end}.shape", f"one of {sorted(formations.SHAPES)}")
            try:
                pts[end] = formations.SHAPES[shape](n, **spec)
            except (TypeError, ValueError) as e:
                raise ConfigError(file, f"formation.{end}", str(e)) from None
        vehicles += [Vehicle(len(vehicles) + i + 1, p, None, []) for i, p in enumerate(pts["start"])]
        goals = pts["goal"]
    ids = [v.id for v in vehicles] + [i for g in groups for i in g.vehicles]
    if len(set(ids)) != len(ids) or any(not 1 <= i <= 250 for i in ids):
        raise ConfigError(file, "vehicles", "ids must be unique system ids 1..250")
    if team is None and not ids:
        raise ConfigError(file, "vehicles", "no vehicles")
    unlabelled = [v for v in vehicles if v.goal is None] + [g for g in groups if g.goal is None]
    if unlabelled and goals is None:
        raise ConfigError(file, "goals", "vehicles without goal need [goals] positions")
    obstacles = [_box(file, f"obstacles[{i}]", o) for i, o in enumerate(doc.get("obstacles", []))]
    regions = [_box(file, f"regions[{i}]", r) for i, r in enumerate(doc.get("regions", []))]
    return Scenario(file, duration, room, prism, safety, vehicles, goals, obstacles, opts, groups,
                    regions, team)
