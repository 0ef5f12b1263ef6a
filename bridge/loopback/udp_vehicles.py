"""Loopback vehicles as UDP MAVLink endpoints (DESIGN.md, ``microswarm sim``).

Vehicle k listens on 127.0.0.1:(base + k - 1) and sends to the address of the last
datagram it received, and to every other peer heard in the last few seconds (as SITL
vehicles do), so the daemon and a ground station reach it together as they would reach a
WiFi vehicle.  :class:`UdpVehicles` gives the loopback fleet the same calls as the
in-process radio medium (``take_for_vehicles``, ``from_vehicle``, ``from_vehicles``), with
the vehicle's channel standing for its endpoint.  The fleet asks at 600 Hz: every
endpoint's datagrams are read, and a tick's replies sent, in one C call
(``bridge/links/batch_io``), the endpoints keeping their peers.
"""
from __future__ import annotations

import time

import numpy as np

from microswarm.bridge.links.batch_io import SocketBatch, host_address, network_address
from microswarm.bridge.links.udp import DROP_POLL_PERIOD, UdpVehicleEndpoint

DEFAULT_UDP_BASE = 14560
ROUNDS = 64       # datagrams one call takes from one endpoint at most (a flooded one cannot hold the tick)


class UdpVehicles:
    """One UDP endpoint per vehicle; channel c is the endpoint of the vehicle on channel c."""

    def __init__(self, channels_by_sysid: dict[int, int], base: int = DEFAULT_UDP_BASE, host: str = "127.0.0.1"):
        self.endpoints = {}
        try:
            for sysid, channel in channels_by_sysid.items():
                self.endpoints[channel] = UdpVehicleEndpoint(base + sysid - 1, host=host)
        except OSError as exc:
            self.close()
            raise OSError(f"cannot bind the vehicles' UDP ports {base}..{base + max(channels_by_sysid) - 1}: "
                          f"{exc.strerror}") from None
        self.rx_datagrams = 0
        self.tx_unanswered = 0   # vehicle bytes with nobody to send them to (no datagram yet)
        self._channels = list(self.endpoints)
        self._row = {c: k for k, c in enumerate(self._channels)}
        self._batch = SocketBatch([ep.socket for ep in self.endpoints.values()])
        self._addresses: dict[tuple[int, int], tuple[str, int]] = {}     # network order -> (host, port)
        self._network: dict[tuple[str, int], tuple[int, int]] = {}       # and back
        self._next_drop_poll = 0.0

    def take_for_vehicles(self, now: float) -> list[tuple[int, bytes]]:
        """Every datagram waiting at any vehicle's endpoint, as (channel, bytes), each
        endpoint's in order; each sender becomes a peer of its endpoint."""
        if (t := time.monotonic()) >= self._next_drop_poll:     # the kernel's drop counters, now and then
            self._next_drop_poll = t + DROP_POLL_PERIOD
            for ep in self.endpoints.values():
                ep.poll_drops()
        who, ip, port, data = self._batch.recv(ROUNDS)
        if not data:
            return []
        eps, channels, names = list(self.endpoints.values()), self._channels, self._addresses
        out = []
        for w, a, p, d in zip(who.tolist(), ip.tolist(), port.tolist(), data):
            src = names.get((a, p))
            if src is None:
                src = names[(a, p)] = host_address(a, p)
                if len(names) > 4096:            # bounded: a spoofer's many sources
                    names.pop(next(iter(names)))
            eps[w].heard(d, src)
            out.append((channels[w], d))
        self.rx_datagrams += len(out)
        return out

    def from_vehicle(self, channel: int, data: bytes, now: float) -> None:
        if not self.endpoints[channel].send(data):
            self.tx_unanswered += 1

    def from_vehicles(self, items, now: float) -> None:
        """``(channel, bytes)`` of many vehicles, each to its endpoint's peers, in one call."""
        rows, ips, ports, out, who = [], [], [], [], []
        net = self._network
        for channel, data in items:
            ep = self.endpoints[channel]
            peers = ep.destinations()
            if not peers:
                ep.stats.dropped_tx += 1
                self.tx_unanswered += 1
                continue
            row = self._row[channel]
            for peer in peers:
                a = net.get(peer)
                if a is None:
                    a = net[peer] = network_address(peer)
                    if len(net) > 4096:
                        net.pop(next(iter(net)))
                rows.append(row)
                ips.append(a[0])
                ports.append(a[1])
                out.append(data)
                who.append(ep)
        if not out:
            return
        err = self._batch.send(np.array(rows), np.array(ips, np.uint32), np.array(ports, np.uint16), out)
        for ep, data, e in zip(who, out, err.tolist()):
            if e:
                ep.stats.dropped_tx += 1      # a full buffer or a peer gone: the flight goes on
            else:
                ep.stats.frames_sent += 1
                ep.stats.bytes_sent += len(data)

    def close(self) -> None:
        for ep in self.endpoints.values():
            ep.close()
        self.endpoints = {}
