"""The command client: one request to the daemon's socket, one reply, with a timeout
(``microswarm ctl`` and scripts; docs/commands.md)."""
from __future__ import annotations

import errno
import json
import os
import socket
import time
from pathlib import Path

from microswarm.bridge.operator.schema import encode

class CommandClientError(Exception):
    """The client could not get a reply (base of the client's errors)."""


class DaemonUnreachable(CommandClientError):
    """Nothing listens on the socket, or it cannot be reached."""


class DaemonTimeout(CommandClientError):
    """The daemon accepted the connection but did not reply in time."""


def default_socket_path() -> Path:
    """``$XDG_RUNTIME_DIR/microswarm.sock`` when that directory is set, else
    ``/tmp/microswarm-$UID.sock``."""
    run = os.environ.get("XDG_RUNTIME_DIR")
    if run:
        return Path(run) / "microswarm.sock"
    return Path(f"/tmp/microswarm-{os.getuid()}.sock")


def send_command(path: str | Path | None, obj: dict, timeout: float = 2.0) -> dict:
    """Send one request and wait for its reply; blocks at most ``timeout`` [s].

    path: the daemon's socket (None: :func:`default_socket_path`).  Returns the reply
    object (``reply["ok"]`` says whether the daemon accepted).  Raises
    DaemonUnreachable when nothing listens there, DaemonTimeout when no reply comes."""
    path = Path(path) if path is not None else default_socket_path()
    deadline = time.monotonic() + timeout
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.settimeout(timeout)
        try:
            sock.connect(str(path))
        except FileNotFoundError:
            raise DaemonUnreachable(f"no daemon is listening on {path} (no such socket; is `microswarm fly` "
                                    "running, and with this --socket?)") from None
        except ConnectionRefusedError:
            raise DaemonUnreachable(f"no daemon is listening on {path} (connection refused: a stale socket)") from None
        except PermissionError:
            raise DaemonUnreachable(f"cannot connect to {path}: permission denied "
                                    "(the socket belongs to another user)") from None
        except socket.timeout:
            raise DaemonTimeout(f"the daemon on {path} did not accept the connection within {timeout} s") from None
        except OSError as e:
            if e.errno in (errno.ENOTSOCK, errno.ENOTDIR, errno.EINVAL):
                raise DaemonUnreachable(f"{path} is not a daemon's socket") from None
            raise DaemonUnreachable(f"cannot connect to {path}: {e.strerror or e}") from None
        buf = bytearray()
        try:
            sock.sendall(encode(obj))
            while b"\n" not in buf:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise socket.timeout
                sock.settimeout(left)
                data = sock.recv(65536)
                if not data:
                    raise DaemonUnreachable(f"the daemon on {path} closed the connection without a reply")
                buf += data
        except socket.timeout:
            raise DaemonTimeout(f"no reply from the daemon on {path} within {timeout} s") from None
        except (BrokenPipeError, ConnectionResetError):
            raise DaemonUnreachable(f"the daemon on {path} closed the connection") from None
        line = bytes(buf[:buf.index(b"\n")])
        try:
            reply = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise CommandClientError(f"the daemon on {path} sent a malformed reply: {line[:80]!r}") from None
        if not isinstance(reply, dict) or "ok" not in reply:
            raise CommandClientError(f"the daemon on {path} sent a reply without 'ok': {line[:80]!r}")
        return reply
    finally:
        sock.close()
