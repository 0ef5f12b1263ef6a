"""The command client: one request to the daemon's socket, one reply, with a timeout
(``microswarm ctl`` and scripts; docs/commands.md)."""
from __future__ import annotations

import errno
import json
import os
import socket
import stat
import struct
import time
from pathlib import Path

from microswarm.bridge.operator.schema import encode
from microswarm.errors import ConfigError


class CommandClientError(Exception):
    """The client could not get a reply (base of the client's errors)."""


class DaemonUnreachable(CommandClientError):
    """Nothing listens on the socket, or it cannot be reached."""


class DaemonTimeout(CommandClientError):
    """The daemon accepted the connection but did not reply in time."""


def runtime_dir() -> Path:
    """The daemon's private directory: ``$XDG_RUNTIME_DIR/microswarm`` when that is set, else
    ``/tmp/microswarm-$UID`` (mode 0700, owned by this user: see :func:`check_private_dir`)."""
    run = os.environ.get("XDG_RUNTIME_DIR")
    return Path(run) / "microswarm" if run else Path(f"/tmp/microswarm-{os.getuid()}")


def default_socket_path() -> Path:
    """``microswarm.sock`` in :func:`runtime_dir`."""
    return runtime_dir() / "microswarm.sock"


def check_private_dir(d: Path, create: bool) -> None:
    """A directory only this user can enter, or a ConfigError naming it: a directory (not a
    symbolic link), owned by this user, with no permission for group or others.  With
    ``create`` it is made (mode 0700) when missing.  Another user who made it first (the
    name in /tmp is predictable) is refused, never trusted."""
    if create:
        try:
            d.mkdir(mode=0o700, parents=False)
        except FileExistsError:
            pass
        except OSError as exc:
            raise ConfigError(str(d), None, f"cannot create the daemon's directory: {exc.strerror or exc}") from None
    try:
        st = d.lstat()
    except FileNotFoundError:
        raise ConfigError(str(d), None, "no such directory") from None
    if not stat.S_ISDIR(st.st_mode):
        raise ConfigError(str(d), None, "is not a directory (a symbolic link or a file): refused")
    if st.st_uid != os.getuid():
        raise ConfigError(str(d), None, f"belongs to uid {st.st_uid}, not to you (uid {os.getuid()}): refused")
    if st.st_mode & 0o077:
        raise ConfigError(str(d), None, f"mode {stat.S_IMODE(st.st_mode):04o}: others may enter it; "
                          "it must be 0700 (chmod 700, or remove it)")


def peer_credentials(sock: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end of a Unix socket (SO_PEERCRED)."""
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", raw)


def trusted_uid(uid: int) -> bool:
    """The daemon and its operators are one user (and root, who can be anyone anyway)."""
    return uid in (os.getuid(), 0)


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
        _, uid, _ = peer_credentials(sock)
        if not trusted_uid(uid):
            raise DaemonUnreachable(f"{path} is served by uid {uid}, not by you (uid {os.getuid()}): "
                                    "refusing to send it commands")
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
