"""Ground-station endpoints on the daemon, as a MAVLink router offers them (``fly --gcs URL``,
``[gcs] endpoints``; README "Ground stations").

Every ground station attached gets every vehicle's frames as the vehicle sent them (each
group node taps what it received, one datagram a tick, to this router's local port), each
vehicle's mocap position and velocity as LOCAL_POSITION_NED at 10 Hz, and the daemon's own
HEARTBEAT and events (STATUSTEXT) as component 190 of system 255.

What a ground station sends goes through the daemon's own checks, or is refused:
- COMMAND_LONG / COMMAND_INT arm, disarm, land, take-off and flight termination become the
  operator's requests (the command server's checks, its audit trail), answered with a
  COMMAND_ACK: accepted when the daemon took it, denied with the reason's STATUSTEXT when
  not, unsupported for any other command;
- MAVLink FTP requests get a NAK at once (it is not spoken);
- parameters are read from what the vehicles reported (each vehicle's PARAM_VALUEs at
  connection, repeated as they were sent); a PARAM_SET is refused (PARAM_ERROR, permission
  denied: gains are set in the configuration);
- setpoints of any kind (SET_ATTITUDE_TARGET, SET_POSITION_TARGET_*, MANUAL_CONTROL,
  RC_CHANNELS_OVERRIDE) are dropped and counted: a ground station never becomes a second
  writer of setpoints.

All of it runs in one thread of the supervisor's process, off the 100 Hz path; it never
blocks on a ground station (bridge/links/gcs_endpoint.py).
"""
from __future__ import annotations

import collections
import select
import socket
import threading
import time

from microswarm.bridge.links.gcs_endpoint import GcsEndpoint
from microswarm.bridge.mavlink import gcs as codec

POSITION_PERIOD = 0.1      # [s] LOCAL_POSITION_NED of every vehicle
HEARTBEAT_PERIOD = 1.0     # [s] the daemon's HEARTBEAT
STATUSTEXT_PER_SECOND = 10 # events sent as STATUSTEXT a second (the rest wait; beyond 256 waiting, the oldest go)
SETPOINTS = {"SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
             "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE", "SET_ACTUATOR_CONTROL_TARGET"}


class GcsRouter:
    def __init__(self, urls: list[str], sysids: list[int], clock, server=None):
        """Opens the endpoints (ConfigError for a bad URL or a port in use, before anything
        flies) and the tap the group nodes send to; :meth:`attach` gives it the poses, then
        :meth:`start`."""
        self.endpoints = [GcsEndpoint(u) for u in urls]
        self.sysids, self.clock, self.server = list(sysids), clock, server
        self.bus = self.index = None
        self.codec = codec.GcsCodec(self.sysids)
        self._tap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._tap.bind(("127.0.0.1", 0))
        self._tap.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self._tap.setblocking(False)
        self.tap_address = self._tap.getsockname()
        self._parsers: dict = {}
        self._params: dict[int, dict[str, bytes]] = collections.defaultdict(dict)   # sysid -> name -> frame
        self._outbox: collections.deque = collections.deque(maxlen=1024)            # (endpoint, peer, bytes)
        self._events: collections.deque = collections.deque(maxlen=256)
        self._events_seen = 0
        self.stats = collections.Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gcs-router", daemon=True)

    # --- the supervisor's side -----------------------------------------------------------
    def attach(self, bus, index: dict) -> "GcsRouter":
        self.bus, self.index = bus, index
        return self

    def start(self) -> "GcsRouter":
        self._thread.start()
        return self

    def on_status(self, status) -> None:
        """The supervisor's status a few times a second: its new events become STATUSTEXT."""
        fresh = status.events_total - self._events_seen      # status.events holds the latest ones
        new = status.events[len(status.events) - fresh:] if 0 <= fresh <= len(status.events) else status.events
        self._events_seen = status.events_total
        self._events.extend(f"{e.source}: {e.text}" for e in new)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for e in self.endpoints:
            e.close()
        self._tap.close()

    # --- the router's thread ----------------------------------------------------------------
    def _run(self) -> None:
        next_pos = next_hb = next_text = 0.0
        texts = 0
        while not self._stop.is_set():
            socks = {self._tap: None}
            for e in self.endpoints:
                for s in e.sockets():
                    socks[s] = e
            try:
                ready, _, _ = select.select(list(socks), [], [], 0.01)
            except (OSError, ValueError):          # a socket closed under us: next round
                continue
            for s in ready:
                try:
                    if s is self._tap:
                        self._from_vehicles()
                    else:
                        for peer, data in socks[s].readable(s):
                            self._from_gcs(socks[s], peer, data)
                except Exception:                  # noqa: BLE001 - whatever a peer sends, the router goes on
                    self.stats["internal_errors"] += 1
            while self._outbox:
                endpoint, peer, data = self._outbox.popleft()
                endpoint.send(data, to=peer)
            now = time.monotonic()
            if now >= next_pos:
                next_pos = now + POSITION_PERIOD
                self._positions()
            if now >= next_hb:
                next_hb = now + HEARTBEAT_PERIOD
                self._send_all(self.codec.heartbeat(True))
            if now >= next_text:
                next_text, texts = now + 1.0, 0
            while self._events and texts < STATUSTEXT_PER_SECOND:
                self._send_all(self.codec.statustext(self._events.popleft()))
                texts += 1

    def _send_all(self, data: bytes) -> None:
        for e in self.endpoints:
            e.send(data)

    def _from_vehicles(self) -> None:
        for _ in range(256):
            try:
                data = self._tap.recv(1 << 17)
            except (BlockingIOError, InterruptedError):
                return
            self._send_all(data)                   # the vehicles' own frames, as they sent them
            self.stats["vehicle_bytes"] += len(data)
            for sysid, msgid, frame in codec.split_frames(data):
                if msgid == codec.PARAM_VALUE_ID:
                    self._keep_param(sysid, frame)

    def _keep_param(self, sysid: int, frame: bytes) -> None:
        name = frame[10 + 8:10 + 24].split(b"\0", 1)[0].decode("ascii", "replace")   # PARAM_VALUE.param_id
        self._params[sysid][name] = frame

    def _positions(self) -> None:
        idx = [self.index[s] for s in self.sysids]
        p = self.bus.read(idx)
        ok = p.valid
        if not ok.any():
            return
        ms = int(1e3 * max(self.clock.now(), 0.0)) & 0xFFFFFFFF
        sysids = [s for s, good in zip(self.sysids, ok) if good]
        self._send_all(self.codec.positions(sysids, ms, p.pos[ok], p.vel[ok]))

    def _from_gcs(self, endpoint, peer, data: bytes) -> None:
        parser = self._parsers.setdefault((id(endpoint), peer), codec.GcsParser())
        if len(self._parsers) > 64:                # bounded: peers come and go
            self._parsers.pop(next(iter(self._parsers)))
        for m in parser.feed(data):
            kind = m.get_type()
            if kind in ("COMMAND_LONG", "COMMAND_INT"):
                self._command(endpoint, peer, m)
            elif kind == "PARAM_REQUEST_LIST" and m.target_system in self._params:
                for frame in self._params[m.target_system].values():
                    endpoint.send(frame, to=peer)
            elif kind == "PARAM_REQUEST_READ" and m.target_system in self.sysids:
                frame = self._params[m.target_system].get(m.param_id)
                endpoint.send(frame if frame is not None else self.codec.param_error(
                    m.target_system, m.param_id.encode(), codec.mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST,
                    m.get_srcSystem(), m.get_srcComponent()), to=peer)
            elif kind == "PARAM_SET" and m.target_system in self.sysids:
                self.stats["param_set_refused"] += 1
                endpoint.send(self.codec.param_error(m.target_system, m.param_id.encode(),
                                                     codec.mavlink.MAV_PARAM_ERROR_PERMISSION_DENIED,
                                                     m.get_srcSystem(), m.get_srcComponent()), to=peer)
                frame = self._params[m.target_system].get(m.param_id)
                if frame is not None:
                    endpoint.send(frame, to=peer)
            elif kind == "FILE_TRANSFER_PROTOCOL" and m.target_system in self.sysids and m.payload[3] not in (128, 129):
                endpoint.send(self.codec.ftp_nak(m.target_system, m, m.get_srcSystem(), m.get_srcComponent()), to=peer)
            elif kind in SETPOINTS:
                self.stats["setpoints_dropped"] += 1

    def _command(self, endpoint, peer, m) -> None:
        request, vehicles, command = codec.command_request(m, self.sysids)
        src = (m.get_srcSystem(), m.get_srcComponent())
        mav = codec.mavlink
        if not vehicles:
            return                                 # not for one of our vehicles
        if request is None or (command == mav.MAV_CMD_DO_FLIGHTTERMINATION and not m.param1 > 0.5):
            for s in vehicles:
                endpoint.send(self.codec.ack(s, command, mav.MAV_RESULT_UNSUPPORTED, *src), to=peer)
            return
        if self.server is None:
            for s in vehicles:
                endpoint.send(self.codec.ack(s, command, mav.MAV_RESULT_DENIED, *src), to=peer)
            return
        self.stats["commands"] += 1

        def on_reply(reply, vehicles=vehicles):    # on the supervisor's thread: queue the answer
            ok = bool(reply.get("ok"))
            ignored = reply.get("ignored", {}) if ok else {}
            for s in vehicles:
                result = mav.MAV_RESULT_ACCEPTED if ok and str(s) not in ignored else mav.MAV_RESULT_DENIED
                self._outbox.append((endpoint, peer, self.codec.ack(s, command, result, *src)))
            if not ok:
                self._events.append(f"ground station {request['cmd']} refused: {reply.get('error')}")
            elif ignored:
                self._events.append(f"ground station {request['cmd']} does not apply to vehicles "
                                    f"{', '.join(f'{k} ({v})' for k, v in ignored.items())}")
        self.server.submit(request, f"ground station {endpoint.url}", on_reply)
