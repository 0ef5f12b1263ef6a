"""UDP vehicles that call in (``vehicles[].udp = "udpin:HOST:PORT"``, DESIGN.md "Autopilots").

ArduPilot SITL and many WiFi bridges are UDP *clients*: they send to a port and expect the
other side to answer where their frames come from.  The daemon's link listens on that port
for them.  Real sockets and real MAVLink (pymavlink) on both sides; the "vehicle" is a plain
UDP socket that sends first, as ArduPilot's ``udpclient`` does.
"""
from __future__ import annotations

import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from microswarm.bridge.links.udp import LISTEN, UdpLink, UdpVehicleEndpoint
from microswarm.clock import RealClock
from microswarm.config import load_config
from microswarm.errors import ConfigError


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _heartbeat(sysid: int) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0).pack(mav)


def _command(target: int) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    return mav.command_long_encode(target, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)


def _client() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(1.0)
    return s


def _recv_on(link: UdpLink, timeout: float = 1.0):
    got = link.recv(timeout)
    assert got is not None, "nothing arrived on the link"
    return got


def test_a_vehicle_that_sends_first_is_answered_where_its_frames_come_from():
    """GIVEN a link with channel 4 listening on a fixed port (udpin) for vehicle 7, and channel 9
    a vehicle that listens (``microswarm sim``'s contract) on the same link
    WHEN the link sends to channel 4 before vehicle 7 has sent anything, then vehicle 7 (a plain
    UDP client) sends a HEARTBEAT to the port and the link answers with an arm command
    THEN the first send is counted as dropped (there is nowhere to send it), the HEARTBEAT comes
    back on channel 4, the answer reaches the client's own address and decodes as a command to
    system 7, and the listening vehicle on channel 9 is served as before."""
    port = _free_port()
    sim_vehicle = UdpVehicleEndpoint(0)
    link = UdpLink(RealClock(), {4: ("127.0.0.1", port, LISTEN), 9: sim_vehicle.address})
    client = _client()
    try:
        link.send(4, _command(7))
        assert link.stats.dropped_tx == 1
        client.sendto(_heartbeat(7), ("127.0.0.1", port))
        ch, data = _recv_on(link)
        assert ch == 4
        assert mavlink2.MAVLink(None).decode(bytearray(data)).get_srcSystem() == 7
        link.send(4, _command(7))
        reply, src = client.recvfrom(65535)
        assert src == ("127.0.0.1", port)                     # from the port it called
        msg = mavlink2.MAVLink(None).decode(bytearray(reply))
        assert msg.get_type() == "COMMAND_LONG" and msg.target_system == 7
        link.send(9, _command(2))
        assert sim_vehicle.recv(1.0) is not None
        assert sim_vehicle.send(_heartbeat(2))
        assert _recv_on(link)[0] == 9
        assert link.stats.foreign == 0
    finally:
        link.close()
        client.close()
        sim_vehicle.close()


def test_a_vehicle_that_restarts_from_a_new_port_is_followed():
    """GIVEN a listening channel whose vehicle has called in from one port
    WHEN the vehicle restarts and calls in from another port (a new socket), then the link sends
    THEN the answer goes to the new address only, the old socket gets nothing, and the change is
    counted once in ``stats.peer_changes`` (MAVProxy's udpin also answers its latest sender)."""
    port = _free_port()
    link = UdpLink(RealClock(), {1: ("127.0.0.1", port, LISTEN)})
    old, new = _client(), _client()
    try:
        old.sendto(_heartbeat(1), ("127.0.0.1", port))
        _recv_on(link)
        new.sendto(_heartbeat(1), ("127.0.0.1", port))
        _recv_on(link)
        link.send(1, _command(1))
        assert new.recvfrom(65535)[0]
        old.settimeout(0.2)
        with pytest.raises(socket.timeout):
            old.recvfrom(65535)
        assert link.stats.peer_changes == 1
    finally:
        link.close()
        old.close()
        new.close()


def test_udpin_in_the_config(tmp_path):
    """GIVEN configs with ``udp = "udpin:127.0.0.1:P"`` and ``"127.0.0.1:P"`` vehicles
    WHEN they are loaded
    THEN the first is a listening endpoint (host, port, "udpin"), the second as before
    (host, port); a udpin without a port, and two vehicles listened for on one port, are
    ConfigErrors naming the file and the vehicle's ``udp`` key."""
    good = tmp_path / "good.toml"
    good.write_text('[[vehicles]]\nid = 1\nstart = [0, 0, 0]\nudp = "udpin:127.0.0.1:14660"\n'
                    '[[vehicles]]\nid = 2\nstart = [1, 0, 0]\nudp = "127.0.0.1:14561"\n')
    cfg = load_config(good)
    assert [v.udp_address for v in cfg.vehicles] == [("127.0.0.1", 14660, "udpin"), ("127.0.0.1", 14561)]
    for text, key, problem in (
            ('[[vehicles]]\nid = 1\nstart = [0, 0, 0]\nudp = "udpin:127.0.0.1"\n', "vehicles[0].udp", "udpin:host:port"),
            ('[[vehicles]]\nid = 1\nstart = [0, 0, 0]\nudp = "udpin:127.0.0.1:14660"\n'
             '[[vehicles]]\nid = 2\nstart = [1, 0, 0]\nudp = "udpin:127.0.0.1:14660"\n', "vehicles[1].udp",
             "listened on for vehicle 1")):
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(ConfigError, match=problem) as err:
            load_config(bad)
        assert err.value.key == key and str(bad) in str(err.value)
