"""A group node on the emulated air, no simulator: the vehicles of a loopback layout, each with the
autopilot given, on radio modules over one lossless RadioMedium, in virtual time."""
from __future__ import annotations

import dataclasses

from microswarm.airframe import load_airframe
from microswarm.bridge.daemon.group_node import GroupNode
from microswarm.bridge.daemon.radio import RadioModule, RadioTiming
from microswarm.bridge.daemon.supervisor import node_settings
from microswarm.bridge.links.loopback import LoopbackLink, RadioMedium
from microswarm.clock import VirtualClock
from microswarm.config import load_config
from microswarm.mocap.pose_bus import PoseBus


def air_node(autopilots, key: bytes | None = None, airframe=None):
    """``(node, clock, bus, medium, specs)``: vehicle k flown by ``autopilots[k]`` ("microswarm" or
    "ardupilot"); ``key``: MAVLink signing key of the node's frames (None: unsigned).  The caller
    closes ``bus``."""
    cfg = load_config(None, n_sim=len(autopilots))
    specs = [dataclasses.replace(s, autopilot=a) for s, a in zip(cfg.vehicles, autopilots)]
    clock, bus = VirtualClock(), PoseBus(len(specs))
    medium = RadioMedium(clock, 0.0, 0.0)
    modules = {}
    for s in specs:
        chans = [x.channel for x in specs if x.radio_module == s.radio_module]
        modules.setdefault(s.radio_module, RadioModule(s.radio_module, LoopbackLink(medium, chans, name=s.radio_module),
                                                       chans, RadioTiming()))
    settings = dataclasses.replace(node_settings(cfg), signing_key=key)
    node = GroupNode("w1", specs, settings, airframe or load_airframe(), clock, bus, range(len(specs)), modules)
    return node, clock, bus, medium, specs
