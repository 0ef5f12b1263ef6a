"""The command server on a real Unix socket, and raw clients of it.

:class:`Polled` polls a server every 2 ms in a thread (the 100 Hz loop, faster);
:func:`serving` gives one the test polls itself.  Both serve a real Flight
(``support.flight.TableFlight`` unless given) through the real CommandSocket and
CommandServer, and close both."""
from __future__ import annotations

import contextlib
import json
import signal
import socket
import threading
import time

import pytest

from microswarm.bridge.operator.server import CommandServer, CommandSocket, ServerSettings

from support.flight import TableFlight

ROOM = ((-3.0, -3.0, 0.0), (3.0, 3.0, 2.5))
SETTINGS = ServerSettings(room_min=ROOM[0], room_max=ROOM[1])
TEST_TIME_LIMIT = 20      # [s] per test, wall clock


@pytest.fixture(autouse=True)
def time_limit():
    """Every test bounded in time by SIGALRM (every socket wait has its own timeout)."""
    def expired(*_):
        raise TimeoutError(f"test ran longer than {TEST_TIME_LIMIT} s")
    previous = signal.signal(signal.SIGALRM, expired)
    signal.alarm(TEST_TIME_LIMIT)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


@pytest.fixture
def sock_path(tmp_path):
    return tmp_path / "ms.sock"


@contextlib.contextmanager
def serving(path, flight=None, settings: ServerSettings = SETTINGS):
    """A command server of ``flight`` on a socket at ``path``, polled by the test itself."""
    sock = CommandSocket(path)
    server = CommandServer(flight if flight is not None else TableFlight(), sock, settings)
    try:
        yield server
    finally:
        server.close()
        sock.close()


class Polled:
    """A server polled every 2 ms in a thread (the 100 Hz loop, faster); ``commands`` holds
    the node commands it returned, in order; ``on_commands(new)`` sees each poll's, in the
    poll's thread (a flight that answers a command)."""

    def __init__(self, path, flight=None, settings: ServerSettings = SETTINGS, on_commands=None):
        self.flight = flight if flight is not None else TableFlight()
        self.socket = CommandSocket(path)
        self.server = CommandServer(self.flight, self.socket, settings)
        self.on_commands = on_commands
        self.commands: list = []
        self.polls = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    @property
    def dispatch(self):
        return self.server.dispatch

    def _loop(self):
        while not self._stop.is_set():
            new = self.server.poll()
            self.commands += new
            if new and self.on_commands is not None:
                self.on_commands(new)
            self.polls += 1
            time.sleep(0.002)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5)
        assert not self._thread.is_alive()
        self.server.close()
        self.socket.close()


@contextlib.contextmanager
def polled_by_hand(path, flight=None):
    """A command server the test polls itself (as the 100 Hz loop would, one ``poll`` at a
    time), its flight and one raw client connected to it: (server, flight, client)."""
    flight = flight if flight is not None else TableFlight()
    with serving(path, flight) as srv:
        s = raw_client(path)
        try:
            yield srv, flight, s
        finally:
            s.close()


def raw_client(path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(3.0)
    s.connect(str(path))
    return s


def read_line(s: socket.socket) -> dict:
    buf = b""
    while not buf.endswith(b"\n"):
        data = s.recv(65536)
        assert data, "server closed without a reply"
        buf += data
    return json.loads(buf)


def read_lines(s: socket.socket, n: int) -> list[dict]:
    buf = b""
    while buf.count(b"\n") < n:
        data = s.recv(65536)
        assert data, "server closed early"
        buf += data
    return [json.loads(x) for x in buf.splitlines()]
