"""The command server: JSON lines over a Unix domain socket, off the 100 Hz path.

The paper's IPC path (section 6.1): an operator, a script or ``microswarm ctl``
connects to the daemon's socket and writes one JSON object per line; the daemon
answers every line with one JSON object on one line, ``{"ok": true, ...}`` or
``{"ok": false, "error": "..."}``, in the order the requests came.  The protocol,
every request and every error are documented in ``docs/commands.md``; the schema is
``bridge/operator/schema.py``.

:class:`CommandServer` is polled once per control tick by the supervisor.  Non-blocking
throughout (``selectors``, ``setblocking(False)``), with bounded line length, bounded
clients and a bounded amount of work per poll; it never raises into the control loop.
The reply to a node command lists the targeted vehicles whose flight phase the command
does not apply in (``bridge/phases.py``, the table the nodes use), so the operator is
told at once.

Reading a plan file and checking its trajectories, or parsing and checking a long inline
trajectory, takes tens of milliseconds (a 16-vehicle plan: 27 to 53 ms here), several
ticks: in real time such a request is prepared on the server's own thread against a
snapshot of the flight (its vehicles, groups and room), and finished in a later poll (the
start check, the shutdown check, the command handed to the nodes, the reply and the audit
entry).  A client's later lines wait for its pending request, so replies keep their order;
one that takes longer than JOB_DEADLINE is refused.  In virtual time the loop may wait, so
every request is served at once and a flight stays deterministic.
"""
from __future__ import annotations

import collections
import concurrent.futures
import json
import os
import selectors
import socket
import stat
import time
from pathlib import Path

import numpy as np

from microswarm.bridge.commands import FollowTrajectory
from microswarm.bridge.operator.client import (check_private_dir, default_socket_path, peer_credentials, runtime_dir,
                                               trusted_uid)
from microswarm.bridge.operator.deconfliction import Deconfliction
from microswarm.bridge.operator.schema import (START_TOLERANCE, CommandError, encode, fmt_vec, parse_line,
                                               plan_command, targeted_vehicles, validate_request)
from microswarm.bridge.phases import Phase, Trigger, applies
from microswarm.bridge.status import Event
from microswarm.config import SAFETY_DISTANCE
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
AUDIT_REPEAT = 10.0          # [s] the same request and result of one peer within this is counted, not logged again
ESTOP_CANDIDATES = 8         # lines holding "estop" parsed per client per poll to find an estop request
EARLY_MARK = b"\0"           # in a client's buffer: the place of an estop already served (its reply goes there)
ARM_MEMORY = 1.0             # [s] an arm let through counts as arming this long while statuses still say disarmed
HEAVY_LINE = 64 << 10        # [bytes] a longer request line is parsed and checked off the loop (real time)
JOB_DEADLINE = 10.0          # [s] a request prepared off the loop that is not ready by then is refused
# Refused once a shutdown was requested: nothing may start a new flight phase.
REFUSED_WHILE_SHUTTING_DOWN = ("arm", "takeoff", "goto", "hold", "trajectory", "plan")


def _command_of(req, vehicles: set, layout: dict, room: tuple, separation: float | None):
    """The node command of a validated request: a plan loaded and checked, else the
    request's own (None for one the server answers itself)."""
    if req.kind == "plan":
        return plan_command(req.args["path"], req.args["target"], vehicles=vehicles, groups_of=layout,
                            room_min=room[0], room_max=room[1], separation=separation)
    return req.command


def _prepare(obj, line: bytes, vehicles: set, layout: dict, room: tuple, separation: float | None):
    """On the server's thread: parse the line (unless ``obj`` is given), check it against the
    flight's vehicles, groups and room, and load and check a plan.  Returns (obj, request,
    node command or None, the exception that refused it or None)."""
    req = None
    try:
        if obj is None:
            obj = parse_line(line)
        req = validate_request(obj, room[0], room[1], vehicles=vehicles, groups=layout)
        return obj, req, _command_of(req, vehicles, layout, room, separation), None
    except Exception as e:       # answered in the loop, as an error raised there would be
        return obj, req, None, e


class _Job:
    """A request being prepared on the server's thread; ``finish(reply)`` answers it."""
    __slots__ = ("future", "started", "finish", "peer", "obj")

    def __init__(self, future, finish, peer: str, obj):
        self.future, self.finish, self.peer, self.obj = future, finish, peer, obj
        self.started = time.monotonic()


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
        self.job: _Job | None = None  # its request being prepared off the loop: later lines wait
        self.early: collections.deque = collections.deque()   # replies of estops served ahead of their lines


class CommandServer:
    """A non-blocking Unix domain socket server of JSON-line requests.

    ``poll(supervisor)`` is called once per control tick: it accepts connections, reads
    what has arrived, answers every complete request line and returns the validated
    node commands in the order they came.  It never blocks and never raises.

    path: the socket's path (default :func:`default_socket_path`); a stale socket file
    there is replaced, a live one (another daemon) or any other file is a ConfigError.
    room_min, room_max: the room's corners, world ENU [m], to refuse positions outside it.
    separation: [m] the airframe's tip-to-tip span: a plan whose vehicles come closer (in
    x and in y at once) is refused, whatever its file says of its own check.
    The socket is made readable and writable by its owner only.
    """

    def __init__(self, path: str | Path | None = None, room_min=None, room_max=None, separation: float | None = None):
        if path is None:
            check_private_dir(runtime_dir(), create=True)
        self.path = Path(path) if path is not None else default_socket_path()
        self.room_min = tuple(room_min) if room_min is not None else None
        self.room_max = tuple(room_max) if room_max is not None else None
        self.separation = separation   # [m] a plan's vehicles closer than this (x and y) is refused
        self.deconfliction = Deconfliction(SAFETY_DISTANCE, room_min, room_max)   # eq. 15 against the others
        self.shutdown_requested = False
        self.requests = 0            # answered, ok or not
        self.refused = 0
        self.internal_errors = 0     # bugs caught so that the control loop goes on
        self.evicted = 0             # idle clients closed to make room for a new one
        self.refused_peers = 0       # connections from another user, closed at once
        self.last_internal_error: str | None = None
        self._clients: dict[int, _Client] = {}
        self._submitted: collections.deque = collections.deque()   # (request, peer, on_reply, strict) from submit()
        self._turn = 0                                             # the client served first in the next poll
        self._arms: dict[int, float] = {}                          # sysid -> monotonic time its arm went to the nodes
        self._deadline = 0.0                                       # perf_counter() when this poll stops serving lines
        self._audited: dict = {}                                   # (peer, text) -> (t first told, repeats since)
        self._layout: dict[str, list[int]] | None = None
        self._jobs: list[_Job] = []                                # requests prepared off the loop
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="ms-commands")
        self.jobs_done = 0           # requests prepared off the loop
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

    def __enter__(self) -> "CommandServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close every connection and the socket, and remove the socket file."""
        if self._closed:
            return
        self._closed = True
        self._pool.shutdown(wait=False, cancel_futures=True)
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
    def poll(self, supervisor) -> list[dict]:
        """Serve what has arrived; returns the node commands to apply this tick.  Never
        blocks, never raises (an unexpected error is counted in ``internal_errors``)."""
        if self._closed:
            return []
        commands: list[dict] = []
        try:
            budget = [MAX_READ_PER_POLL, MAX_REQUESTS_PER_POLL]
            self._finish_jobs(supervisor, commands)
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
                self._serve_submitted(supervisor, commands, budget, 1)
            clients = list(self._clients.values())
            for c in clients:
                self._serve_estop_early(c, supervisor, commands)
            virtual = getattr(getattr(supervisor, "clock", None), "virtual", False)   # deterministic: no time budget
            self._deadline = float("inf") if virtual else time.perf_counter() + POLL_TIME
            self._serve_submitted(supervisor, commands, budget, LINES_PER_CLIENT)
            # then every client in turn, a few lines each, until the budget is spent; the
            # first served changes every poll (a burst, or the lines of earlier ticks, wait)
            if clients:
                start = self._turn % len(clients)
                self._turn += 1
                order = clients[start:] + clients[:start]
                while budget[1] > 0:
                    before = budget[1]
                    for c in order:
                        self._serve(c, supervisor, commands, budget, limit=LINES_PER_CLIENT)
                    if budget[1] == before:
                        break
        except Exception as e:   # the 100 Hz loop must go on whatever a client sends or a bug does
            self.internal_errors += 1
            self.last_internal_error = f"{type(e).__name__}: {e}"
        return commands

    def _serve_submitted(self, supervisor, commands: list, budget, limit: int) -> None:
        while self._submitted and budget[1] > 0 and limit > 0:
            request, peer, on_reply, strict = self._submitted.popleft()
            budget[1] -= 1
            limit -= 1
            reply = self._handle(json.dumps(request).encode(), supervisor, commands, peer, finish=on_reply,
                                 strict=strict)
            if reply is not None:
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

    def _serve(self, c: _Client, supervisor, commands: list, budget, limit: int = LINES_PER_CLIENT) -> None:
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
            reply = self._handle(line, supervisor, commands, c.peer, finish=answer)
            if reply is None:
                c.job = self._jobs[-1]        # its later lines wait for this reply
            else:
                self._reply(c, reply)

    def _serve_estop_early(self, c: _Client, supervisor, commands: list) -> None:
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
            self._abandon(c.job, supervisor, "refused: an emergency stop came after it")
        c.early.append(self._handle(line, supervisor, commands, c.peer))

    def _handle(self, line: bytes, supervisor, commands: list, peer: str = "?", finish=None,
                strict: bool = False) -> dict | None:
        """One request line -> its reply; a node command is appended to commands.  Every
        request but the read-only ones (status, ping) goes into the flight's events with its
        peer and its result: the audit trail of who commanded what (the manifest's summary).
        With ``finish`` and in real time, a long line or a plan is prepared off the loop:
        None is returned, and ``finish(reply)`` is called by a later poll."""
        self.requests += 1
        obj = None
        defer = finish is not None and not getattr(getattr(supervisor, "clock", None), "virtual", False)
        try:
            if defer and len(line) > HEAVY_LINE:
                self._start_job(supervisor, None, line, finish, peer)
                return None
            obj = parse_line(line)
            if defer and obj.get("cmd") == "plan":
                self._start_job(supervisor, obj, line, finish, peer)
                return None
            reply = self._execute(obj, supervisor, commands, strict)
        except Exception as e:
            reply = self._refusal(e)
        return self._answered(supervisor, peer, obj, reply)

    def _refusal(self, e: Exception) -> dict:
        if isinstance(e, CommandError):
            self.refused += 1
            return {"ok": False, "error": str(e)}
        # a bug must not stop the flight: say so to the client and count it
        self.internal_errors += 1
        self.last_internal_error = f"{type(e).__name__}: {e}"
        return {"ok": False, "error": f"internal error in the daemon: {self.last_internal_error}"}

    def _answered(self, supervisor, peer: str, obj, reply: dict) -> dict:
        """The reply with the request's id, and its audit entry."""
        rid = obj.get("id") if isinstance(obj, dict) else None
        if isinstance(rid, (str, int, float)):
            reply["id"] = rid
        kind = obj.get("cmd") if isinstance(obj, dict) else None
        if kind not in ("status", "ping"):
            self._audit(supervisor, peer, kind, reply)
        return reply

    # --- requests prepared off the loop -------------------------------------------------
    def _start_job(self, supervisor, obj, line: bytes, finish, peer: str) -> None:
        """Prepare a request on the server's thread against a snapshot of the flight."""
        states = dict(supervisor.states())
        layout = self._groups(supervisor)
        room = (self.room_min, self.room_max)
        future = self._pool.submit(_prepare, obj, line, set(states), layout, room, self.separation)
        self._jobs.append(_Job(future, finish, peer, obj))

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

    def _abandon(self, job: _Job, supervisor, why: str) -> None:
        """Answer a pending request with a refusal now (its preparation's result is dropped)."""
        self._jobs.remove(job)
        job.future.cancel()
        self.refused += 1
        self.jobs_done += 1
        job.finish(self._answered(supervisor, job.peer, job.obj, {"ok": False, "error": why}))

    def _finish_jobs(self, supervisor, commands: list) -> None:
        """Answer the requests whose preparation ended (or ran out of time), in this poll."""
        now = time.monotonic()
        for job in [j for j in self._jobs if not j.future.done() and now - j.started > JOB_DEADLINE]:
            self._abandon(job, supervisor, f"refused: not read and checked within {JOB_DEADLINE:g} s")
        for job in [j for j in self._jobs if j.future.done()]:
            self._jobs.remove(job)
            obj = job.obj
            try:
                obj, req, cmd, error = job.future.result()
                if error is not None:
                    raise error
                # a long line that is not a node command (status, ...) is served here as usual
                reply = (self._node_command(req, cmd, supervisor, commands) if cmd is not None
                         else self._execute(obj, supervisor, commands))
            except Exception as e:
                reply = self._refusal(e)
            self.jobs_done += 1
            job.finish(self._answered(supervisor, job.peer, obj, reply))

    def _audit(self, supervisor, peer: str, kind, reply: dict) -> None:
        events = getattr(supervisor, "events", None)
        if not isinstance(events, list):
            return
        what = kind if isinstance(kind, str) and len(kind) <= 32 else "request"
        result = "ok" if reply.get("ok") else f"refused: {str(reply.get('error'))[:160]}"
        t = float(getattr(supervisor, "t", 0.0) or 0.0)
        text = f"{what}: {result}"
        # a flood of the same request is one event a window, with its count (a peer sending
        # thousands a second grew the daemon by 400 MB in 20 s)
        key = (peer, text)
        last = self._audited.get(key)
        if last is not None and t - last[0] < AUDIT_REPEAT:
            self._audited[key] = (last[0], last[1] + 1)
            return
        if last is not None and last[1]:
            text = f"{text} (and {last[1]} more since t = {last[0]:.1f} s)"
        self._audited[key] = (t, 0)
        if len(self._audited) > 1024:
            self._audited.pop(next(iter(self._audited)))
        events.append(Event(t, f"operator ({peer})", text))

    def _execute(self, obj: dict, supervisor, commands: list, strict: bool = False) -> dict:
        states = dict(supervisor.states())
        layout = self._groups(supervisor)
        req = validate_request(obj, self.room_min, self.room_max, vehicles=set(states), groups=layout)
        if req.kind == "ping":
            return {"ok": True, "cmd": "ping", "t": getattr(supervisor, "t", None)}
        if req.kind == "status":
            st = supervisor.status().as_dict()
            events = st.get("events", [])
            st.setdefault("events_total", len(events))
            st["events"] = events[len(events) - req.args["events"]:] if req.args["events"] else []
            st["shutdown_requested"] = self.shutdown_requested
            return {"ok": True, "cmd": "status", "status": st}
        if req.kind == "shutdown":
            scenario = getattr(supervisor, "scenario", None)
            request = getattr(scenario, "request_shutdown", None)
            if request is None:
                raise CommandError("shutdown: this flight has no scenario that ends on request; "
                                   "land the vehicles and stop the daemon")
            request()
            self.shutdown_requested = True
            return {"ok": True, "cmd": "shutdown", "ending": "landing every vehicle, then the flight ends"}
        if req.kind == "readmit":
            readmit = getattr(supervisor, "readmit", None)
            back = readmit(req.args["groups"]) if readmit is not None else []
            if not back:
                raise CommandError(f"readmit: none of {', '.join(req.args['groups'])} was lost by a worker on "
                                   "another host in this flight")
            return {"ok": True, "cmd": "readmit", "groups": back}
        cmd = _command_of(req, set(states), layout, (self.room_min, self.room_max), self.separation)
        return self._node_command(req, cmd, supervisor, commands, states, strict)

    def _node_command(self, req, cmd, supervisor, commands: list, states: dict | None = None,
                      strict: bool = False) -> dict:
        """The checks that need the flight as it is now (``states``: the vehicles' phases read
        in this poll, if the caller has them), then the command to the nodes."""
        if self.shutdown_requested and req.kind in REFUSED_WHILE_SHUTTING_DOWN:
            raise CommandError(f"{req.kind}: refused, the flight is shutting down (land, disarm and estop "
                               "are still accepted)")
        states = self._with_arms(dict(supervisor.states()) if states is None else states)
        layout = self._groups(supervisor)
        if isinstance(cmd, FollowTrajectory):
            self._check_start(cmd, supervisor, states, layout)
        targeted = targeted_vehicles(cmd.target, sorted(states), set(states), layout)
        ignored = {str(s): states[s] for s in targeted if not applies(states[s], cmd.kind)}
        if cmd.kind == Trigger.ARM:
            now = time.monotonic()
            self._arms.update({s: now for s in targeted if str(s) not in ignored})
        if strict and targeted and len(ignored) == len(targeted):
            raise CommandError(f"{req.kind} does not apply to vehicle{'s' if len(ignored) > 1 else ''} "
                               f"{', '.join(f'{k} ({v})' for k, v in ignored.items())}")
        forced = self.deconfliction.check_command(req, cmd, supervisor, states, targeted)
        commands.append(cmd)
        reply = {"ok": True, "cmd": req.kind, "vehicles": targeted}
        if ignored:
            reply["ignored"] = ignored
        if forced:
            reply["forced"] = forced
        return reply

    def _with_arms(self, states: dict) -> dict:
        """The phases, with a vehicle whose arm this server let through in the last ARM_MEMORY
        seconds taken as arming while its status still says disarmed (a worker's status is up
        to 0.2 s old: a take-off sent right after the arm's ACK was refused as "disarmed")."""
        now = time.monotonic()
        for s, t in list(self._arms.items()):
            if now - t > ARM_MEMORY or states.get(s) not in (Phase.DISARMED, None):
                del self._arms[s]
            elif states.get(s) == Phase.DISARMED:
                states[s] = Phase.ARMING
        return states

    def _groups(self, supervisor) -> dict[str, list[int]]:
        """{group: [sysid, ...]} of the flight, read once (the layout does not change)."""
        if self._layout is None:
            self._layout = supervisor.layout()
        return self._layout

    @staticmethod
    def _check_start(cmd: FollowTrajectory, supervisor, states, layout) -> None:
        """Refuse a trajectory that starts far from a flying vehicle (a reference jump)."""
        if not cmd.relative:
            return
        pos = {v.sysid: v.pos for v in supervisor.status().vehicles}
        for s in targeted_vehicles(cmd.target, sorted(states), set(states), layout):
            if not applies(states[s], Trigger.TRAJECTORY) or pos.get(s) is None:
                continue
            tr = cmd.for_vehicle(s)
            if tr is None:
                continue
            start = np.asarray(tr.sample(tr.t_start).pos)
            gap = float(np.linalg.norm(start - np.asarray(pos[s])))
            if gap > START_TOLERANCE:
                raise CommandError(f"{cmd.kind}: vehicle {s} is {gap:.2f} m from the trajectory's start "
                                   f"{fmt_vec(start)} (at most {START_TOLERANCE} m); goto the start first")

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
