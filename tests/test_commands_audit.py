"""The audit trail (bridge/operator/audit.py): who commanded what, in the flight's events."""
from __future__ import annotations

import os

from microswarm.bridge.operator import client

from support.flight import TableFlight
from support.server import Polled, sock_path, time_limit  # noqa: F401 - fixtures


def test_every_command_is_recorded_with_its_peer_and_result(sock_path):
    """GIVEN a flight that keeps the events recorded
    WHEN a client sends land (accepted), a goto outside the room (refused) and a status
    (read-only)
    THEN the events hold one line per command with the client's pid and the result, and
    nothing for the status: the flight log's audit trail of who commanded what."""
    flight = TableFlight()
    with Polled(sock_path, flight):
        assert client.send_command(sock_path, {"cmd": "land"})["ok"]
        assert not client.send_command(sock_path, {"cmd": "goto", "position": [9, 0, 1]})["ok"]
        assert client.send_command(sock_path, {"cmd": "status"})["ok"]
    me = f"operator (pid {os.getpid()})"
    assert [(e.source, e.text.split(":")[0], e.text.split(": ")[1][:7]) for e in flight.recorded] == [
        (me, "land", "ok"), (me, "goto", "refused")]
