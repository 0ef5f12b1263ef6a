"""The batched hop cycle (bridge/daemon/radio.py HopCycles, issue 24): a tick's setpoints from the
codec's buffer to the UDP sockets in one call, their statistics as numpy columns, their log
records built in one call.

The reference is the per-module path, the code as it was: the same node over links that send one
datagram a call (``Link.send``, what the loopback air, serial and CAN links do), so every row goes
through ``RadioModule.run_frame``.  What the vehicles' sockets received is read back with the
socket module, the tlogs compared byte for byte.
"""
from __future__ import annotations

import bisect
import dataclasses
import types

import numpy as np
import pytest

from microswarm.airframe import load_airframe
from microswarm.bridge.commands import EStop, GoTo
from microswarm.bridge.daemon import workers
from microswarm.bridge.daemon.group_node import GroupNode
from microswarm.bridge.daemon.radio import ChannelStats, HopCycles, RadioModule, RadioTiming, Rings
from microswarm.bridge.daemon.supervisor import node_settings, radio_timing
from microswarm.bridge.links.base import Link
from microswarm.bridge.links.udp import LISTEN, PayloadSizeError, UdpLink
from microswarm.bridge.logs.writer import FlightLog
from microswarm.bridge.phases import Phase
from microswarm.clock import RealClock, VirtualClock
from microswarm.config import load_config
from microswarm.errors import LinkError
from microswarm.mocap.pose_bus import PoseBus

from support.udp import local_sockets


class OneByOne(Link):
    """A module's link sent one datagram a call (no send_batch): the per-module path."""

    datagrams = True

    def __init__(self, inner: Link):
        super().__init__(inner.clock, inner.name)
        self.inner = inner

    def _send_internal(self, channel, data, slot=None):
        self.inner.send(channel, data, slot)

    def _recv_internal(self, timeout):
        return self.inner.recv(0.0)

    def _recv_ready(self):
        return self.inner.recv_all()

    def cork(self):
        self.inner.cork()

    def flush(self):
        self.inner.flush()


def _fly(tmp_path, name: str, n: int, batched: bool, key: bytes | None, ticks: int = 120):
    """A worker's node of n vehicles over UDP (one shared link, a view per module), every
    vehicle flying from t = 0, poses moving on the bus, a go-to and an e-stop given; returns
    (datagrams each vehicle socket got, tlog bytes by sysid, summary, status columns, node)."""
    cfg = load_config(None, n_sim=n)
    specs = list(cfg.vehicles)
    settings = dataclasses.replace(node_settings(cfg), signing_key=key)
    clock = VirtualClock()
    clock.wall_epoch = 1_800_000_000.0
    veh = {s.channel: sock for s, sock in zip(specs, local_sockets(n))}
    udp = {}
    for s in specs:
        udp.setdefault(s.radio_module, {})[s.channel] = veh[s.channel].getsockname()
    links = workers._udp_links(clock, types.SimpleNamespace(udp=udp, name="w1"))
    shared = next(iter(links.values())).shared
    if not batched:
        links = {m: OneByOne(link) for m, link in links.items()}
    modules = {m: RadioModule(m, links[m], list(udp[m]), radio_timing(cfg)) for m in udp}
    log = FlightLog(tmp_path / name, None, [s.sysid for s in specs], background=False)
    got = {ch: [] for ch in veh}
    with PoseBus(n) as bus:
        node = GroupNode("w1", specs, settings, load_airframe(), clock, bus, list(range(n)), modules, log=log)
        node.take_over(0.0, {s.sysid: Phase.FLYING for s in specs})
        start = np.array([s.start for s in specs], float)
        quat = np.tile([1.0, 0, 0, 0], (n, 1))
        commands = {20: [GoTo(target={"vehicles": [specs[1].sysid]}, position=(0.5, 0.5, 1.0), duration=0.3)],
                    60: [EStop(target={"vehicles": [specs[2].sysid]})]}
        for k in range(ticks):
            t = 0.01 * (k + 1)
            clock.sleep_until(t)
            pos = start + [0.0, 0.0, 0.5 + 0.002 * k]
            seen = np.arange(n) if k % 7 else np.arange(n)[1:]          # vehicle 1 unseen now and then
            bus.publish(seen, t - 0.004, pos[seen], quat[seen], pos[seen], np.zeros((len(seen), 3)))
            node.tick(t, commands.get(k, ()))
            log.tick(t)
            for ch, sock in veh.items():
                while True:
                    try:
                        got[ch].append(sock.recv(65535))
                    except BlockingIOError:
                        break
        summary, cols = node.summary(), node.status(columns=True)
    log.close()
    tlogs = {s.sysid: (tmp_path / name / f"vehicle-{s.sysid}.tlog").read_bytes() for s in specs}
    shared.close()
    for sock in veh.values():
        sock.close()
    return got, tlogs, summary, cols, node


@pytest.mark.parametrize("key", [None, bytes(range(32))], ids=["unsigned", "signed"])
def test_the_batched_hop_cycle_sends_and_logs_what_the_per_module_path_does(tmp_path, key):
    """GIVEN the same flight twice, 12 vehicles on 3 modules (5, 5, 2) of one shared UDP link:
    every vehicle flying, poses on the bus, one vehicle unseen every 7th tick, mocap forwarded a
    few times a second (command frames queued: those rows leave the batch), a go-to and an
    e-stop (a termination queued, events logged); once batched, once over links that send one
    datagram a call (the per-module path, the reference)
    WHEN both fly 120 ticks
    THEN every vehicle's socket received the same datagrams in the same order, the tlogs are
    byte-identical, the summaries equal and the status's radio columns (setpoint rate, last
    age, telemetry rate) equal; and the batch did carry most setpoints (fewer run_frame slots)."""
    got_b, logs_b, sum_b, cols_b, node_b = _fly(tmp_path, "batched", 12, True, key)
    got_r, logs_r, sum_r, cols_r, node_r = _fly(tmp_path, "reference", 12, False, key)
    assert sum(map(len, got_r.values())) >= 12 * 110
    assert got_b == got_r
    for sysid in logs_r:
        assert len(logs_r[sysid]) > 120 * 2 * 60
        assert logs_b[sysid] == logs_r[sysid], f"vehicle {sysid}'s tlog differs"
    assert sum_b == sum_r
    assert any(v["setpoints_superseded"] == 0 for v in sum_b.values())
    for field in ("setpoint_hz", "telemetry_hz", "setpoint_age_ms"):
        a, b = getattr(cols_b, field), getattr(cols_r, field)
        assert np.array_equal(a, b, equal_nan=True), field
    assert node_b._hops.batch_links and not node_r._hops.batch_links
    assert node_b._hops.table.sent.sum() == node_r._hops.table.sent.sum() > 12 * 100
    assert node_b._hops.table.commands_sent.sum() == node_r._hops.table.commands_sent.sum() > 0
