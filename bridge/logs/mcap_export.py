"""``microswarm export LOGDIR --mcap FILE``: a flight log as MCAP, for Foxglove (DESIGN.md).

Reads the log through its documented format (``bridge/logs/reader.py``) and writes one MCAP
file with foxglove-sdk, the topics of ``bridge/logs/foxglove_scene.py``.  Every message's log
time is its tlog record's time (the flight's clock, Unix); each channel holds one message per
frame of its kind in the tlog (``/scene`` excepted: SCENE_HZ of flight time), so Foxglove's
plots read what MAVLink tools read.  Obstacles are not in a flight log: ``--scenario
SCENARIO.toml`` draws a planner scenario's obstacles (and its room, when the log has none).

The file is written beside FILE and renamed onto it once whole; an existing FILE is replaced
only with ``--force``.
"""
from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

import numpy as np

from microswarm.bridge.logs import foxglove_scene as fx
from microswarm.bridge.logs.reader import (BASE_SYSTEM, MSG, FlightLogData, LogFormatError, message_name,
                                           parse_frames, read_log)
from microswarm.bridge.mavlink.boundary import quat_ned_frd_to_enu_flu
from microswarm.errors import ConfigError
from microswarm.onboard import ONBOARD

ARMED_FLAG = 128            # MAV_MODE_FLAG_SAFETY_ARMED in HEARTBEAT.base_mode
STALE_POSE_S = 0.5          # [s] a vehicle unseen this long is not drawn in /scene
TRAIL_HZ = 20.0             # [Hz] the poses of a trail


def _jsonable(v):
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, bytes):
        return v.split(b"\0", 1)[0].decode("utf-8", "replace")
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    return v


def _decoded(frames, idx) -> list[dict]:
    """Frames ``idx`` (one tlog's, any message ids) as {"msg", "seq", fields...} in file order."""
    out: list = [None] * len(idx)
    mids = frames.msgid[idx]
    for mid in np.unique(mids):
        rows = np.flatnonzero(mids == mid)
        name = message_name(mid)
        try:
            payload = frames.payloads(idx[rows], int(mid))
        except KeyError:                  # not in the common dialect: the frame is named, not decoded
            for r in rows:
                out[r] = {"msg": name, "seq": int(frames.seq[idx[r]])}
            continue
        fields = payload.dtype.names
        for r, values in zip(rows, payload.tolist()):
            d = {"msg": name, "seq": int(frames.seq[idx[r]])}
            d.update((f, _jsonable(list(v) if isinstance(v, tuple) else v)) for f, v in zip(fields, values))
            out[r] = d
    return out


def statustexts(frames) -> list[tuple[float, int, str]]:
    """(record time [Unix s], severity, text) of the bridge's STATUSTEXTs, chunks joined: frames
    of one non-zero ``id`` are one text in ``chunk_seq`` order (MAVLink 2); id 0 a text alone."""
    i = frames.select(MSG["STATUSTEXT"], BASE_SYSTEM)
    m = frames.payloads(i, MSG["STATUSTEXT"])
    out, open_ids = [], {}
    for t, sev, raw, tid, seq in zip(frames.t[i], m["severity"], m["text"], m["id"], m["chunk_seq"]):
        text = raw.split(b"\0", 1)[0].decode("utf-8", "replace")
        if tid == 0:
            out.append([float(t), int(sev), text])
            continue
        k = open_ids.get(int(tid))
        if k is None or seq == 0:
            open_ids[int(tid)] = len(out)
            out.append([float(t), int(sev), text])
        else:
            out[k][2] += text
    return [tuple(e) for e in out]


def _strip_prefix(sysid: int, text: str) -> str:
    prefix = f"v{sysid}: "
    return text[len(prefix):] if text.startswith(prefix) else text


def obstacles_of(scenario: str | None) -> tuple[list, tuple | None]:
    """A planner scenario's obstacles [(lo, hi)] and room (lo, hi) [m], or ([], None)."""
    if scenario is None:
        return [], None
    from microswarm.planner.scenario import load_scenario
    scn = load_scenario(scenario)
    return [(np.asarray(lo, float), np.asarray(hi, float)) for lo, hi in scn.obstacles], scn.room


def export_mcap(log_dir, path, *, obstacles=(), room=None, force: bool = False) -> dict:
    """Write the flight log in ``log_dir`` as MCAP at ``path``; returns {topic: messages}.  Blocks
    (a 16-vehicle, 30 s flight: a few seconds).  Raises ConfigError for a LOGDIR without a
    log, an existing ``path`` without ``force`` or a ``path`` that cannot be written."""
    import foxglove
    log = read_log(log_dir)
    if not (Path(log_dir) / "manifest.json").exists() and not log.vehicles:
        raise ConfigError(str(log_dir), "LOGDIR", "holds no flight log (no manifest.json, no vehicle-*.tlog)")
    if not any(v.records for v in log.vehicles.values()):
        raise ConfigError(str(log_dir), "LOGDIR", "no tlog holds a readable record: nothing to export")
    path = Path(path)
    if path.exists() and not force:
        raise ConfigError(str(path), "--mcap", "exists (use --force to replace it)")
    if not path.parent.is_dir():
        raise ConfigError(str(path), "--mcap", f"no directory {path.parent}")
    cfg_room = log.manifest.get("config", {}).get("room")
    if cfg_room is not None:
        room = (cfg_room["min"], cfg_room["max"])
    cfg_obstacles = log.manifest.get("config", {}).get("obstacles") or []
    obstacles = list(obstacles) + [(o["min"], o["max"]) for o in cfg_obstacles]
    tmp = path.with_name(f".{path.name}.part")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    ctx = foxglove.Context()
    try:
        writer = foxglove.open_mcap(tmp, context=ctx)
    except OSError as exc:
        raise ConfigError(str(path), "--mcap", f"cannot write there: {exc.strerror or exc}") from None
    try:
        topics = fx.Topics(ctx, list(log.vehicles))
        counts = _write(log, topics, room, obstacles)
        topics.close()
        writer.close()
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return counts


def _write(log: FlightLogData, topics: fx.Topics, room, obstacles) -> dict:
    """Every message, in log-time order over all channels (Foxglove reads such a file fastest)."""
    t0 = min((a[0] for v in log.vehicles.values() for a in (v.tm_t, v.mocap_rec_t, v.ref_t, v.sp_t) if len(a)),
             default=log.epoch)
    counts: dict = {}
    streams = []          # (times (n,), kind, sysid, per-message data)
    for s, v in log.vehicles.items():
        fr, _ = parse_frames(v.path.read_bytes()) if v.path is not None and v.path.exists() else (None, None)
        if fr is None:
            continue
        streams.append((v.mocap_rec_t, "pose", s, (v.mocap_pos, v.mocap_quat)))
        streams.append((v.ref_t, "reference", s, v.ref_pos))
        i = fr.select(MSG["SET_ATTITUDE_TARGET"], BASE_SYSTEM)
        sp = fr.payloads(i, MSG["SET_ATTITUDE_TARGET"])
        q = quat_ned_frd_to_enu_flu(sp["q"].astype(np.float64)) if len(i) else np.zeros((0, 4))
        streams.append((fr.t[i], "setpoint", s, (sp, q, fr.t[i] - log.epoch)))
        i = np.flatnonzero(fr.sysid == s)
        streams.append((fr.t[i], "telemetry", s, _decoded(fr, i)))
        i = fr.select(MSG["HEARTBEAT"], s)
        hb = fr.payloads(i, MSG["HEARTBEAT"])
        streams.append((fr.t[i], "state", s, hb))
        texts = statustexts(fr)
        streams.append((np.array([e[0] for e in texts]), "event", s, texts))
    end = max((a[-1] for a, *_ in streams if len(a)), default=t0)
    scene_t = np.arange(t0, end + 1e-9, 1.0 / fx.SCENE_HZ)
    streams.append((scene_t, "scene", 0, None))
    times = np.concatenate([np.asarray(a, float) for a, *_ in streams])
    which = np.concatenate([np.full(len(a), k) for k, (a, *_) in enumerate(streams)])
    within = np.concatenate([np.arange(len(a)) for a, *_ in streams])
    order = np.lexsort((within, which, times))
    topics.room.log(fx.room_update(t0, *room, obstacles) if room is not None else fx.room_update(t0, *_room_of(log),
                    obstacles), log_time=fx.ns(t0))
    counts["/room"] = 1
    scene = _SceneSampler(log)
    names = ONBOARD.state_names
    for k, j in zip(which[order].tolist(), within[order].tolist()):
        t_arr, kind, s, data = streams[k]
        t = float(t_arr[j])
        lt = fx.ns(t)
        if kind == "pose":
            topics.pose[s].log(fx.pose_in_world(t, data[0][j], data[1][j]), log_time=lt)
            topic = f"/vehicle{s}/pose"
        elif kind == "reference":
            topics.reference[s].log(fx.pose_in_world(t, data[j]), log_time=lt)
            topic = f"/vehicle{s}/reference"
        elif kind == "setpoint":
            sp, q, ft = data
            topics.setpoint[s].log({"t": round(float(ft[j]), 6), "q": [round(float(x), 7) for x in q[j]],
                                    "body_rates": [float(sp["body_roll_rate"][j]), float(sp["body_pitch_rate"][j]),
                                                   float(sp["body_yaw_rate"][j])],
                                    "thrust": float(sp["thrust"][j]), "type_mask": int(sp["type_mask"][j])},
                                   log_time=lt)
            topic = f"/vehicle{s}/setpoint"
        elif kind == "telemetry":
            topics.telemetry[s].log(data[j], log_time=lt)
            topic = f"/vehicle{s}/telemetry"
        elif kind == "state":
            code = int(data["custom_mode"][j])
            topics.state[s].log({"state": names[code] if 0 <= code < len(names) else f"state {code}",
                                 "armed": bool(data["base_mode"][j] & ARMED_FLAG),
                                 "system_status": int(data["system_status"][j])}, log_time=lt)
            topic = f"/vehicle{s}/state"
        elif kind == "event":
            _, sev, text = data[j]
            topics.events.log(fx.event_log(t, f"vehicle {s}", _strip_prefix(s, text), fx.log_level(sev)),
                              log_time=lt)
            topic = "/events"
        else:
            topics.scene.log(scene.at(t), log_time=lt)
            topic = "/scene"
        counts[topic] = counts.get(topic, 0) + 1
    return counts


def _room_of(log: FlightLogData) -> tuple:
    """The room from the poses when the manifest has none: their bounding box, 0.5 m around."""
    pts = np.concatenate([v.mocap_pos for v in log.vehicles.values() if len(v.mocap_pos)] or [np.zeros((1, 3))])
    return tuple(pts.min(axis=0) - 0.5), tuple(pts.max(axis=0) + 0.5)


class _SceneSampler:
    """The vehicles at a flight instant from the log: latest pose, reference and state at or before it."""

    def __init__(self, log: FlightLogData):
        self.vehicles = list(log.vehicles.values())
        self.sysids = list(log.vehicles)
        self.names = ONBOARD.state_names

    def at(self, t: float):
        n = len(self.vehicles)
        pos, quat, ref = np.full((n, 3), np.nan), np.tile([1.0, 0, 0, 0], (n, 1)), np.full((n, 3), np.nan)
        trails, states = [], []
        for k, v in enumerate(self.vehicles):
            j = np.searchsorted(v.mocap_rec_t, t, side="right") - 1
            trail = np.zeros((0, 3))
            if j >= 0 and t - v.mocap_rec_t[j] <= STALE_POSE_S:
                pos[k], quat[k] = v.mocap_pos[j], v.mocap_quat[j]
                a = np.searchsorted(v.mocap_rec_t, t - fx.TRAIL_S)
                step = max(1, int(round((j - a + 1) / (fx.TRAIL_S * TRAIL_HZ)))) if j >= a else 1
                trail = v.mocap_pos[a:j + 1][::-1][::step][::-1]
            trails.append(trail)
            r = np.searchsorted(v.ref_t, t, side="right") - 1
            if r >= 0 and t - v.ref_t[r] <= STALE_POSE_S:
                ref[k] = v.ref_pos[r]
            h = np.searchsorted(v.hb_t, t, side="right") - 1
            code = int(v.hb_state[h]) if h >= 0 else -1
            states.append(self.names[code] if 0 <= code < len(self.names) else None)
        return fx.vehicles_update(t, self.sysids, pos, quat, ref, trails, states)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("export", help="a recorded flight as MCAP, for Foxglove",
                              description="Write a flight log as one MCAP file with Foxglove's schemas: a 3D scene "
                              "(/room, /scene: the room, obstacles, each vehicle's pose, reference and trail), each "
                              "vehicle's pose, reference, setpoint, telemetry and state, and the events (/events). "
                              "Open it in Foxglove (Open local file) and add a 3D panel.",
                              epilog="example: microswarm export flights/20250101-120000 --mcap flight.mcap")
    p.add_argument("logdir", metavar="LOGDIR", help="flight log directory (manifest.json, vehicle-*.tlog)")
    p.add_argument("--mcap", required=True, metavar="FILE", help="the MCAP file to write")
    p.add_argument("--scenario", metavar="SCENARIO.toml", default=None,
                   help="draw this planner scenario's obstacles (a flight log holds none)")
    p.add_argument("--force", action="store_true", help="replace FILE if it exists")


def run(args) -> int:
    """``microswarm export``: 0 written; 2 usage error (no log, a newer format, FILE exists or
    cannot be written, a bad scenario); one line on stderr."""
    try:
        obstacles, room = obstacles_of(args.scenario)
        counts = export_mcap(args.logdir, args.mcap, obstacles=obstacles, room=room, force=args.force)
    except (LogFormatError, ConfigError) as exc:
        print(f"microswarm export: {exc}", file=sys.stderr)
        return 2
    size = Path(args.mcap).stat().st_size
    print(f"export: {args.mcap}: {sum(counts.values())} messages on {len(counts)} topics, {size / 1e6:.1f} MB")
    return 0
