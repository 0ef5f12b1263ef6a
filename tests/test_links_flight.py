"""A loopback flight end to end over the serial and the CAN radio-module protocols.

The group node's radio module drives a real SerialLink on a pseudo-terminal, or a real
CanLink on python-can's virtual bus; on the far side the emulated module
(bridge/loopback/module_emulator.py) decodes the protocol of docs/radio-serial.md or
docs/radio-can.md and puts the MAVLink frames on the loopback air.  The flight is
judged from its tlogs, as the UDP and loopback flights are (tests/test_closed_loop.py).
"""
import os

import can
import numpy as np
import pytest

from microswarm.bridge.daemon.scenario import Scenario
from microswarm.bridge.links.can_link import CanLink
from microswarm.bridge.links.serial_link import SerialLink
from microswarm.bridge.loopback.module_emulator import CanModuleEmulator, SerialModuleEmulator
from microswarm.config import load_config

from flights import build_flight, fly

from test_closed_loop import HOVER_STD_XY, HOVER_STD_Z, error_in, hover_window, track


def fly_over(kind, tmp_path, n=3):
    """n vehicles hover 10 s; the first radio module's link is a real SerialLink on a pty or
    CanLink on a virtual bus, with the emulated module between it and the loopback air."""
    made = {}

    def module_link(cfg, clock, medium, links):
        module = cfg.vehicles[0].radio_module
        channels = [v.channel for v in cfg.vehicles]
        if kind == "serial":
            master, slave = os.openpty()
            links[module] = SerialLink(clock, os.ttyname(slave))
            made["emulator"] = SerialModuleEmulator(master, medium, module, channels)
        else:
            name = f"microswarm-test-{os.getpid()}-{id(tmp_path)}"
            links[module] = CanLink(clock, can.Bus(interface="virtual", channel=name), module_id=3)
            made["emulator"] = CanModuleEmulator(can.Bus(interface="virtual", channel=name), medium, module, 3, channels)
        made["link"] = links[module]
        return [made["emulator"]]

    cfg = load_config(None, n_sim=n)
    flight = build_flight(tmp_path / "log", cfg=cfg, seed=3, links=module_link,
                          scenario=Scenario("hover", 10.0, cfg["flight"], cfg["layout"]["hover_height"]))
    fly(flight, max_time=60)
    return flight.summary, made["emulator"], flight.log.dir, made["link"]


@pytest.mark.flight
@pytest.mark.parametrize("kind", ["serial", "can"])
def test_loopback_flight_over_radio_module_protocol(tmp_path, kind):
    """GIVEN three vehicles whose only path to the bridge is the radio-module protocol: a real
    SerialLink on a pseudo-terminal, or a real CanLink on python-can's virtual bus, with the
    emulated module on the far side (seed 3, a 10 s hover, in virtual time)
    WHEN the flight is flown
    THEN every vehicle ends disarmed, each hovers within the loopback bounds (HOVER_STD_XY,
    HOVER_STD_Z of tests/test_closed_loop.py, from the tlogs), and the frames really crossed
    the protocol both ways (more than 1500 setpoints down and 500 telemetry frames up per
    vehicle), none dropped by the link."""
    summary, emulator, log, link = fly_over(kind, tmp_path)
    assert all(v["state"] == "disarmed" for v in summary["vehicles"].values()), summary["events"]
    for sysid in (1, 2, 3):
        mocap, ref, sp = track(log, sysid)
        std = error_in(mocap, ref, *hover_window(ref)).std(axis=0)
        print(f"{kind}: vehicle {sysid} hover std {np.round(100 * std, 2)} cm, {len(sp)} setpoints")
        assert std[0] <= HOVER_STD_XY and std[1] <= HOVER_STD_XY and std[2] <= HOVER_STD_Z
    assert emulator.frames_down > 3 * 1500 and emulator.frames_up > 3 * 500
    assert link.stats.dropped_rx == 0
