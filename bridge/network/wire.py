"""What crosses hosts, as bytes: pose samples, commands, status, and the join and clock
exchanges (docs/network.md has the layouts and key expressions).

Nothing here is pickled: a peer on the network could make an unpickler run code. Poses
are one binary sample per mocap frame; everything else is JSON of the typed values of
``bridge/commands.py`` and ``bridge/status.py``. A decoder raises :class:`WireError` on
anything malformed; the receiver counts it and drops it.
"""
from __future__ import annotations

import dataclasses
import json
import math
import struct

import numpy as np

from microswarm.bridge.commands import BY_NAME, FollowTrajectory
from microswarm.bridge.status import Event, GroupStatus, VehicleStatus
from microswarm.mocap.pose_bus import SLOT
from microswarm.trajectory import PiecewisePolynomial

POSE_MAGIC = b"MSP1"
# magic, sample sequence number, supervisor flight time of publication [s], vehicles n
POSE_HEADER = struct.Struct("<4sIdI")
MAX_VEHICLES = 250


class WireError(ValueError):
    """A message that does not decode: counted and dropped by its receiver."""


# --- poses: the supervisor's pose bus, all slots, once per mocap frame ------------------

def encode_poses(seq: int, t_pub: float, rows: np.ndarray) -> bytes:
    """``rows``: (n, SLOT) float64 slots of the pose bus (column 15, the publication time,
    already in the supervisor's flight time)."""
    rows = np.ascontiguousarray(rows, dtype="<f8")
    return POSE_HEADER.pack(POSE_MAGIC, seq & 0xFFFFFFFF, t_pub, rows.shape[0]) + rows.tobytes()


def decode_poses(data: bytes, n: int) -> tuple[int, float, np.ndarray]:
    """(seq, t_pub, rows (n, SLOT)) of a pose sample for a flight of ``n`` vehicles."""
    if len(data) < POSE_HEADER.size:
        raise WireError(f"pose sample of {len(data)} bytes: shorter than its header")
    magic, seq, t_pub, count = POSE_HEADER.unpack_from(data)
    if magic != POSE_MAGIC:
        raise WireError(f"pose sample with magic {magic!r}")
    if count != n or len(data) != POSE_HEADER.size + 8 * SLOT * n:
        raise WireError(f"pose sample of {count} vehicles in {len(data)} bytes; this flight has {n}")
    if not math.isfinite(t_pub):
        raise WireError("pose sample with a non-finite time")
    rows = np.frombuffer(data, "<f8", offset=POSE_HEADER.size).reshape(n, SLOT).copy()
    return seq, t_pub, rows


# --- JSON messages -------------------------------------------------------------------------

def encode_json(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def decode_json(data: bytes) -> dict:
    try:
        obj = json.loads(bytes(data))
    except (ValueError, UnicodeDecodeError) as exc:
        raise WireError(f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise WireError("not a JSON object")
    return obj


def _trajectory(tr: PiecewisePolynomial) -> dict:
    return {"breaks": tr.breaks.tolist(), "coeffs": tr.coeffs[:, :, :3].tolist(), "yaw": tr.coeffs[:, :, 3].tolist()}


def _from_trajectory(d: dict) -> PiecewisePolynomial:
    return PiecewisePolynomial(d["breaks"], np.asarray(d["coeffs"], float), np.asarray(d["yaw"], float))


def command_to_dict(cmd) -> dict:
    """A typed command (bridge/commands.py) as JSON-able data."""
    out = {"cmd": cmd.kind.value}
    for f in dataclasses.fields(cmd):
        v = getattr(cmd, f.name)
        if isinstance(v, PiecewisePolynomial):
            v = _trajectory(v)
        elif f.name == "trajectories" and v is not None:
            v = {str(s): _trajectory(tr) for s, tr in v.items()}
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


def command_from_dict(d: dict):
    """The typed command of :func:`command_to_dict`'s output; WireError if it is not one."""
    try:
        cls = BY_NAME[d["cmd"]]
        kwargs = {k: v for k, v in d.items() if k != "cmd"}
        if cls is FollowTrajectory:
            if kwargs.get("trajectory") is not None:
                kwargs["trajectory"] = _from_trajectory(kwargs["trajectory"])
            if kwargs.get("trajectories") is not None:
                kwargs["trajectories"] = {int(s): _from_trajectory(t) for s, t in kwargs["trajectories"].items()}
        for name in ("position", "offset"):
            if kwargs.get(name) is not None:
                kwargs[name] = tuple(float(x) for x in kwargs[name])
        return cls(**kwargs)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        raise WireError(f"not a command: {exc!r}") from None


def status_to_dict(groups: list[GroupStatus], events: list[Event]) -> dict:
    return {"groups": [dataclasses.asdict(g) for g in groups], "events": [dataclasses.asdict(e) for e in events]}


def status_from_dict(d: dict) -> tuple[list[GroupStatus], list[Event]]:
    try:
        groups = []
        for g in d["groups"]:
            vehicles = [VehicleStatus(**{**v, "pos": tuple(v["pos"]) if v["pos"] is not None else None})
                        for v in g["vehicles"]]
            groups.append(GroupStatus(**{**g, "vehicles": vehicles}))
        return groups, [Event(**e) for e in d["events"]]
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        raise WireError(f"not a status: {exc!r}") from None
