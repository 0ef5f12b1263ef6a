"""The supervisor: builds the flight, runs its loop, and watches where the groups are hosted.

It owns the pose bus, the mocap node, the scenario or the operator's commands, the
dashboard feed and the flight's events.  Where the group nodes run is a
:class:`GroupHost`, chosen by how the flight is flown:

- :class:`InProcessHost`: every group node in this process, ticked in turn after the
  mocap node publishes.  In virtual time this is lockstep and deterministic (tests,
  ``--fast``, ``--nodes inline``).
- :class:`WorkerHost`: the groups shared out over a pool of worker processes
  (``bridge/daemon/workers.py``), each one GroupNode over all of its groups, reading
  the pose bus in shared memory and woken the moment new poses are on it.  A worker
  that dies is reported and its vehicles are landed by a rescue node in this process.

One loop (:meth:`Supervisor.run`) serves both: wait for the next mocap frame or period,
step the loopback fleet if there is one, publish the poses, hand the tick's commands to
the host, report, snapshot.  Nodes see commands, never the scenario: the built-in
scenarios and ``microswarm ctl`` speak the same command schema (``bridge/operator/schema.py``).
"""
from __future__ import annotations

import collections
import dataclasses
import functools
import heapq
import os
import sys
import time
from typing import Callable, Protocol

from microswarm import scheduling
from microswarm.bridge.commands import Command, EStop, Land
from microswarm.bridge.daemon.group_node import GroupNode, NodeSettings
from microswarm.bridge.daemon.radio import RadioModule, RadioTiming
from microswarm.bridge.logs.writer import FlightLog
from microswarm.bridge.operator.server import CommandServer, CommandSocket, ServerSettings
from microswarm.bridge.phases import Phase
from microswarm.bridge.events import EventKind as K
from microswarm.bridge.status import Event, FlightStatus, GroupStatus
from microswarm.config import Config
from microswarm.errors import ConfigError
from microswarm.mocap.node import MocapNode
from microswarm.mocap.pose_bus import PoseBus

STATUS_PERIOD = 0.2      # [s] of flight time between dashboard snapshots
SNAPSHOT_EVENTS = 256    # the latest events a status snapshot carries (ctl status asks for fewer)
COLLISION_REPORT = 1.0   # [s] of flight time between two collision events of one channel
WATCH_TICKS = 10         # ticks between two runs of the supervisor's watchdogs (0.1 s at 100 Hz)


def node_settings(cfg: Config, gcs_tap=None) -> NodeSettings:
    """``gcs_tap``: where the ground-station router takes the vehicles' frames (or None)."""
    fl = cfg["flight"]
    return NodeSettings(rate_hz=cfg["control"]["rate_hz"], hover_height=cfg["layout"]["hover_height"],
                        takeoff_time=fl["takeoff_time"], land_time=fl["land_time"],
                        arm_timeout=fl["arm_timeout"], arm_retries=fl["arm_retries"],
                        mocap_to_vehicle_hz=fl["mocap_to_vehicle_hz"], battery_land_percent=fl["battery_land_percent"],
                        disarm_delay=fl["disarm_delay"],
                        room_min=tuple(cfg["room"]["min"]), room_max=tuple(cfg["room"]["max"]),
                        signing_key=cfg.signing_key(), gcs_tap=gcs_tap)


def radio_timing(cfg: Config) -> RadioTiming:
    r = cfg["radio"]
    return RadioTiming(frame=1.0 / cfg["control"]["rate_hz"], slot=r["slot_time"], tune=r["tune_time"])


def groups_of(cfg: Config) -> dict[str, list]:
    """Vehicle specs by group, in the order groups first appear."""
    out: dict[str, list] = collections.OrderedDict()
    for v in cfg.vehicles:
        out.setdefault(v.group, []).append(v)
    return out


def check_radio_capacity(cfg: Config) -> None:
    """Refuse, with the numbers, a module asked to serve more vehicles than its hop cycle fits."""
    timing = radio_timing(cfg)
    seen: dict = {}
    for k, v in enumerate(cfg.vehicles):              # before any node starts: the file and the key
        other = seen.setdefault((v.radio_module, v.channel), v.sysid)
        if other != v.sysid:
            raise ConfigError(cfg.source, f"vehicles[{k}].channel", f"vehicle {v.sysid} is on channel {v.channel} "
                              f"of radio module {v.radio_module}, as vehicle {other} is: one vehicle a channel")
    per_module = collections.Counter(v.radio_module for v in cfg.vehicles)
    for name, count in per_module.items():
        try:
            RadioModule(name, None, range(count), timing)   # raises ConfigError when it does not fit
        except ConfigError as exc:
            raise ConfigError(cfg.source, f"radio module {name}", exc.problem) from None


def mocap_events(node: MocapNode, seen: dict) -> list[Event]:
    """New (t, kind, text) events of the mocap node and of its source, as flight events."""
    out = []
    for owner, source in ((node, "mocap"), (node.source, "mocap source")):
        events = getattr(owner, "events", None)
        last = seen.get(id(events))
        if not events or events[-1] is last:      # nothing new: the common case, every tick
            continue
        items = list(events)              # a bounded deque: find the last one taken by identity
        k = next((i + 1 for i in range(len(items) - 1, -1, -1) if items[i] is last), 0) if last is not None else 0
        out += [Event.of(t, source, K.MOCAP, what=kind, text=text) for t, kind, text in items[k:]]
        seen[id(events)] = items[-1]
    return out


def worker_log(log_dir: str, sysids: list[int], append: bool = False) -> FlightLog:
    """The flight log of a worker's vehicles: their tlogs in ``log_dir``, written by a thread
    behind the tick (the supervisor writes the manifest); ``append``: after what is there."""
    return FlightLog(log_dir, None, sysids, background=True, append=append)


class GroupHost(Protocol):
    """Where a flight's group nodes run.  ``tick`` is called once per control tick, after
    the poses of that tick are on the bus; nothing here blocks longer than a tick."""

    def tick(self, t: float, commands: list[Command]) -> None: ...
    def wake(self, t: float) -> None: ...      # the poses of tick t are on the bus: start it now
    def states(self) -> dict[int, Phase]: ...
    def status(self) -> list[GroupStatus]: ...
    def events(self) -> list[Event]: ...
    def radio_collisions(self) -> dict[int, int]: ...
    def stop(self) -> None: ...
    def summary(self) -> tuple[dict, list[Event], dict]: ...   # vehicles, events, extra summary keys
    def readmit(self, groups: list[str]) -> list[str]: ...     # lost groups let join again (see Supervisor)


def _modules(specs, links: dict, timing: RadioTiming) -> dict[str, RadioModule]:
    """One radio module per named module of these vehicles, on its link."""
    out = {}
    for s in specs:
        if s.radio_module not in out:
            chans = [x.channel for x in specs if x.radio_module == s.radio_module]
            out[s.radio_module] = RadioModule(s.radio_module, links[s.radio_module], chans, timing)
    return out


class InProcessHost:
    """Every group node in this process, one per group, ticked in turn.

    ``log``: the flight log the nodes write into (a sink: buffers and a ``tick(t)`` that
    hands them to its writer), ticked here once per tick after every node.
    ``radio_modules``: emulated modules between serial/CAN links and the loopback air
    (``bridge/loopback/module_emulator.py``), polled before and after the nodes."""

    def __init__(self, cfg: Config, airframe, clock, bus: PoseBus, index: dict, links: dict, *,
                 log=None, gains=None, radio_modules=(), gcs_tap=None):
        self.log, self.radio_modules = log, list(radio_modules)
        settings, timing = node_settings(cfg, gcs_tap), radio_timing(cfg)
        self.nodes = [GroupNode(group, specs, settings, airframe, clock, bus, [index[s.sysid] for s in specs],
                                _modules(specs, links, timing), log=log, gains=gains)
                      for group, specs in groups_of(cfg).items()]
        airs = [getattr(link, "medium", None) for link in links.values()] + [m.medium for m in self.radio_modules]
        self._airs = list({id(m): m for m in airs if hasattr(m, "collisions")}.values())

    def wake(self, t: float) -> None:
        """Nothing to start ahead: the nodes tick here, in :meth:`tick`."""

    def tick(self, t: float, commands: list[Command]) -> None:
        for m in self.radio_modules:     # telemetry up to the links
            m.poll()
        for node in self.nodes:
            node.tick(t, commands)
        for m in self.radio_modules:     # setpoints on the air before the fleet's next ticks
            m.poll()
        if self.log is not None:
            self.log.tick(t)
            if (text := self.log.failure()) is not None:
                self.nodes[0].events.append(Event.of(t, "supervisor", K.LOG_FAILURE, text=text))

    def states(self) -> dict[int, Phase]:
        return {v.sysid: v.state for node in self.nodes for v in node.vehicles}

    def status(self) -> list[GroupStatus]:
        return [g for node in self.nodes for g in node.status()]

    def events(self) -> list[Event]:
        return [e for node in self.nodes for e in node.events]

    def radio_collisions(self) -> dict[int, int]:
        """Collisions counted so far, by channel (loopback air only; real radios do not report them)."""
        out: collections.Counter = collections.Counter()
        for air in self._airs:
            out.update(air.collisions)
        return dict(out)

    def stop(self) -> None:
        pass

    def readmit(self, groups: list[str]) -> list[str]:
        return []                       # every group is in this process: none is lost to another host

    def summary(self) -> tuple[dict, list[Event], dict]:
        vehicles = {}
        for node in self.nodes:
            vehicles.update(node.summary())
        return vehicles, self.events(), {}


class WorkerHost:
    """The groups in a pool of worker processes (``bridge/daemon/workers.py``), reached over UDP.

    ``udp_addresses``: {sysid: (host, port)} of each vehicle: loopback vehicles served by
    this process (``bridge/loopback/udp_vehicles.py``), ``microswarm sim``, or anything
    else that speaks MAVLink on UDP.  Each worker writes its vehicles' tlogs into
    ``log(sysids)`` (a picklable factory, e.g. :func:`worker_log`: each worker builds its
    own sink in its process).  A worker that dies is reported within a tick, and its vehicles are
    landed by a rescue node run here on new sockets."""

    def __init__(self, cfg: Config, airframe, clock, bus: PoseBus, index: dict, udp_addresses: dict, *,
                 log=None, gains=None, remote=None, gcs_tap=None):
        from microswarm.bridge.daemon.workers import NodeSpec, assign_workers, default_workers, start_nodes
        self.airframe, self.clock, self.bus, self.index = airframe, clock, bus, index
        self.gains, self.udp_addresses = gains, udp_addresses
        self.virtual = clock.virtual
        self.settings, self.timing = node_settings(cfg, gcs_tap), radio_timing(cfg)
        self.groups = groups_of(cfg)
        self.remote = remote              # RemoteWorkers: the groups flown on other hosts (bridge/network/)
        local = {g: vs for g, vs in self.groups.items() if remote is None or g not in remote.wanted}
        d = cfg["daemon"]
        shares = assign_workers(local, d["workers"] or default_workers(d["cpus"])) if local else []
        specs = []
        for k, names in enumerate(shares):
            vs = [v for g in names for v in self.groups[g]]
            specs.append(NodeSpec(name=f"w{k + 1}", specs=vs, settings=self.settings, airframe=airframe, gains=gains,
                                  bus=bus, bus_index=[index[v.sysid] for v in vs], udp=self._udp_of(vs),
                                  timing=self.timing, log=log,
                                  virtual=self.virtual, t0_monotonic=clock.origin or 0.0,
                                  wall_epoch=clock.wall_epoch, groups=names, cpus=d["cpus"],
                                  realtime=d["realtime"], nice=d["nice"]))
        self.handles = start_nodes(specs) if specs else []
        self.log_factory = log            # a rescue node's vehicles' tlogs go on in the same files
        self.rescue_logs: list = []
        self._states_key, self._states_local = None, {}   # states() of the local workers, by their arrivals
        if remote is not None:
            told = {"at": 0.0}

            def progress(missing):
                if time.monotonic() - told["at"] >= 5.0:
                    told["at"] = time.monotonic()
                    print(f"microswarm fly: waiting for the workers of group{'s' if len(missing) > 1 else ''} "
                          f"{', '.join(missing)}", file=sys.stderr, flush=True)
            try:
                remote.wait_joined(cfg["network"]["join_timeout"], progress)
            except BaseException:
                self.rescue, self.remote = [], None
                self.stop()                        # the local workers do not outlive a flight that never began
                raise
        self.rescue: list[GroupNode] = []
        self.t = 0.0
        self._woken: float | None = None       # the tick whose poses the workers were woken for
        self._died: list[Event] = []

    def _udp_of(self, specs) -> dict:
        out: dict = {}
        for v in specs:
            out.setdefault(v.radio_module, {})[v.channel] = self.udp_addresses[v.sysid]
        return out

    def wake(self, t: float) -> None:
        """The poses of tick t are on the bus: every live worker ticks on them now (with the
        commands it already has), before the supervisor gathers this tick's commands (they
        go to the workers for the next tick either way), so a pose waits for nothing."""
        self._woken = t
        if self.remote is not None:
            self.remote.publish_poses()          # the same sample, to the other hosts' workers
        self._wake()

    def tick(self, t: float, commands: list[Command]) -> None:
        """Wake every live worker if :meth:`wake` has not for t, collect their status, land a
        dead worker's vehicles, tick the rescue nodes, and queue this tick's commands for the next."""
        self.t = t
        if self._woken != t:
            self.wake(t)
        for h in self.handles:
            h.drain_status()
            if not h.dead and not h.process.is_alive():
                self._worker_died(h)
        if self.remote is not None:
            self.remote.poll(t)
            self.remote.send(commands)
        for node in self.rescue:
            node.tick(t)
        for log in self.rescue_logs:
            log.tick(t)
        for c in commands:
            for h in self.handles:
                if not h.dead:
                    h.commands.put(c)
            for node in self.rescue:
                node.command(c)

    def _wake(self) -> None:
        """New poses are on the bus: every live worker ticks now; in virtual time, wait for them."""
        live = [h for h in self.handles if not h.dead]
        for h in live:
            h.go.set()
        if not self.virtual:
            # a worker on this CPU would wait for the supervisor's slice to end: hand it the CPU
            # now (pose-to-link wake-up at 20 vehicles: 0.19 -> 0.14 ms, swarm_latency's trace)
            os.sched_yield()
            return
        for h in live:
            while not h.done.wait(timeout=0.2):
                if not h.process.is_alive():
                    self._worker_died(h)
                    break

    def _worker_died(self, h) -> None:
        """Report a dead worker and land its vehicles from here (a rescue node on new sockets)."""
        from microswarm.bridge.links.udp import UdpLink
        h.dead = True
        h.drain_status()
        self._died.append(Event.of(self.t, f"worker {h.name}", K.WORKER_DIED,
                                   groups=f"group{'s' if len(h.spec.groups) > 1 else ''} {', '.join(h.spec.groups)}"))
        specs = h.spec.specs
        links = {m: UdpLink(self.clock, ep, name=m) for m, ep in self._udp_of(specs).items()}
        log = None
        if self.log_factory is not None:   # the landing and its event go into the vehicles' tlogs
            try:
                log = self.log_factory([v.sysid for v in specs], append=True)
                self.rescue_logs.append(log)
            except Exception:  # noqa: BLE001 - no log is no reason not to land them
                log = None
        node = GroupNode(f"{h.name}-rescue", specs, self.settings, self.airframe, self.clock, self.bus,
                         [self.index[v.sysid] for v in specs], _modules(specs, links, self.timing), gains=self.gains,
                         log=log)
        last = h.states()
        node.take_over(self.t, last)
        node.command(Land(duration=self.settings.land_time))
        self.rescue.append(node)

    def _all(self) -> list:
        """The local workers' handles and the remote workers (alike in what is read here)."""
        return self.handles + (self.remote.snapshot() if self.remote is not None else [])

    def states(self) -> dict[int, Phase]:
        """sysid -> phase of every vehicle: the latest statuses of the local workers (made again
        only when one has arrived: the dict is the same between), then the remote workers' and
        the rescue nodes'.  The caller may change what it gets."""
        key = tuple(h.arrivals for h in self.handles)
        if self._states_key != key:
            local = {v.sysid: Phase.DISARMED for vs in self.groups.values() for v in vs}
            for h in self.handles:
                local.update(h.states())
            self._states_key, self._states_local = key, local
        out = dict(self._states_local)
        if self.remote is not None:
            out.update(self.remote.states())
        for node in self.rescue:
            out.update({v.sysid: v.state for v in node.vehicles})
        return out

    def status(self) -> list[GroupStatus]:
        groups = [g for h in self._all() if h.latest is not None and not h.dead for g in h.latest]
        return groups + [g for node in self.rescue for g in node.status()]

    def events(self) -> list[Event]:
        remote = self.remote.events if self.remote is not None else []
        return (self._died + remote + [e for h in self._all() for e in h.events]
                + [e for node in self.rescue for e in node.events])

    def radio_collisions(self) -> dict[int, int]:
        return {}                       # real radios and UDP do not report collisions

    def readmit(self, groups: list[str]) -> list[str]:
        return self.remote.readmit(groups) if self.remote is not None else []

    def stop(self) -> None:
        """Stop every worker and collect its summary (bounded: workers.STOP_DEADLINE to end by
        themselves, then terminated, then killed)."""
        if self.remote is not None:
            self.remote.stop()
        for log in self.rescue_logs:
            log.close()
        from microswarm.bridge.daemon.workers import stop_nodes
        stop_nodes(self.handles)

    def summary(self) -> tuple[dict, list[Event], dict]:
        vehicles, events, latency, nodes, log_errors = {}, list(self._died), {}, {}, {}
        if self.remote is not None:
            events += self.remote.events
        for h in self._all():
            if h.final and "vehicles" in h.final:
                vehicles.update(h.final["vehicles"])
                events += [Event(**e) for e in h.final["events"]]
                if h.final.get("log_error"):
                    log_errors[h.name] = h.final["log_error"]
                latency[h.name] = h.final["latency_ms"]
                st = h.final["status"][0] if h.final["status"] else None
                nodes[h.name] = {"groups": h.final["groups"], "vehicles": len(h.spec.specs),
                                 "cpu_percent": round(st.cpu_percent, 1) if st else 0.0,
                                 "tick_ms": round(st.tick_ms, 3) if st else 0.0,
                                 "overruns": h.final["overruns"], "scheduling": h.final["scheduling"]}
            else:
                events += h.events
                if h in self.handles and not h.dead:         # it ended, but its report never came whole
                    events.append(Event.of(self.t, f"worker {h.name}", K.WORKER_DIED_UNREPORTED,
                                           code=h.process.exitcode))
                    vehicles.update({v.sysid: {"group": g.name, "state": v.state.value, "setpoints": 0,
                                               "max_setpoint_gap_s": 0.0, "telemetry_frames": 0, "telemetry_lost": 0,
                                               "mocap_used": 0, "lost_with_worker": h.name}
                                     for g in (h.latest or []) for v in g.vehicles})
                if getattr(h, "host", None) is not None:     # a remote worker lost before its report
                    vehicles.update({v.sysid: {"group": v.group, "state": Phase.FAILED.value, "setpoints": 0,
                                               "max_setpoint_gap_s": 0.0, "telemetry_frames": 0, "telemetry_lost": 0,
                                               "mocap_used": 0, "lost_with_worker": h.name} for v in h.spec.specs})
            if getattr(h, "clock", None):          # a remote worker: its clock against ours
                nodes.setdefault(h.name, {"groups": h.spec.groups, "vehicles": len(h.spec.specs)})
                nodes[h.name].update(host=h.host, clock=h.clock, lost=h.dead)
        for node in self.rescue:
            vehicles.update(node.summary())
            events += node.events
        overruns = sum(n.get("overruns", {}).get("count", 0) for n in nodes.values())
        extra = {"latency_ms": latency, "nodes": nodes, "tick_overruns": overruns}
        if log_errors:
            extra["log_incomplete"] = log_errors      # {worker: the error that stopped its tlogs}
        if self.remote is not None:
            extra["network"] = {"malformed_messages": self.remote.malformed, "lost_groups": sorted(self.remote.lost)}
        return vehicles, events, extra


class OperatorSeam:
    """The flight as the command server sees it (``bridge/operator/seam.py`` Flight): the
    supervisor's phases, layout, status and events, its scenario's shutdown and its
    readmission of lost groups."""

    def __init__(self, sup: "Supervisor"):
        self._sup = sup

    @property
    def virtual(self) -> bool:
        return self._sup.clock.virtual

    def time(self) -> float:
        return self._sup.t

    def states(self) -> dict[int, Phase]:
        return self._sup.states()

    def layout(self) -> dict[str, list[int]]:
        return self._sup.layout()

    def status(self) -> FlightStatus:
        return self._sup.status()

    def request_shutdown(self) -> bool:
        if self._sup.scenario is None:
            return False
        self._sup.scenario.request_shutdown()
        return True

    def readmit(self, groups: list[str]) -> list[str]:
        return self._sup.readmit(groups)

    def record(self, event: Event) -> None:
        self._sup.events.append(event)


class Supervisor:
    """Runs one flight: the mocap node, the commands, and the groups on a :class:`GroupHost`.

    Build it with :meth:`in_process` or :meth:`in_workers`.  ``mocap_source`` feeds the
    mocap node (None: no mocap, a flight without poses); ``fleet``, the loopback vehicles
    when this process steps them; ``scenario``, the built-in scenario whose commands the
    nodes get (None: only the operator's); ``commands``, the operator's CommandSocket (bound),
    served once per tick by a CommandServer over this flight; ``on_status(FlightStatus)`` a
    few times a second (the dashboard); ``watchdogs``: checks of what the flight cannot go on
    without, each returning None while all is well, else why the flight ends."""

    def __init__(self, cfg: Config, airframe, clock, host: Callable[[PoseBus, dict], GroupHost], *,
                 mocap_source=None, fleet=None, scenario=None, on_status=None,
                 commands: CommandSocket | None = None, mocap_period=None, gcs=None, watchdogs=()):
        self.cfg, self.airframe, self.clock = cfg, airframe, clock
        self.fleet, self.scenario, self.on_status = fleet, scenario, on_status
        self.dt = 1.0 / cfg["control"]["rate_hz"]
        n = len(cfg.vehicles)
        self.bus = PoseBus(n)
        self.index = {v.sysid: i for i, v in enumerate(cfg.vehicles)}
        self.mocap = (MocapNode(mocap_source, n, self.bus, cfg["sim"]["mocap_pos_std"],
                                sysids=[v.sysid for v in cfg.vehicles])
                      if mocap_source is not None else None)
        if self.mocap is not None and mocap_period is not None:
            self.mocap.period = mocap_period
        self._layout = {g: [v.sysid for v in vs] for g, vs in groups_of(cfg).items()}
        self.scheduling: dict | None = None    # this process's, set by whoever applied it
        self._estop_requested: str | None = None
        self.events: list[Event] = []
        self._status_events: tuple[list[Event], int] = ([], 0)
        self.t = 0.0
        self._wall0 = time.monotonic()
        self._collisions_reported: dict[int, tuple[int, float]] = {}   # channel -> (count, flight time)
        self._mocap_seen: dict[int, tuple] = {}                        # id(event deque) -> last event taken
        self.host = host(self.bus, self.index)
        self.gcs = gcs                          # ground stations: started with the poses to read
        if gcs is not None:
            gcs.attach(self.bus, self.index).start()
        self.watchdogs = list(watchdogs)        # run every WATCH_TICKS
        self.ended_by: str | None = None
        self.commands = (CommandServer(OperatorSeam(self), commands, ServerSettings.of(cfg, airframe))
                         if commands is not None else None)

    @classmethod
    def in_process(cls, cfg: Config, airframe, clock, links: dict, *, fleet=None, scenario=None, log=None,
                   gains=None, on_status=None, commands=None, radio_modules=(), gcs=None) -> "Supervisor":
        """Every group node in this process, on ``links`` ({radio module: Link}); the mocap is
        the loopback fleet's (if any).  ``gcs``: a GcsRouter (bridge/daemon/gcs.py) or None."""
        def host(bus, index):
            return InProcessHost(cfg, airframe, clock, bus, index, links, log=log, gains=gains,
                                 radio_modules=radio_modules, gcs_tap=gcs.tap_address if gcs else None)
        return cls(cfg, airframe, clock, host, mocap_source=fleet.mocap if fleet is not None else None,
                   fleet=fleet, scenario=scenario, on_status=on_status, commands=commands, gcs=gcs)

    @classmethod
    def in_workers(cls, cfg: Config, airframe, clock, udp_addresses: dict, *, mocap_source, fleet=None,
                   scenario=None, log_dir=None, gains=None, on_status=None, commands=None,
                   remote=None, gcs=None, watchdogs=()) -> "Supervisor":
        """The groups in a pool of worker processes reaching their vehicles over UDP;
        ``remote(clock, bus)``: the RemoteWorkers of the groups flown on other hosts;
        ``gcs``: a GcsRouter (bridge/daemon/gcs.py) or None."""
        def host(bus, index):
            log = functools.partial(worker_log, str(log_dir)) if log_dir is not None else None
            return WorkerHost(cfg, airframe, clock, bus, index, udp_addresses, log=log, gains=gains,
                              remote=remote(clock, bus) if remote is not None else None,
                              gcs_tap=gcs.tap_address if gcs else None)
        return cls(cfg, airframe, clock, host, mocap_source=mocap_source, fleet=fleet, scenario=scenario,
                   on_status=on_status, commands=commands, mocap_period=1.0 / cfg["control"]["rate_hz"], gcs=gcs,
                   watchdogs=watchdogs)

    # --- what the command server and the dashboard read -----------------------------------
    def layout(self) -> dict[str, list[int]]:
        """{group: [sysid, ...]} of the flight, in layout order."""
        return self._layout

    def states(self) -> dict[int, Phase]:
        return self.host.states()

    def status(self) -> FlightStatus:
        mocap_hz = self.mocap.frames / self.t if self.mocap is not None and self.t > 0 else 0.0
        events, total = self._latest_events()
        return FlightStatus(self.t, mocap_hz, self.host.status(), events, events_total=total)

    def _latest_events(self) -> tuple[list[Event], int]:
        """(the latest SNAPSHOT_EVENTS events in time order, the count of all): chosen anew only
        when an event was added (the status re-sorted every event five times a second)."""
        events = self.host.events() + self.events
        if len(events) != self._status_events[1]:
            latest = heapq.nlargest(SNAPSHOT_EVENTS, enumerate(events), key=lambda ie: (ie[1].t, ie[0]))
            self._status_events = ([e for _, e in reversed(latest)], len(events))
        return self._status_events

    def radio_collisions(self) -> dict[int, int]:
        return self.host.radio_collisions()

    # --- the loop -------------------------------------------------------------------------
    def run(self, max_time: float = float("inf")) -> dict:
        """Fly until the scenario ends (or max_time [s]); returns the summary.  Blocks."""
        k, next_status = 0, 0.0
        # real time with a source that signals arrivals (hardware, the simulator process):
        # the loop wakes on each mocap frame, at most 1.5 periods apart when none comes
        wake_on = None
        if not self.clock.virtual and self.fleet is None and self.mocap is not None:
            wake_on = getattr(self.mocap.source, "wait", None)
        collector = scheduling.CollectorAtSafePoints()   # garbage collected after a tick, not inside it
        try:
            while True:
                if wake_on is not None:
                    wake_on(1.5 * self.dt)
                    t = self.t = self.clock.now()
                else:
                    t = self.t = k * self.dt
                    self.clock.sleep_until(t)
                if self.fleet is not None:
                    self.fleet.advance_to(t)
                if self.mocap is not None:
                    self.mocap.tick(t)
                self.host.wake(t)             # the poses on the bus go to the workers first
                self.host.tick(t, self._commands_now(t))
                self._report_collisions(t)
                if self.mocap is not None:
                    self.events += mocap_events(self.mocap, self._mocap_seen)
                if (self.on_status is not None or self.gcs is not None) and t >= next_status:
                    status = self.status()
                    if self.on_status is not None:
                        self.on_status(status)
                    if self.gcs is not None:
                        self.gcs.on_status(status)
                    next_status = t + STATUS_PERIOD
                if (self.scenario is not None and self.scenario.done) or t >= max_time:
                    if self.scenario is not None and self.scenario.failure and self.ended_by is None:
                        self.ended_by = self.scenario.failure
                        self.events.append(Event.of(t, "supervisor", K.FLIGHT_FAILED, why=self.scenario.failure))
                    break
                if k % WATCH_TICKS == 0 and self._watch(t):
                    break
                collector.collect()
                k += 1
        finally:
            collector.stop()
            self.host.stop()
        return self.summary()

    def _watch(self, t: float) -> bool:
        for check in self.watchdogs:
            why = check()
            if why is not None:
                self.ended_by = why
                self.events.append(Event.of(t, "supervisor", K.FLIGHT_FAILED, why=why))
                return True
        return False

    def readmit(self, groups: list[str]) -> list[str]:
        """Let a worker on another host join again for these lost groups; returns those readmitted."""
        back = self.host.readmit(groups)
        if back:
            self.events.append(Event.of(self.t, "supervisor", K.READMITTED, groups=", ".join(back)))
        return back

    def request_estop(self, why: str) -> None:
        """Emergency stop of every vehicle at the next tick (safe from a signal handler: it
        only sets a flag).  Never refused."""
        self._estop_requested = why

    def _commands_now(self, t: float) -> list[Command]:
        cmds = self.scenario.step(t, self.states()) if self.scenario is not None else []
        if self._estop_requested is not None:
            self.events.append(Event.of(t, "supervisor", K.ESTOP_ALL, why=self._estop_requested))
            self._estop_requested = None
            cmds.append(EStop())
        if self.gcs is not None:
            self.gcs.poll(self)                 # the ground stations' requests, for the server's poll
        if self.commands is not None:
            cmds += self.commands.poll()
        return cmds

    def _report_collisions(self, t: float) -> None:
        """An event when a channel's collision count grows: at once, then at most every COLLISION_REPORT s."""
        for ch, count in sorted(self.host.radio_collisions().items()):
            reported, at = self._collisions_reported.get(ch, (0, -float("inf")))
            if count > reported and t - at >= COLLISION_REPORT:
                modules = sorted({v.radio_module for v in self.cfg.vehicles if v.channel == ch})
                self.events.append(Event.of(t, "supervisor", K.RADIO_COLLISIONS, channel=ch,
                                            modules=", ".join(modules), count=count))
                self._collisions_reported[ch] = (count, t)

    def summary(self) -> dict:
        vehicles, events, extra = self.host.summary()
        return {"flight_time_s": round(self.t, 3), "vehicles": vehicles, **extra,
                "radio_collisions": self.radio_collisions(), "scheduling": self.scheduling,
                **({"gcs": self.gcs.summary()} if self.gcs is not None else {}),
                "clock_epoch_unix": round(self.clock.wall_epoch, 6),
                "supervisor_cpu_percent": round(100 * time.process_time() / max(time.monotonic() - self._wall0, 1e-9), 1),
                **({"ended_by": self.ended_by} if self.ended_by is not None else {}),
                "events": [dataclasses.asdict(e) for e in sorted(events + self.events, key=lambda e: e.t)]}

    def close(self) -> None:
        if self.commands is not None:
            self.commands.close()
        if self.gcs is not None:
            self.gcs.close()                    # before the bus it reads goes
        self.bus.close()
