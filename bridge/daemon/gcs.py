"""Ground-station endpoints on the daemon, as a MAVLink router offers them (``fly --gcs URL``,
``[gcs] endpoints``; README "Ground stations", docs/trust.md).

Every ground station attached gets every vehicle's frames as the vehicle sent them (each
group node taps what it received, one datagram a tick, to this router's local port), each
vehicle's mocap position and velocity as LOCAL_POSITION_NED at 10 Hz, the daemon's HEARTBEAT
(255/190) and the daemon's events as STATUSTEXT from the vehicles they are about.

The router runs in a process of its own, below the control loop's priority: whatever a
ground station sends, a flood included, is read, parsed and rate-limited there, never in the
supervisor's interpreter.  The supervisor sees only the requests that passed, over a
datagram socket it reads a bounded number of times per tick (:meth:`GcsRouter.poll`).

Who may command (``[gcs] commands``, DESIGN.md): ``signed``: only COMMAND_LONG / COMMAND_INT
frames signed with the [signing] key (signature first, then the stream's timestamp; others
dropped and counted); ``off``: read-only, every command answered DENIED with a STATUSTEXT
saying how to enable them; ``any``: every peer.  A command taken becomes the operator's
request (the command server's checks and audit): arm, disarm, take-off, land and flight
termination, answered with one COMMAND_ACK per vehicle whose result is the request's: an arm
or disarm is ACCEPTED once the vehicle's phase shows it done (so a take-off sent right after
the ACK finds it armed), FAILED if it does not happen, DENIED when refused.  Identical
requests of one peer waiting for their answer are one request (MAVSDK and MAVProxy resend
until answered).  What else a ground station may send:
- MAVLink FTP requests get a NAK at once (it is not spoken);
- parameters are read from what the vehicles reported; a PARAM_SET is refused (PARAM_ERROR,
  permission denied: gains are set in the configuration);
- setpoints of any kind are dropped and counted: a ground station never becomes a second
  writer of setpoints.

Floods: every peer has a rate of datagrams and of commands, and all peers together one of
datagrams; beyond them datagrams are dropped unread and counted, and the supervisor reports
the drops in one event a second at most and in the flight summary (``gcs``).
"""
from __future__ import annotations

import collections
import json
import multiprocessing as mp
import os
import select
import socket
import time

from microswarm.bridge.links.gcs_endpoint import GcsEndpoint
from microswarm.bridge.mavlink import gcs as codec
from microswarm.bridge.phases import ARMED_OR_FLYING, Phase
from microswarm.bridge.events import EventKind as K
from microswarm.bridge.status import Event

POSITION_PERIOD = 0.1       # [s] LOCAL_POSITION_NED of every vehicle
HEARTBEAT_PERIOD = 1.0      # [s] the daemon's HEARTBEAT
STATS_PERIOD = 1.0          # [s] the router's counts to the supervisor (and at most one drop event)
TEXT_FRAMES_PER_SECOND = 40  # STATUSTEXT frames a second to ground stations (the rest wait; beyond 512, the oldest go)
PEER_RATE = (300.0, 600.0)       # (datagrams/s, burst) of one ground station
TOTAL_RATE = (1500.0, 3000.0)    # (datagrams/s, burst) of all of them together
COMMAND_RATE = (10.0, 20.0)      # (commands/s, burst) one ground station may have served
PENDING_DEADLINE = 10.0     # [s] a request the supervisor has not answered by then is forgotten
REFUSAL_TEXT_PERIOD = 5.0   # [s] the "commands are off" STATUSTEXT to one peer at most this often
ROUTER_NICE = 10            # the router's process yields to the control loop's under load
POLL_MESSAGES = 32          # messages from the router the supervisor takes per tick at most
PIPE_BUFFER = 1 << 20       # [bytes] socket buffers between the router and the supervisor
IN_PLACE_WAIT = 0.5         # [s] a frame for a vehicle's own stream waits this long for a frame to replace, then
                            # goes from the vehicle's daemon component (the vehicle is silent)
WAITS = {"arm": (ARMED_OR_FLYING, "armed"), "disarm": (frozenset({Phase.DISARMED}), "disarmed")}

_MAV = codec.mavlink


class TokenBucket:
    """``rate`` tokens a second up to ``burst``; :meth:`take` one if there is one."""
    __slots__ = ("rate", "burst", "tokens", "t")

    def __init__(self, rate: float, burst: float):
        self.rate, self.burst, self.tokens, self.t = rate, burst, burst, time.monotonic()

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


# --- the supervisor's side -------------------------------------------------------------------
class GcsRouter:
    """The supervisor's handle on the router process: opens the endpoints (ConfigError for a
    bad URL or a port in use, before anything flies) and the tap the group nodes send to;
    :meth:`attach` gives it the poses, :meth:`start` forks the router, :meth:`poll` once a
    tick serves the ground stations' requests, :meth:`on_status` passes the events on."""

    def __init__(self, urls: list[str], sysids: list[int], clock, server=None, *, commands: str = "off",
                 key: bytes | None = None, arm_wait: float = 4.0):
        if commands not in ("signed", "off", "any"):
            raise ValueError(f"gcs commands: {commands!r}")
        if commands == "signed" and key is None:
            raise ValueError("gcs commands 'signed' needs a signing key")
        self.endpoints = [GcsEndpoint(u) for u in urls]
        self.sysids, self.clock, self.server = list(sysids), clock, server
        self.commands, self.key, self.arm_wait = commands, key, arm_wait
        self.bus = self.index = None
        self._tap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._tap.bind(("127.0.0.1", 0))
        self._tap.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self._tap.setblocking(False)
        self.tap_address = self._tap.getsockname()
        self._pipe, self._child_pipe = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        for s in (self._pipe, self._child_pipe):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, PIPE_BUFFER)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, PIPE_BUFFER)
            s.setblocking(False)
        self._events_seen = 0
        self._waiting: list = []          # (request id, kind, {sysid: result}, deadline) of arms/disarms
        self.stats: dict = {}             # the router's counts, as it last sent them
        self.lost_messages = 0            # to the router, dropped: its buffer was full
        self._drops_told = 0
        self._process = None

    def attach(self, bus, index: dict) -> "GcsRouter":
        self.bus, self.index = bus, index
        return self

    def start(self) -> "GcsRouter":
        origin = time.monotonic() - max(self.clock.now(), 0.0)
        args = (self.endpoints, self._tap, self._child_pipe, self.sysids,
                [self.index[s] for s in self.sysids] if self.index else [],
                self.bus.name if self.bus is not None else None, len(self.index or ()),
                self.commands, self.key, origin)
        self._process = mp.get_context("fork").Process(target=_router_main, args=args, name="microswarm-gcs",
                                                       daemon=True)
        self._process.start()
        for e in self.endpoints:            # the router owns them now
            e.close()
        self._tap.close()
        self._child_pipe.close()
        return self

    def _send(self, message: dict) -> None:
        try:
            self._pipe.send(json.dumps(message).encode())
        except (BlockingIOError, InterruptedError, OSError):
            self.lost_messages += 1

    def on_status(self, status) -> None:
        """The supervisor's status a few times a second: its new events go to the router."""
        fresh = status.events_total - self._events_seen      # status.events holds the latest ones
        new = status.events[len(status.events) - fresh:] if 0 <= fresh <= len(status.events) else status.events
        self._events_seen = status.events_total
        for k in range(0, len(new), 64):
            self._send({"events": [[e.source, e.text] for e in new[k:k + 64]]})

    def poll(self, supervisor) -> None:
        """Once a tick, before the command server's poll: the router's requests (an estop
        first) to the server, the answers of finished arms and disarms back.  Bounded; never
        blocks (a datagram socket is read whole messages at a time, or not at all)."""
        urgent, normal = [], []
        for _ in range(POLL_MESSAGES):
            try:
                msg = json.loads(self._pipe.recv(PIPE_BUFFER))
            except (BlockingIOError, InterruptedError):
                break
            except (OSError, ValueError):
                continue
            if "stats" in msg:
                self._take_stats(supervisor, msg["stats"])
            elif "req" in msg:
                (urgent if msg.get("urgent") else normal).append(msg)
        for msg in urgent + normal:
            self._submit(msg)
        if self._waiting:
            self._finish_waits(supervisor)

    def _submit(self, msg: dict) -> None:
        rid, request = msg["req"], msg["request"]
        if self.server is None:
            self._send({"rep": rid, "results": {s: _MAV.MAV_RESULT_DENIED for s in msg["vehicles"]}})
            return

        def on_reply(reply, rid=rid, request=request, vehicles=msg["vehicles"]):
            ok = bool(reply.get("ok"))
            ignored = reply.get("ignored", {}) if ok else {}
            results = {s: _MAV.MAV_RESULT_ACCEPTED if ok and str(s) not in ignored else _MAV.MAV_RESULT_DENIED
                       for s in vehicles}
            if request["cmd"] in WAITS and any(r == _MAV.MAV_RESULT_ACCEPTED for r in results.values()):
                self._waiting.append((rid, request["cmd"], results, time.monotonic() + self.arm_wait))
                return
            self._send({"rep": rid, "results": results})
        self.server.submit(request, msg["peer"], on_reply, urgent=bool(msg.get("urgent")), strict=True)

    def _finish_waits(self, supervisor) -> None:
        """An arm (disarm) is ACCEPTED when the vehicle is armed (disarmed), FAILED when it is
        not within ``arm_wait`` or its arm failed: the ACK a ground station gets is the flight's."""
        states, now, still = supervisor.states(), time.monotonic(), []
        for rid, kind, results, deadline in self._waiting:
            done, name = WAITS[kind]
            open_ = [s for s, r in results.items() if r == _MAV.MAV_RESULT_ACCEPTED and states.get(s) not in done]
            failed = [s for s in open_ if states.get(s) in (Phase.FAILED, Phase.TERMINATED) or now > deadline]
            if len(failed) < len(open_):
                still.append((rid, kind, results, deadline))
                continue
            for s in failed:
                results[s] = _MAV.MAV_RESULT_FAILED
            if failed:
                supervisor.events.append(Event.of(
                    supervisor.t, "ground stations", K.GCS_NOT_DONE, command=kind, done=name,
                    vehicles=f"vehicle{'s' if len(failed) > 1 else ''} {', '.join(map(str, failed))}"))
            self._send({"rep": rid, "results": results})
        self._waiting = still

    def _take_stats(self, supervisor, stats: dict) -> None:
        self.stats = stats
        dropped = stats.get("dropped_total", 0)
        if dropped > self._drops_told:
            worst = stats.get("worst_peer")
            supervisor.events.append(Event.of(supervisor.t, "ground stations", K.GCS_DROPPED,
                                              dropped=dropped - self._drops_told, total=dropped,
                                              worst=f"; most from {worst}" if worst else ""))
            self._drops_told = dropped

    def summary(self) -> dict:
        return {**self.stats, "messages_lost_to_router": self.lost_messages}

    def close(self) -> None:
        if self._process is not None and self._process.is_alive():
            self._send({"stop": True})
            self._process.join(timeout=1.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(timeout=1.0)
        self._pipe.close()
        if self._process is None:
            for e in self.endpoints:
                e.close()
            self._tap.close()
            self._child_pipe.close()


# --- the router's process --------------------------------------------------------------------
def _router_main(endpoints, tap, pipe, sysids, indices, bus_name, n, commands, key, origin) -> None:
    try:
        os.nice(ROUTER_NICE)
    except OSError:
        pass
    bus = None
    if bus_name is not None:
        from microswarm.mocap.pose_bus import PoseBus
        bus = PoseBus(n, name=bus_name)
    try:
        _Router(endpoints, tap, pipe, sysids, indices, bus, commands, key, origin).run()
    finally:
        if bus is not None:
            bus.close()


class _Pending:
    __slots__ = ("rid", "command", "waiters", "t")

    def __init__(self, rid: int, command: int, t: float):
        self.rid, self.command, self.waiters, self.t = rid, command, [], t


class _Router:
    def __init__(self, endpoints, tap, pipe, sysids, indices, bus, commands, key, origin):
        self.endpoints, self.tap, self.pipe = endpoints, tap, pipe
        self.sysids, self.indices, self.bus, self.origin = list(sysids), list(indices), bus, origin
        self.mode = commands
        self.codec = codec.GcsCodec(self.sysids, key)
        self.verifier = codec.Verifier(key) if key is not None else None
        self.params: dict[int, dict[str, object]] = collections.defaultdict(dict)  # sysid -> name -> PARAM_VALUE
        # frames for each vehicle's own stream, waiting for a frame of it to replace: ACKs first, then parameters
        self.held: dict[int, tuple[collections.deque, dict]] = {s: (collections.deque(maxlen=256), {})
                                                                for s in self.sysids}
        self.carrier_seen = dict.fromkeys(self.sysids, 0.0)   # sysid -> when its last ATTITUDE_QUATERNION came
        self.texts: collections.deque = collections.deque(maxlen=512)             # (sysid or None, text)
        self.total = TokenBucket(*TOTAL_RATE)
        self.peers: dict = {}            # (endpoint, peer) -> [datagram bucket, command bucket, tcp rest, refusal told]
        self.pending: dict = {}          # coalescing key -> _Pending
        self.by_id: dict[int, tuple] = {}
        self.next_id = 1
        self.stats = collections.Counter()
        self.dropped_by_peer = collections.Counter()

    # the loop
    def run(self) -> None:
        next_pos = next_hb = next_stats = next_text = 0.0
        texts = 0
        parent = os.getppid()
        while True:
            socks = {self.tap: None, self.pipe: None}
            for e in self.endpoints:
                for s in e.sockets():
                    socks[s] = e
            try:
                ready, _, _ = select.select(list(socks), [], [], 0.01)
            except (OSError, ValueError):          # a socket closed under us: next round
                continue
            for s in ready:
                try:
                    if s is self.tap:
                        self._from_vehicles()
                    elif s is self.pipe:
                        if not self._from_supervisor():
                            return
                    else:
                        for peer, data in socks[s].readable(s):
                            self._from_gcs(socks[s], peer, data)
                except Exception:                  # noqa: BLE001 - whatever a peer sends, the router goes on
                    self.stats["internal_errors"] += 1
            now = time.monotonic()
            if now >= next_pos:
                next_pos = now + POSITION_PERIOD
                self._positions(now)
            if now >= next_hb:
                next_hb = now + HEARTBEAT_PERIOD
                self._send_all(self.codec.heartbeat(True))
                if os.getppid() != parent:         # the daemon is gone
                    return
            if now >= next_text:
                next_text, texts = now + 1.0, 0
            while self.texts and texts < TEXT_FRAMES_PER_SECOND:
                sysid, text = self.texts.popleft()
                self._send_all(self.codec.statustext(sysid, text))
                texts += 1
            self._release(now)
            if now >= next_stats:
                next_stats = now + STATS_PERIOD
                self._expire(now)
                self._report()

    def _send_all(self, data: bytes) -> None:
        for e in self.endpoints:
            e.send(data)

    def _to_supervisor(self, message: dict) -> bool:
        try:
            self.pipe.send(json.dumps(message).encode())
            return True
        except (BlockingIOError, InterruptedError, OSError):
            self.stats["supervisor_busy"] += 1
            return False

    def _report(self) -> None:
        worst = self.dropped_by_peer.most_common(1)
        stats = dict(self.stats)
        stats["dropped_total"] = sum(self.stats[k] for k in ("dropped_rate", "dropped_total_rate",
                                                             "dropped_command_rate", "unsigned_commands"))
        if self.verifier is not None:
            stats["signature_refusals"] = dict(self.verifier.refused)
        stats["clients"] = sum(e.clients for e in self.endpoints)
        if worst:
            stats["worst_peer"] = worst[0][0]
        self._to_supervisor({"stats": stats})

    def _from_supervisor(self) -> bool:
        for _ in range(64):
            try:
                data = self.pipe.recv(PIPE_BUFFER)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError:
                return False
            if not data:
                return False
            try:
                msg = json.loads(data)
            except ValueError:
                continue
            if msg.get("stop"):
                return False
            if "events" in msg:
                for source, text in msg["events"]:
                    if source == "ground stations":        # the router's own counts: from the daemon, once
                        self.texts.append((None, f"{source}: {text}"))
                        continue
                    for s in codec.vehicles_of_event(source, text, self.sysids):
                        self.texts.append((s, f"{source}: {text}" if not source.startswith("vehicle ") else text))
            elif "rep" in msg:
                self._answer(msg["rep"], {int(k): v for k, v in msg["results"].items()})
        return True

    # the vehicles' frames
    def _from_vehicles(self) -> None:
        for _ in range(256):
            try:
                data = self.tap.recv(1 << 17)
            except (BlockingIOError, InterruptedError):
                return
            self.stats["vehicle_bytes"] += len(data)
            split = codec.split_frames(data)
            data = self._carry(data, split)
            self._send_all(data)                   # the vehicles' own frames, as they sent them
            for sysid, msgid, frame in split:
                if msgid == codec.PARAM_VALUE_ID and sysid in self.held:
                    m = codec.decode(frame)
                    if m is not None:
                        self.params[sysid][m.param_id] = m

    def _hold(self, sysid: int, msg) -> None:
        """``msg`` to go out in vehicle ``sysid``'s own stream, in place of its next
        ATTITUDE_QUATERNION (a COMMAND_ACK before any parameter; a parameter held once)."""
        acks, params = self.held[sysid]
        if msg.get_type() == "PARAM_VALUE":
            params[msg.param_id] = msg
        else:
            acks.append(msg)

    def _next_held(self, sysid: int):
        acks, params = self.held[sysid]
        return acks.popleft() if acks else params.pop(next(iter(params)))

    def _carry(self, data: bytes, split) -> bytes:
        """``data`` with held frames in place of vehicle ATTITUDE_QUATERNIONs (their sequence numbers)."""
        now = time.monotonic()
        holding = any(acks or params for acks, params in self.held.values())
        out, used = bytearray(), 0
        for sysid, msgid, frame in split:
            used += len(frame)
            if msgid == codec.REPLACEABLE_ID and frame[6] == codec.VEHICLE_COMPONENT and sysid in self.held:
                self.carrier_seen[sysid] = now
                if holding and any(self.held[sysid]):
                    frame = self.codec.in_place(sysid, self._next_held(sysid), frame[4])
                    self.stats["frames_in_place"] += 1
            if holding:
                out += frame
        return bytes(out + data[used:]) if holding else data

    def _release(self, now: float) -> None:
        """The held frames of a vehicle that has sent nothing to replace for IN_PLACE_WAIT go
        from its daemon component (its telemetry stopped, or TEL_ATT_HZ is 0)."""
        for sysid, (acks, params) in self.held.items():
            if (acks or params) and now - self.carrier_seen[sysid] > IN_PLACE_WAIT:
                while acks or params:
                    self._send_all(self.codec.own(sysid, self._next_held(sysid)))
                    self.stats["frames_not_in_place"] += 1

    def _positions(self, now: float) -> None:
        if self.bus is None or not self.indices:
            return
        p = self.bus.read(self.indices)
        ok = p.valid
        if not ok.any():
            return
        ms = int(1e3 * max(now - self.origin, 0.0)) & 0xFFFFFFFF
        sysids = [s for s, good in zip(self.sysids, ok) if good]
        self._send_all(self.codec.positions(sysids, ms, p.pos[ok], p.vel[ok]))

    # the ground stations' frames
    def _peer(self, endpoint, peer) -> list:
        key = (id(endpoint), peer)
        state = self.peers.get(key)
        if state is None:
            state = self.peers[key] = [TokenBucket(*PEER_RATE), TokenBucket(*COMMAND_RATE), b"", -1e9]
            if len(self.peers) > 256:              # bounded: peers come and go
                self.peers.pop(next(iter(self.peers)))
        return state

    def _from_gcs(self, endpoint, peer, data: bytes) -> None:
        now = time.monotonic()
        state = self._peer(endpoint, peer)
        if not state[0].take(now):
            self.stats["dropped_rate"] += 1
            self.dropped_by_peer[_peer_name(endpoint, peer)] += 1
            return
        if not self.total.take(now):
            self.stats["dropped_total_rate"] += 1
            return
        self.stats["datagrams"] += 1
        if endpoint.kind == "tcpin":               # a stream: a frame may span reads
            data = state[2] + data
        found, skipped, rest = codec.frames(data)
        if endpoint.kind == "tcpin":
            state[2] = data[rest:] if len(data) - rest <= 280 else b""
        self.stats["garbage_bytes"] += skipped
        for msgid, frame in found:
            if msgid in codec.COMMAND_IDS:
                self._command(endpoint, peer, state, frame, now)
            elif msgid in codec.REQUEST_IDS:
                self._request(endpoint, peer, frame)
            elif msgid in codec.SETPOINT_IDS:
                self.stats["setpoints_dropped"] += 1

    def _request(self, endpoint, peer, frame: bytes) -> None:
        m = codec.decode(frame)
        if m is None:
            self.stats["bad_frames"] += 1
            return
        kind, target = m.get_type(), getattr(m, "target_system", None)
        if target not in self.sysids:
            return
        src = (m.get_srcSystem(), m.get_srcComponent())
        if kind == "PARAM_REQUEST_LIST":
            for p in self.params[target].values():
                self._hold(target, p)
        elif kind == "PARAM_REQUEST_READ":
            p = self.params[target].get(m.param_id)
            if p is not None:
                self._hold(target, p)
            else:
                self._send_all(self.codec.param_error(target, m.param_id.encode(),
                                                      _MAV.MAV_PARAM_ERROR_DOES_NOT_EXIST, *src))
        elif kind == "PARAM_SET":
            self.stats["param_set_refused"] += 1
            self._send_all(self.codec.param_error(target, m.param_id.encode(),
                                                  _MAV.MAV_PARAM_ERROR_PERMISSION_DENIED, *src))
            p = self.params[target].get(m.param_id)
            if p is not None:
                self._hold(target, p)
        elif kind == "FILE_TRANSFER_PROTOCOL" and m.payload[3] not in (128, 129):
            self._send_all(self.codec.ftp_nak(target, m, *src))

    def _command(self, endpoint, peer, state, frame: bytes, now: float) -> None:
        target = codec.target_of(frame)
        if target != 0 and target not in self.sysids:
            return                                 # not for one of our vehicles
        m = codec.decode(frame)
        if m is None:
            self.stats["bad_frames"] += 1
            return
        request, vehicles, command = codec.command_request(m, self.sysids)
        src = (m.get_srcSystem(), m.get_srcComponent())
        if not vehicles:
            return
        urgent = request is not None and request["cmd"] == "estop"
        if not urgent and not state[1].take(now):  # an estop is never held back by the command rate
            self.stats["dropped_command_rate"] += 1
            self.dropped_by_peer[_peer_name(endpoint, peer)] += 1
            return
        if request is None or (command == _MAV.MAV_CMD_DO_FLIGHTTERMINATION and not m.param1 > 0.5):
            self.stats["commands_unsupported"] += 1   # what the daemon never does: said to anyone, signed or not
            for s in vehicles:
                self._hold(s, codec.ack_message(command, _MAV.MAV_RESULT_UNSUPPORTED, *src))
            return
        if self.mode == "signed" and not self.verifier.accept(frame):
            self.stats["unsigned_commands"] += 1
            self.dropped_by_peer[_peer_name(endpoint, peer)] += 1
            return
        if self.mode == "off":
            self.stats["commands_refused_off"] += 1
            for s in vehicles:
                self._hold(s, codec.ack_message(command, _MAV.MAV_RESULT_DENIED, *src))
            if now - state[3] >= REFUSAL_TEXT_PERIOD:
                state[3] = now
                self._send_all(self.codec.statustext(vehicles[0], "commands from ground stations are off: set "
                                                     "[gcs] commands = \"signed\" and a [signing] key_file "
                                                     "(docs/trust.md)", _MAV.MAV_SEVERITY_WARNING))
            return
        key = (id(endpoint), peer, json.dumps(request, sort_keys=True))
        pending = self.pending.get(key)
        if pending is not None:                    # the same request again while the first waits: one
            self.stats["commands_coalesced"] += 1
            pending.waiters.append((endpoint, peer, src))
            return
        rid, self.next_id = self.next_id, self.next_id + 1
        pending = _Pending(rid, command, now)
        pending.waiters.append((endpoint, peer, src))
        if not self._to_supervisor({"req": rid, "request": request, "vehicles": vehicles, "urgent": urgent,
                                    "peer": f"ground station {_peer_name(endpoint, peer)}"}):
            for s in vehicles:
                self._hold(s, codec.ack_message(command, _MAV.MAV_RESULT_TEMPORARILY_REJECTED, *src))
            return
        self.stats["commands"] += 1
        self.pending[key] = pending
        self.by_id[rid] = key

    def _answer(self, rid: int, results: dict) -> None:
        key = self.by_id.pop(rid, None)
        pending = self.pending.pop(key, None) if key is not None else None
        if pending is None:
            return
        for src in dict.fromkeys(w[2] for w in pending.waiters):   # one ACK per vehicle and asker
            for s, result in results.items():
                self._hold(s, codec.ack_message(pending.command, result, *src))

    def _expire(self, now: float) -> None:
        for key in [k for k, p in self.pending.items() if now - p.t > PENDING_DEADLINE]:
            self.by_id.pop(self.pending.pop(key).rid, None)


def _peer_name(endpoint, peer) -> str:
    if isinstance(peer, tuple):
        return f"{endpoint.url} from {peer[0]}:{peer[1]}"
    return f"{endpoint.url} (a TCP client)"
