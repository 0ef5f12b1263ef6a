"""The supervisor's side of groups flown by workers on other hosts (docs/network.md).

:class:`RemoteWorkers` holds the zenoh declarations of one flight: it publishes every pose
sample and command, answers workers' join and clock queries, and reads their status and
liveliness. A worker appears to the group host as a :class:`RemoteWorker` with the same
fields a local worker's handle has (``latest``, ``events``, ``final``, ``dead``).

Liveness: each worker holds a liveliness token and names its zenoh session's id at the
join. It is reported lost at the next tick after its last zenoh link goes (the process
killed: its TCP connection closed; the host unplugged: the link lease runs out) or its
token's deletion arrives, whichever comes first. The link comes first, and is the one to
trust: zenoh deletes a peer's tokens only once it has closed the peer's links, and closing
a TLS link first flushes what TLS still holds, which waits as long as TCP retries
(minutes) when the unplugged peer left the socket's send buffer full (zenoh issue #1886).
Its vehicles are left to their onboard failsafe (level and descend, then motors off): no
other host can reach their radios. A worker that joins for groups lost earlier in the
flight is refused until the operator readmits them (``ctl readmit GROUP``).

Threads: zenoh's callbacks only put into FIFO channels; everything is taken off them by
``poll`` on the supervisor's loop, so no lock guards the workers' state except the one
the join answer needs.
"""
from __future__ import annotations

import os
import socket
import threading
import time

from microswarm.bridge.network import wire
from microswarm.bridge.phases import Phase
from microswarm.bridge.events import EventKind as K
from microswarm.bridge.status import Event

JOIN_POLL = 0.05          # [s] between two looks at the joined workers while waiting
SUPERVISOR = "supervisor"  # the supervisor's own liveliness token: workers stop when it goes


def keys(prefix: str) -> dict[str, str]:
    """The key expressions of a flight under ``prefix`` (docs/network.md)."""
    return {"poses": f"{prefix}/poses", "commands": f"{prefix}/commands", "control": f"{prefix}/control",
            "status": f"{prefix}/status", "join": f"{prefix}/join", "clock": f"{prefix}/clock",
            "alive": f"{prefix}/alive"}


class RemoteGroupsMissing(RuntimeError):
    """The remote groups did not all join in time."""


class _Spec:
    """What the group host reads of a worker's spec: its group names and vehicles."""

    def __init__(self, groups: list[str], specs: list):
        self.groups, self.specs = groups, specs


class RemoteWorker:
    """One worker on another host, as the supervisor knows it."""

    def __init__(self, name: str, groups: list[str], specs: list, info: dict):
        self.name, self.spec = name, _Spec(groups, specs)
        self.host, self.pid = info.get("host", "?"), info.get("pid", 0)
        self.clock = info.get("clock", {})          # offset_ms, rtt_ms: measured by the worker at join
        self.latest = None                          # [GroupStatus] of its groups
        self.events: list[Event] = []
        self.final: dict | None = None
        self.dead = False
        self.alive_seen = False                     # its liveliness token has been seen
        self.zid = str(info["zid"]) if info.get("zid") else None    # its zenoh session's id


class RemoteWorkers:
    def __init__(self, session, prefix: str, groups: dict[str, list], clock, bus):
        self.session, self.k, self.clock, self.bus = session, keys(prefix), clock, bus
        self.wanted = dict(groups)                  # group -> [VehicleSpec], the remote groups
        self.workers: dict[str, RemoteWorker] = {}
        self.lost: dict[str, float] = {}            # group -> flight time its worker was lost
        self.events: list[Event] = []
        self.malformed = 0                          # messages that did not decode, dropped
        self._lock = threading.Lock()
        self._seq = 0
        self._t0 = clock.origin or 0.0             # the flight clock's monotonic origin (virtual: 0)
        import zenoh
        fifo = zenoh.handlers.FifoChannel
        self._put = zenoh.SampleKind.PUT
        # DROP: a sample never queues behind a slow link (the next one is 10 ms away); not
        # express, which lost 3..26 samples in 1000 here where batching lost none
        self._poses = session.declare_publisher(self.k["poses"], congestion_control=zenoh.CongestionControl.DROP)
        self._commands = session.declare_publisher(self.k["commands"], congestion_control=zenoh.CongestionControl.BLOCK,
                                                   reliability=zenoh.Reliability.RELIABLE)
        self._control = session.declare_publisher(self.k["control"], reliability=zenoh.Reliability.RELIABLE)
        self._status = session.declare_subscriber(f"{self.k['status']}/*", fifo(4096))
        self._alive = session.liveliness().declare_subscriber(f"{self.k['alive']}/*", fifo(256), history=True)
        self._join = session.declare_queryable(self.k["join"], self._on_join)
        self._clock_q = session.declare_queryable(self.k["clock"], self._on_clock)
        self._token = session.liveliness().declare_token(f"{self.k['alive']}/{SUPERVISOR}")
        self._links = session.info.declare_link_events_listener(fifo(256), history=True)
        self._link_count: dict[str, int] = {}       # peer zid -> its links up now

    # --- queries, answered on zenoh's threads ----------------------------------------------
    def _on_clock(self, query) -> None:
        query.reply(self.k["clock"], wire.encode_json({"t": self.clock.now()}))

    def _on_join(self, query) -> None:
        try:
            ask = wire.decode_json(query.payload.to_bytes() if query.payload is not None else b"")
            name, groups = str(ask["worker"]), [str(g) for g in ask["groups"]]
        except (wire.WireError, KeyError, TypeError):
            self.malformed += 1
            query.reply(self.k["join"], wire.encode_json({"admit": False, "why": "malformed join request"}))
            return
        with self._lock:
            why = self._refusal(name, groups)
            if why is None:
                specs = [v for g in groups for v in self.wanted[g]]
                self.workers[name] = RemoteWorker(name, groups, specs, ask)
        answer = {"admit": why is None, "why": why, "wall_epoch": self.clock.wall_epoch, "t": self.clock.now(),
                  "zid": str(self.session.info.zid())}
        query.reply(self.k["join"], wire.encode_json(answer))

    def _refusal(self, name: str, groups: list[str]) -> str | None:
        unknown = [g for g in groups if g not in self.wanted]
        if unknown:
            return (f"groups {', '.join(unknown)} are not remote groups of this flight "
                    f"(network.remote_groups: {', '.join(self.wanted) or 'none'})")
        if name in self.workers and not self.workers[name].dead:
            return f"a worker named {name} is already in the flight"
        taken = [g for g in groups for w in self.workers.values() if not w.dead and g in w.spec.groups]
        if taken:
            return f"groups {', '.join(taken)} are already flown by another worker"
        lost = [g for g in groups if g in self.lost]
        if lost:
            return (f"groups {', '.join(lost)} were lost in this flight; the operator readmits them with "
                    f"`microswarm ctl readmit {' '.join(lost)}`")
        return None

    # --- the supervisor's loop ----------------------------------------------------------------
    def wait_joined(self, timeout: float, progress=None) -> None:
        """Block until every remote group has a worker whose liveliness token is seen."""
        deadline = time.monotonic() + timeout
        while True:
            self.poll(self.clock.now())
            missing = self.missing()
            if not missing:
                return
            if time.monotonic() >= deadline:
                raise RemoteGroupsMissing(
                    f"remote groups {', '.join(missing)} did not join within {timeout:g} s: on their host, run "
                    f"`microswarm worker CONFIG --groups {','.join(missing)} --connect <this host's network.listen>`")
            if progress is not None:
                progress(missing)
            time.sleep(JOIN_POLL)

    def missing(self) -> list[str]:
        with self._lock:
            served = {g for w in self.workers.values() if w.alive_seen and not w.dead for g in w.spec.groups}
        return [g for g in self.wanted if g not in served]

    def publish_poses(self) -> None:
        """The pose bus as it is now (one sample for every vehicle), to every worker."""
        rows = self.bus.rows()
        rows[:, 15] -= self._t0                     # publication time: monotonic -> flight time
        self._seq += 1
        self._poses.put(wire.encode_poses(self._seq, self.clock.now(), rows))

    def send(self, commands) -> None:
        for c in commands:
            self._commands.put(wire.encode_json(wire.command_to_dict(c)))

    def poll(self, t: float) -> None:
        """Take what arrived: status, finals, liveliness changes."""
        while (sample := self._status.try_recv()) is not None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            try:
                msg = wire.decode_json(sample.payload.to_bytes())
                self._take(name, msg)
            except (wire.WireError, KeyError, TypeError, ValueError):
                self.malformed += 1
        while (sample := self._alive.try_recv()) is not None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            with self._lock:
                w = self.workers.get(name)
            if w is None:
                continue
            if sample.kind == self._put:
                if not w.alive_seen:
                    w.alive_seen = True
                    self.events.append(Event.of(t, f"worker {name}", K.WORKER_JOINED, host=w.host, pid=w.pid,
                                                groups=_groups_text(w.spec.groups), clock=_clock_text(w.clock)))
            elif not w.dead and w.final is None:
                self._lost(w, t)
        for zid in link_changes(self._links, self._link_count):
            for w in self.snapshot():
                if w.zid == zid and not w.dead and w.final is None:
                    self._lost(w, t)

    def _take(self, name: str, msg: dict) -> None:
        with self._lock:
            w = self.workers.get(name)
        if w is None or w.dead:
            return
        kind = msg["kind"]
        if kind == "status":
            groups, events = wire.status_from_dict(msg)
            w.latest = groups
            w.events += events
            w.clock = msg.get("clock", w.clock)
        elif kind == "final":
            final = msg["final"]
            final["vehicles"] = {int(s): v for s, v in final["vehicles"].items()}
            final["status"], _ = wire.status_from_dict({"groups": final["status"], "events": []})
            w.final = final
        elif kind == "error":
            w.final = {"error": msg["error"]}

    def _lost(self, w: RemoteWorker, t: float) -> None:
        w.dead = True
        for g in w.spec.groups:
            self.lost[g] = t
        self.events.append(Event.of(t, f"worker {w.name}", K.WORKER_LOST, host=w.host,
                                    groups=_groups_text(w.spec.groups)))

    def readmit(self, groups: list[str]) -> list[str]:
        """The operator lets a worker take these lost groups again; returns those readmitted."""
        with self._lock:
            back = [g for g in groups if self.lost.pop(g, None) is not None]
        return back

    def snapshot(self) -> list[RemoteWorker]:
        """The workers known so far (a copy: the join answer adds to them on zenoh's thread)."""
        with self._lock:
            return list(self.workers.values())

    def states(self) -> dict:
        out = {}
        for w in self.snapshot():
            if w.dead:
                out.update({v.sysid: Phase.FAILED for v in w.spec.specs})
            elif w.latest is not None:
                out.update({v.sysid: Phase(v.state) for g in w.latest for v in g.vehicles})
        return out

    def stop(self, timeout: float = 10.0) -> None:
        """Tell every worker the flight is over and wait (bounded) for their final reports."""
        self._control.put(wire.encode_json({"stop": True}))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll(self.clock.now())
            if all(w.dead or w.final is not None for w in self.snapshot()):
                break
            time.sleep(JOIN_POLL)

    def close(self) -> None:
        for d in (self._token, self._join, self._clock_q, self._status, self._alive, self._links, self._poses,
                  self._commands, self._control):
            try:
                d.undeclare()
            except Exception:   # noqa: BLE001 - the session may be closing already
                pass


def link_changes(listener, count: dict[str, int]) -> list[str]:
    """Take ``listener``'s link events into ``count`` ({peer zid: links up}); the zids
    whose last link just went."""
    import zenoh
    gone = []
    while (ev := listener.try_recv()) is not None:
        zid = str(ev.link.zid)
        if ev.kind == zenoh.SampleKind.PUT:
            count[zid] = count.get(zid, 0) + 1
        elif count.get(zid, 0) > 0:
            count[zid] -= 1
            if count[zid] == 0:
                gone.append(zid)
    return gone


def _groups_text(groups) -> str:
    return f"group{'s' if len(groups) > 1 else ''} {', '.join(groups)}"


def _clock_text(clock: dict) -> str:
    if not clock:
        return ""
    offset = f"clock offset {clock['offset_ms']:+.2f} ms, " if "offset_ms" in clock else ""
    return f" ({offset}round trip {clock.get('rtt_ms', 0.0):.2f} ms)"


def this_host() -> str:
    return f"{socket.gethostname()}"


def default_worker_name() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"
