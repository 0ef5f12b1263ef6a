"""The command client (bridge/operator/client.py): typed errors and the daemon's default
socket path in a private directory."""
from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest

from microswarm.bridge.operator import client

from support.server import time_limit  # noqa: F401 - every test bounded in time


def test_client_errors_are_typed(tmp_path):
    """GIVEN no socket at the path, then a socket that accepts connections and never answers
    WHEN the client sends a ping, the second with a timeout of 0.2 s (the default is 2 s)
    THEN DaemonUnreachable for the first; DaemonTimeout for the second, after at least 0.2 s
    and naming 0.2 s: the given timeout was used, not the default."""
    with pytest.raises(client.DaemonUnreachable, match="no daemon is listening"):
        client.send_command(tmp_path / "none.sock", {"cmd": "ping"})
    # a socket that accepts but never answers
    mute = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    mute.bind(str(tmp_path / "mute.sock"))
    mute.listen(1)
    t0 = time.monotonic()
    with pytest.raises(client.DaemonTimeout, match=r"no reply .* within 0\.2 s"):
        client.send_command(tmp_path / "mute.sock", {"cmd": "ping"}, timeout=0.2)
    # a lower bound only (it waited, it did not fail at once); no upper bound on the wall
    # clock: the message shows which timeout was used, and SIGALRM bounds a hang
    assert time.monotonic() - t0 >= 0.2 - 1e-3
    mute.close()


def test_default_socket_path_is_in_a_private_directory(monkeypatch):
    """GIVEN XDG_RUNTIME_DIR set to /run/user/1000, then unset
    WHEN the default socket path is asked for
    THEN it is microswarm.sock in the directory microswarm under it, then in
    /tmp/microswarm-<uid>/: a directory of the daemon's own (mode 0700), not a name in /tmp
    that another user can take first."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", "/run/user/1000")
    assert client.default_socket_path() == Path("/run/user/1000/microswarm/microswarm.sock")
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert client.default_socket_path() == Path(f"/tmp/microswarm-{os.getuid()}/microswarm.sock")
