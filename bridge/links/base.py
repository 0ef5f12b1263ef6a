"""The link interface: MAVLink bytes between the bridge and vehicles, one channel per vehicle.

Shaped after python-can's ``BusABC``: the public :meth:`Link.recv` owns the timeout
and the bookkeeping, each backend implements one ``_recv_internal`` hook and one
``_send_internal``; links are context managers, raise typed errors
(:class:`~microswarm.errors.LinkError`) and use bounded queues, counting what they
drop.  A *channel* is the radio channel of one vehicle on the link's radio module
(DESIGN.md manifest: ``radio_module``, ``channel``); backends map it to a UDP port,
a serial frame field, a CAN identifier or a loopback vehicle.

Deadlines are measured on the link's :class:`~microswarm.clock.Clock`, so a link
works the same in real and in virtual time.
"""
from __future__ import annotations

import abc
import dataclasses

import numpy as np

from microswarm.clock import Clock
from microswarm.errors import LinkError


@dataclasses.dataclass
class LinkStats:
    """Counters of one link, all since it was opened."""

    frames_sent: int = 0
    frames_received: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    dropped_tx: int = 0      # lost on the way out (queue full, simulated loss, collision)
    dropped_rx: int = 0      # lost on the way in (queue full, malformed)


@dataclasses.dataclass(frozen=True)
class Received:
    """What a link received, as arrays: item k came on ``channels[k]``, its bytes are
    ``data[off[k]:off[k] + length[k]]`` (every item's bytes in one object, in arrival order)."""

    channels: np.ndarray     # (k,) int64
    off: np.ndarray          # (k,) uint32
    length: np.ndarray       # (k,) uint32
    data: bytes

    def __len__(self) -> int:
        return len(self.channels)

    @classmethod
    def of(cls, items) -> "Received":
        """From ``(channel, bytes)`` items."""
        k = len(items)
        length = np.fromiter((len(d) for _, d in items), np.uint32, k)
        off = np.zeros(k, np.uint32)
        np.cumsum(length[:-1], out=off[1:])
        return cls(np.fromiter((c for c, _ in items), np.int64, k), off, length, b"".join(d for _, d in items))

    def items(self) -> list[tuple[int, bytes]]:
        data = self.data
        return [(c, data[o:o + n]) for c, o, n in zip(self.channels.tolist(), self.off.tolist(), self.length.tolist())]


class Link(abc.ABC):
    """A bidirectional byte link to the vehicles of one radio module."""

    #: True where each received item is one whole datagram (UDP): the telemetry parser then
    #: drops a frame cut at its end instead of letting it swallow the next items' bytes.
    datagrams = False

    def __init__(self, clock: Clock, name: str = "link") -> None:
        self.clock = clock
        self.name = name
        self.stats = LinkStats()
        self._closed = False

    def send(self, channel: int, data: bytes, slot: tuple[float, float] | None = None) -> None:
        """Send one or more whole MAVLink frames to the vehicle on ``channel``; does not block.

        ``slot`` is the (start, end) air time on the flight clock [s] that the radio
        hopper gives the transmission; links that emulate the air (loopback) use it.
        """
        if self._closed:
            raise LinkError(f"{self.name}: send on a closed link")
        self._send_internal(channel, data, slot)
        self.stats.frames_sent += 1
        self.stats.bytes_sent += len(data)

    def recv(self, timeout: float | None = 0.0) -> tuple[int, bytes] | None:
        """Next ``(channel, bytes)`` from a vehicle, or None once ``timeout`` [s] has passed.

        ``timeout=0`` polls; ``None`` waits without limit (never used on the 100 Hz path).
        """
        if self._closed:
            raise LinkError(f"{self.name}: recv on a closed link")
        deadline = None if timeout is None else self.clock.now() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - self.clock.now())
            item = self._recv_internal(remaining)
            if item is not None:
                self.stats.frames_received += 1
                self.stats.bytes_received += len(item[1])
                return item
            if self.clock.virtual or (deadline is not None and self.clock.now() >= deadline):
                return None  # in virtual time only the simulation loop moves the clock

    def recv_all(self) -> list[tuple[int, bytes]]:
        """Everything that has arrived by now, without waiting."""
        if self._closed:
            raise LinkError(f"{self.name}: recv on a closed link")
        out = self._recv_ready()
        if out:
            self.stats.frames_received += len(out)
            self.stats.bytes_received += sum(len(item[1]) for item in out)
        return out

    def recv_batch(self) -> Received:
        """Everything that has arrived by now, without waiting, as arrays (:class:`Received`):
        one call a tick for all of the link's channels."""
        if self._closed:
            raise LinkError(f"{self.name}: recv on a closed link")
        got = self._recv_batch()
        if len(got):
            self.stats.frames_received += len(got)
            self.stats.bytes_received += int(got.length.sum())
        return got

    def _recv_batch(self) -> Received:
        """A link that reads into one buffer overrides this (default: :meth:`_recv_ready`'s items)."""
        return Received.of(self._recv_ready())

    def _recv_ready(self) -> list[tuple[int, bytes]]:
        """Every item that has arrived, without waiting; a link that can take them in one
        batch overrides this (default: _recv_internal(0) until it has nothing)."""
        out = []
        while (item := self._recv_internal(0.0)) is not None:
            out.append(item)
        return out

    @abc.abstractmethod
    def _send_internal(self, channel: int, data: bytes, slot: tuple[float, float] | None = None) -> None: ...

    @abc.abstractmethod
    def _recv_internal(self, timeout: float | None) -> tuple[int, bytes] | None:
        """Return one received item, waiting at most ``timeout`` [s] (None: no limit)."""

    def cork(self) -> None:
        """Hold sends until :meth:`flush`, where the link can send a batch in one call
        (UDP); elsewhere sends go at once and this does nothing."""

    def flush(self) -> None:
        """Send what :meth:`cork` held; idempotent."""

    def close(self) -> None:
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
