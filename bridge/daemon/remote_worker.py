"""``microswarm worker``: the groups of a flight whose supervisor runs on another host.

The worker loads the same configuration as the supervisor, joins it over zenoh for the
groups named (``--groups``), and flies them as the supervisor's own workers do: one node
process (bridge/daemon/workers.py) with the groups' radio links on this host, ticking on
each pose sample, writing the tlogs of its vehicles into ``--log DIR``. Poses arrive from
the supervisor onto a pose bus of this host, commands are forwarded to the node, and the
node's status and events go back five times a second. When the supervisor ends the flight
the worker sends its final report and exits 0; when the supervisor is gone (its session
ended) the worker stops its node and exits 1, its vehicles left to their onboard failsafe.
"""
from __future__ import annotations

import functools
import os
import signal
import sys
import time

from microswarm import airframe as airframe_mod
from microswarm.bridge.daemon.supervisor import (check_radio_capacity, groups_of, node_settings, radio_timing,
                                                 worker_log)
from microswarm.bridge.daemon.workers import NodeSpec, start_nodes, stop_nodes
from microswarm.bridge.network.remote import default_worker_name, this_host
from microswarm.bridge.network.security import session_security
from microswarm.bridge.network.session import open_session
from microswarm.bridge.network.worker_link import CLOCK_PERIOD, SupervisorLink, json_final
from microswarm.config import load_config
from microswarm.errors import ConfigError
from microswarm.mocap.pose_bus import PoseBus

LOOP_PERIOD = 0.05        # [s] between two passes of the worker's forwarding loop
STATUS_PERIOD = 0.2       # [s] between two status reports to the supervisor


def run_worker(args) -> int:
    """Returns the exit status (0: the supervisor ended the flight; 1: it was lost or refused us)."""
    from microswarm.bridge.daemon.flight import gains_from, vehicle_addresses
    cfg = load_config(args.config)
    groups = groups_of(cfg)
    names = [g.strip() for g in args.groups.split(",") if g.strip()]
    unknown = [g for g in names if g not in groups]
    if not names or unknown:
        raise ConfigError(args.config, "--groups", f"{', '.join(unknown) or 'no group'}: the groups of this "
                          f"config are {', '.join(groups)}")
    connect = [args.connect] if args.connect else list(cfg["network"]["connect"])
    if not connect:
        raise ConfigError(args.config, "network.connect", "no endpoint to reach the supervisor: give --connect "
                          "ENDPOINT (e.g. tls/10.0.0.1:7447) or network.connect")
    security = session_security(cfg, connect, "--connect" if args.connect else "network.connect", listening=False)
    if security.warning():
        print(f"microswarm worker: {security.warning()}", file=sys.stderr, flush=True)
    check_radio_capacity(cfg)
    af = airframe_mod.load_airframe(cfg.airframe_path) if cfg.airframe_path else airframe_mod.load_airframe()
    specs = [v for g in names for v in groups[g]]
    addresses = vehicle_addresses(cfg, args.config, specs)
    name = args.name or default_worker_name()
    session = open_session(connect=connect, lease=cfg["network"]["lease"], where="--connect", security=security)
    link = SupervisorLink(session, cfg["network"]["prefix"], name, len(cfg.vehicles))
    handles, bus = [], None
    try:
        print(f"microswarm worker {name}: reaching the supervisor at {', '.join(connect)} ...", flush=True)
        if not link.measure_clock(3) and not _wait_clock(link, cfg["network"]["join_timeout"]):
            hint = (" (TLS: the supervisor must present a certificate signed by network.ca_file that names the "
                    "address connected to, and accept this host's)") if security.tls else ""
            print(f"microswarm worker: no supervisor answered at {', '.join(connect)} within "
                  f"{cfg['network']['join_timeout']:g} s{hint}", file=sys.stderr)
            return 1
        link.measure_clock()
        answer = link.join(names, {"host": this_host(), "pid": os.getpid(), "clock": link.clock_report()},
                           cfg["network"]["join_timeout"])
        if answer is None:
            print("microswarm worker: the supervisor did not answer the join", file=sys.stderr)
            return 1
        if not answer.get("admit"):
            print(f"microswarm worker: refused: {answer.get('why')}", file=sys.stderr)
            return 1
        wall_epoch = float(answer["wall_epoch"])
        clock = link.clock_report(wall_epoch)
        index = {v.sysid: i for i, v in enumerate(cfg.vehicles)}
        bus = PoseBus(len(cfg.vehicles))
        udp: dict = {}
        for v in specs:
            udp.setdefault(v.radio_module, {})[v.channel] = addresses[v.sysid]
        d = cfg["daemon"]
        spec = NodeSpec(name=name, specs=specs, settings=node_settings(cfg), airframe=af, gains=gains_from(cfg, af),
                        bus=bus, bus_index=[index[v.sysid] for v in specs], udp=udp, timing=radio_timing(cfg),
                        log=functools.partial(worker_log, str(args.log)) if args.log else None, virtual=False,
                        t0_monotonic=link.local_t0, wall_epoch=wall_epoch, groups=names, cpus=d["cpus"],
                        realtime=d["realtime"], nice=d["nice"])
        handles = start_nodes([spec])
        link.start(bus, [h.go for h in handles])
        print(f"microswarm worker {name}: flying group{'s' if len(names) > 1 else ''} {', '.join(names)} "
              f"({len(specs)} vehicles; clock offset {clock.get('offset_ms', 0.0):+.2f} ms, "
              f"round trip {clock['rtt_ms']:.2f} ms)", flush=True)
        return _forward(link, handles, wall_epoch)
    finally:
        for h in handles:
            if h.process.is_alive():
                h.stop.value = True
                h.go.set()
                h.process.join(timeout=5)
                if h.process.is_alive():
                    h.process.terminate()
        link.close()
        if bus is not None:
            bus.close()
        session.close()


def _wait_clock(link: SupervisorLink, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if link.measure_clock(1):
            return True
        time.sleep(0.2)
    return False


def _forward(link: SupervisorLink, handles: list, wall_epoch: float) -> int:
    """Commands to the node, status back, until the supervisor stops the flight (or a signal)."""
    stopped = {"why": None}

    def on_signal(signum, _frame):
        stopped["why"] = signal.Signals(signum).name
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    sent = {h.name: 0 for h in handles}
    next_status = next_clock = time.monotonic()
    while stopped["why"] is None:
        for c in link.commands():
            for h in handles:
                h.commands.put(c)
        if link.stop_requested():
            break
        if link.supervisor_gone():
            stopped["why"] = "the supervisor's session ended"
            print(f"microswarm worker: {stopped['why']}: stopping; the vehicles are left to their onboard "
                  "failsafe", file=sys.stderr)
        now = time.monotonic()
        if now >= next_clock:
            link.measure_clock(3)
            next_clock = now + CLOCK_PERIOD
        for h in handles:
            h.drain_status()
            if not h.process.is_alive():
                link.send_error(f"the node process of worker {h.name} died (exit {h.process.exitcode})")
                return 1
        if now >= next_status:
            for h in handles:
                if h.latest is not None:
                    link.send_status(h.latest, h.events[sent[h.name]:], link.clock_report(wall_epoch))
                    sent[h.name] = len(h.events)
            next_status = now + STATUS_PERIOD
        time.sleep(LOOP_PERIOD)
    stop_nodes(handles)
    for h in handles:
        if h.final is not None:
            final = json_final(h.final)
            final["clock"] = link.clock_report(wall_epoch)
            final["pose_samples"] = link.samples
            final["malformed_messages"] = link.malformed
            link.send_final(final)
    time.sleep(0.3)                       # the final report on its way before the session closes
    return 0 if stopped["why"] is None else 1
