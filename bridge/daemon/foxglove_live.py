"""``fly --foxglove [PORT]``: the flight served live over Foxglove's WebSocket protocol (DESIGN.md).

The server runs in a process of its own (foxglove-sdk's, at nice ``NICE``), as the dashboard
does: the control loop's only cost is :meth:`FoxgloveLive.on_status`, a put on a bounded
queue that never blocks (a snapshot that finds it full is dropped and counted), five times a
second.  The poses it reads itself, from the pose bus in shared memory, as the ground-station
router does.  Topics and schemas are those of ``microswarm export --mcap``
(``bridge/logs/foxglove_scene.py``), fed from what the daemon has live:

- ``/vehicle<k>/pose`` and ``/scene``: the pose bus at ``POSE_HZ`` / SCENE_HZ of wall time;
  trails from the poses read here;
- ``/vehicle<k>/reference``: the reference the vehicle flies (its status's polynomial),
  evaluated at the pose's sample time;
- ``/vehicle<k>/state``: the daemon's phase and the firmware's state, each status;
- ``/vehicle<k>/telemetry``: the daemon's figures of the vehicle (``msg = "status"``: rates,
  loss, battery, setpoint age, position error), each status;
- ``/vehicle<k>/setpoint``: the setpoint rate and age, each status (the setpoints themselves
  stay in the workers; the MCAP export has every one);
- ``/events``: the flight's events as they come.

Log times are the wall clock's (what Foxglove shows live).
"""
from __future__ import annotations

import collections
import queue
import socket
import time

import numpy as np

from microswarm.errors import ConfigError

DEFAULT_PORT = 8765          # Foxglove's own default
POSE_HZ = 30.0               # [Hz] of wall time: poses read from the bus and sent
QUEUE_SNAPSHOTS = 8          # status snapshots waiting for the server at most (1.6 s of them)
NICE = 10                    # the server yields the CPU to the flight
READY_TIMEOUT = 15.0         # [s] for the server's interpreter to start and bind
STOP_TIMEOUT = 3.0           # [s] for the server to end after the flight
UNARMED = ("disarmed", "terminated", "failed")   # the daemon's phases of a vehicle whose motors cannot run


class FoxgloveLive:
    """The supervisor's handle on the live server: :meth:`start` (with the pose bus) before the
    flight, :meth:`on_status` at each status snapshot, :meth:`close` after.  ConfigError when the
    port cannot be bound (before anything flies)."""

    def __init__(self, port: int, sysids, room_min, room_max, host: str = "127.0.0.1"):
        if not 0 < port < 65536:
            raise ConfigError(None, "--foxglove", f"port {port}: must be 1..65535")
        probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise ConfigError(None, "--foxglove", f"cannot serve on {host}:{port}: {exc.strerror}") from None
        finally:
            probe.close()
        self.port, self.host = port, host
        self.sysids = list(sysids)
        self.room = (tuple(room_min), tuple(room_max))
        self.dropped = 0            # snapshots not handed over (the queue was full)
        self.sent = 0
        self._process = None
        self._queue = self._ready = None

    def start(self, bus, index: dict) -> "FoxgloveLive":
        """Start the server process on the pose bus; waits until it serves (READY_TIMEOUT)."""
        import multiprocessing as mp
        ctx = mp.get_context("spawn")              # a clean interpreter, whatever threads the daemon has
        self._queue = ctx.Queue(maxsize=QUEUE_SNAPSHOTS)
        self._ready = ctx.Event()
        self._process = ctx.Process(target=_server_main, name="microswarm-foxglove", daemon=True, args=(
            self._queue, self._ready, self.host, self.port, self.sysids, [index[s] for s in self.sysids],
            bus.name, bus.n, self.room))
        self._process.start()
        self._ready.wait(READY_TIMEOUT)
        return self

    def on_status(self, status) -> None:
        """The supervisor's snapshot (FlightStatus); never blocks."""
        if self._queue is None:
            return
        try:
            self._queue.put_nowait(status)
            self.sent += 1
        except queue.Full:
            self.dropped += 1

    def close(self) -> None:
        if self._process is None:
            return
        try:
            self._queue.put(None, timeout=STOP_TIMEOUT)
        except queue.Full:
            pass
        self._process.join(timeout=STOP_TIMEOUT)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=1.0)
        self._queue.close()
        self._process = None

    def summary(self) -> dict:
        return {"url": f"ws://{self.host}:{self.port}", "snapshots_sent": self.sent, "snapshots_dropped": self.dropped}


# --- the server's process --------------------------------------------------------------------
def _server_main(q, ready, host, port, sysids, indices, bus_name, n, room) -> None:
    import os
    try:
        os.nice(NICE)
    except OSError:
        pass
    import foxglove
    from microswarm.bridge.logs import foxglove_scene as fx
    from microswarm.mocap.pose_bus import PoseBus
    ctx = foxglove.Context()
    topics = fx.Topics(ctx, sysids)
    server = foxglove.start_server(name="microswarm", host=host, port=port, context=ctx)
    bus = PoseBus(n, name=bus_name)
    try:
        _Live(q, topics, sysids, indices, bus, room).run(ready)
    finally:
        bus.close()
        server.stop()


class _Live:
    def __init__(self, q, topics, sysids, indices, bus, room):
        from microswarm.bridge.logs import foxglove_scene as fx
        self.fx, self.q, self.topics, self.bus = fx, q, topics, bus
        self.sysids, self.indices, self.room = list(sysids), list(indices), room
        self.trails = {s: collections.deque(maxlen=int(fx.TRAIL_S * POSE_HZ)) for s in sysids}
        self.refs: dict = {}              # sysid -> (status reference dict, PiecewisePolynomial)
        self.states: dict = {}            # sysid -> the daemon's phase
        self.events_seen = 0

    def run(self, ready) -> None:
        fx = self.fx
        self.topics.room.log(fx.room_update(time.time(), *self.room))
        ready.set()
        period, scene_period = 1.0 / POSE_HZ, 1.0 / fx.SCENE_HZ
        next_pose = next_scene = next_room = time.monotonic()
        while True:
            now = time.monotonic()
            try:
                status = self.q.get(timeout=max(0.0, min(next_pose, next_scene) - now))
                if status is None:
                    return
                self._status(status)
            except queue.Empty:
                pass
            now = time.monotonic()
            if now >= next_pose:
                next_pose = now + period
                pose = self._poses()
                if now >= next_scene and pose is not None:
                    next_scene = now + scene_period
                    self.topics.scene.log(fx.vehicles_update(time.time(), self.sysids, *pose))
            if now >= next_room:              # a client that joins later gets the room too
                next_room = now + 2.0
                self.topics.room.log(fx.room_update(time.time(), *self.room))

    def _poses(self):
        fx = self.fx
        p = self.bus.read(self.indices)
        now = time.time()
        n = len(self.sysids)
        pos = np.where(p.valid[:, None], p.pos, np.nan)
        quat = np.where(p.valid[:, None], p.quat, np.nan)
        ref = np.full((n, 3), np.nan)
        for k, s in enumerate(self.sysids):
            if not p.valid[k]:
                continue
            self.trails[s].append(p.pos[k].copy())
            self.topics.pose[s].log(fx.pose_in_world(now, p.pos[k], p.quat[k]))
            if s in self.refs and np.isfinite(p.t_sample[k]):
                ref[k] = self.refs[s][1].sample(float(p.t_sample[k])).pos
                self.topics.reference[s].log(fx.pose_in_world(now, ref[k]))
        quat = np.where(np.isfinite(quat), quat, [1.0, 0.0, 0.0, 0.0])
        return pos, quat, ref, [np.array(self.trails[s]) for s in self.sysids], \
            [self.states.get(s) for s in self.sysids]

    def _status(self, status) -> None:
        from microswarm.bridge.control.reference import reference_from_status
        fx = self.fx
        now = time.time()
        for v in status.vehicles:
            s = v.sysid
            if s not in self.trails:
                continue
            self.states[s] = v.state
            if v.reference is not None and self.refs.get(s, (None,))[0] != v.reference:
                self.refs[s] = (v.reference, reference_from_status(v.reference))
            self.topics.state[s].log({"state": v.state, "firmware": v.fw_state,
                                      "armed": v.state not in UNARMED})
            self.topics.telemetry[s].log({"msg": "status", "t": status.t, "telemetry_hz": v.telemetry_hz,
                                          "loss": v.loss, "battery": v.battery, "link_lost": v.link_lost,
                                          "tracking_lost": v.tracking_lost,
                                          "error_cm": None if v.error_m is None else round(100 * v.error_m, 2)})
            self.topics.setpoint[s].log({"t": status.t, "setpoint_hz": v.setpoint_hz,
                                         "setpoint_age_ms": v.setpoint_age_ms})
        fresh = status.events_total - self.events_seen        # status.events holds the latest ones
        new = status.events[len(status.events) - fresh:] if 0 <= fresh <= len(status.events) else status.events
        self.events_seen = status.events_total
        for e in new:
            self.topics.events.log(fx.event_log(now, e.source, e.text))
