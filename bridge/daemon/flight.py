"""``microswarm fly``: validate everything, build the flight, fly it, summarise.

The flight itself is the supervisor's (``bridge/daemon/supervisor.py``): a mocap node, one
group node per group with its radio modules, and a scenario that sends the same
commands an operator would.  Here: the command line's checks, the loopback fleet
and radio medium for ``--sim``, the flight log, the live display and the exit status.
"""
from __future__ import annotations

import dataclasses
import math
import signal
import socket
import sys
import time

import numpy as np

from microswarm import airframe as airframe_mod
from microswarm.bridge.control.position import PositionGains
from microswarm.bridge.logs.writer import FlightLog, default_log_dir
from microswarm.bridge.loopback.build import build_loopback, loopback_fleet
from microswarm.bridge.loopback.firmware import check_airframe
from microswarm.bridge.daemon.scenario import SCENARIOS, Scenario
from microswarm.bridge.daemon.supervisor import Supervisor, check_radio_capacity
from microswarm.bridge.events import EventKind
from microswarm.bridge.network.remote import RemoteGroupsMissing, RemoteWorkers
from microswarm.bridge.network.session import open_session
from microswarm.clock import RealClock, VirtualClock
from microswarm.config import Config, check_flyable, load_config
from microswarm.errors import ConfigError


def gains_from(cfg: Config, airframe) -> PositionGains:
    g = PositionGains.default(airframe)
    c = cfg["control"]
    over = {k: np.array(c[k], float) for k in ("kp", "kv", "ki") if c[k] is not None}
    return dataclasses.replace(g, max_tilt=math.radians(c["max_tilt_deg"]), drag_feedforward=c["drag_feedforward"],
                               **over)


def manifest_for(cfg: Config, airframe) -> dict:
    return {"config": cfg.as_dict(), "airframe": airframe.as_dict(),
            "vehicles": [{"sysid": v.sysid, "group": v.group, "radio_module": v.radio_module,
                          "channel": v.channel} for v in cfg.vehicles]}


def open_log(arg: str | None, cfg: Config, airframe, sysids=None, started_unix=None) -> FlightLog | None:
    """``--log`` absent: None; ``--log`` alone: a timestamped directory under ./flights/.
    ``sysids``: the vehicles whose tlogs this host writes (default all; a remote group's
    worker writes its own)."""
    if arg is None:
        return None
    log_dir = default_log_dir() if arg == "" else arg
    if arg == "":
        log_dir.parent.mkdir(exist_ok=True)
    return FlightLog(log_dir, manifest_for(cfg, airframe), [v.sysid for v in cfg.vehicles] if sysids is None else sysids,
                     started_unix=started_unix)


def run_fly(args) -> int:
    """``microswarm fly``; returns the exit status."""
    if args.sim is None:
        return run_fly_hardware(args)
    if not 1 <= args.sim <= 250:
        raise ConfigError(None, "--sim", f"{args.sim} vehicles: must be 1..250")
    _check_scenario(args)
    plan = _load_plan(args)
    cfg = load_config(args.config, n_sim=args.sim)
    af = airframe_mod.load_airframe(cfg.airframe_path) if cfg.airframe_path else airframe_mod.load_airframe()
    if plan is not None and _is_csv_plan(args.plan):
        if len(plan) != args.sim:
            raise ConfigError(args.plan, "vehicles", f"{len(plan)} trajectories, --sim asks for {args.sim}")
        if getattr(args, "plan_frame", "grid") == "grid":      # Crazyswarm's relative=True
            plan = _anchor_relative(cfg, plan)
    if plan is not None:
        cfg = _vehicles_under_plan(cfg, af, plan, args)
    check_flyable(cfg)
    check_radio_capacity(cfg)
    if cfg["network"]["remote_groups"]:
        raise ConfigError(cfg.source, "network.remote_groups", "groups on other hosts fly with `fly CONFIG` against "
                          "`microswarm sim --host ADDR` or real vehicles, not with --sim (its world is in this host)")
    check_airframe(af)                      # the loopback firmware's mixer is built from one airframe
    views = _Views(args, cfg)
    clock = VirtualClock() if args.fast else RealClock()
    server = _command_server(args)
    log = open_log(args.log, cfg, af, started_unix=clock.wall_epoch)
    rng = np.random.default_rng(cfg["sim"]["seed"])
    scenario = Scenario("plan" if plan else args.scenario, args.duration, cfg["flight"],
                        cfg["layout"]["hover_height"], plan=plan, wait_for=_slow_to_arm(cfg))
    nodes = getattr(args, "nodes", None) or cfg["daemon"]["nodes"]
    if nodes == "auto":
        nodes = "inline" if args.fast else "process"
    medium = None
    if nodes == "inline":
        fleet, medium, links = build_loopback(cfg, af, clock, rng)
        sup = Supervisor.in_process(cfg, af, clock, links, fleet=fleet, scenario=scenario, log=log,
                         gains=gains_from(cfg, af), on_status=views.feed, commands=server,
                         gcs=_gcs_router(args, cfg, clock, server))
    elif not args.fast:
        return _fly_with_sim_process(args, cfg, af, clock, scenario, log, server, views)
    else:
        fleet = loopback_fleet(cfg, af, rng)
        vehicles_io, addresses = _udp_vehicles(cfg)
        fleet.attach(vehicles_io, {v.sysid: v.channel for v in cfg.vehicles})
        sup = Supervisor.in_workers(cfg, af, clock, addresses, mocap_source=fleet.mocap, fleet=fleet,
                                scenario=scenario, log_dir=log.dir if log else None, gains=gains_from(cfg, af),
                                on_status=views.feed, commands=server, gcs=_gcs_router(args, cfg, clock, server))
    try:
        return _fly(sup, args, log, medium, views=views)
    finally:
        if server is not None:
            server.close()


class _Views:
    """What the supervisor's status feeds a few times a second: the terminal dashboard (unless
    --headless) and ``--foxglove``'s live server, each in a process of its own.  Built before
    the flight (a port in use is a ConfigError before anything starts), its listener given to
    the supervisor at construction (:attr:`feed`), started by :func:`_fly` once the pose bus
    exists, closed at the end."""

    def __init__(self, args, cfg: Config):
        self.dashboard = self.live = None
        if getattr(args, "foxglove", None) is not None:
            from microswarm.bridge.daemon.foxglove_live import FoxgloveLive
            self.live = FoxgloveLive(args.foxglove, [v.sysid for v in cfg.vehicles], cfg["room"]["min"],
                                     cfg["room"]["max"])
        if not args.headless:
            from microswarm.bridge.operator.dashboard import DashboardProcess
            self.dashboard = DashboardProcess()

    @property
    def feed(self):
        """The supervisor's on_status, or None when there is no view (no status is made then)."""
        return self.on_status if self.dashboard is not None or self.live is not None else None

    def on_status(self, status) -> None:
        if self.dashboard is not None:
            self.dashboard.update(status)
        if self.live is not None:
            self.live.on_status(status)

    def start(self, sup) -> None:
        if self.live is not None:
            self.live.start(sup.bus, sup.index)
        if self.dashboard is not None:
            self.dashboard.__enter__()

    def close(self, sup, summary: dict | None) -> None:
        if self.dashboard is not None:
            self.dashboard.final(sup.status())      # the last view is the end of the flight
            self.dashboard.__exit__(None, None, None)
        if self.live is not None:
            self.live.close()
            if summary is not None:
                summary["foxglove"] = self.live.summary()


def _fly(sup, args, log, medium, after=None, views=None) -> int:
    """Run the supervisor to the end (or an interrupt), close the log, print the summary.
    ``after(summary)`` may add to the summary before the log is closed; ``views``, what the
    supervisor feeds (:class:`_Views`), are started here and closed at the end."""
    wall0 = time.monotonic()
    interrupted = False
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    # SIGUSR1: emergency stop of every vehicle, when the command socket cannot be reached
    previous_usr1 = signal.signal(signal.SIGUSR1, lambda *_: sup.request_estop("SIGUSR1"))
    if views is not None:
        views.start(sup)
    summary = None
    try:
        summary = _profiled(sup.run)
    except KeyboardInterrupt:
        interrupted = True
        summary = {**_summary_of(sup), "interrupted": True}
    except Exception as exc:   # reported as it is, after the log is closed with what is known
        summary = {**_summary_of(sup), "error": f"{type(exc).__name__}: {exc}"}
        raise
    finally:
        if views is not None:
            views.close(sup, summary)
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGUSR1, previous_usr1)
        if after is not None:
            after(summary)
        if log is not None:
            log.close(summary, ended_unix=sup.clock.unix_time(sup.t))
        sup.close()
    summary["wall_time_s"] = round(time.monotonic() - wall0, 2)
    if medium is not None:
        summary["radio_collisions"] = dict(medium.collisions)
    _print_summary(args, summary, log)
    if log is not None and (log.incomplete is not None or log.write_error is not None):
        print(f"microswarm fly: the flight log in {log.dir} is incomplete: "
              f"{log.incomplete or log.write_error.strerror}", file=sys.stderr)
        return 1
    if summary.get("ended_by"):
        print(f"microswarm fly: {summary['ended_by']}", file=sys.stderr)
        return 1
    if interrupted:
        return 1
    what = failed_endings(summary)
    if what:
        print(f"microswarm fly: {'; '.join(what)}", file=sys.stderr)
        return 1
    return 0


def failed_endings(summary: dict) -> list[str]:
    """What in a whole flight's summary makes ``fly`` exit 1, one phrase each: the vehicles
    that did not end disarmed, then each source whose flight a failsafe ended."""
    not_disarmed = sorted(int(k) for k, v in summary["vehicles"].items() if v["state"] != "disarmed")
    what = [f"vehicles {', '.join(map(str, not_disarmed))} did not end disarmed"] if not_disarmed else []
    return what + [f"{who}: {why}" for who, why in failsafe_landings(summary["events"]).items()]


def failsafe_landings(events) -> dict[str, str]:
    """{source: the first failsafe event's text} of a flight's events (dicts, as in the summary):
    the sources (a vehicle, a worker) whose flight a failsafe ended, not the scenario (exit 1,
    said which).  Decided by the events' kinds (``EventKind.failsafe``), never by their texts."""
    out: dict[str, str] = {}
    for e in events:
        if EventKind(e.get("kind", EventKind.NOTE)).failsafe and e["source"] not in out:
            out[e["source"]] = e["text"]
    return out


class SimProcess:
    """The loopback world of a real-time ``fly --sim N`` in a process of its own
    (``bridge/loopback/sim_server.py``): vehicles on UDP ports, mocap as a NatNet server, the daemon
    reaching both as it reaches hardware.  A context manager; raises RuntimeError if the
    simulator cannot start."""

    START_TIMEOUT = 60.0   # [s] to import, build the fleet and bind its ports (a loaded machine)

    def __init__(self, cfg: Config, airframe, host: str = "127.0.0.1"):
        import multiprocessing as mp
        from microswarm.bridge.loopback.sim_server import sim_process_main
        ctx = mp.get_context("fork")            # before any worker or mocap thread starts
        self._conn, child = ctx.Pipe(duplex=False)
        self._stop = ctx.Event()
        self.process = ctx.Process(target=sim_process_main, name="microswarm-sim", daemon=True,
                                   args=(cfg, airframe, host, child, self._stop, int(time.time_ns() % 2**32)))
        self.process.start()
        child.close()
        if not self._conn.poll(self.START_TIMEOUT):
            self.close()
            raise RuntimeError(f"the simulator process did not start within {self.START_TIMEOUT:g} s")
        try:
            info = self._conn.recv()
        except EOFError:
            self.close()
            raise RuntimeError(f"the simulator process exited (status {self.process.exitcode}) before it started") from None
        if "error" in info:
            self.close()
            raise RuntimeError(f"the simulator could not bind its ports: {info['error']}")
        self.host, self.udp_base, self.natnet_port = host, info["udp_base"], info["natnet_port"]
        self.scheduling = info.get("scheduling")
        self.figures: dict = {}

    def gone(self) -> str | None:
        """None while the simulator runs; else why the flight cannot go on (a watchdog)."""
        if self.process.is_alive():
            return None
        code = self.process.exitcode
        how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}"
        return (f"the simulator process died ({how}): its vehicles and mocap are gone, the flight ends "
                f"(the log keeps everything up to now)")

    def addresses(self, cfg: Config) -> dict:
        """sysid -> (host, port) of each vehicle's UDP endpoint."""
        return {v.sysid: (self.host, self.udp_base + v.sysid - 1) for v in cfg.vehicles}

    def close(self) -> None:
        """Stop the world (bounded: a few seconds at worst) and keep its figures."""
        self._stop.set()
        self.process.join(timeout=5.0)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=2.0)
        try:
            while self._conn.poll(0):
                self.figures = self._conn.recv()
        except (EOFError, OSError):
            pass
        self._conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fly_with_sim_process(args, cfg: Config, af, clock, scenario, log, server, views) -> int:
    """Real-time loopback: the simulator in its own process, the daemon as on hardware (UDP
    links, NatNet mocap through libmotioncapture, worker processes)."""
    from microswarm.mocap.sources import MotionCaptureSource, MocapError
    sched = _apply_daemon_scheduling(cfg)
    sim = SimProcess(cfg, af)
    source = sup = None
    try:
        try:
            source = MotionCaptureSource("optitrack", sim.host, {f"vehicle{v.sysid}": i for i, v in
                                                                 enumerate(cfg.vehicles)},
                                         clock, connect_timeout=max(10.0, cfg["mocap"]["connect_timeout"]),
                                         n=len(cfg.vehicles), latency_s=cfg["sim"]["mocap_latency"],
                                         port_command=sim.natnet_port)
        except MocapError as exc:
            print(f"microswarm fly: simulator mocap: {exc}", file=sys.stderr)
            return 1
        sup = Supervisor.in_workers(cfg, af, clock, sim.addresses(cfg), mocap_source=source, scenario=scenario,
                                log_dir=log.dir if log else None, gains=gains_from(cfg, af), commands=server,
                                gcs=_gcs_router(args, cfg, clock, server), on_status=views.feed,
                                watchdogs=[sim.gone])
        sup.scheduling = {"supervisor": sched, "sim": sim.scheduling}
        return _fly(sup, args, log, None, after=lambda summary: summary.update(sim=_sim_figures(sim)),
                    views=views)
    finally:
        if source is not None:
            source.close()
        sim.close()
        if server is not None:
            server.close()
        if sup is None and log is not None:
            log.close()


def _slow_to_arm(cfg: Config) -> frozenset:
    """Vehicles whose arm the take-off waits for: ArduPilot's (mode, pre-arm checks: seconds)."""
    return frozenset(v.sysid for v in cfg.vehicles if v.autopilot == "ardupilot")


def _sim_figures(sim: SimProcess) -> dict:
    sim.close()
    return sim.figures


def _apply_daemon_scheduling(cfg: Config) -> dict:
    from microswarm import scheduling
    d = cfg["daemon"]
    return scheduling.apply(d["cpus"], d["realtime"], d["nice"])


def _profiled(run):
    """run(), under cProfile into $MICROSWARM_PROFILE_DIR/supervisor.prof if that is set."""
    from microswarm import scheduling
    return scheduling.run_profiled("supervisor", run)


SIM_UDP_BASE = 14560        # `microswarm sim`'s default UDP port of vehicle 1 (DESIGN.md)


def vehicle_addresses(cfg: Config, source, specs) -> dict[int, tuple[str, int]]:
    """Each vehicle's MAVLink UDP address: ``vehicles[].udp``, else ``daemon.udp_host`` on port
    ``daemon.udp_base`` (0: 14560) + sysid - 1. ConfigError for a vehicle without one, or an
    address that does not resolve (checked before any process starts)."""
    host, base = cfg["daemon"]["udp_host"], cfg["daemon"]["udp_base"] or SIM_UDP_BASE
    wanted = {v.sysid for v in specs}
    out, missing = {}, []
    for k, v in enumerate(cfg.vehicles):
        if v.sysid not in wanted:
            continue
        if v.udp_address is not None:
            addr, key = v.udp_address, f"vehicles[{k}].udp"
        elif host:
            addr, key = (host, base + v.sysid - 1), "daemon.udp_host"
        else:
            missing.append(v.sysid)
            continue
        try:
            socket.getaddrinfo(addr[0], addr[1], socket.AF_INET, socket.SOCK_DGRAM)
        except (socket.gaierror, OSError) as exc:
            raise ConfigError(source, key, f"cannot resolve {addr[0]}: {exc}") from None
        out[v.sysid] = addr
    if missing:
        raise ConfigError(source, "vehicles[].udp", f"vehicles {missing} have no link address: give "
                          "vehicles[].udp or daemon.udp_host (UDP is the link this version flies; serial and CAN "
                          "modules are in bridge/links/)")
    return out


def remote_groups(cfg: Config) -> list[str]:
    """``network.remote_groups``, checked: groups of this config, and a listen endpoint for them."""
    from microswarm.bridge.daemon.supervisor import groups_of
    remote, groups = cfg["network"]["remote_groups"], groups_of(cfg)
    unknown = [g for g in remote if g not in groups]
    if unknown:
        raise ConfigError(cfg.source, "network.remote_groups", f"{', '.join(unknown)}: not a group of this config "
                          f"({', '.join(groups)})")
    if remote and not cfg["network"]["listen"]:
        raise ConfigError(cfg.source, "network.listen", "remote groups need an endpoint their workers connect to, "
                          "e.g. listen = [\"tcp/0.0.0.0:7447\"]")
    return list(remote)


class _Network:
    """The supervisor's zenoh session and, once the pose bus exists, its RemoteWorkers."""

    def __init__(self, cfg: Config, remote: list[str], security=None):
        from microswarm.bridge.daemon.supervisor import groups_of
        self.cfg, self.groups = cfg, {g: vs for g, vs in groups_of(cfg).items() if g in remote}
        self.session = open_session(listen=cfg["network"]["listen"], lease=cfg["network"]["lease"],
                                    where="network.listen", security=security)
        self.workers = None

    def remote(self, clock, bus):
        self.workers = RemoteWorkers(self.session, self.cfg["network"]["prefix"], self.groups, clock, bus)
        return self.workers

    def close(self) -> None:
        if self.workers is not None:
            self.workers.close()
        self.session.close()


def _network(cfg: Config, remote: list[str], security=None) -> _Network | None:
    return _Network(cfg, remote, security) if remote else None


def _network_security(cfg: Config, remote: list[str]):
    """The TLS files of the supervisor's zenoh session, checked before anything starts (a
    ConfigError names the file and key); prints the one warning line of plain TCP."""
    if not remote:
        return None
    from microswarm.bridge.network.security import session_security    # cryptography: only when used
    security = session_security(cfg, cfg["network"]["listen"], "network.listen", listening=True)
    if security.warning():
        print(f"microswarm fly: {security.warning()}", file=sys.stderr, flush=True)
    return security


def run_fly_hardware(args) -> int:
    """``microswarm fly CONFIG.toml``: real vehicles (or ``microswarm sim``) over UDP, mocap from
    a real system through libmotioncapture; group nodes as processes, real time."""
    from microswarm.mocap.sources import MotionCaptureSource, MocapError
    if args.config is None:
        raise ConfigError(None, "CONFIG.toml", "flying without --sim needs a configuration with the vehicles, "
                          "their links and the mocap system (see README, 'Flying real vehicles')")
    if args.fast:
        raise ConfigError(None, "--fast", "real vehicles fly in real time; --fast is for loopback (--sim N)")
    _check_scenario(args)
    cfg = load_config(args.config)
    if not cfg.vehicles:
        raise ConfigError(args.config, "vehicles", "no [[vehicles]] listed")
    check_flyable(cfg)
    if not cfg["mocap"]["system"]:
        raise ConfigError(args.config, "mocap.system", "a hardware flight needs a mocap system (e.g. optitrack)")
    remote = remote_groups(cfg)
    security = _network_security(cfg, remote)
    addresses = vehicle_addresses(cfg, args.config, [v for v in cfg.vehicles if v.group not in remote])
    check_radio_capacity(cfg)
    af = airframe_mod.load_airframe(cfg.airframe_path) if cfg.airframe_path else airframe_mod.load_airframe()
    if cfg.signing_key() is None:      # anyone on the vehicles' network can then read and write them
        print("microswarm fly: warning: no [signing] key: the vehicles' telemetry and the daemon's commands are "
              "not authenticated (docs/trust.md)", file=sys.stderr, flush=True)
    clock = RealClock()
    views = _Views(args, cfg)
    m = cfg["mocap"]
    options = {"port_command": m["port"]} if m["system"] == "optitrack" else {}
    try:
        source = MotionCaptureSource(m["system"], m["hostname"], {v.rigid_body: i for i, v in enumerate(cfg.vehicles)},
                                     clock, axis_up=m["axis_up"], connect_timeout=m["connect_timeout"],
                                     n=len(cfg.vehicles), latency_s=m["latency"], **options)
    except MocapError as exc:
        print(f"microswarm fly: {exc}", file=sys.stderr)
        return 1
    server = _command_server(args)
    log = open_log(args.log, cfg, af, sorted(addresses), started_unix=clock.wall_epoch)
    scenario = Scenario(args.scenario, args.duration, cfg["flight"], cfg["layout"]["hover_height"],
                        wait_for=_slow_to_arm(cfg))
    sup = network = None
    try:
        sched = _apply_daemon_scheduling(cfg)
        network = _network(cfg, remote, security)
        try:
            sup = Supervisor.in_workers(cfg, af, clock, addresses, mocap_source=source, scenario=scenario,
                                        log_dir=log.dir if log else None, gains=gains_from(cfg, af),
                                        commands=server, remote=network.remote if network else None,
                                        gcs=_gcs_router(args, cfg, clock, server), on_status=views.feed)
        except RemoteGroupsMissing as exc:
            print(f"microswarm fly: {exc}", file=sys.stderr)
            return 1
        sup.scheduling = {"supervisor": sched}
        return _fly(sup, args, log, None, views=views)
    finally:
        if network is not None:
            network.close()
        source.close()
        if server is not None:
            server.close()
        if sup is None and log is not None:
            log.close()


def _gcs_router(args, cfg: Config, clock, server):
    """The ground-station endpoints of ``[gcs] endpoints`` and ``--gcs``, or None."""
    urls = list(cfg["gcs"]["endpoints"]) + list(getattr(args, "gcs", None) or [])
    if not urls:
        return None
    from microswarm.bridge.daemon.gcs import GcsRouter
    commands = cfg.gcs_commands()
    if commands == "any":
        print("microswarm fly: warning: [gcs] commands = \"any\": every peer that reaches a ground-station endpoint "
              "can arm, take off, land and terminate the vehicles (docs/trust.md)", file=sys.stderr, flush=True)
    f = cfg["flight"]
    return GcsRouter(urls, [v.sysid for v in cfg.vehicles], clock, server, commands=commands,
                     key=cfg.signing_key(), arm_wait=2 * f["arm_timeout"] * f["arm_retries"] + 1.0)


def _command_server(args):
    """The command socket for ``microswarm ctl``: in real time, or wherever --socket asks; the
    supervisor serves it (bridge/operator/server.py).

    A virtual-time flight outruns any operator, so ``--fast`` opens none unless asked
    (and parallel test flights do not contend for the default path).  A socket in use
    is a ConfigError (exit 2), found before any node starts."""
    from microswarm.bridge.operator.transport import CommandSocket
    if args.fast and getattr(args, "socket", None) is None:
        return None
    return CommandSocket(getattr(args, "socket", None))


def _load_plan(args):
    """``--plan``: {sysid: PiecewisePolynomial}, or None; a plan that failed its check is refused.
    Crazyswarm CSVs (``a.csv,b.csv,...``: vehicle k flies the k-th) start at time 0 wherever
    their pieces put them; with ``--plan-frame grid`` :func:`_anchor_relative` moves each to its
    vehicle's hover point, with ``world`` they fly where they are written.  A PLAN.json is
    written in the room's frame and its vehicles start under its starts: both frames fly it
    where it is written."""
    if getattr(args, "plan", None) is None:
        return None
    if _is_csv_plan(args.plan):
        from microswarm.planner.crazyswarm_csv import read_csv
        return {k + 1: read_csv(path) for k, path in enumerate(p for p in args.plan.split(",") if p)}
    from microswarm.planner.errors import PlanCheckFailed
    from microswarm.planner.plan import load_plan
    plan = load_plan(args.plan)
    try:
        return plan.references()
    except PlanCheckFailed as exc:
        raise ConfigError(args.plan, "check", f"the plan failed its sampled check, fly refuses it: {exc}") from None


def _is_csv_plan(arg: str) -> bool:
    return all(p.lower().endswith(".csv") for p in arg.split(",") if p)


def _anchor_relative(cfg: Config, plan: dict) -> dict:
    """Crazyswarm flies a CSV relative to where the vehicle is: each trajectory shifted so
    that it starts at its vehicle's grid position, at the hover height."""
    out = {}
    for spec, sysid in zip(cfg.vehicles, sorted(plan)):
        tr = plan[sysid]
        start = np.array([spec.start[0], spec.start[1], cfg["layout"]["hover_height"]])
        out[sysid] = tr.moved(start - tr.sample(tr.t_start).pos)
    return out


def _vehicles_under_plan(cfg: Config, af, plan: dict, args) -> Config:
    """Loopback vehicles on the floor under their trajectories' starts, system ids from the plan."""
    if len(plan) != args.sim:
        raise ConfigError(args.plan, "vehicles", f"the plan has {len(plan)} vehicles, --sim asks for {args.sim}")
    if args.config is not None and any(v.sysid not in plan for v in cfg.vehicles) and cfg.source != "<built-in>":
        raise ConfigError(args.config, "vehicles", "the config's vehicle ids differ from the plan's")
    # a plan's own check is not trusted: every trajectory flown is finite and inside this
    # room, above its floor, and no two vehicles' rotors touch
    from microswarm.bridge.operator.schema import CommandError, check_separation, check_trajectory
    from microswarm.config import SAFETY_DISTANCE
    room = (np.asarray(cfg["room"]["min"], float), np.asarray(cfg["room"]["max"], float))
    csv = _is_csv_plan(args.plan)
    files = [p for p in args.plan.split(",") if p] if csv else []
    world = csv and getattr(args, "plan_frame", "grid") == "world"
    source = (lambda sysid: files[sorted(plan).index(sysid)]) if csv else (lambda sysid: args.plan)
    for sysid, tr in plan.items():
        try:
            check_trajectory(tr, room, f"vehicle {sysid}'s trajectory")
        except CommandError as exc:
            hint = ""
            if world and tr.sample(tr.t_start).pos[2] < room[0][2] + 0.1:
                # Crazyswarm's own sets (figure8, crossing4) start at z = 0: written for relative=True
                hint = "; it starts on the floor: a file written relative to the hover point flies with --plan-frame grid"
            raise ConfigError(source(sysid), f"vehicles (sysid {sysid})", f"{exc}{hint}") from None
    if world:       # the start layout is the files' first points: the vehicles stand under them
        ids = sorted(plan)
        xy = np.array([plan[s].sample(plan[s].t_start).pos[:2] for s in ids])
        for i in range(len(ids)):
            for j in range(i + 1, len(ids)):
                d = float(np.linalg.norm(xy[i] - xy[j]))
                if d < SAFETY_DISTANCE - 1e-9:
                    raise ConfigError(source(ids[j]), "first point", f"vehicles {ids[i]} and {ids[j]} would start "
                                      f"{d:.2f} m apart under their trajectories' first points, closer than the "
                                      f"{SAFETY_DISTANCE} m safety distance (eq. 15)")
    try:
        check_separation(plan, af.tip_to_tip, "the plan")
    except CommandError as exc:
        hint = "; files written in the room's frame fly with --plan-frame world" if csv and not world else ""
        raise ConfigError(args.plan, "vehicles", f"{exc}{hint}") from None
    ordered = sorted(plan)
    specs = []
    for spec, sysid in zip(cfg.vehicles, ordered):
        p = plan[sysid].sample(plan[sysid].t_start).pos
        specs.append(dataclasses.replace(spec, sysid=sysid, start=(float(p[0]), float(p[1]), 0.0)))
    return dataclasses.replace(cfg, vehicles=tuple(specs))


MAX_DURATION = 7 * 24 * 3600.0   # [s] the longest flight asked for on the command line


def _check_scenario(args) -> None:
    if not (0 < args.duration <= MAX_DURATION):
        raise ConfigError(None, "--duration", f"must be a positive number of seconds, at most {MAX_DURATION:g} "
                          f"(a week), got {args.duration:g}")
    if args.scenario not in SCENARIOS:
        raise ConfigError(None, "--scenario", f"unknown scenario {args.scenario!r} (known: {', '.join(SCENARIOS)})")


def _udp_vehicles(cfg: Config):
    """Loopback vehicles on UDP ports base + sysid - 1 (a free range unless daemon.udp_base)."""
    from microswarm.bridge.loopback.udp_vehicles import UdpVehicles
    channels = {v.sysid: v.channel for v in cfg.vehicles}
    bases = [cfg["daemon"]["udp_base"]] if cfg["daemon"]["udp_base"] else list(
        np.random.default_rng().integers(20000, 60000 - 256, 8))
    for base in bases:
        try:
            io = UdpVehicles(channels, int(base))
        except OSError as exc:
            error = exc
            continue
        return io, {s: ("127.0.0.1", int(base) + s - 1) for s in channels}
    raise ConfigError(cfg.source, "daemon.udp_base", str(error))


def _summary_of(sup) -> dict:
    """The supervisor's summary, or as much as can be had when the flight broke."""
    try:
        return sup.summary()
    except Exception as exc:   # noqa: BLE001 - the log must still be closed
        return {"flight_time_s": round(getattr(sup, "t", 0.0), 3), "vehicles": {}, "events": [],
                "summary_error": f"{type(exc).__name__}: {exc}"}


def _raise_interrupt(*_):
    raise KeyboardInterrupt


SUMMARY_ROWS = 40     # vehicles printed one line each at the end of a flight; beyond, states and the worst
WORST_ROWS = 10


def _print_summary(args, summary: dict, log) -> None:
    n = len(summary["vehicles"])
    what = f"plan {args.plan}" if getattr(args, "plan", None) else f"scenario {args.scenario}"
    print(f"flight of {n} vehicles, {what}: "
          f"{summary['flight_time_s']:.2f} s flight time in {summary['wall_time_s']:.2f} s wall time")
    rows = list(summary["vehicles"].items())
    if n > SUMMARY_ROWS:                 # a large swarm: its states in one line, then its worst vehicles
        from microswarm.sightings import vehicle_set
        by_state: dict[str, list[int]] = {}
        for sysid, v in rows:
            by_state.setdefault(v["state"], []).append(int(sysid))
        print("  " + "; ".join(f"{state}: {vehicle_set(ids, n)}" for state, ids in sorted(by_state.items())))
        rows = sorted(rows, key=lambda kv: -kv[1]["max_setpoint_gap_s"])[:WORST_ROWS]
        print(f"  the {len(rows)} largest setpoint gaps:")
    for sysid, v in rows:
        print(f"  vehicle {sysid:>3} [{v['group']}]: {v['state']:<10} setpoints {v['setpoints']:6d} "
              f"(largest gap {1e3 * v['max_setpoint_gap_s']:.1f} ms), telemetry {v['telemetry_frames']} frames, "
              f"{v['telemetry_lost']} lost, mocap samples {v['mocap_used']}")
    from microswarm.bridge.status import Event, merge_vehicle_events
    for e, count in merge_vehicle_events([Event(**d) for d in summary["events"]], n):
        print(f"  t = {e.t:.2f} s {e.source}: {e.text}" + (f" ({count} events)" if count > 1 else ""))
    if summary.get("radio_collisions"):
        print(f"  radio collisions by channel: {summary['radio_collisions']}")
    if log is not None:
        print(f"log: {log.dir}")
