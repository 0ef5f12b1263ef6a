"""Loopback flights for the tests: built in one process, in virtual time, logged, and read
back from their tlogs with pymavlink (tests/tlogs.py).  Used by the failsafe, swarm,
radio-link, mocap, report and real-time tests; the fixture ``loopback_flight`` of
tests/conftest.py builds one in a test's temporary directory."""
from __future__ import annotations

import dataclasses

import numpy as np

from microswarm import airframe as airframe_mod
from microswarm.bridge.daemon.flight import gains_from, manifest_for
from microswarm.bridge.daemon.scenario import Scenario
from microswarm.bridge.daemon.supervisor import Supervisor
from microswarm.bridge.logs.writer import FlightLog
from microswarm.bridge.loopback.build import build_loopback
from microswarm.bridge.mavlink.boundary import ned_to_enu
from microswarm.clock import VirtualClock
from microswarm.config import load_config
from tlogs import read_tlog

TICK = 0.01            # [s] the 100 Hz control tick: an event fires on the first tick past its threshold
FAULT_AT = 4.5         # [s] flight time of injected faults: after take-off (2.5 s) and 2 s of settling


class BlindMocap:
    """The fleet's mocap model, with some vehicles' samples dropped from a given time on.

    ``blind`` maps a vehicle index (0-based) to the sample time [s] from which it is
    unseen; its rows of later frames are marked invalid (NaN), as a real system reports
    a rigid body it lost.  Everything else passes through unchanged.
    """

    def __init__(self, inner, blind: dict[int, float]):
        self.inner, self.blind = inner, dict(blind)

    def ready(self, t: float):
        out = []
        for b in self.inner.ready(t):
            gone = [i for i, t0 in self.blind.items() if b.t_sample >= t0 - 1e-9]
            if gone:
                valid, pos, quat = b.valid.copy(), b.pos.copy(), b.quat.copy()
                valid[gone] = False
                pos[gone] = np.nan
                quat[gone] = np.nan
                b = dataclasses.replace(b, valid=valid, pos=pos, quat=quat)
            out.append(b)
        return out


class Scripted:
    """A scenario plus timed actions: ``(t, fn)``, fn(t) returns commands (or None) and may
    change the world (the air, the mocap).  Each action runs once, at the first tick >= t."""

    def __init__(self, scenario, actions=()):
        self.scenario = scenario
        self.actions = sorted(actions, key=lambda a: a[0])

    @property
    def done(self):
        return self.scenario.done

    @property
    def failure(self):
        return self.scenario.failure

    def request_shutdown(self):
        self.scenario.request_shutdown()

    def step(self, t, states):
        cmds = self.scenario.step(t, states)
        while self.actions and t >= self.actions[0][0] - 1e-9:
            _, fn = self.actions.pop(0)
            cmds += fn(t) or []
        return cmds


@dataclasses.dataclass
class Flight:
    cfg: object
    airframe: object
    clock: VirtualClock
    fleet: object
    medium: object
    sup: Supervisor
    log: FlightLog
    log_dir: object
    summary: dict | None = None
    links: dict | None = None

    def t_of(self, unix_time: float) -> float:
        """Flight time [s] of a log timestamp (virtual time: start + elapsed, DESIGN.md)."""
        return unix_time - self.clock.wall_epoch

    def events(self, sysid=None, contains="", kind=None):
        """The summary's events of vehicle ``sysid`` (all sources: None), of ``kind`` (an EventKind)
        if given, whose text contains ``contains``."""
        return [e for e in self.summary["events"]
                if (sysid is None or e["source"] == f"vehicle {sysid}") and contains in e["text"]
                and (kind is None or e["kind"] == kind)]

    def tlog(self, sysid, types=None):
        return read_tlog(self.log_dir / f"vehicle-{sysid}.tlog", types)


def build_flight(log_dir, n=None, *, cfg=None, duration=4.0, actions=(), blind=None, scenario=None,
                 seed=None, links=None, mocap=None, commands=None) -> Flight:
    """A loopback flight in one process, in virtual time, logged to ``log_dir``.

    By default the hover scenario of ``duration`` [s] with timed ``actions`` (see
    :class:`Scripted`) over n vehicles of the default grid; ``scenario`` replaces it.
    ``seed``: the random generator of the fleet (default: the config's ``sim.seed``).
    ``links(cfg, clock, medium, links)`` may replace radio links before the flight is
    built (a serial or CAN module between bridge and air) and returns the emulated radio
    modules to poll each tick;
    ``mocap(fleet, rng)`` may replace the fleet's mocap model; ``blind`` wraps it in
    :class:`BlindMocap`; ``commands``: a bound CommandSocket the supervisor serves."""
    cfg = cfg if cfg is not None else load_config(None, n_sim=n)
    af = airframe_mod.load_airframe()
    clock = VirtualClock()
    rng = np.random.default_rng(cfg["sim"]["seed"] if seed is None else seed)
    fleet, medium, radio_links = build_loopback(cfg, af, clock, rng)
    radio_modules = links(cfg, clock, medium, radio_links) if links is not None else ()
    if mocap is not None:
        fleet.mocap = mocap(fleet, rng)
    log = FlightLog(log_dir, manifest_for(cfg, af), [v.sysid for v in cfg.vehicles])
    if scenario is None:
        scenario = Scripted(Scenario("hover", duration, cfg["flight"], cfg["layout"]["hover_height"]), actions)
    sup = Supervisor.in_process(cfg, af, clock, radio_links, fleet=fleet, scenario=scenario, log=log,
                                gains=gains_from(cfg, af), radio_modules=radio_modules, commands=commands)
    if blind:
        sup.mocap.source = BlindMocap(fleet.mocap, blind)
    return Flight(cfg, af, clock, fleet, medium, sup, log, log_dir, links=radio_links)


def fly(flight: Flight, max_time=float("inf")) -> Flight:
    """Run the flight to its end (or ``max_time`` [s]); the log is closed with the summary
    and the supervisor and links closed, whatever happens."""
    try:
        flight.summary = flight.sup.run(max_time)
    finally:
        flight.log.close(flight.summary)
        flight.sup.close()
        for link in (flight.links or {}).values():
            close = getattr(link, "close", None)
            if close is not None:
                close()
    return flight


def statustexts(flight, sysid, contains):
    """Flight times of the bridge's STATUSTEXTs in the vehicle's tlog that contain ``contains``."""
    return [flight.t_of(m._timestamp) for m in flight.tlog(sysid, ("STATUSTEXT",))
            if contains in m.text and m.get_srcSystem() == 255]


def mocap_samples(flight, sysid):
    """(t_sample [s] flight time, x, y, z ENU) of every ATT_POS_MOCAP the bridge logged."""
    rows = {(m.time_usec, m.x, m.y, m.z) for m in flight.tlog(sysid, ("ATT_POS_MOCAP",))}
    a = np.array(sorted(rows), float)
    return np.column_stack([a[:, 0] * 1e-6 - flight.clock.wall_epoch, ned_to_enu(a[:, 1:4])])
