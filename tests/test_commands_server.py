"""The command server (bridge/operator/server.py) and its seam to the flight
(bridge/operator/seam.py): what the server is given is a Flight, the supervisor's
OperatorSeam is one, and a real flight answers the operator through it."""
from __future__ import annotations

import threading
import time
import types

import pytest

from microswarm.bridge.daemon.supervisor import OperatorSeam
from microswarm.bridge.operator import client
from microswarm.bridge.operator.seam import Flight
from microswarm.bridge.operator.server import CommandServer, CommandSocket

from flights import build_flight
from support.flight import TableFlight
from support.server import sock_path, time_limit  # noqa: F401 - fixtures


class OldShape:
    """What the server once probed a supervisor for: states, layout, status, t, scenario, but
    no time(), virtual, record(), request_shutdown() or readmit()."""
    t, scenario = 1.0, None

    def states(self):
        return {1: "flying"}

    def layout(self):
        return {"g1": [1]}

    def status(self):
        return types.SimpleNamespace(vehicles=[], as_dict=lambda: {})


@pytest.mark.flight
def test_the_supervisor_serves_the_operator_through_its_seam(tmp_path, sock_path):
    """GIVEN a real unflown 4-vehicle in-process loopback flight (virtual time, the hover
    scenario) built with a bound CommandSocket, and an object of the shape the server's old
    test fake had (states, layout, status, t, but none of time, virtual, record,
    request_shutdown, readmit)
    WHEN the supervisor's own command server is polled while a client sends ping, status,
    readmit g1 and shutdown; and a CommandServer is built over the old shape
    THEN the supervisor's OperatorSeam and the table flight are Flights and the old shape is
    not (its server is refused with a TypeError naming it); ping answers flight time 0.0,
    status lists the flight's vehicles 1..4 disarmed, readmit is refused (no group was lost
    on another host), the shutdown reaches the scenario, and the supervisor's events hold the
    audit of readmit and shutdown."""
    assert isinstance(TableFlight(), Flight)
    assert not isinstance(OldShape(), Flight)
    with CommandSocket(sock_path) as sock:
        with pytest.raises(TypeError, match="OldShape is not a bridge.operator.seam.Flight"):
            CommandServer(OldShape(), sock)
        f = build_flight(tmp_path / "log", 4, commands=sock)
        stop = threading.Event()

        def loop():
            while not stop.is_set():
                f.sup.commands.poll()
                time.sleep(0.002)
        poller = threading.Thread(target=loop, daemon=True)
        try:
            assert isinstance(f.sup.commands.flight, OperatorSeam) and isinstance(f.sup.commands.flight, Flight)
            poller.start()
            assert client.send_command(sock_path, {"cmd": "ping"}) == {"ok": True, "cmd": "ping", "t": 0.0}
            st = client.send_command(sock_path, {"cmd": "status"})["status"]
            assert [(v["sysid"], v["state"]) for g in st["groups"] for v in g["vehicles"]] == [
                (s, "disarmed") for s in (1, 2, 3, 4)]
            r = client.send_command(sock_path, {"cmd": "readmit", "groups": ["g1"]})
            assert not r["ok"] and "none of g1 was lost" in r["error"]
            assert client.send_command(sock_path, {"cmd": "shutdown"})["ok"]
        finally:
            stop.set()
            poller.join(timeout=5)
            f.sup.close()
            f.log.close()
    assert f.sup.scenario.scenario.shutdown
    assert [e.text.split(":")[0] for e in f.sup.events if e.source.startswith("operator")] == ["readmit", "shutdown"]
