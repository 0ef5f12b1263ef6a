"""``microswarm sim``: loopback vehicles as separate MAVLink endpoints, and their mocap.

N vehicles (numpy plant + the real C firmware at 600 Hz) run in real time.  Vehicle k
listens on UDP 127.0.0.1:(PORT + k - 1) (``--host ADDR``: on ADDR) and answers the address
of the last datagram it received (DESIGN.md) and every other peer heard in the last 5 s,
as SITL vehicles do, so the daemon and a MAVLink ground station share it as they would a
WiFi vehicle.  Their poses, from the mocap model (noise, latency,
dropouts), are served as an OptiTrack NatNet server (unicast, 127.0.0.1, command port
CMD and data port CMD + 1; rigid body k is ``vehicle<k>``, z-up, ENU metres), which
``microswarm fly`` reads through libmotioncapture like a real OptiTrack system.
Runs until interrupted.
"""
from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import time

import numpy as np

from microswarm import airframe as airframe_mod, scheduling
from microswarm.bridge.loopback.firmware import check_airframe
from microswarm.bridge.loopback.udp_vehicles import DEFAULT_UDP_BASE, UdpVehicles
from microswarm.clock import RealClock
from microswarm.config import check_flyable, load_config
from microswarm.signing import load_key
from microswarm.errors import ConfigError

DEFAULT_NATNET_PORT = 1510
SLIP = 0.05                 # [s] further behind real time than this: the world slips (see SimWorld.run)
MAX_DURATION = 7 * 24 * 3600.0   # [s] the longest run asked for on the command line
REPORT_PERIOD = 5.0         # [s] between one-line progress reports


def add_parser(sub) -> None:
    p = sub.add_parser("sim", help="run loopback vehicles as UDP MAVLink endpoints with NatNet mocap",
                       description=__doc__.split("\n\n")[1].replace("\n", " "),
                       epilog="example: microswarm sim --vehicles 4 &  microswarm fly examples/sim-udp.toml")
    p.add_argument("--vehicles", type=int, required=True, metavar="N", help="number of vehicles (1..250)")
    p.add_argument("--udp-base", type=int, default=DEFAULT_UDP_BASE, metavar="PORT",
                   help=f"UDP port of vehicle 1; vehicle k uses PORT + k - 1 (default {DEFAULT_UDP_BASE})")
    p.add_argument("--natnet-port", type=int, default=DEFAULT_NATNET_PORT, metavar="CMD",
                   help=f"NatNet command port; data goes to CMD + 1 (default {DEFAULT_NATNET_PORT})")
    p.add_argument("--host", default="127.0.0.1", metavar="ADDR",
                   help="address the UDP vehicles and the NatNet server bind to, e.g. this host's address on the "
                        "lab network so that a daemon on another host reaches them (default 127.0.0.1)")
    p.add_argument("--config", metavar="CONFIG.toml", help="room, layout, airframe and sim noise (see README)")
    p.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                   help="stop after this long (default: run until interrupted)")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help="MAVLink 2 signing: the vehicles sign every frame and drop unsigned or badly signed "
                        "ones (a file of 64 hex digits, mode 0600; DESIGN.md); default: [signing] key_file of "
                        "the config, else none")


def run(args) -> int:
    from microswarm.mocap.natnet_server import NatNetError
    if not 1 <= args.vehicles <= 250:
        raise ConfigError(None, "--vehicles", f"{args.vehicles}: must be 1..250")
    if not 1 <= args.udp_base <= 65535 - args.vehicles:
        raise ConfigError(None, "--udp-base", f"{args.udp_base}: ports PORT..PORT+N-1 must be valid")
    if not 1 <= args.natnet_port <= 65534:
        raise ConfigError(None, "--natnet-port", f"{args.natnet_port}: the command port CMD and the data port "
                          "CMD + 1 must both be 1..65535")
    if args.duration is not None and not 0 < args.duration <= MAX_DURATION:
        raise ConfigError(None, "--duration", f"must be a positive number of seconds, at most {MAX_DURATION:g} "
                          f"(a week), got {args.duration:g}")
    try:
        socket.getaddrinfo(args.host, None, socket.AF_INET)
    except (socket.gaierror, UnicodeError) as exc:
        raise ConfigError(None, "--host", f"cannot resolve {args.host}: {exc}") from None
    cfg = load_config(args.config, n_sim=args.vehicles)
    check_flyable(cfg)
    af = airframe_mod.load_airframe(cfg.airframe_path) if cfg.airframe_path else airframe_mod.load_airframe()
    check_airframe(af)
    key = load_key(args.signing_key) if args.signing_key else cfg.signing_key()
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    try:
        world = SimWorld(cfg, af, args.udp_base, args.natnet_port, host=args.host, signing_key=key)
    except OSError as exc:
        raise ConfigError(None, "--udp-base" if "ddress" not in str(exc) else "--host", str(exc)) from None
    except NatNetError as exc:
        raise ConfigError(None, "--natnet-port", str(exc)) from None
    print(f"microswarm sim: {args.vehicles} vehicles on UDP {args.host}:{args.udp_base}.."
          f"{args.udp_base + args.vehicles - 1}, NatNet on {args.host}:{world.natnet.command_port} "
          f"(data {world.natnet.data_port}); Ctrl-C to stop", flush=True)
    try:
        world.run(lambda: bool(stop), args.duration, report=lambda line: print(line, flush=True))
    except KeyboardInterrupt:
        pass
    finally:
        world.close()
    print("microswarm sim: stopped", file=sys.stderr)
    return 0


class SimWorld:
    """The loopback world in real time: the fleet (plant, sensors, C firmware at 600 Hz) on
    UDP endpoints, and its mocap as a NatNet server.  Reached only as hardware is: MAVLink
    over UDP and NatNet.  Raises OSError (UDP ports) or NatNetError (NatNet port)."""

    def __init__(self, cfg, airframe, udp_base: int, natnet_port: int, host: str = "127.0.0.1",
                 signing_key: bytes | None = None):
        from microswarm.mocap.natnet_server import NatNetServer
        from microswarm.bridge.loopback.build import loopback_fleet
        self.cfg = cfg
        self.fleet = loopback_fleet(cfg, airframe, np.random.default_rng(cfg["sim"]["seed"]), signing_key)
        channels = {v.sysid: v.sysid for v in cfg.vehicles}        # one endpoint per vehicle, keyed by sysid
        self.io = UdpVehicles(channels, udp_base, host=host)
        self.fleet.attach(self.io, channels)
        try:
            self.natnet = NatNetServer({v.sysid: f"vehicle{v.sysid}" for v in cfg.vehicles}, host=host,
                                       command_port=natnet_port)
        except BaseException:
            self.io.close()
            raise
        self.sysid_of = np.array([v.sysid for v in cfg.vehicles])
        self.behind_max = 0.0          # [s] the worst lag of a tick behind real time
        self.slips = 0                 # times the world fell more than SLIP behind and slipped
        self.slipped = 0.0             # [s] real time the world did not simulate
        self.slip_times: list[tuple[float, float]] = []   # (Unix time [s], length [s]) of each slip
        self.ticks = 0                 # 600 Hz ticks run
        self.mocap_policy = None       # the mocap thread's scheduling, once run
        self._next_report = REPORT_PERIOD
        self.frame_no = 0              # NatNet frames published

    def run(self, should_stop, duration: float | None = None, report=None) -> None:
        """Advance in real time, one 600 Hz firmware tick at a time, until ``should_stop()`` or
        ``duration`` [s].  The tick from s to s + dt runs when the wall clock reaches s, on the
        datagrams that have arrived by then, as a vehicle's firmware takes them at its tick; each
        mocap frame is served when it arrives (its sample time + the mocap latency) by
        :class:`_MocapService`'s thread, as a mocap system serves its frames whatever the
        vehicles cost.  Raises what the mocap thread met."""
        clock = RealClock()
        fleet = self.fleet
        dt = fleet.dt
        k, self._next_report = 0, REPORT_PERIOD
        service = _MocapService(self, clock)
        try:
            while not should_stop() and (duration is None or k * dt < duration):
                s = k * dt
                clock.sleep_until(s)
                fleet.advance_to(s + dt)
                service.captured()
                k += 1
                self._account(clock, s, dt, report)
        finally:
            service.stop()
            self.ticks = k
            self.mocap_policy = service.policy
        service.check()

    def _account(self, clock, s: float, dt: float, report) -> None:
        """After the tick from s [s]: its lateness, a slip if the world fell too far behind, and
        the progress line every REPORT_PERIOD."""
        behind = clock.now() - s            # this tick's lateness, its compute included
        self.behind_max = max(self.behind_max, behind)
        if behind > SLIP:
            # The process was not run for a while (a loaded or paused host): rather than
            # fly the vehicles through the lost time in a burst, with their setpoints held
            # back, the world slips, as a paused world would.  Counted and reported.
            clock.shift(behind - dt)
            self.slips += 1
            self.slipped += behind - dt
            if len(self.slip_times) < 1000:
                self.slip_times.append((round(time.time(), 3), round(behind - dt, 4)))
        if report is not None and s >= self._next_report:
            fleet = self.fleet
            st = [fleet.firmware.status(i)["state_name"] for i in range(fleet.n)]
            report(f"  t = {s:6.1f} s: {sum(v == 'flying' for v in st)} flying, {st.count('disarmed')} disarmed, "
                   f"{self.natnet.stats['frames']} mocap frames, {len(self.natnet.clients)} NatNet clients, "
                   f"behind real time {1e3 * max(0.0, clock.now() - s - dt):.1f} ms")
            self._next_report += REPORT_PERIOD

    def step(self, t: float) -> None:
        """Advance the fleet to t [s] and serve the mocap frames that have arrived by then, at
        once (tools/bench/loopback_speed.py: the world's cost, not its timing)."""
        self.fleet.advance_to(t)
        self._serve(self.fleet.mocap.ready(t), t)

    def _serve(self, frames, t: float) -> None:
        """Mocap frames to the NatNet clients at time t [s] (their latency: t less the sample time)."""
        for frame in frames:
            self.frame_no += 1
            seen = frame.vehicle
            self.natnet.publish_arrays(self.frame_no, frame.t_sample, self.sysid_of[seen], frame.pos[seen],
                                       frame.quat[seen], latency=t - frame.t_sample)

    def close(self) -> None:
        self.natnet.close()
        self.io.close()




class _MocapService:
    """The world's mocap frames served from a thread of their own, each when it arrives: the
    thread sleeps until the oldest captured frame's arrival (its sample time + the mocap
    latency) and sends it, while the world's thread goes on with the vehicles' ticks (the
    firmware and the plant, mostly in C and numpy, which let the thread in).  At real-time
    priority it runs one above the world's ticks.  A failure in the thread is raised in the
    world's, at its next tick."""

    SWITCH_INTERVAL = 0.0002     # [s] the interpreter hands the thread the GIL within this

    def __init__(self, world: SimWorld, clock) -> None:
        self.world, self.clock, self.mocap = world, clock, world.fleet.mocap
        self.error: BaseException | None = None
        self._halt = False
        self._queued = threading.Event()
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(self.SWITCH_INTERVAL)
        self._policy = _thread_policy()
        self.policy = "SCHED_OTHER" if self._policy is None else \
            f"{scheduling.policy_name(self._policy[0])} {self._policy[1].sched_priority}"
        self._thread = threading.Thread(target=self._run, name="mocap-service", daemon=True)
        self._thread.start()

    def captured(self) -> None:
        """After each tick: a frame may wait now (raises what the thread met)."""
        self.check()
        if not self._queued.is_set() and self.mocap.next_arrival() is not None:
            self._queued.set()

    def check(self) -> None:
        """Raise what the thread met, if anything."""
        if self.error is not None:
            raise self.error

    def stop(self) -> None:
        self._halt = True
        self._queued.set()
        self._thread.join(timeout=1.0)
        sys.setswitchinterval(self._switch)

    def _run(self) -> None:
        try:
            if self._policy is not None:
                try:
                    os.sched_setscheduler(0, *self._policy)    # 0: this thread
                except OSError as exc:       # refused: the thread serves on the normal policy
                    self.policy = f"SCHED_OTHER ({self.policy} refused: {exc})"
            while not self._halt:
                arrival = self.mocap.next_arrival()
                if arrival is None:
                    self._queued.wait(0.05)
                    self._queued.clear()
                    continue
                # one sleep, not the clock's 1 ms pieces: each piece would take the GIL back
                # from the world's thread (this CPU is awake with its 600 Hz ticks anyway)
                time.sleep(max(0.0, min(arrival - self.clock.now(), 0.05)))
                if self.clock.now() >= arrival:
                    self.world._serve(self.mocap.ready(arrival), arrival)
        except BaseException as exc:     # the world's thread raises it
            self.error = exc


def _thread_policy():
    """The mocap thread's scheduling: this process's real-time policy one priority above, if it
    has one (a thread starts on the normal policy under SCHED_RESET_ON_FORK), else None."""
    policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    if policy not in (getattr(os, "SCHED_FIFO", -1), getattr(os, "SCHED_RR", -1)):
        return None
    return policy, os.sched_param(os.sched_getparam(0).sched_priority + 1)


def sim_process_main(cfg, airframe, host: str, ready, stop, seed_ports: int) -> None:
    """Entry point of ``fly --sim N``'s simulator process (real time): bind free ports, say
    where (``ready.send``), run until ``stop`` is set or the daemon dies, then send its
    figures.  Pinned to ``[sim] cpus`` if given.  With ``$MICROSWARM_PROFILE_DIR`` set, the
    run is profiled into ``sim.prof`` there (as the workers are, bridge/daemon/workers.py)."""
    return scheduling.run_profiled("sim", _sim_process_main, cfg, airframe, host, ready, stop, seed_ports)


def _sim_process_main(cfg, airframe, host: str, ready, stop, seed_ports: int) -> None:
    from microswarm.mocap.natnet_server import NatNetError
    parent = scheduling.die_with_parent()
    scheduling.name_process("microswarm-sim")
    signal.signal(signal.SIGINT, signal.SIG_IGN)        # the daemon decides when the world ends
    # the world stands in for the mocap system and the vehicles: with a real-time daemon it runs
    # at real-time priority too, below the daemon's (nothing of the host's cuts into a frame)
    sched = scheduling.apply(cfg["sim"]["cpus"], cfg["daemon"]["realtime"], priority=scheduling.SIM_PRIORITY)
    rng = np.random.default_rng(seed_ports)
    world, error = None, None
    for _ in range(8):
        base = int(rng.integers(20000, 60000 - 256))
        try:
            world = SimWorld(cfg, airframe, base, 0, host=host)
            break
        except (OSError, NatNetError) as exc:
            error = exc
    if world is None:
        ready.send({"error": str(error)})
        return
    ready.send({"udp_base": base, "natnet_port": world.natnet.command_port, "scheduling": sched})
    try:
        world.run(lambda: stop.is_set() or os.getppid() != parent)
    finally:
        world.close()
        ready.send({"behind_max_ms": round(1e3 * world.behind_max, 2), "ticks": world.ticks,
                    "slips": world.slips, "cpu_s": round(time.process_time(), 3), "slip_times": world.slip_times, "slipped_ms": round(1e3 * world.slipped, 1),
                    "natnet_frames": world.natnet.stats["frames"], "scheduling": sched,
                    "mocap_thread": world.mocap_policy})
