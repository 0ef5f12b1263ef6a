"""Loopback vehicles as UDP MAVLink endpoints (DESIGN.md, ``microswarm sim``).

Vehicle k listens on 127.0.0.1:(base + k - 1) and sends to the address of the last
datagram it received, and to every other peer heard in the last few seconds (as SITL
vehicles do), so the daemon and a ground station reach it together as they would reach a
WiFi vehicle.  :class:`UdpVehicles` gives the loopback fleet the same two
calls as the in-process radio medium (``take_for_vehicles``, ``from_vehicle``), with
the vehicle's channel standing for its endpoint.
"""
from __future__ import annotations

import selectors

from microswarm.bridge.links.udp import UdpVehicleEndpoint

DEFAULT_UDP_BASE = 14560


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
        # one epoll call finds the endpoints with datagrams waiting: the fleet asks every
        # 600 Hz tick, and polling 200 sockets one by one would cost 120,000 syscalls a second
        self._ready = selectors.DefaultSelector()
        for channel, ep in self.endpoints.items():
            self._ready.register(ep.fileno(), selectors.EVENT_READ, channel)

    def take_for_vehicles(self, now: float) -> list[tuple[int, bytes]]:
        """Every datagram waiting at any vehicle's endpoint, as (channel, bytes)."""
        out = []
        ready = self._ready.select(0)
        while ready:
            # one datagram from each ready endpoint, then ask again: an endpoint with more
            # waiting is ready again, and none costs a read that finds nothing (a quarter of
            # the simulator's time at 250 vehicles went to those)
            before = len(out)
            for key, _ in ready:
                data = self.endpoints[key.data].recv(0.0)
                if data is not None:
                    out.append((key.data, data))
            # a round that read nothing (readable for an ICMP error, not a datagram): done
            ready = self._ready.select(0) if len(out) > before else []
        self.rx_datagrams += len(out)
        return out

    def from_vehicle(self, channel: int, data: bytes, now: float) -> None:
        if not self.endpoints[channel].send(data):
            self.tx_unanswered += 1

    def close(self) -> None:
        if hasattr(self, "_ready"):
            self._ready.close()
        for ep in self.endpoints.values():
            ep.close()
        self.endpoints = {}
