"""The supervisor: builds the flight's nodes, runs them, and watches them.

It owns the pose bus, the mocap node, one group node per group (with its radio
modules), the scenario or the operator's commands, the dashboard feed and the
flight log's manifest.  Two ways to run the nodes:

- **in one process** (:meth:`Supervisor.run`): every 100 Hz tick the loopback fleet
  runs up to now, the mocap node publishes, then each group node ticks in turn.
  In virtual time this is lockstep and deterministic (tests, ``--fast``).
- **in a pool of worker processes** (``bridge/daemon/workers.py``): the groups shared
  out over a few workers, each one GroupNode over all of its groups, reading the pose
  bus in shared memory and woken the moment new poses are on it.

Nodes see commands, never the scenario: the built-in scenarios and ``microswarm
ctl`` speak the same command schema (``bridge/operator/schema.py``).
"""
from __future__ import annotations

import collections
import dataclasses
import time

from microswarm.bridge.control import reference as ref_mod
from microswarm.bridge.daemon.group_node import GroupNode, NodeSettings
from microswarm.bridge.daemon.radio import RadioModule, RadioTiming
from microswarm.bridge.status import Event, FlightStatus
from microswarm.config import Config
from microswarm.mocap.node import MocapNode
from microswarm.mocap.pose_bus import PoseBus

STATUS_PERIOD = 0.2      # [s] of flight time between dashboard snapshots
COLLISION_REPORT = 1.0   # [s] of flight time between two collision events of one channel


def node_settings(cfg: Config) -> NodeSettings:
    fl = cfg["flight"]
    return NodeSettings(rate_hz=cfg["control"]["rate_hz"], hover_height=cfg["layout"]["hover_height"],
                        takeoff_time=fl["takeoff_time"], land_time=fl["land_time"],
                        arm_timeout=fl["arm_timeout"], arm_retries=fl["arm_retries"],
                        mocap_to_vehicle_hz=fl["mocap_to_vehicle_hz"],
                        room_min=tuple(cfg["room"]["min"]), room_max=tuple(cfg["room"]["max"]))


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
    per_module = collections.Counter(v.radio_module for v in cfg.vehicles)
    for name, count in per_module.items():
        RadioModule(name, None, range(count), timing)   # raises ConfigError when it does not fit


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
        out += [Event(t, source, f"{kind}: {text}") for t, kind, text in items[k:]]
        seen[id(events)] = items[-1]
    return out


class _Operator:
    """What both supervisors do each tick besides the nodes: the scenario's and the
    operator's commands, and the dashboard snapshot a few times a second."""

    def _commands_now(self, t: float) -> list[dict]:
        cmds = self.scenario.step(t, self.states()) if self.scenario is not None else []
        if self.commands is not None:
            cmds += self.commands.poll(self)
        return cmds

    def _snapshot(self, t: float, next_status: float) -> float:
        """Call on_status if due; returns the time of the next snapshot."""
        if self.on_status is not None and t >= next_status:
            self.on_status(self.status())
            return t + STATUS_PERIOD
        return next_status

    def _finished(self, t: float, max_time: float) -> bool:
        return (self.scenario is not None and self.scenario.done) or t >= max_time


class Supervisor(_Operator):
    """Runs one flight with every group node in this process."""

    def __init__(self, cfg: Config, airframe, clock, links: dict, *, fleet=None, scenario=None,
                 log=None, gains=None, on_status=None, commands=None, radio_modules=()):
        """``radio_modules``: emulated modules between serial/CAN links and the loopback air
        (``bridge/loopback/module_emulator.py``), polled before and after the nodes each tick."""
        self.cfg, self.airframe, self.clock = cfg, airframe, clock
        self.fleet, self.scenario, self.log = fleet, scenario, log
        self.on_status, self.commands = on_status, commands
        self.radio_modules = list(radio_modules)
        self.dt = 1.0 / cfg["control"]["rate_hz"]
        n = len(cfg.vehicles)
        self.bus = PoseBus(n)
        self.index = {v.sysid: i for i, v in enumerate(cfg.vehicles)}
        settings, timing = node_settings(cfg), radio_timing(cfg)
        self.nodes: list[GroupNode] = []
        for group, specs in groups_of(cfg).items():
            modules = {}
            for s in specs:
                if s.radio_module not in modules:
                    chans = [x.channel for x in specs if x.radio_module == s.radio_module]
                    modules[s.radio_module] = RadioModule(s.radio_module, links[s.radio_module], chans, timing)
            self.nodes.append(GroupNode(group, specs, settings, airframe, clock, self.bus,
                                        [self.index[s.sysid] for s in specs], modules, log=log, gains=gains))
        self.mocap = MocapNode(fleet.mocap, n, self.bus, cfg["sim"]["mocap_pos_std"]) if fleet is not None else None
        self.events: list[Event] = []
        self.t = 0.0
        # Added (found by tests/test_swarm.py): radio collisions were counted by the loopback
        # air (RadioMedium.collisions) but reported to the operator only in `fly`'s printed
        # summary, not in the events (dashboard, log) nor the summary of a Supervisor run.
        airs = [getattr(link, "medium", None) for link in links.values()] + [m.medium for m in self.radio_modules]
        self._airs = list({id(m): m for m in airs if hasattr(m, "collisions")}.values())
        self._collisions_reported: dict[int, tuple[int, float]] = {}   # channel -> (count, flight time)
        self._mocap_seen: dict[int, tuple] = {}                        # id(event deque) -> last event taken

    def _report_collisions(self, t: float) -> None:
        """An event when a channel's collision count grows: at once, then at most every COLLISION_REPORT s."""
        for air in self._airs:
            for ch, count in sorted(air.collisions.items()):
                reported, at = self._collisions_reported.get(ch, (0, -float("inf")))
                if count > reported and t - at >= COLLISION_REPORT:
                    modules = sorted({v.radio_module for v in self.cfg.vehicles if v.channel == ch})
                    self.events.append(Event(t, "supervisor", f"radio collisions on channel {ch} "
                                             f"(modules {', '.join(modules)}): {count} so far"))
                    self._collisions_reported[ch] = (count, t)

    def _mocap_events(self) -> None:
        """The mocap node's and its source's events (malformed frames, tracking lost, a
        stalled source, rejected fits) join the flight's events (dashboard, summary)."""
        if self.mocap is not None:
            self.events += mocap_events(self.mocap, self._mocap_seen)

    def radio_collisions(self) -> dict[int, int]:
        """Collisions counted so far, by channel (loopback air only; real radios do not report them)."""
        out: collections.Counter = collections.Counter()
        for air in self._airs:
            out.update(air.collisions)
        return dict(out)

    def states(self) -> dict[int, str]:
        return {v.sysid: v.state for node in self.nodes for v in node.vehicles}

    def status(self) -> FlightStatus:
        groups = [g for node in self.nodes for g in node.status()]
        events = sorted((e for node in self.nodes for e in node.events), key=lambda e: e.t) + self.events
        mocap_hz = 0.0
        if self.mocap is not None and self.t > 0:
            mocap_hz = self.mocap.frames / self.t
        return FlightStatus(self.t, mocap_hz, groups, sorted(events, key=lambda e: e.t))

    def run(self, max_time: float = float("inf")) -> dict:
        """Fly until the scenario ends (or max_time [s]); returns the summary.  Blocks."""
        k = 0
        next_status = 0.0
        while True:
            t = self.t = k * self.dt
            self.clock.sleep_until(t)
            if self.fleet is not None:
                self.fleet.advance_to(t)
            if self.mocap is not None:
                self.mocap.tick(t)
            cmds = self._commands_now(t)
            for m in self.radio_modules:     # telemetry up to the links
                m.poll()
            for node in self.nodes:
                node.tick(t, cmds)
            for m in self.radio_modules:     # setpoints on the air before the fleet's next ticks
                m.poll()
            self._report_collisions(t)
            self._mocap_events()
            next_status = self._snapshot(t, next_status)
            if self._finished(t, max_time):
                break
            k += 1
        return self.summary()

    def summary(self) -> dict:
        vehicles = {}
        for node in self.nodes:
            vehicles.update(node.summary())
        # in flight-time order with the supervisor's own events (collisions) among the nodes'
        events = sorted([e for node in self.nodes for e in node.events] + self.events, key=lambda e: e.t)
        return {"flight_time_s": round(self.t, 3), "vehicles": vehicles,
                "events": [dataclasses.asdict(e) for e in events], "radio_collisions": self.radio_collisions()}

    def close(self) -> None:
        self.bus.close()


class ProcessSupervisor(_Operator):
    """Runs one flight with the groups in a pool of worker processes (``bridge/daemon/workers.py``).

    The vehicles are reached over UDP: loopback vehicles served by this process
    (``bridge/loopback/udp_vehicles.py``) or anything else that speaks MAVLink on UDP
    (``microswarm sim``, WiFi vehicles).  ``mocap_source`` feeds the mocap node here;
    the nodes read the poses from the shared-memory bus.  A node that dies is reported
    and its vehicles are landed by a rescue node run in this process.
    """

    def __init__(self, cfg: Config, airframe, clock, udp_addresses: dict, *, mocap_source, fleet=None,
                 scenario=None, log_dir=None, gains=None, on_status=None, commands=None):
        from microswarm.bridge.daemon.workers import NodeSpec, assign_workers, default_workers, start_nodes
        self.cfg, self.airframe, self.clock = cfg, airframe, clock
        self.fleet, self.scenario, self.on_status, self.commands = fleet, scenario, on_status, commands
        self.gains, self.log_dir, self.udp_addresses = gains, log_dir, udp_addresses
        self.dt = 1.0 / cfg["control"]["rate_hz"]
        n = len(cfg.vehicles)
        self.bus = PoseBus(n)
        self.index = {v.sysid: i for i, v in enumerate(cfg.vehicles)}
        self.mocap = MocapNode(mocap_source, n, self.bus, cfg["sim"]["mocap_pos_std"])
        self.mocap.period = self.dt
        self.virtual = clock.virtual
        self.settings, self.timing = node_settings(cfg), radio_timing(cfg)
        self.groups = groups_of(cfg)
        d = cfg["daemon"]
        shares = assign_workers(self.groups, d["workers"] or default_workers(d["cpus"]))
        specs = []
        for k, names in enumerate(shares):
            vs = [v for g in names for v in self.groups[g]]
            specs.append(NodeSpec(name=f"w{k + 1}", specs=vs, settings=self.settings, airframe=airframe, gains=gains,
                                  bus=self.bus, bus_index=[self.index[v.sysid] for v in vs], udp=self._udp_of(vs),
                                  timing=self.timing, log_dir=str(log_dir) if log_dir is not None else None,
                                  virtual=self.virtual, t0_monotonic=getattr(clock, "_t0", 0.0),
                                  wall_epoch=clock.wall_epoch, groups=names, cpus=d["cpus"],
                                  realtime=d["realtime"], nice=d["nice"]))
        self.handles = start_nodes(specs)
        self.rescue: list = []
        self.scheduling: dict | None = None    # the supervisor process's, set by whoever applied it
        self.events: list[Event] = []
        self._mocap_seen: dict[int, tuple] = {}
        self.t = 0.0
        self._wall0 = time.monotonic()

    def _udp_of(self, specs) -> dict:
        out: dict = {}
        for v in specs:
            out.setdefault(v.radio_module, {})[v.channel] = self.udp_addresses[v.sysid]
        return out

    def states(self) -> dict[int, str]:
        out = {v.sysid: "disarmed" for v in self.cfg.vehicles}
        for h in self.handles:
            if h.latest is not None:
                out.update({v.sysid: v.state for g in h.latest for v in g.vehicles})
        for node in self.rescue:
            out.update({v.sysid: v.state for v in node.vehicles})
        return out

    def status(self) -> FlightStatus:
        groups = [g for h in self.handles if h.latest is not None and not h.dead for g in h.latest]
        groups += [g for node in self.rescue for g in node.status()]
        events = sorted(self.events + [e for h in self.handles for e in h.events]
                        + [e for node in self.rescue for e in node.events], key=lambda e: e.t)
        return FlightStatus(self.t, self.mocap.frames / self.t if self.t > 0 else 0.0, groups, events)

    def _broadcast(self, cmds: list[dict]) -> None:
        for c in cmds:
            for h in self.handles:
                if not h.dead:
                    h.commands.put(c)
            for node in self.rescue:
                node.command(c)

    def _wake(self) -> None:
        """New poses are on the bus: every live node ticks now; in virtual time, wait for them."""
        live = [h for h in self.handles if not h.dead]
        for h in live:
            h.go.set()
        if not self.virtual:
            return
        for h in live:
            while not h.done.wait(timeout=0.2):
                if not h.process.is_alive():
                    self._node_died(h)
                    break

    def _node_died(self, h) -> None:
        """Report a dead node and land its vehicles from here (a rescue node on new sockets)."""
        from microswarm.bridge.daemon.group_node import GroupNode
        from microswarm.bridge.links.udp import UdpLink
        h.dead = True
        h.drain_status()
        self.events.append(Event(self.t, f"worker {h.name}", f"worker process died: landing the vehicles of "
                                 f"group{'s' if len(h.spec.groups) > 1 else ''} {', '.join(h.spec.groups)}"))
        specs = h.spec.specs
        udp = self._udp_of(specs)
        modules = {m: RadioModule(m, UdpLink(self.clock, ep, name=m), list(ep), self.timing) for m, ep in udp.items()}
        node = GroupNode(f"{h.name}-rescue", specs, self.settings, self.airframe, self.clock, self.bus,
                         [self.index[v.sysid] for v in specs], modules, gains=self.gains)
        last = {v.sysid: v.state for g in h.latest for v in g.vehicles} if h.latest is not None else {}
        node.t = self.t
        for v in node.vehicles:
            v.state = "flying" if last.get(v.sysid) in ("taking off", "flying", "landing", "failsafe") else "disarmed"
            v.tm.armed = v.airborne = v.state == "flying"
            v.tm.fw_state = "flying" if v.tm.armed else "unknown"
        node._poses(self.t)                                  # noqa: SLF001 - start from the last poses
        node.references = ref_mod.ReferenceBatch([ref_mod.hold(p) for p in node.pos])
        node.ref_now = node.references.sample(self.t)
        node.command({"cmd": "land", "target": "all", "duration": self.settings.land_time})
        self.rescue.append(node)

    def run(self, max_time: float = float("inf")) -> dict:
        k, next_status = 0, 0.0
        # real time with a source that signals arrivals (hardware, the simulator process):
        # the loop wakes on each mocap frame, at most 1.5 periods apart when none comes
        wake_on = getattr(self.mocap.source, "wait", None) if not self.virtual and self.fleet is None else None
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
                self.mocap.tick(t)
                self._wake()
                self.events += mocap_events(self.mocap, self._mocap_seen)
                for h in self.handles:
                    h.drain_status()
                    if not h.dead and not h.process.is_alive():
                        self._node_died(h)
                for node in self.rescue:
                    node.tick(t)
                self._broadcast(self._commands_now(t))
                next_status = self._snapshot(t, next_status)
                if self._finished(t, max_time):
                    break
                k += 1
        finally:
            self._stop()
        return self.summary()

    def _stop(self) -> None:
        for h in self.handles:
            h.stop.value = True
            h.go.set()
        for h in self.handles:
            h.process.join(timeout=10)
            h.drain_status()
            if h.process.is_alive():
                h.process.terminate()
                h.process.join(timeout=2)
            h.go.close()
            h.done.close()

    def summary(self) -> dict:
        vehicles, events, latency, nodes = {}, list(self.events), {}, {}
        for h in self.handles:
            if h.final and "vehicles" in h.final:
                vehicles.update(h.final["vehicles"])
                events += [Event(**e) for e in h.final["events"]]
                latency[h.name] = h.final["latency_ms"]
                st = h.final["status"][0] if h.final["status"] else None
                nodes[h.name] = {"groups": h.final["groups"], "vehicles": len(h.spec.specs),
                                 "cpu_percent": round(st.cpu_percent, 1) if st else 0.0,
                                 "tick_ms": round(st.tick_ms, 3) if st else 0.0,
                                 "overruns": h.final["overruns"], "scheduling": h.final["scheduling"]}
            else:
                events += h.events
        for node in self.rescue:
            vehicles.update(node.summary())
            events += node.events
        overruns = sum(n["overruns"]["count"] for n in nodes.values())
        return {"flight_time_s": round(self.t, 3), "vehicles": vehicles, "latency_ms": latency, "nodes": nodes,
                "tick_overruns": overruns, "scheduling": self.scheduling,
                "clock_epoch_unix": round(self.clock.wall_epoch, 6),
                "supervisor_cpu_percent": round(100 * time.process_time() / max(time.monotonic() - self._wall0, 1e-9), 1),
                "events": [dataclasses.asdict(e) for e in sorted(events, key=lambda e: e.t)]}

    def close(self) -> None:
        self.bus.close()
