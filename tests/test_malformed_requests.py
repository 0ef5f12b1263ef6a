"""Malformed requests on the command socket (issue 23 #7): an integer with 5000 digits and JSON
nested 100,000 deep are refused as malformed, not answered "internal error".

Python's json raises ValueError for an integer past ``sys.get_int_max_str_digits()`` (4300)
and RecursionError for nesting past the recursion limit; neither is a JSONDecodeError, so
both used to fall through to the server's catch-all and be counted as daemon bugs.  The
server is the real CommandServer on a real Unix socket, polled in a thread, serving a
table flight (tests/support/flight.py: a Flight of the server's seam).
"""
from __future__ import annotations

import json
import socket
import sys
import threading
import time

import pytest

from microswarm.bridge.operator import schema
from microswarm.bridge.operator.server import CommandServer, CommandSocket
from microswarm.bridge.phases import Phase

from support.flight import TableFlight
from support.server import SETTINGS, read_line

DIGITS = "1" * 5000
DEEP = 100_000
MALFORMED = {
    "an integer of 5000 digits": '{"cmd": "goto", "position": [' + DIGITS + ', 0, 1]}',
    "an id of 5000 digits": '{"cmd": "ping", "id": ' + DIGITS + '}',
    "arrays nested 100,000 deep": '{"cmd": "goto", "position": ' + "[" * DEEP + "]" * DEEP + '}',
    "objects nested 100,000 deep": '{"cmd": "status", "events": ' + '{"a": ' * DEEP + "1" + "}" * DEEP + '}',
    "a bare array nested 100,000 deep": "[" * DEEP + "]" * DEEP,
    # a line naming estop is parsed early, to serve an estop first: that parse must refuse it too
    "an estop with an id nested 100,000 deep": '{"cmd": "estop", "id": ' + "[" * DEEP + "]" * DEEP + '}',
}


@pytest.mark.parametrize("what", list(MALFORMED))
def test_parse_line_refuses_huge_integers_and_deep_nesting_as_malformed(what):
    """GIVEN a request line holding an integer of 5000 digits (past Python's 4300) or JSON
    nested 100,000 deep, as text and as bytes
    WHEN parse_line reads it
    THEN it raises CommandError "malformed request: ..." naming the integer's limit or the
    nesting (not ValueError or RecursionError, which the server counts as its own bugs)."""
    line = MALFORMED[what]
    for form in (line, line.encode()):
        with pytest.raises(schema.CommandError) as err:
            schema.parse_line(form)
        text = str(err.value)
        assert text.startswith("malformed request: "), text
        if "digits" in what:
            assert f"an integer longer than {sys.get_int_max_str_digits()} digits" in text
        else:
            assert "nested too deeply" in text
        assert "set_int_max_str_digits" not in text        # Python's hint is for Python, not the operator


def test_a_4300_digit_integer_and_nesting_of_50_still_parse():
    """GIVEN an integer of exactly 4300 digits and arrays nested 50 deep (within the limits)
    WHEN parse_line reads them
    THEN they parse to what json gives (the limits refuse only what json cannot read)."""
    big = "9" * sys.get_int_max_str_digits()
    assert schema.parse_line('{"id": ' + big + '}')["id"] == int(big)
    assert schema.parse_line('{"x": ' + "[" * 50 + "]" * 50 + '}') == json.loads('{"x": ' + "[" * 50 + "]" * 50 + '}')


def two_flying() -> TableFlight:
    """Two flying vehicles in one group, real time."""
    return TableFlight({1: "g1", 2: "g1"}, {1: Phase.FLYING, 2: Phase.FLYING},
                       {s: (0.35 * s, 0.0, 1.0) for s in (1, 2)}, t=3.0)




def test_malformed_requests_over_the_socket_are_refused_and_the_server_serves_on(tmp_path):
    """GIVEN a CommandServer on a Unix socket polled every 2 ms (the 100 Hz loop, faster) in
    real time, so that the 200 kB nested lines are prepared off the loop and the 5 kB ones in it
    WHEN one client sends each malformed line of MALFORMED, each followed by a ping
    THEN every malformed line is answered {"ok": false} with an error naming "malformed",
    every ping after it is answered ok on the same connection, a second client's ping is
    answered too, and the server counts 0 internal errors (it counted one per line before)."""
    flight, stop = two_flying(), threading.Event()
    sock = CommandSocket(tmp_path / "ms.sock")
    server = CommandServer(flight, sock, SETTINGS)

    def loop():
        while not stop.is_set():
            server.poll()
            time.sleep(0.002)

    poller = threading.Thread(target=loop, daemon=True)
    poller.start()
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
            c.settimeout(5.0)
            c.connect(str(tmp_path / "ms.sock"))
            for k, (what, line) in enumerate(MALFORMED.items()):
                c.sendall(line.encode() + b"\n")
                reply = read_line(c)
                assert reply["ok"] is False and "malformed" in reply["error"], (what, reply)
                assert "internal error" not in reply["error"], (what, reply)
                c.sendall(json.dumps({"cmd": "ping", "id": k}).encode() + b"\n")
                assert read_line(c) == {"ok": True, "cmd": "ping", "t": flight.t, "id": k}, what
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as other:
            other.settimeout(5.0)
            other.connect(str(tmp_path / "ms.sock"))
            other.sendall(b'{"cmd": "ping", "id": "other"}\n')
            assert read_line(other)["ok"] is True
    finally:
        stop.set()
        poller.join(timeout=5)
        server.close()
        sock.close()
    assert server.dispatch.internal_errors == 0, server.dispatch.last_internal_error
    assert server.dispatch.refused == len(MALFORMED)
    assert server.dispatch.jobs_done >= 4          # the four 200 kB lines went through the off-loop path
