"""The loopback vehicles of a configuration: plant, sensors and the C firmware (``LoopbackFleet``),
on an emulated radio medium with one loopback link per radio module.  Used by ``fly --sim``
(inline), by ``microswarm sim`` and by the tests."""
from __future__ import annotations

import numpy as np

from microswarm.bridge.links.loopback import LoopbackLink, RadioMedium
from microswarm.clock import Clock
from microswarm.config import Config


def loopback_fleet(cfg: Config, airframe, rng: np.random.Generator, signing_key: bytes | None = None):
    """The loopback vehicles (plant, sensors, C firmware) of the configuration; their
    firmware signs with ``signing_key`` (default: the config's [signing] key), as vehicles
    given the key over a wire would."""
    from microswarm.bridge.loopback.fleet import LoopbackFleet
    from microswarm.bridge.loopback.sensors import MocapNoise
    sim = cfg["sim"]
    noise = MocapNoise(pos_std=sim["mocap_pos_std"], att_std=sim["mocap_att_std"],
                       latency=sim["mocap_latency"], dropout_prob=sim["mocap_dropout"])
    lo, hi = cfg["room"]["min"], cfg["room"]["max"]
    fleet = LoopbackFleet(airframe, [v.sysid for v in cfg.vehicles], [v.start for v in cfg.vehicles], rng,
                          mocap_rate_hz=sim["mocap_rate_hz"], disturbance=sim["disturbance"],
                          ground_effect=sim["ground_effect"], mocap_noise=noise,
                          ceiling_height=hi[2] if sim["ceiling_effect"] else None,    # the room's top
                          inflow=sim["inflow"], downwash=sim["downwash"],
                          room_volume=float(np.prod(np.subtract(hi, lo))),           # where the wakes recirculate
                          battery=sim["battery"], battery_charge=sim["battery_charge"],
                          rotor_drag=sim["rotor_drag"], wake_trail=sim["wake_trail"])
    if sim["mocap_markers"]:        # raw marker clouds through the pose fit (the paper's Vicon node)
        from microswarm.mocap.markers import MarkerMocapSource
        from microswarm.mocap.markers import DEFAULT_PATTERN
        patterns = [v.markers for v in cfg.vehicles] if cfg.vehicles[0].markers else DEFAULT_PATTERN
        fleet.mocap = MarkerMocapSource(fleet.n, rng, [v.start for v in cfg.vehicles], patterns=patterns,
                                        sysids=[v.sysid for v in cfg.vehicles])
    key = signing_key if signing_key is not None else cfg.signing_key()
    if key is not None:
        from microswarm.signing import timestamp_now
        fleet.firmware.set_signing_key(key, timestamp_now())
    return fleet


def build_loopback(cfg: Config, airframe, clock: Clock, rng: np.random.Generator):
    """The loopback fleet on a radio medium, and one loopback link per radio module."""
    fleet = loopback_fleet(cfg, airframe, rng)
    medium = RadioMedium(clock, cfg["link"]["latency"], cfg["link"]["loss"], rng)
    fleet.attach(medium, {v.sysid: v.channel for v in cfg.vehicles})
    links = {}
    for v in cfg.vehicles:
        if v.radio_module not in links:
            chans = [x.channel for x in cfg.vehicles if x.radio_module == v.radio_module]
            links[v.radio_module] = LoopbackLink(medium, chans, name=v.radio_module)
    return fleet, medium, links
