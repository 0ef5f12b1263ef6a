"""Ground-station endpoints in MAVProxy's URL syntax (DESIGN.md ``fly --gcs URL``).

- ``udpout:HOST:PORT``: send to a ground station listening there (QGroundControl listens
  on 14550); its replies come back to the same socket.
- ``udpin:HOST:PORT``: listen there and serve every peer heard in the last ``PEER_TIMEOUT``
  seconds (at most ``MAX_PEERS``).
- ``tcpin:HOST:PORT``: accept TCP clients (at most ``MAX_PEERS``) and serve each; when all
  places are taken a new client takes the place of the one that has sent nothing for
  longest, so idle connections cannot lock a ground station out (as the command socket does).

Nothing here blocks: every socket is non-blocking, a TCP client whose send buffer is full
loses what did not fit (counted) and one that stays full for ``STALL_LIMIT`` sends is
dropped, so a slow ground station can never hold up the daemon. Bytes only: the MAVLink side
is ``bridge/mavlink/gcs.py``.
"""
from __future__ import annotations

import errno
import socket
import time

from microswarm.errors import ConfigError

PEER_TIMEOUT = 5.0     # [s] a udpin peer is served this long after it last sent
MAX_PEERS = 8
STALL_LIMIT = 100      # consecutive sends a TCP client's full buffer may refuse before it is dropped
RECV_MAX = 65536


def parse_url(url: str) -> tuple[str, str, int]:
    """(kind, host, port) of ``udpout:H:P``, ``udpin:H:P`` or ``tcpin:H:P``; ConfigError otherwise."""
    kind, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if kind not in ("udpout", "udpin", "tcpin") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(None, "--gcs", f"{url!r}: expected udpout:HOST:PORT, udpin:HOST:PORT or tcpin:HOST:PORT "
                          "(MAVProxy's syntax; QGroundControl listens on udpout:127.0.0.1:14550)")
    return kind, host, int(port)


class GcsEndpoint:
    """One endpoint: ``sockets()`` to select on, ``readable(sock)`` -> [(peer, bytes)],
    ``send(data)`` to every ground station it serves."""

    def __init__(self, url: str):
        self.url = url
        self.kind, host, port = parse_url(url)
        self.dropped_tx = 0
        self._peers: dict = {}                    # udpin: addr -> last heard; tcpin: socket -> stalls
        self._heard: dict = {}                    # tcpin: socket -> last time it sent anything
        self.evicted = 0                          # tcpin clients closed to make room for a new one
        try:
            if self.kind == "tcpin":
                self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self._sock.bind((host, port))
                self._sock.listen(MAX_PEERS)
            else:
                self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                if self.kind == "udpin":
                    self._sock.bind((host, port))
                else:
                    self._remote = (socket.gethostbyname(host), port)
            self._sock.setblocking(False)
        except OSError as exc:
            raise ConfigError(None, "--gcs", f"{url}: {exc.strerror or exc}") from None

    @property
    def clients(self) -> int:
        if self.kind == "udpout":
            return 1
        if self.kind == "udpin":
            now = time.monotonic()
            return sum(now - t <= PEER_TIMEOUT for t in self._peers.values())
        return len(self._peers)

    def sockets(self) -> list:
        return [self._sock] + (list(self._peers) if self.kind == "tcpin" else [])

    def readable(self, sock) -> list[tuple[object, bytes]]:
        out = []
        if self.kind == "tcpin" and sock is self._sock:
            self._accept()
            return out
        for _ in range(64):                       # bounded: the daemon's thread has other work
            try:
                if self.kind == "tcpin":
                    data = sock.recv(RECV_MAX)
                    if not data:
                        self._drop(sock)
                        return out
                    self._heard[sock] = time.monotonic()
                    out.append((sock, data))
                else:
                    data, addr = sock.recvfrom(RECV_MAX)
                    if self.kind == "udpin":
                        self._peers.pop(addr, None)
                        self._peers[addr] = time.monotonic()
                        while len(self._peers) > MAX_PEERS:
                            del self._peers[next(iter(self._peers))]
                    out.append((addr, data))
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                if self.kind == "tcpin":
                    self._drop(sock)
                return out
        return out

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError, OSError):
                return
            if len(self._peers) >= MAX_PEERS:
                self.evicted += 1
                self._drop(min(self._peers, key=lambda p: self._heard.get(p, 0.0)))
            c.setblocking(False)
            self._peers[c] = 0
            self._heard[c] = time.monotonic()

    def _drop(self, sock) -> None:
        self._peers.pop(sock, None)
        self._heard.pop(sock, None)
        try:
            sock.close()
        except OSError:
            pass

    def send(self, data: bytes, to=None) -> None:
        """To every ground station (or only ``to``, a peer of :meth:`readable`)."""
        if not data:
            return
        if self.kind == "udpout":
            targets = [self._remote]
        elif self.kind == "udpin":
            now = time.monotonic()
            for addr in [a for a, t in self._peers.items() if now - t > PEER_TIMEOUT]:
                del self._peers[addr]
            targets = list(self._peers)
        else:
            targets = list(self._peers)
        if to is not None:
            targets = [t for t in targets if t == to]
        for t in targets:
            try:
                if self.kind == "tcpin":
                    sent = t.send(data)
                    self._peers[t] = 0 if sent == len(data) else self._peers[t] + 1
                    if sent < len(data):
                        self.dropped_tx += len(data) - sent
                else:
                    for k in range(0, len(data), 60000):
                        self._sock.sendto(data[k:k + 60000], t)
            except (BlockingIOError, InterruptedError):
                self.dropped_tx += len(data)
                if self.kind == "tcpin":
                    self._peers[t] += 1
            except OSError as exc:
                self.dropped_tx += len(data)
                if self.kind == "tcpin" or exc.errno not in (errno.ECONNREFUSED, errno.ENETUNREACH, errno.EHOSTUNREACH):
                    if self.kind == "tcpin":
                        self._drop(t)
            if self.kind == "tcpin" and t in self._peers and self._peers[t] > STALL_LIMIT:
                self._drop(t)

    def close(self) -> None:
        for s in self.sockets():
            try:
                s.close()
            except OSError:
                pass
        self._peers.clear()
