"""The command server's transport: JSON lines over a Unix domain socket, off the 100 Hz path.

:class:`CommandSocket` owns the socket and its connections: it accepts (SO_PEERCRED: the
daemon's own user only), reads, cuts lines, serves them to a :class:`Handler` (the
dispatcher, ``bridge/operator/dispatch.py``) and writes the replies back in the order the
requests came.  Non-blocking throughout (``selectors``, ``setblocking(False)``), with
bounded line length, bounded clients and a bounded amount of work per poll:

- clients take turns (round-robin), a few lines each, so a flood on one connection leaves
  every other connection its share of each tick;
- an emergency stop, from a ground station or anywhere in a client's buffered lines, is
  served first, ahead of the lines before it; its reply still goes out in order;
- a new connection is never refused: the longest idle client gives up its slot.

Requests from elsewhere than the socket (ground stations, ``bridge/daemon/gcs.py``) are
queued with :meth:`CommandSocket.submit` and served in the same poll, the same way.
"""
from __future__ import annotations

import collections
import json
import os
import selectors
import socket
import stat
import time
from pathlib import Path
from typing import Callable, Protocol

from microswarm.bridge.operator.client import (check_private_dir, default_socket_path, peer_credentials, runtime_dir,
                                               trusted_uid)
from microswarm.bridge.operator.jobs import Job
from microswarm.bridge.operator.schema import CommandError, encode, parse_line
from microswarm.errors import ConfigError

MAX_LINE = 1 << 20           # [bytes] longest request line (an inline trajectory can be long)
MAX_CLIENTS = 16             # connections served at once; one more takes the slot of the longest idle one
MAX_READ_PER_POLL = 256 << 10   # [bytes] read per poll over all clients: bounds the work of one tick
MAX_REQUESTS_PER_POLL = 32   # handled per poll; the rest wait, buffered, for the next tick
POLL_TIME = 0.001            # [s] a poll serves lines for this long at most (a flood of status requests cost
                             # 3 ms of each 10 ms tick); an estop is served first, whatever the time
LINES_PER_CLIENT = 4         # a client's lines served per poll: clients take turns (round-robin), so a flood of
                             # lines on one connection leaves every other connection its share of each tick
MAX_REPLY_BACKLOG = 4 << 20  # [bytes] unsent replies to one client (it stopped reading): dropped
MAX_SUBMITTED = 64           # requests from ground stations waiting for the next poll
MAX_BUFFERED = 256 << 10     # [bytes] unserved request bytes held per client; beyond it, not read until served
ESTOP_CANDIDATES = 8         # lines holding "estop" parsed per client per poll to find an estop request
EARLY_MARK = b"\0"           # in a client's buffer: the place of an estop already served (its reply goes there)


class Handler(Protocol):
    """What serves the lines (``bridge/operator/dispatch.py`` Dispatcher)."""

    def handle(self, line: bytes, peer: str = "?", finish: Callable[[dict], None] | None = None,
               strict: bool = False) -> dict | Job:
        """The reply to one request line; or, given ``finish``, a Job answered later by ``finish(reply)``."""
        ...

    def abandon(self, job: Job, why: str) -> None:
        """Answer a pending Job now with a refusal."""
        ...


class _Client:
    __slots__ = ("sock", "inbuf", "outbuf", "eof", "closing", "active", "peer", "job", "early")

    def __init__(self, sock):
        self.sock = sock
        self.active = time.monotonic()   # last time it sent anything (or connected)
        self.peer = "?"                   # "pid N" of the client process (SO_PEERCRED)
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.eof = False             # the client has shut its side: serve the lines it sent, then close
        self.closing = False         # close once outbuf is sent
        self.job: Job | None = None  # its request being prepared off the loop: later lines wait
        self.early: collections.deque = collections.deque()   # replies of estops served ahead of their lines


class CommandSocket:
    """A non-blocking Unix domain socket of JSON-line requests, bound at construction.

    path: the socket's path (default :func:`default_socket_path`); a stale socket file
    there is replaced, a live one (another daemon) or any other file is a ConfigError, so a
    socket in use is found before any node starts.  The socket is made readable and
    writable by its owner only.  A context manager; :meth:`close` removes the file."""

    def __init__(self, path: str | Path | None = None):
        if path is None:
            check_private_dir(runtime_dir(), create=True)
        self.path = Path(path) if path is not None else default_socket_path()
        self.evicted = 0             # idle clients closed to make room for a new one
        self.refused_peers = 0       # connections from another user, closed at once
        self._clients: dict[int, _Client] = {}
        self._submitted: collections.deque = collections.deque()   # (request, peer, on_reply, strict) from submit()
        self._turn = 0                                             # the client served first in the next poll
        self._deadline = 0.0                                       # perf_counter() when this poll stops serving lines
        self._sel = selectors.DefaultSelector()
        self._sock = self._bind(self.path)
        self._sel.register(self._sock, selectors.EVENT_READ, None)
        self._closed = False

    @staticmethod
    def _bind(path: Path) -> socket.socket:
        if len(os.fsencode(path)) > 107:
            raise ConfigError(str(path), None, "socket path longer than 107 bytes (the Unix socket limit); "
                              "use a shorter --socket path")
        if path.exists() or path.is_symlink():
            st = path.lstat()
            if not stat.S_ISSOCK(st.st_mode):
                raise ConfigError(str(path), None, "exists and is not a socket; use another --socket path")
            if st.st_uid != os.getuid():
                raise ConfigError(str(path), None, f"a socket of uid {st.st_uid}, not yours: refused (another user "
                                  "would receive your commands); use another --socket path")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            probe.settimeout(0.2)
            try:
                probe.connect(str(path))
            except OSError:
                path.unlink()                  # stale: left by a daemon that did not close it
            else:
                raise ConfigError(str(path), None, "another daemon is listening on this socket; "
                                  "stop it or use another --socket path")
            finally:
                probe.close()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(str(path))
            os.chmod(path, 0o600)
            sock.listen(MAX_CLIENTS)
        except OSError as e:
            sock.close()
            raise ConfigError(str(path), None, f"cannot listen: {e.strerror or e}") from None
        sock.setblocking(False)
        return sock

    def __enter__(self) -> "CommandSocket":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close every connection and the socket, and remove the socket file."""
        if self._closed:
            return
        self._closed = True
        for c in list(self._clients.values()):
            self._drop(c)
        self._sel.unregister(self._sock)
        self._sock.close()
        self._sel.close()
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass

    @property
    def clients(self) -> int:
        return len(self._clients)

    def buffered(self) -> list[int]:
        """[bytes] of unserved request lines held for each client."""
        return [len(c.inbuf) for c in list(self._clients.values())]

    def submit(self, request: dict, peer: str, on_reply, urgent: bool = False, strict: bool = False) -> None:
        """A request from elsewhere than the socket (a ground station, bridge/daemon/gcs.py),
        checked and applied at the next poll as a socket's would be; ``on_reply(reply)`` is
        called then, on the poll's thread.  ``urgent`` (an estop) goes ahead of every waiting
        request; ``strict``: a node command that applies to none of its vehicles is refused
        (a ground station's ACK must say what the flight did).  Not thread-safe: call it on
        the poll's thread.  Bounded (the oldest waiting is refused when MAX_SUBMITTED are)."""
        if len(self._submitted) >= MAX_SUBMITTED:
            old = self._submitted.pop() if urgent else self._submitted.popleft()
            old[2]({"ok": False, "error": "too many requests waiting"})
        item = (request, peer, on_reply, strict)
        if urgent:
            self._submitted.appendleft(item)
        else:
            self._submitted.append(item)

    # --- one poll -----------------------------------------------------------------------
    def poll(self, handler: Handler, serve_time: float = POLL_TIME) -> None:
        """Accept, read and serve what has arrived to ``handler``: estops first, then the
        ground stations' requests and every client in turn until MAX_REQUESTS_PER_POLL lines
        or ``serve_time`` [s] (inf: no time budget, for virtual time).  Never blocks; an
        error of the handler or of a socket call propagates (the server counts it)."""
        if self._closed:
            return
        budget = [MAX_READ_PER_POLL, MAX_REQUESTS_PER_POLL]
        ready = self._sel.select(0)
        for key, mask in ready:                 # connections first: a new ctl gets its turn this tick
            if key.data is None:
                self._accept()
        for key, mask in ready:
            c = key.data
            if c is None:
                continue
            if mask & selectors.EVENT_WRITE:
                self._flush(c)
            if (mask & selectors.EVENT_READ and c.sock.fileno() >= 0 and not (c.closing or c.eof)
                    and self._wants_more(c)):           # a flood waits in the kernel, not here
                self._read(c, budget)
        # an estop anywhere, from a ground station or in any client's lines, before anything else
        if self._submitted and self._submitted[0][0].get("cmd") == "estop":
            self._serve_submitted(handler, budget, 1)
        clients = list(self._clients.values())
        for c in clients:
            self._serve_estop_early(c, handler)
        self._deadline = time.perf_counter() + serve_time
        self._serve_submitted(handler, budget, LINES_PER_CLIENT)
        # then every client in turn, a few lines each, until the budget is spent; the
        # first served changes every poll (a burst, or the lines of earlier ticks, wait)
        if clients:
            start = self._turn % len(clients)
            self._turn += 1
            order = clients[start:] + clients[:start]
            while budget[1] > 0:
                before = budget[1]
                for c in order:
                    self._serve(c, handler, budget, limit=LINES_PER_CLIENT)
                if budget[1] == before:
                    break

    def _serve_submitted(self, handler: Handler, budget, limit: int) -> None:
        while self._submitted and budget[1] > 0 and limit > 0:
            request, peer, on_reply, strict = self._submitted.popleft()
            budget[1] -= 1
            limit -= 1
            reply = handler.handle(json.dumps(request).encode(), peer, finish=on_reply, strict=strict)
            if isinstance(reply, dict):
                on_reply(reply)

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            sock.setblocking(False)
            try:
                pid, uid, _ = peer_credentials(sock)
            except OSError:
                pid, uid = -1, -1
            if not trusted_uid(uid):
                self.refused_peers += 1
                try:
                    sock.send(encode({"ok": False, "error": f"refused: uid {uid} is not the daemon's user"}))
                except OSError:
                    pass
                sock.close()
                continue
            c = _Client(sock)
            c.peer = f"pid {pid}"
            if len(self._clients) >= MAX_CLIENTS:
                self._evict_idlest()
            self._clients[sock.fileno()] = c
            self._sel.register(sock, selectors.EVENT_READ, c)

    def _evict_idlest(self) -> None:
        """Make room for a new client: the one that has sent nothing for longest is told so
        and closed.  A new connection is never refused, so an emergency stop always gets
        through, however many connections are held open."""
        idlest = min(self._clients.values(), key=lambda c: (bool(c.inbuf), c.active))
        self.evicted += 1
        try:
            idlest.sock.send(encode({"ok": False, "error": f"closed: idle while {MAX_CLIENTS} clients were "
                                     "connected and another one came"}))
        except OSError:
            pass
        self._drop(idlest)

    @staticmethod
    def _wants_more(c: _Client) -> bool:
        """Read on while under MAX_BUFFERED, or while no line is complete (a long request may
        take up to MAX_LINE); a flood of complete lines waits in the kernel until served."""
        return len(c.inbuf) < MAX_BUFFERED or c.inbuf.find(b"\n") < 0

    def _read(self, c: _Client, budget) -> None:
        while budget[0] > 0 and self._wants_more(c):
            try:
                data = c.sock.recv(min(65536, budget[0]))
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(c)
                return
            if not data:            # the client shut its side; its complete lines are still served
                c.eof = True
                return
            budget[0] -= len(data)
            c.active = time.monotonic()
            c.inbuf += data
            if b"\n" not in data and len(c.inbuf) > MAX_LINE:
                self._reply(c, {"ok": False, "error": f"request line longer than {MAX_LINE} bytes"})
                c.inbuf.clear()
                c.closing = True
                self._flush(c)
                return

    def _serve(self, c: _Client, handler: Handler, budget, limit: int = LINES_PER_CLIENT) -> None:
        """Serve up to ``limit`` of the client's complete lines, in order."""
        served = 0
        while (budget[1] > 0 and served < limit and not c.closing and c.sock.fileno() >= 0 and c.job is None
               and time.perf_counter() < self._deadline):
            nl = c.inbuf.find(b"\n")
            if nl < 0:
                if c.eof:           # a partial last line goes with the client
                    c.inbuf.clear()
                    c.closing = True
                    self._flush(c)
                return
            line = bytes(c.inbuf[:nl]).strip()
            del c.inbuf[:nl + 1]
            if not line:
                continue
            served += 1
            budget[1] -= 1
            if line == EARLY_MARK and c.early:   # an estop served ahead of its place: its reply, in order
                self._reply(c, c.early.popleft())
                continue

            def answer(reply, c=c):
                self._reply(c, reply)
                c.job = None
            reply = handler.handle(line, c.peer, finish=answer)
            if isinstance(reply, dict):
                self._reply(c, reply)
            else:
                c.job = reply                 # its later lines wait for this reply

    def _serve_estop_early(self, c: _Client, handler: Handler) -> None:
        """An estop among a client's complete lines is applied now, ahead of the lines before
        it (a flood of lines on the same connection must not delay it); its line is replaced
        by a mark, so its reply still goes out in the order of the requests.  A request of
        the client's that waits off the loop is refused."""
        at = self._estop_line(c)
        if at is None:
            return
        start, end = at
        line = bytes(c.inbuf[start:end]).strip()
        c.inbuf[start:end] = EARLY_MARK
        if c.job is not None:
            handler.abandon(c.job, "refused: an emergency stop came after it")
        c.early.append(handler.handle(line, c.peer))

    @staticmethod
    def _estop_line(c: _Client) -> tuple[int, int] | None:
        """(start, end) in the client's buffer of its first complete line that is an estop
        request, or None; a few candidate lines are parsed at most (lines that merely hold
        the word cost a search, not a parse each)."""
        end = c.inbuf.rfind(b"\n")
        k = 0
        for _ in range(ESTOP_CANDIDATES):
            hit = c.inbuf.find(b"estop", k, end)
            if hit < 0:
                return None
            start = c.inbuf.rfind(b"\n", 0, hit) + 1
            stop = c.inbuf.find(b"\n", hit)
            try:
                if parse_line(bytes(c.inbuf[start:stop])).get("cmd") == "estop":
                    return start, stop
            except CommandError:
                pass
            k = stop + 1
        return None

    # --- output -------------------------------------------------------------------------
    def _reply(self, c: _Client, reply: dict) -> None:
        c.outbuf += encode(reply)
        if len(c.outbuf) > MAX_REPLY_BACKLOG:
            self._drop(c)
            return
        self._flush(c)

    def _flush(self, c: _Client) -> None:
        while c.outbuf:
            try:
                n = c.sock.send(c.outbuf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._drop(c)
                return
            del c.outbuf[:n]
        if c.sock.fileno() < 0:
            return
        if not c.outbuf and c.closing:
            self._drop(c)
            return
        want = (selectors.EVENT_READ if not c.eof else 0) | (selectors.EVENT_WRITE if c.outbuf else 0)
        # an idle client at EOF stays registered for reading (it then reads as ready: cheap)
        self._sel.modify(c.sock, want or selectors.EVENT_READ, c)

    def _drop(self, c: _Client) -> None:
        fd = c.sock.fileno()
        if fd < 0:
            return
        self._clients.pop(fd, None)
        try:
            self._sel.unregister(c.sock)
        except (KeyError, ValueError):
            pass
        c.sock.close()
