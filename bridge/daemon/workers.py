"""Group nodes in a pool of worker processes (paper 6.1: a control node per group, hosted).

The groups are shared out over a bounded pool of workers (:func:`assign_workers`, by
default one per CPU the daemon may use); each worker is one OS process that hosts
one :class:`~microswarm.bridge.daemon.group_node.GroupNode` over all of its groups, so a
tick is one batched pass (one controller call, one codec call, one log write) for
all of them.  A worker builds its own radio links (UDP to the vehicles: real
sockets), attaches to the pose bus in shared memory by name and writes the tlogs of
its own vehicles (behind the tick, in a writer thread).  The supervisor talks to it
through a command queue and a status queue, both off the 100 Hz path.

Time: a worker ticks when the supervisor tells it that new poses are on the bus
(event ``go``), so a pose is turned into a setpoint as soon as it is published (the
mocap-to-setpoint latency is the worker's own compute, not a wait for its next
period).  In real time a worker that hears nothing for 1.5 periods ticks on the
clock anyway, so its failsafes still run without mocap; a tick that starts more
than one period after the previous one is counted as an overrun.  In virtual time
(``--fast``) the supervisor also waits for ``done`` after each tick: lockstep.  A
worker that stops answering is found dead by its process state, not by waiting
forever; the supervisor then lands its vehicles.

Statuses and commands travel over :class:`Channel`, a Unix SOCK_SEQPACKET pair: the kernel
delivers each packet whole or not at all, a message larger than a packet is cut into
numbered chunks, and neither end ever blocks on the other (a reader takes what has arrived;
a writer that finds the buffer full drops that message, counted).  A worker that died in
the middle of a large status leaves chunks that are never completed: they are dropped, and
nothing waits for the rest.  (A multiprocessing.Queue's reader blocks forever on a message
its writer died writing: `fly --sim 250` never ended.)
"""
from __future__ import annotations

import ctypes
import dataclasses
import math
import multiprocessing as mp
import os
import pickle
import signal
import select
import socket
import struct
import time
import traceback

from microswarm import scheduling
from microswarm.bridge.daemon.group_node import GroupNode, latency_percentiles
from microswarm.bridge.links.udp import UdpLink, UdpLinkView
from microswarm.bridge.daemon.radio import RadioModule
from microswarm.bridge.events import EventKind as K
from microswarm.bridge.status import Event, StatusColumns
from microswarm.clock import RealClock, VirtualClock

STATUS_PERIOD = 0.2     # [s] flight time between status snapshots sent to the supervisor
STEP_TIMEOUT = 5.0      # [s] wall time a lockstep node may take for one tick before it is presumed dead
FLUSH_TIMEOUT = 2.0     # [s] a node's last report may take to reach the supervisor before the node exits
STOP_DEADLINE = 3.0     # [s] the workers' own ending at the flight's end; then they are terminated, then killed
CHUNK = 48 << 10        # [bytes] largest packet of a Channel (a message is cut into chunks of this)
CHANNEL_BUFFER = 4 << 20  # [bytes] kernel buffer asked for each way (root may exceed net.core.wmem_max)
FAULT_ENV = "MICROSWARM_FAULT"   # tests: "die-mid-status" / "die-mid-final": a worker sends the first chunk of a
                                 # status (at t >= 1 s) / of its final report, then dies (SIGKILL in mid-write);
                                 # "spin": at t >= 1 s a worker loops for good without blocking (a stuck worker)
_HEADER = struct.Struct("<IHH")  # message number, chunk index, chunk count


class Channel:
    """One direction of messages between two processes, over a Unix SOCK_SEQPACKET pair
    made before the fork: :meth:`put` on one side, :meth:`take` on the other.  Neither
    blocks for longer than asked: ``put`` drops a message the buffer has no room for (and
    says so), ``take`` returns the whole messages that have arrived and keeps incomplete
    ones only until a later message completes (a writer that died mid-message)."""

    def __init__(self) -> None:
        self._rx, self._tx = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        for sock, opt, force in ((self._tx, socket.SO_SNDBUF, 32), (self._rx, socket.SO_RCVBUF, 33)):
            for option in (force, opt):              # SO_SNDBUFFORCE / SO_RCVBUFFORCE, then the plain ones
                try:
                    sock.setsockopt(socket.SOL_SOCKET, option, CHANNEL_BUFFER)
                    break
                except OSError:
                    continue
        self._rx.setblocking(False)
        self._next = 0
        self._parts: dict[int, list] = {}
        self.dropped = 0                 # messages put could not send whole
        self.chunk = CHUNK

    # the writer's side
    def put(self, obj, timeout: float = 0.0, die_mid: bool = False) -> bool:
        """Send ``obj`` (pickled); wait at most ``timeout`` [s] for buffer room.  False if it
        could not be sent whole (the reader then drops the chunks that came).  ``die_mid``
        (fault injection, tests): the process dies once the first of several chunks is out."""
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        n = max(1, -(-len(data) // self.chunk))
        number, self._next = self._next, (self._next + 1) & 0xFFFFFFFF
        deadline = time.monotonic() + timeout
        for k in range(n):
            packet = _HEADER.pack(number, k, n) + data[k * self.chunk:(k + 1) * self.chunk]
            while True:
                try:
                    self._tx.send(packet, socket.MSG_DONTWAIT)
                    break
                except (BlockingIOError, InterruptedError):
                    left = deadline - time.monotonic()
                    if left <= 0 or not select.select([], [self._tx], [], left)[1]:
                        self.dropped += 1
                        return False
                except OSError:                      # the reader is gone
                    self.dropped += 1
                    return False
            if die_mid and k == 0 and n > 1:
                os.kill(os.getpid(), signal.SIGKILL)  # fault injection: dead in the middle of a message
        return True

    # the reader's side
    def take(self, limit: int = 64) -> list:
        """The whole messages that have arrived (at most ``limit``), oldest first; never blocks."""
        out = []
        while len(out) < limit:
            try:
                packet = self._rx.recv(self.chunk + _HEADER.size + 64, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if len(packet) < _HEADER.size:
                break                                # end of stream (the writer closed)
            number, k, n = _HEADER.unpack_from(packet)
            if n == 1:
                parts = [packet[_HEADER.size:]]
            else:
                parts = self._parts.get(number)
                if k == 0 or parts is None or len(parts) != n:   # a message begins (again: its number reused)
                    parts = self._parts[number] = [None] * n
                if k >= n:
                    continue
                parts[k] = packet[_HEADER.size:]
                if any(p is None for p in parts):
                    continue
                del self._parts[number]
            for older in [m for m in self._parts if m != number]:
                del self._parts[older]               # never to be completed: its writer moved on, or died
            try:
                out.append(pickle.loads(b"".join(parts)))
            except Exception:                        # noqa: BLE001 - a torn message is dropped, not a crash
                continue
        return out

    def wait(self, timeout: float) -> bool:
        """Whether something can be taken within ``timeout`` [s]."""
        return bool(select.select([self._rx], [], [], max(0.0, timeout))[0])

    def writer_side(self) -> None:
        """In the writing process: let go of the reading end."""
        self._rx.close()

    def reader_side(self) -> None:
        """In the reading process: let go of the writing end."""
        self._tx.close()

    def close(self) -> None:
        for sock in (self._rx, self._tx):
            try:
                sock.close()
            except OSError:
                pass


def assign_workers(groups: dict[str, list], workers: int) -> list[list[str]]:
    """Share the groups out over at most ``workers`` workers, balancing vehicles per worker
    (largest group first onto the least loaded worker; groups keep their layout order
    within a worker).  Returns the group names of each worker, none empty."""
    workers = max(1, min(int(workers), len(groups)))
    load, share = [0] * workers, [[] for _ in range(workers)]
    order = {g: k for k, g in enumerate(groups)}
    for g in sorted(groups, key=lambda g: (-len(groups[g]), order[g])):
        w = min(range(workers), key=lambda k: (load[k], k))
        share[w].append(g)
        load[w] += len(groups[g])
    return [sorted(names, key=order.get) for names in share if names]


def default_workers(cpus=None) -> int:
    """One worker per CPU the daemon may use (its affinity mask), at least one."""
    try:
        return max(1, len(cpus) if cpus else len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


@dataclasses.dataclass
class NodeSpec:
    """Everything a worker process needs, picklable."""

    name: str
    specs: list                       # VehicleSpec of the vehicles of every group the worker hosts
    settings: object                  # NodeSettings
    airframe: object
    gains: object
    bus: object                       # PoseBus (re-attached by name in the child)
    bus_index: list
    udp: dict                         # radio module -> {channel: (host, port)}
    timing: object                    # RadioTiming
    log: object                       # sysids -> the log sink of these vehicles (a FlightLog), or None
    virtual: bool
    t0_monotonic: float               # RealClock origin, shared by every process
    wall_epoch: float                 # Unix time of flight time 0 (log timestamps)
    groups: list = dataclasses.field(default_factory=list)   # the group names it hosts
    cpus: list = dataclasses.field(default_factory=list)     # CPU affinity ([] : inherited)
    realtime: bool = False            # SCHED_RR where permitted (else the nice value)
    nice: int = 0


class Wakeup:
    """A one-way wake-up between processes on a Linux eventfd (inherited across fork).

    ``set`` never blocks and never fails for a peer that died: it adds to the counter.
    ``wait(timeout)`` sleeps in poll(2) until set, takes the wake-up and says whether there
    was one.  (multiprocessing.Event is a condition variable: its ``set`` waits for every
    sleeper to acknowledge, so a worker killed while waiting would hang the supervisor.)"""

    def __init__(self) -> None:
        self.fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self._poller = None               # made in the waiting process, on its first wait

    def set(self) -> None:
        try:
            os.eventfd_write(self.fd, 1)
        except BlockingIOError:          # the counter is full: it is set already
            pass

    def _poll(self, timeout_ms: float) -> bool:
        poller = self._poller
        if poller is None:
            poller = self._poller = select.poll()
            poller.register(self.fd, select.POLLIN)
        return bool(poller.poll(timeout_ms))

    def wait(self, timeout: float) -> bool:
        if not self._poll(max(0.0, timeout) * 1e3):
            return False
        try:
            os.eventfd_read(self.fd)
        except BlockingIOError:          # taken by a concurrent reader
            return False
        return True

    def is_set(self) -> bool:
        """Set and not yet taken (the next ``wait`` returns at once); never blocks."""
        return self._poll(0)

    def close(self) -> None:
        """Release the eventfd (idempotent; set and wait must not follow)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd, self._poller = -1, None


class NodeHandle:
    """The supervisor's side of one node process."""

    def __init__(self, spec: NodeSpec, ctx):
        self.spec, self.name = spec, spec.name
        self.commands = Channel()          # supervisor -> worker
        self.status = Channel()            # worker -> supervisor
        self.go = Wakeup()                 # supervisor -> worker: new poses are on the bus
        self.done = Wakeup()               # worker -> supervisor: lockstep tick done (virtual time)
        self.stop = ctx.Value(ctypes.c_bool, False, lock=False)   # set, then go: end the run
        self.process = ctx.Process(target=node_main, name=f"microswarm-node-{spec.name}",
                                   args=(spec, self.commands, self.status, self.go, self.done, self.stop),
                                   daemon=True)
        self.columns: StatusColumns | None = None   # the latest status of its groups, as sent
        self._references: list | None = None        # every row's reference, the latest of each
        self._latest = None           # [GroupStatus] made from columns (on first read after each)
        self._states = None           # sysid -> phase, from columns (likewise)
        self.arrivals = 0             # statuses taken so far (what the caches above are of)
        self.events: list = []        # the node's events so far
        self.final = None             # the node's summary when it ended
        self.dead = False
        self.scheduling = None        # what the worker's CPU affinity and scheduling are

    def started(self) -> None:
        """In the supervisor, once the process runs: let go of the worker's ends."""
        self.commands.writer_side()
        self.status.reader_side()

    @property
    def latest(self):
        """The latest [GroupStatus] of its groups (None before the first), made once per arrival."""
        if self._latest is None and self.columns is not None:
            self._latest = self.columns.group_status(self._references)
        return self._latest

    def states(self) -> dict:
        """sysid -> phase of its vehicles in the latest status ({} before the first), once per arrival."""
        if self._states is None:
            self._states = self.columns.states() if self.columns is not None else {}
        return self._states

    def drain_status(self) -> None:
        """Take what the worker has sent; never blocks (a worker that died mid-message leaves
        an incomplete one, dropped)."""
        for kind, payload in self.status.take():
            if kind == "status":
                self.columns, events = payload
                self._references = self.columns.merge_references(self._references)
                self._latest = self._states = None
                self.arrivals += 1
                self.events += events
            elif kind == "final":
                self.final = payload
            elif kind == "error":
                self.final = {"error": payload}
            elif kind == "ready":
                self.scheduling = payload


def _clock(spec: NodeSpec):
    if spec.virtual:
        clock = VirtualClock()
    else:
        clock = RealClock(origin=spec.t0_monotonic)   # one origin for every process
    clock.wall_epoch = spec.wall_epoch
    return clock


def _udp_links(clock, spec: NodeSpec) -> dict:
    """The worker's links: one UdpLink over every channel of its modules (one poll a tick for
    all), a view of it per module; a link per module if two modules share a channel."""
    channels = [ch for eps in spec.udp.values() for ch in eps]
    if len(set(channels)) != len(channels):
        return {name: UdpLink(clock, eps, name=name) for name, eps in spec.udp.items()}
    shared = UdpLink(clock, {ch: ep for eps in spec.udp.values() for ch, ep in eps.items()}, name=f"udp-{spec.name}")
    return {name: UdpLinkView(shared, list(eps), name=name) for name, eps in spec.udp.items()}


class TickGate:
    """When a real-time worker ticks: on each wake-up (its poses are on the bus), and on its
    clock when none came for 1.5 periods (the vehicles keep their setpoints and failsafes).
    A wake-up within half a period of such a clock tick (the late poses) is passed over: the
    next one takes them.  Two ticks then would put two setpoints on a vehicle's channel in one
    radio frame, and load a late worker twice.  Never while commands wait: an emergency stop
    waits for no tick.  Times are time.monotonic() [s]."""

    def __init__(self, period: float):
        self.period = period
        self._clock_tick = -math.inf      # the last tick made on the clock

    def admit(self, woke: bool, now: float, commands_waiting) -> bool:
        """Tick now?  ``woke``: a wake-up came (else the wait timed out); ``commands_waiting(0.0)``
        says whether commands wait (asked only for a wake-up that would be passed over)."""
        if not woke:
            self._clock_tick = now
            return True
        return now - self._clock_tick >= 0.5 * self.period or commands_waiting(0.0)


class Overruns:
    """Counts a real-time worker's tick overruns: a tick whose compute took longer than the
    control period, or that began more than two periods after the one before (the worker
    was not woken or not scheduled in time).  Reported as spells, two events each: when
    overruns begin, and when none has come for ``QUIET`` [s] (or the flight ends) with the
    spell's count, length and worst.  The count so far goes into every status (:meth:`stamp`).
    Times are wall times [s] on one monotonic clock."""

    QUIET = 2.0   # [s] without an overrun: the spell has ended

    def __init__(self, period: float):
        self.period = period
        self.count = 0                 # overruns of the whole run
        self.worst_ms = 0.0            # the worst of them [ms]
        self.spells = 0
        self._last_start: float | None = None
        self._spell: dict | None = None    # the open spell: first, last [s], count, worst_ms, told

    def tick(self, start: float, end: float) -> bool:
        """Record one tick's wall start and end [s]; True if it overran."""
        late = self._last_start is not None and start - self._last_start > 2.0 * self.period
        interval = start - self._last_start if self._last_start is not None else 0.0
        self._last_start = start
        if not (late or end - start > self.period):
            return False
        ms = 1e3 * max(end - start, interval)
        self.count += 1
        self.worst_ms = max(self.worst_ms, ms)
        if self._spell is None:
            self.spells += 1
            self._spell = {"first": start, "last": end, "count": 0, "worst_ms": 0.0, "told": False}
        sp = self._spell
        sp["last"], sp["count"], sp["worst_ms"] = end, sp["count"] + 1, max(sp["worst_ms"], ms)
        return True

    @property
    def active(self) -> bool:
        """In a spell of overruns (the last one less than QUIET ago, as of the last report)."""
        return self._spell is not None

    def report(self, now: float) -> str | None:
        """The event text due at wall time ``now`` [s], if any: a spell began, or ended (none for
        QUIET s).  Call every tick; at most one text a call."""
        sp = self._spell
        if sp is None:
            return None
        if not sp["told"]:
            sp["told"] = True
            return f"tick overruns began (worst {sp['worst_ms']:.1f} ms, period {1e3 * self.period:.0f} ms)"
        if now - sp["last"] >= self.QUIET:
            return self.end()
        return None

    def end(self) -> str | None:
        """The open spell's closing text (at the flight's end), or None if there is none."""
        sp, self._spell = self._spell, None
        if sp is None:
            return None
        span = sp["last"] - sp["first"]
        return (f"tick overruns ended: {sp['count']} in {span:.1f} s, worst {sp['worst_ms']:.0f} ms"
                if span >= 1.0 else
                f"tick overruns ended: {sp['count']} in {1e3 * span:.0f} ms, worst {sp['worst_ms']:.0f} ms")

    def stamp(self, statuses):
        """``statuses`` (GroupStatus of this worker's groups, or their StatusColumns) with its
        overrun count and spell."""
        if isinstance(statuses, StatusColumns):
            return statuses.stamped(overruns=self.count, overrunning=self.active)
        return [dataclasses.replace(g, overruns=self.count, overrunning=self.active) for g in statuses]

    def as_dict(self) -> dict:
        return {"count": self.count, "worst_ms": round(self.worst_ms, 2), "spells": self.spells}


def status_message(node, overruns: Overruns, events: list, sent_refs: list | None):
    """The ``("status", (columns, events))`` message of a node: its StatusColumns stamped with the
    overruns, carrying only the references that changed since ``sent_refs`` (the references of
    the last message that got through, by row; None: all).  Returns the message and every
    row's reference (the next call's ``sent_refs`` once this message got through)."""
    cols = overruns.stamp(node.status(columns=True))
    refs = [cols.references[k] for k in range(len(cols.sysid))]
    if sent_refs is not None and len(sent_refs) == len(refs):
        cols.references = {k: r for k, (r, old) in enumerate(zip(refs, sent_refs)) if r is not old}
    return ("status", (cols, events)), refs


def node_main(spec: NodeSpec, commands, status, go, done, stop) -> None:
    """Entry point of a worker process: build, signal ready, tick until told to stop
    (profiled into ``worker-<name>.prof`` under ``$MICROSWARM_PROFILE_DIR``)."""
    scheduling.run_profiled(f"worker-{spec.name}", _node_main, spec, commands, status, go, done, stop)


def _node_main(spec: NodeSpec, commands, status, go, done, stop) -> None:
    log = None
    parent = scheduling.die_with_parent()
    status.writer_side()
    commands.reader_side()
    scheduling.name_process(f"microswarm-{spec.name}")
    def _stop(*_):
        stop.value = True
        go.set()
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGUSR1, signal.SIG_IGN)    # the supervisor's emergency stop, not a worker's
    try:
        sched = scheduling.apply(spec.cpus, spec.realtime, spec.nice)
        clock = _clock(spec)
        links = _udp_links(clock, spec)
        modules = {name: RadioModule(name, links[name], list(spec.udp[name]), spec.timing) for name in spec.udp}
        if spec.log is not None:
            log = spec.log([s.sysid for s in spec.specs])
        node = GroupNode(spec.name, spec.specs, spec.settings, spec.airframe, clock, spec.bus,
                         spec.bus_index, modules, log=log, gains=spec.gains)
        status.put(("ready", sched), timeout=FLUSH_TIMEOUT)
        fault = os.environ.get(FAULT_ENV, "")
        spin = fault == "spin"
        if fault:
            status.chunk = 1024              # every status in several chunks
        dt = 1.0 / spec.settings.rate_hz
        overruns = Overruns(dt)
        k, next_status, sent_events, sent_refs = 0, 0.0, 0, None
        # in real time, the next tick's poses may arrive while this tick is still at its tail: a
        # status is then put off to the next tick (never twice in a row), as the node puts off
        # its telemetry (GroupNode.tick), so that those poses wait for neither
        pose_waiting, status_put_off = (None if spec.virtual else go.is_set), False
        collector = scheduling.CollectorAtSafePoints()   # garbage collected after a tick, not inside it
        gate = None if spec.virtual else TickGate(dt)
        while not stop.value:
            woke = go.wait(timeout=0.5 if spec.virtual else 1.5 * dt)
            if stop.value or os.getppid() != parent:     # stopped, or the supervisor is gone
                break
            if spec.virtual and not woke:
                continue
            w0 = time.monotonic()
            if gate is not None and not gate.admit(woke, w0, commands.wait):
                continue
            t = k * dt if spec.virtual else clock.now()
            clock.sleep_until(t)
            if spin and t >= 1.0:
                while True:                  # stuck: ignores its stop, its SIGTERM; ended by SIGKILL
                    pass
            node.tick(t, commands.take(limit=1024), pose_waiting)
            if log is not None:
                log.tick(t)                  # the tick's buffers to the writer thread
                if (text := log.failure()) is not None:
                    node.events.append(Event.of(t, f"worker {spec.name}", K.LOG_FAILURE, text=text))
            if not spec.virtual:
                overruns.tick(w0, time.monotonic())
                if (text := overruns.report(time.monotonic())) is not None:
                    node.events.append(Event.of(t, f"worker {spec.name}", K.TICK_OVERRUNS, text=text))
            if t >= next_status and (status_put_off or pose_waiting is None or not pose_waiting()):
                # never waits: a status the supervisor has no room for is dropped (the next one is
                # 0.2 s away); its events go with the next status that does get through
                message, refs = status_message(node, overruns, node.events[sent_events:], sent_refs)
                if status.put(message, die_mid=fault == "die-mid-status" and t >= 1.0):
                    sent_events, sent_refs = len(node.events), refs
                next_status, status_put_off = t + STATUS_PERIOD, False
            elif t >= next_status:
                status_put_off = True
            if spec.virtual:
                done.set()
            collector.collect()
            k += 1
        if (text := overruns.end()) is not None:      # a spell still open at the flight's end
            node.events.append(Event.of(node.t, f"worker {spec.name}", K.TICK_OVERRUNS, text=text))
        if log is not None:
            log.close()                      # before the final report, which says if it is whole
        status.put(("final", {"log_error": (log.write_error.strerror or str(log.write_error))
                              if log is not None and log.write_error is not None else None,
                              "vehicles": node.summary(), "events": [dataclasses.asdict(e) for e in node.events],
                              "latency_ms": latency_percentiles(node.latency), "status": overruns.stamp(node.status()),
                              "overruns": overruns.as_dict(), "scheduling": sched, "groups": spec.groups,
                              "status_dropped": status.dropped}), timeout=FLUSH_TIMEOUT,
                   die_mid=fault == "die-mid-final")
    except Exception:  # reported to the supervisor, which lands this worker's vehicles
        status.put(("error", traceback.format_exc(limit=8)), timeout=FLUSH_TIMEOUT)
    finally:
        if log is not None:
            log.close()
        # the last report waited at most FLUSH_TIMEOUT for room (with the supervisor gone, or
        # stopped, nobody reads: an orphaned node once waited on its full pipe forever)
        status.close()
        commands.close()


def start_nodes(specs: list[NodeSpec], ready_timeout: float = 30.0) -> list[NodeHandle]:
    """Start one process per worker and wait until each has built itself."""
    ctx = mp.get_context("fork")
    handles = [NodeHandle(s, ctx) for s in specs]
    for h in handles:
        h.process.start()
        h.started()
    deadline = time.monotonic() + ready_timeout
    for h in handles:
        while h.scheduling is None:
            if not h.status.wait(max(0.0, min(0.1, deadline - time.monotonic()))):
                if time.monotonic() >= deadline or not h.process.is_alive():
                    _stop_all(handles)
                    raise RuntimeError(f"group node {h.name} did not start within {ready_timeout} s"
                                       if h.process.is_alive() else f"group node {h.name} died while starting")
                continue
            h.drain_status()
            if h.final is not None and "error" in h.final:
                _stop_all(handles)
                raise RuntimeError(f"group node {h.name} failed to start:\n{h.final['error']}")
    return handles


def _stop_all(handles: list[NodeHandle]) -> None:
    for h in handles:
        if h.process.is_alive():
            h.process.kill()
        h.process.join(timeout=1.0)


def stop_nodes(handles: list[NodeHandle], deadline: float = STOP_DEADLINE) -> None:
    """End every worker: told to stop; past ``deadline`` [s] terminated, a second later
    killed; their last reports are read all the while (a worker's final summary may wait for
    room in its channel).  Bounded: it returns within deadline + 2 s whatever the workers do."""
    def wait(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end and any(h.process.is_alive() for h in handles):
            for h in handles:
                h.drain_status()
            time.sleep(0.01)

    for h in handles:
        h.stop.value = True
        h.go.set()
    wait(deadline)
    for end_it in ("terminate", "kill"):
        for h in handles:
            if h.process.is_alive():
                getattr(h.process, end_it)()
        wait(1.0)
    for h in handles:
        h.process.join(timeout=0.1)
        h.drain_status()
        for channel in (h.status, h.commands):
            channel.close()
        h.go.close()
        h.done.close()
