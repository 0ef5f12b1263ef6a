"""UDP links, for WiFi vehicles and ``microswarm sim``.

Contract (DESIGN.md, ``microswarm sim``): vehicle k listens on 127.0.0.1:(PORT + k - 1)
and sends to the address of the last datagram it received.  So the bridge side,
:class:`UdpLink`, sends the frames of every vehicle that listens (a ``(host, port)``
endpoint) from ONE local socket per bind address (127.0.0.1 for loopback vehicles,
``bind_host`` for the others) and each vehicle replies to it; a reply is mapped back to its
channel by its source address (ip, port), which is the vehicle's own and differs from
vehicle to vehicle.  One socket, not one per vehicle, because a tick's datagrams then go out
in one ``sendmmsg`` and come in through a few ``recvmmsg`` (at 250 vehicles a quarter less
kernel time a datagram sent, half less received, than a socket each).  A datagram from any
source that is not one of the socket's vehicles is counted (``stats.foreign``) and dropped:
a stranger cannot speak for a vehicle.  Channels given the same vehicle address (a
misconfiguration) keep a socket each, so a reply is never mapped to the wrong one of them.
The price: the vehicles share one receive buffer, so a stranger flooding the shared port
faster than the link reads it (SHARED_QUOTA_PER_VEHICLE datagrams a vehicle a tick) fills it
and costs every vehicle datagrams (counted in ``stats.dropped_rx``), where a socket each kept
that to the flooded channel.

A vehicle that sends first (ArduPilot SITL, many WiFi bridges: a UDP *client*) is an endpoint
``(host, port, LISTEN)`` (config ``vehicles[].udp = "udpin:HOST:PORT"``): its channel has its
own socket, bound to that address, and its frames go to the address its last datagram came from;
before it has sent anything they are counted in ``stats.dropped_tx``.

One datagram carries the bytes of one ``send`` (one or more whole MAVLink frames).
IPv4 only.  Each socket's kernel receive buffer is the link's bounded receive queue
(``rcvbuf`` bytes a channel: a shared socket asks for that times its channels); on Linux
the count of datagrams the kernel dropped because it was full is read with ``SO_MEMINFO``
(at most every ``DROP_POLL_PERIOD``) into ``stats.dropped_rx``.

:class:`UdpVehicleEndpoint` is the vehicle side that ``microswarm sim`` uses.
"""
from __future__ import annotations

import collections
import dataclasses
import errno
import ipaddress
import os
import selectors
import socket
import struct
import sys
import time

import numpy as np

from microswarm.bridge.links.base import Link, LinkStats, Received
from microswarm.bridge.links.batch_io import SocketBatch, host_address, network_address
from microswarm.clock import Clock
from microswarm.errors import LinkError

MAX_DATAGRAM = 65507          # [bytes] largest IPv4 UDP payload
_DRAIN_LIMIT = 1024           # foreign datagrams one recv call may consume
_PER_SOCKET = 64              # datagrams one recv_all takes from one channel's own socket (its passes)
# Datagrams one recv_all takes from a shared socket: this many a vehicle on it, so a flood
# cannot hold the tick (250 vehicles: 2000, about 2 ms of recvmmsg here) and a vehicle's
# telemetry (about one datagram a tick) is drained 16 times as fast as it comes.
SHARED_QUOTA_PER_VEHICLE = 8
SHARED_RCVBUF_PER_VEHICLE = 1 << 16   # [bytes] a shared socket's receive buffer, a vehicle (unless rcvbuf)
SHARED_SNDBUF_PER_VEHICLE = 1 << 13   # [bytes] its send buffer, a vehicle (a tick's datagrams queued at once)
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
_SO_SNDBUFFORCE = getattr(socket, "SO_SNDBUFFORCE", 32)
DROP_POLL_PERIOD = 0.1        # [s] between two reads of the kernel's drop counters
# Linux: SO_MEMINFO reads the socket's u32[9] memory counters; index 8 counts the
# datagrams dropped because the receive buffer was full.
_SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55) if sys.platform.startswith("linux") else None
_MEMINFO = struct.Struct("=9I")
_TRANSIENT_SEND = (errno.EAGAIN, errno.EWOULDBLOCK, errno.ENOBUFS, errno.ECONNREFUSED,
                   errno.EHOSTUNREACH, errno.ENETUNREACH)


class PayloadSizeError(LinkError, ValueError):
    """``send`` was given no bytes, or more than the link can carry in one unit."""


@dataclasses.dataclass
class UdpLinkStats(LinkStats):
    foreign: int = 0          # datagrams from an unexpected source address, dropped
    peer_changes: int = 0     # listening channels: times the vehicle's address changed (a restart)


LISTEN = "udpin"              # third element of an endpoint: listen there, answer the sender


def is_listening(endpoint) -> bool:
    """Whether an endpoint ``(host, port[, LISTEN])`` is a vehicle that sends first."""
    return len(endpoint) == 3 and endpoint[2] == LISTEN


def _resolve(host: str, port: int) -> tuple[str, int]:
    """IPv4 ``(address, port)`` of ``host`` (a name or a dotted address)."""
    try:
        return socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][:2]
    except (socket.gaierror, IndexError) as e:
        raise LinkError(f"cannot resolve UDP address {host}:{port}: {e}") from e


def _set_buffer(sock: socket.socket, force: int, option: int, size: int) -> None:
    """A socket buffer of ``size`` bytes: past the system's maximum where the process may
    (CAP_NET_ADMIN), else as much as the maximum allows."""
    if sys.platform.startswith("linux"):
        try:
            sock.setsockopt(socket.SOL_SOCKET, force, size)
            return
        except OSError:
            pass
    sock.setsockopt(socket.SOL_SOCKET, option, size)


def _open_socket(bind: tuple[str, int], rcvbuf: int | None, vehicles: int = 0) -> socket.socket:
    """A non-blocking UDP socket bound to ``bind``; ``vehicles`` > 0: shared by that many
    vehicles, its buffers sized for them (``rcvbuf`` a vehicle, when given)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        if vehicles:
            have = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            want = vehicles * (rcvbuf if rcvbuf is not None else SHARED_RCVBUF_PER_VEHICLE)
            if rcvbuf is not None or want > have:
                _set_buffer(sock, _SO_RCVBUFFORCE, socket.SO_RCVBUF, want)
            if (want := vehicles * SHARED_SNDBUF_PER_VEHICLE) > sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF):
                _set_buffer(sock, _SO_SNDBUFFORCE, socket.SO_SNDBUF, want)
        elif rcvbuf is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        sock.setblocking(False)
        sock.bind(bind)
    except OSError as e:
        sock.close()
        raise LinkError(f"cannot bind UDP {bind[0]}:{bind[1]}: {e}") from e
    return sock


def _source_keys(sock: np.ndarray, ip: np.ndarray, port: np.ndarray) -> np.ndarray:
    """One uint64 a (socket index, source address, source port): how a datagram finds its row."""
    return (np.asarray(sock).astype(np.uint64) << np.uint64(48)) | (np.asarray(ip).astype(np.uint64) << np.uint64(16)) \
        | np.asarray(port).astype(np.uint64)


class _Receiver:
    """One non-blocking socket's datagram reader with the kernel's drop counter."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._kernel_drops = 0    # last value of the kernel's counter

    def read(self) -> tuple[bytes, tuple[str, int]] | None:
        """``(data, source)``, or None when nothing is waiting."""
        try:
            data, src = self.sock.recvfrom(MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            return None
        except ConnectionRefusedError:   # an ICMP error from an earlier send; not data
            return None
        except OSError as e:
            raise LinkError(f"UDP receive failed: {e}") from e
        return data, src[:2]

    def new_drops(self) -> int:
        """Datagrams the kernel dropped since the last call (one system call)."""
        if _SO_MEMINFO is None:
            return 0
        try:
            total = _MEMINFO.unpack(self.sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, _MEMINFO.size))[8]
        except (OSError, struct.error):
            return 0
        new, self._kernel_drops = (total - self._kernel_drops) & 0xFFFFFFFF, total
        return new


class UdpLink(Link):
    """Bridge side: one local UDP socket for all of the link's vehicles that listen (a socket
    per bind address), a socket of its own for each vehicle that sends first.

    ``endpoints`` maps channel -> ``(host, port)`` of that vehicle.  Those vehicles share one
    socket bound to an ephemeral port on 127.0.0.1 when they are on the loopback network, and
    one on ``bind_host`` (default all interfaces) otherwise; a reply is the channel's whose
    vehicle address it comes from.  A ``(host, port, LISTEN)`` endpoint binds ``host:port``
    itself and answers the address the vehicle sends from.  ``send`` never blocks: a
    datagram the kernel cannot take now, or one refused by the host, is counted in
    ``stats.dropped_tx``.  ``recv`` waits on all sockets at once with ``selectors`` and
    serves ready sockets in turn; ``recv_batch`` takes a bounded count from each socket, so a
    flood cannot hold the tick.

    Raises :class:`~microswarm.errors.LinkError` if an address cannot be resolved or
    bound, on an unknown channel and on use after ``close``; :class:`PayloadSizeError`
    for empty or oversized data.
    """

    datagrams = True

    def __init__(self, clock: Clock, endpoints: dict[int, tuple[str, int]],
                 bind_host: str = "0.0.0.0", rcvbuf: int | None = None,
                 name: str = "udp") -> None:
        super().__init__(clock, name)
        self.stats = UdpLinkStats()
        self._remote: dict[int, tuple[str, int] | None] = {}
        self._listen: set[int] = set()                # channels whose vehicle sends first
        self._rx: list[_Receiver] = []                # the sockets, by index
        self._selector = selectors.DefaultSelector()
        self._ready: collections.deque[tuple[int, bytes]] = collections.deque()
        self._next_drop_poll = 0.0    # time.monotonic() of the next kernel counter read
        self._taken: set[int] = set()                 # views served in this round (take)
        self._inbox: dict[int, list[bytes]] = collections.defaultdict(list)
        self._corked, self._pending = False, []       # sends held until flush(): (channel, bytes)
        self._pending_batches: list[tuple] = []       # and (rows, data, off, length) of send_batch
        try:
            sock_of: dict[int, int] = {}              # channel -> index of its socket
            local_of: dict[int, str] = {}             # channels of vehicles that listen -> the bind address
            for channel, endpoint in endpoints.items():
                remote = _resolve(endpoint[0], endpoint[1])
                if is_listening(endpoint):
                    self._listen.add(channel)
                    self._remote[channel] = None
                    sock_of[channel] = self._add_socket(_open_socket(remote, rcvbuf))
                else:
                    self._remote[channel] = remote
                    local_of[channel] = "127.0.0.1" if ipaddress.ip_address(remote[0]).is_loopback else bind_host
            # a vehicle address given to two channels: a socket each, else one socket a bind address
            users = collections.Counter((local_of[ch], self._remote[ch]) for ch in local_of)
            groups: dict[str | int, list[int]] = collections.defaultdict(list)
            for ch, local in local_of.items():
                groups[local if users[(local, self._remote[ch])] == 1 else ch].append(ch)
            quota = {}
            for key, chs in groups.items():
                local = local_of[chs[0]]
                if isinstance(key, str):
                    index = self._add_socket(_open_socket((local, 0), rcvbuf, vehicles=len(chs)))
                    quota[index] = max(_PER_SOCKET, SHARED_QUOTA_PER_VEHICLE * len(chs))
                else:
                    index = self._add_socket(_open_socket((local, 0), rcvbuf))
                sock_of.update(dict.fromkeys(chs, index))
            # the batched calls: rows (channels, in the endpoints' order), their sockets, the
            # vehicles' addresses as the kernel holds them
            self._channels = list(endpoints)
            self._row = {ch: k for k, ch in enumerate(self._channels)}
            net = [network_address(self._remote[ch] or ("0.0.0.0", 0)) for ch in self._channels]
            self._sock_of = np.array([sock_of[ch] for ch in self._channels], np.int64)   # row -> socket
            self._net_ip = np.array([a for a, _ in net], np.uint32)
            self._net_port = np.array([p for _, p in net], np.uint16)
            self._channel_of = np.array(self._channels, np.int64)
            self._row_of = np.full(max(self._channels, default=-1) + 2, -1, np.int64)   # channel -> row
            self._row_of[self._channel_of] = np.arange(len(self._channels))
            self._no_peer = np.array([self._remote[ch] is None for ch in self._channels], bool)
            # a datagram's row: a listening channel's by its socket, the others' by (socket, source)
            self._listen_row = np.full(len(self._rx), -1, np.int64)
            for ch in self._listen:
                self._listen_row[sock_of[ch]] = self._row[ch]
            rows = np.array([self._row[ch] for ch in local_of], np.int64)
            keys = _source_keys(self._sock_of[rows], self._net_ip[rows], self._net_port[rows])
            order = np.argsort(keys)
            self._keys = np.append(keys[order], np.uint64(2 ** 64 - 1))     # a key no datagram has, last
            self._key_row = np.append(rows[order], -1)
            self._by_source = {(sock_of[ch], self._remote[ch]): ch for ch in local_of}
            self._batch = SocketBatch([rx.sock for rx in self._rx], shared=quota)
            # the kernel's drop counters, as last read (they start at 0 with the sockets)
            self._drops_now = np.zeros(len(self._rx), np.uint32)
            # time.monotonic() each channel's last datagram of a flush was handed to the kernel
            self.sent_at = np.full(len(self._channels), np.nan)
            self._drops_seen = np.zeros(len(self._rx), np.int64)
        except BaseException:
            self.close()
            raise

    def _add_socket(self, sock: socket.socket) -> int:
        self._rx.append(_Receiver(sock))
        self._selector.register(sock, selectors.EVENT_READ, len(self._rx) - 1)
        return len(self._rx) - 1

    @property
    def local_addresses(self) -> dict[int, tuple[str, int]]:
        """channel -> local ``(address, port)`` its vehicle's replies must be sent to (one
        address for the vehicles that share a socket)."""
        names = [rx.sock.getsockname()[:2] for rx in self._rx]
        return {ch: names[self._sock_of[row]] for ch, row in self._row.items()}

    def _send_internal(self, channel: int, data: bytes, slot: tuple[float, float] | None = None) -> None:
        # ``slot`` (air time) only matters to emulated air; a real radio keeps its own slots.
        if channel not in self._remote:
            raise LinkError(f"{self.name}: no UDP endpoint for channel {channel}")
        if not 0 < len(data) <= MAX_DATAGRAM:
            raise PayloadSizeError(f"{self.name}: {len(data)} bytes do not fit one UDP datagram")
        if self._remote[channel] is None:      # a listening channel whose vehicle has not called in
            self.stats.dropped_tx += 1
            return
        if self._corked:
            self._pending.append((channel, data))
            return
        try:
            self._rx[self._sock_of[self._row[channel]]].sock.sendto(data, self._remote[channel])
        except OSError as e:
            if e.errno not in _TRANSIENT_SEND:
                raise LinkError(f"{self.name}: UDP send on channel {channel} failed: {e}") from e
            self.stats.dropped_tx += 1

    def send_batch(self, channels: np.ndarray, data, off: np.ndarray, length: np.ndarray) -> None:
        """Send item k, the bytes ``data[off[k]:off[k] + length[k]]``, to the vehicle on
        ``channels[k]``, each as :meth:`send` would (held while corked, counted the same) but
        with no Python per item: a tick's setpoints in one call.  Raises as ``send`` (nothing
        sent): LinkError on an unknown channel or a closed link, PayloadSizeError for an empty
        or oversized item."""
        if self._closed:
            raise LinkError(f"{self.name}: send on a closed link")
        channels = np.asarray(channels, np.int64)
        if not len(channels):
            return
        rows = self._row_of.take(channels, mode="clip")       # beyond the table: its last entry, -1
        if channels.min() < 0 or rows.min() < 0:
            bad = channels[(channels < 0) | (rows < 0)][0]
            raise LinkError(f"{self.name}: no UDP endpoint for channel {int(bad)}")
        length = np.asarray(length, np.int64)
        if length.min() <= 0 or length.max() > MAX_DATAGRAM:
            bad = length[(length <= 0) | (length > MAX_DATAGRAM)][0]
            raise PayloadSizeError(f"{self.name}: {int(bad)} bytes do not fit one UDP datagram")
        self.stats.frames_sent += len(rows)
        self.stats.bytes_sent += int(length.sum())
        off = np.asarray(off, np.int64)
        if self._listen and self._no_peer.any():   # listening channels whose vehicle has not called in
            keep = ~self._no_peer[rows]
            self.stats.dropped_tx += int((~keep).sum())
            rows, off, length = rows[keep], off[keep], length[keep]
        self._hold_pending()                 # what send held goes first: each channel's order kept
        self._pending_batches.append((rows, data, off, length))
        if not self._corked:
            self.flush()

    def _hold_pending(self) -> None:
        """The datagrams send held, as one batch after those held before."""
        pending, self._pending = self._pending, []
        if pending:
            n = len(pending)
            length = np.fromiter((len(d) for _, d in pending), np.int64, n)
            off = np.zeros(n, np.int64)
            np.cumsum(length[:-1], out=off[1:])
            self._pending_batches.append((np.fromiter((self._row[ch] for ch, _ in pending), np.int64, n),
                                          b"".join(d for _, d in pending), off, length))

    def cork(self) -> None:
        """Hold sends until :meth:`flush` (a tick's datagrams then go out in one call)."""
        self._corked = True

    def flush(self) -> None:
        """Send what :meth:`cork` held, in one call, and send at once again; never blocks.
        A datagram the kernel cannot take now is counted in ``stats.dropped_tx``; any other
        refusal raises LinkError once the rest have gone."""
        self._corked = False
        self._hold_pending()
        batches, self._pending_batches = self._pending_batches, []
        if not batches:
            return
        if len(batches) == 1:
            rows, data, off, length = batches[0]
        else:                                # one buffer: the batches' data back to back
            base = np.cumsum([0] + [len(d) for _, d, _, _ in batches[:-1]])
            rows = np.concatenate([r for r, _, _, _ in batches])
            off = np.concatenate([o + b for (_, _, o, _), b in zip(batches, base.tolist())])
            length = np.concatenate([n for _, _, _, n in batches])
            data = b"".join(d for _, d, _, _ in batches)
        if not len(rows):
            return
        socks = self._sock_of[rows]
        if socks.min() != socks.max():       # each socket's rows one run (one sendmmsg), each channel's order kept
            order = np.argsort(socks, kind="stable")
            rows, socks, off, length = rows[order], socks[order], off[order], length[order]
        times = np.empty(len(rows))
        err = self._batch.send_arrays(socks, self._net_ip[rows], self._net_port[rows], data, off, length, times)
        self.sent_at[rows] = times
        if err.any():
            bad = [(self._channels[rows[k]], int(err[k])) for k in np.flatnonzero(err).tolist()]
            self.stats.dropped_tx += sum(1 for _, e in bad if e in _TRANSIENT_SEND)
            hard = [(ch, e) for ch, e in bad if e not in _TRANSIENT_SEND]
            if hard:
                ch, e = hard[0]
                raise LinkError(f"{self.name}: UDP send on channel {ch} failed: {os.strerror(e)}")

    def sent_times(self, channels) -> np.ndarray:
        """time.monotonic() at which each of ``channels``' last flushed datagram was handed to the
        kernel (NaN: none yet)."""
        return self.sent_at[self._row_of.take(np.asarray(channels, np.int64), mode="clip")]

    def _recv_internal(self, timeout: float | None) -> tuple[int, bytes] | None:
        # In virtual time no thread may block on the clock: poll.
        wait = 0.0 if self.clock.virtual else timeout
        self._poll_drops()
        for _ in range(_DRAIN_LIMIT):
            if self._ready:
                return self._ready.popleft()
            consumed = [self._read_one(key.data) for key, _ in self._selector.select(wait)]
            if not any(consumed):
                self._poll_drops()
                return None
            wait = 0.0   # only foreign datagrams so far: look again at once
        return None      # a flood of foreign datagrams: give the caller its turn

    def _recv_batch(self) -> Received:
        """Everything waiting, bounded, in one C call: a shared socket's datagrams by recvmmsg,
        at most SHARED_QUOTA_PER_VEHICLE a vehicle on it; the other sockets' (epoll) one from
        each ready socket a pass, and again while any is still ready (a vehicle sends about one
        a tick: one pass), at most ``_PER_SOCKET`` passes; so a flood cannot hold the tick.
        Each datagram's channel is found by its socket and source in numpy, not per datagram in
        Python; the items stay in one buffer."""
        self._poll_drops()
        try:
            who, ip, port, off, length, data = self._batch.recv_arrays(_PER_SOCKET)
        except OSError as e:
            raise LinkError(f"{self.name}: UDP receive failed on the socket of "
                            f"{self._socket_channels(e.index)}: {os.strerror(e.errno)}") from e
        if self._ready:                      # what recv() read ahead of a batch comes first
            early = Received.of(list(self._ready))
            self._ready.clear()
            if len(who):
                rest = self._demux(who, ip, port, off, length, data)
                return Received.of(early.items() + rest.items())
            return early
        if not len(who):
            return Received(np.zeros(0, np.int64), off, length, data)
        return self._demux(who, ip, port, off, length, data)

    def _demux(self, who, ip, port, off, length, data) -> Received:
        """The items' channels: a listening channel's socket is its own (its peer learnt from
        the source), any other datagram the row whose socket and vehicle address it has; the
        rest (foreign) counted and dropped."""
        keys = _source_keys(who, ip, port)
        at = np.searchsorted(self._keys, keys)          # the sentinel last: always inside
        row = np.where(self._keys[at] == keys, self._key_row[at], -1)
        if self._listen:
            mine = self._listen_row[who]
            for k in np.flatnonzero(mine >= 0).tolist():
                self._learn(self._channels[mine[k]], host_address(ip[k], port[k]))
            row = np.where(mine >= 0, mine, row)
        foreign = row < 0
        if foreign.any():
            self.stats.foreign += int(foreign.sum())
            keep = ~foreign
            row, off, length = row[keep], off[keep], length[keep]
        return Received(self._channel_of[row], off, length, data)

    def _socket_channels(self, index: int) -> str:
        chs = [ch for ch, row in self._row.items() if self._sock_of[row] == index]
        return f"channel {chs[0]}" if len(chs) == 1 else f"channels {chs}"

    def _recv_ready(self) -> list[tuple[int, bytes]]:
        return self._recv_batch().items()

    def take(self, view: "UdpLinkView") -> list[tuple[int, bytes]]:
        """What arrived for ``view``'s channels (:class:`UdpLinkView`); every socket is polled
        once a round: when the first view asks, or one asks again."""
        if not self._taken or id(view) in self._taken:
            self._taken.clear()
            for channel, data in self.recv_all():
                self._inbox[channel].append(data)
        self._taken.add(id(view))
        out = []
        for channel in view.channels:
            q = self._inbox.get(channel)
            if q:
                out += [(channel, d) for d in q]
                q.clear()
        return out

    def _poll_drops(self) -> None:
        if (now := time.monotonic()) >= self._next_drop_poll:
            self._next_drop_poll = now + DROP_POLL_PERIOD
            if _SO_MEMINFO is None:
                return
            self._batch.drops(self._drops_now)               # every socket's count in one call
            new = (self._drops_now.astype(np.int64) - self._drops_seen) & 0xFFFFFFFF
            self._drops_seen[:] = self._drops_now
            self.stats.dropped_rx += int(new.sum())

    def _read_one(self, index: int) -> bool:
        """Read one datagram of socket ``index`` into the ready queue, or count and drop it.

        Returns whether a datagram was consumed.
        """
        got = self._rx[index].read()
        if got is None:
            return False
        data, src = got
        if (row := self._listen_row[index]) >= 0:
            channel = self._channels[row]
            self._learn(channel, src)
        else:
            channel = self._by_source.get((index, src))
        if channel is None:
            self.stats.foreign += 1
        else:
            self._ready.append((channel, data))
        return True

    def _learn(self, channel: int, src: tuple[str, int]) -> None:
        """A listening channel's vehicle is where its last datagram came from (a vehicle that
        restarts sends from a new port; as MAVProxy's udpin, the latest sender is answered)."""
        if src != self._remote[channel]:
            if self._remote[channel] is not None:
                self.stats.peer_changes += 1
            self._remote[channel] = src
            row = self._row[channel]
            self._net_ip[row], self._net_port[row] = network_address(src)
            self._no_peer[row] = False

    def close(self) -> None:
        """Close every socket; idempotent."""
        super().close()
        if hasattr(self, "_batch"):
            self._batch.close()
        for rx in self._rx:
            rx.sock.close()
        self._selector.close()


PEER_TIMEOUT = 5.0    # [s] a vehicle endpoint keeps answering a peer this long after it last sent
MAX_PEERS = 8         # peers a vehicle endpoint answers at once (a bound on what a spoofer can fan out)


class UdpVehicleEndpoint:
    """Vehicle side: bind 127.0.0.1:``port``, answer every peer that sent to it lately.

    The ``microswarm sim`` contract: the vehicle listens on its port and sends to the
    address of the last datagram it received, and, as SITL vehicles do, to every other
    address that sent it a datagram in the last ``PEER_TIMEOUT`` seconds (at most
    ``MAX_PEERS``, the least recent dropped first), so a ground station and the daemon can
    share a vehicle.  ``send`` before anything was received has no address to go to; it
    returns False and counts ``dropped_tx``.
    ``recv(timeout)`` blocks at most ``timeout`` [s] of ``time.monotonic()`` (0 polls,
    None waits without limit).  ``fileno()`` lets a simulator select over many endpoints.
    """

    def __init__(self, port: int, host: str = "127.0.0.1", rcvbuf: int | None = None) -> None:
        self._rx = _Receiver(_open_socket((host, port), rcvbuf))
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._rx.sock, selectors.EVENT_READ)
        self.peer: tuple[str, int] | None = None   # the last sender
        self.peers: dict[tuple[str, int], float] = {}   # every recent sender -> time.monotonic() last heard
        self.stats = LinkStats()
        self._next_drop_poll = 0.0
        self._closed = False

    @property
    def address(self) -> tuple[str, int]:
        return self._rx.sock.getsockname()[:2]

    def fileno(self) -> int:
        return self._rx.sock.fileno()

    def send(self, data: bytes) -> bool:
        """Send one datagram to the last sender; False (and counted) if there is none yet."""
        if self._closed:
            raise LinkError("UDP vehicle endpoint: send on a closed endpoint")
        if self.peer is None:
            self.stats.dropped_tx += 1
            return False
        sent = False
        for peer in self.destinations():
            try:
                self._rx.sock.sendto(data, peer)
            except OSError as e:
                if e.errno not in _TRANSIENT_SEND:
                    raise LinkError(f"UDP vehicle endpoint: send failed: {e}") from e
                self.stats.dropped_tx += 1
                continue
            sent = True
            self.stats.frames_sent += 1
            self.stats.bytes_sent += len(data)
        return sent

    def poll_drops(self) -> None:
        """The kernel's count of datagrams dropped on a full buffer into ``stats.dropped_rx``
        (at most every DROP_POLL_PERIOD)."""
        if (now := time.monotonic()) >= self._next_drop_poll:
            self._next_drop_poll = now + DROP_POLL_PERIOD
            self.stats.dropped_rx += self._rx.new_drops()

    @property
    def socket(self) -> socket.socket:
        return self._rx.sock

    def destinations(self) -> list[tuple[str, int]]:
        """Where a datagram of the vehicle goes now: every peer heard within PEER_TIMEOUT and
        the last sender (those quiet for longer are forgotten)."""
        if self.peer is None:
            return []
        now = time.monotonic()
        for peer, heard in list(self.peers.items()):
            if now - heard > PEER_TIMEOUT and peer != self.peer:
                del self.peers[peer]                 # quiet for too long: forgotten
        return list(self.peers)

    def heard(self, data: bytes, source: tuple[str, int]) -> None:
        """A datagram arrived from ``source``: it is the last sender now, and a recent peer."""
        self.peer = source
        self.peers.pop(source, None)
        self.peers[source] = time.monotonic()   # most recent last
        while len(self.peers) > MAX_PEERS:
            del self.peers[next(iter(self.peers))]
        self.stats.frames_received += 1
        self.stats.bytes_received += len(data)

    def recv(self, timeout: float | None = 0.0) -> bytes | None:
        """Next datagram, or None once ``timeout`` [s] has passed; remembers its sender."""
        if self._closed:
            raise LinkError("UDP vehicle endpoint: recv on a closed endpoint")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self.poll_drops()
            got = self._rx.read()
            if got is not None:
                self.heard(*got)
                return got[0]
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None
            self._selector.select(remaining)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._selector.close()
            self._rx.sock.close()

    def __enter__(self) -> "UdpVehicleEndpoint":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class UdpLinkView(Link):
    """One radio module's channels on a :class:`UdpLink` that several modules share (all the
    modules a worker hosts): sends go out of the shared link's sockets; receives take this
    module's channels from one poll of all the shared sockets per round (each module asks
    once a tick, so a tick costs one poll for the worker, not one per module)."""

    datagrams = True

    def __init__(self, shared: UdpLink, channels, name: str = "udp") -> None:
        super().__init__(shared.clock, name)
        self.shared, self.channels = shared, [int(c) for c in channels]
        self._local: collections.deque[tuple[int, bytes]] = collections.deque()

    def _send_internal(self, channel: int, data: bytes, slot: tuple[float, float] | None = None) -> None:
        self.shared.send(channel, data, slot)

    def cork(self) -> None:
        self.shared.cork()

    def flush(self) -> None:
        self.shared.flush()

    def _recv_internal(self, timeout: float | None) -> tuple[int, bytes] | None:
        if not self._local:
            self._local.extend(self.shared.take(self))
        return self._local.popleft() if self._local else None

    def _recv_ready(self) -> list[tuple[int, bytes]]:
        out = list(self._local)
        self._local.clear()
        return out + self.shared.take(self)

