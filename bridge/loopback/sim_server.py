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

import signal
import socket
import sys
import time

import numpy as np

from microswarm import airframe as airframe_mod
from microswarm.bridge.loopback.firmware import check_airframe
from microswarm.bridge.loopback.udp_vehicles import DEFAULT_UDP_BASE, UdpVehicles
from microswarm.clock import RealClock
from microswarm.config import check_flyable, load_config
from microswarm.signing import load_key
from microswarm.errors import ConfigError

DEFAULT_NATNET_PORT = 1510
TICK = 0.01                 # [s] the loop advances the fleet and serves mocap every 10 ms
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
        self.ticks = 0
        self.frame_no = 0              # NatNet frames published

    def run(self, should_stop, duration: float | None = None, report=None) -> None:
        """Advance in real time, 10 ms at a time, until ``should_stop()`` or ``duration`` [s]; each
        mocap frame is served when it arrives (its sample time + the mocap latency), as a mocap
        system serves its frames: not when the fleet's step that took it ends, which would move
        each frame with the step's cost (every other step carries the vehicles' telemetry: at 250
        vehicles the frames came 7.5 and 12.5 ms apart by turns)."""
        clock = RealClock()
        k, next_report = 0, REPORT_PERIOD
        fleet, natnet = self.fleet, self.natnet
        while not should_stop() and (duration is None or k * TICK < duration):
            t = k * TICK
            clock.sleep_until(t)
            self.step(t)
            behind = clock.now() - t
            self.behind_max = max(self.behind_max, behind)
            if behind > SLIP:
                # The process was not run for a while (a loaded or paused host): rather than
                # fly the vehicles through the lost time in a burst, with their setpoints held
                # back, the world slips, as a paused world would.  Counted and reported.
                clock.shift(behind - TICK)
                self.slips += 1
                self.slipped += behind - TICK
                if len(self.slip_times) < 1000:
                    self.slip_times.append((round(time.time(), 3), round(behind - TICK, 4)))
            if report is not None and t >= next_report:
                st = [fleet.firmware.status(i)["state_name"] for i in range(fleet.n)]
                report(f"  t = {t:6.1f} s: {sum(s == 'flying' for s in st)} flying, {st.count('disarmed')} disarmed, "
                       f"{natnet.stats['frames']} mocap frames, {len(natnet.clients)} NatNet clients, "
                       f"behind real time {1e3 * max(0.0, clock.now() - t):.1f} ms")
                next_report += REPORT_PERIOD
            self._serve_until(clock, t + TICK)
            k += 1
        self.ticks = k

    def _serve_until(self, clock, end: float) -> None:
        """The mocap frames due before ``end`` [s], each at its arrival time (waiting for it)."""
        while (arrival := self.fleet.mocap.next_arrival()) is not None and arrival < end:
            clock.sleep_until(arrival)
            self._serve(self.fleet.mocap.ready(arrival), arrival)

    def step(self, t: float) -> None:
        """Advance the fleet to t [s] and serve the mocap frames that have arrived by then."""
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




def sim_process_main(cfg, airframe, host: str, ready, stop, seed_ports: int) -> None:
    """Entry point of ``fly --sim N``'s simulator process (real time): bind free ports, say
    where (``ready.send``), run until ``stop`` is set or the daemon dies, then send its
    figures.  Pinned to ``[sim] cpus`` if given.  With ``$MICROSWARM_PROFILE_DIR`` set, the
    run is profiled into ``sim.prof`` there (as the workers are, bridge/daemon/workers.py)."""
    from microswarm import scheduling
    return scheduling.run_profiled("sim", _sim_process_main, cfg, airframe, host, ready, stop, seed_ports)


def _sim_process_main(cfg, airframe, host: str, ready, stop, seed_ports: int) -> None:
    from microswarm import scheduling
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
    import os
    try:
        world.run(lambda: stop.is_set() or os.getppid() != parent)
    finally:
        world.close()
        ready.send({"behind_max_ms": round(1e3 * world.behind_max, 2), "ticks": world.ticks,
                    "slips": world.slips, "cpu_s": round(time.process_time(), 3), "slip_times": world.slip_times, "slipped_ms": round(1e3 * world.slipped, 1),
                    "natnet_frames": world.natnet.stats["frames"], "scheduling": sched})
