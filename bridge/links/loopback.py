"""In-process radio for loopback vehicles: MAVLink bytes with latency, loss and collisions.

A :class:`RadioMedium` is the air of the room: every channel carries what any module
sends on it.  Each radio module talks to it through its own :class:`LoopbackLink`
(the bridge side, a :class:`~microswarm.bridge.links.base.Link`); the loopback fleet
is the vehicles' side (``take_for_vehicles``, ``from_vehicle``).

- Latency and loss are per channel (a default for all).
- Two modules sending on one channel in overlapping slots collide: both
  transmissions are lost and the collision is counted for that channel.
- Queues are bounded; a full queue drops (and counts) the newest item.
"""
from __future__ import annotations

import bisect
import collections
import dataclasses

import numpy as np

from microswarm.bridge.links.base import Link
from microswarm.clock import Clock


@dataclasses.dataclass(slots=True)
class _Transmission:
    deliver_at: float
    channel: int
    data: bytes
    module: str
    start: float
    end: float
    lost: bool = False


class RadioMedium:
    """The channels shared by every loopback radio module and vehicle."""

    def __init__(self, clock: Clock, latency: float = 0.002, loss: float = 0.0,
                 rng: np.random.Generator | None = None, queue_limit: int = 8192):
        if latency < 0 or not 0.0 <= loss <= 1.0:
            raise ValueError("latency must be >= 0 and loss in [0, 1]")
        self.clock = clock
        self.latency, self.loss = latency, loss
        self.channel_loss: dict[int, float] = {}
        self.channel_latency: dict[int, float] = {}
        self.collisions: collections.Counter = collections.Counter()
        self.lost_down = 0
        self.lost_up = 0
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._limit = queue_limit
        self._down: list[_Transmission] = []      # to vehicles, kept sorted by deliver_at
        self._keys: list[float] = []               # their deliver_at, for bisect
        self._on_air: dict[int, list[_Transmission]] = collections.defaultdict(list)  # per channel, not yet delivered
        self._up: dict[int, collections.deque] = collections.defaultdict(collections.deque)

    def set_channel(self, channel: int, loss: float | None = None, latency: float | None = None) -> None:
        """Override loss probability and/or latency [s] of one channel."""
        if loss is not None:
            self.channel_loss[channel] = loss
        if latency is not None:
            self.channel_latency[channel] = latency

    def _lost(self, channel: int) -> bool:
        p = self.channel_loss.get(channel, self.loss)
        return p > 0.0 and self._rng.random() < p

    def transmit(self, module: str, channel: int, data: bytes, slot: tuple[float, float] | None) -> bool:
        """A module sends on ``channel`` during ``slot`` (default: now, zero length)."""
        if slot is not None:
            start, end = slot
        else:
            start = end = self.clock.now()
        deliver_at = end + self.channel_latency.get(channel, self.latency)
        tx = _Transmission(deliver_at, channel, data, module, start, end)
        on_air = self._on_air[channel]
        for other in on_air:
            if other.module != module and other.start < end and start < other.end:
                other.lost = tx.lost = True
        if tx.lost:
            self.collisions[channel] += 1
        if len(self._down) >= self._limit or (self.channel_loss or self.loss > 0.0) and self._lost(channel):
            self.lost_down += 1
            return False
        keys = self._keys
        if not keys or keys[-1] <= deliver_at:       # the usual case: in time order
            keys.append(deliver_at)
            self._down.append(tx)
        else:
            k = bisect.bisect_right(keys, deliver_at)
            keys.insert(k, deliver_at)
            self._down.insert(k, tx)
        on_air.append(tx)
        return not tx.lost

    # --- the vehicles' side ---
    def take_for_vehicles(self, now: float) -> list[tuple[int, bytes]]:
        """Transmissions whose delivery time has come, as (channel, bytes); collided ones vanish."""
        k = bisect.bisect_right(self._keys, now)
        if not k:                       # most 600 Hz ticks: nothing due
            return []
        due = self._down[:k]
        del self._down[:k], self._keys[:k]
        for t in due:
            self._on_air[t.channel].remove(t)
        return [(t.channel, t.data) for t in due if not t.lost]

    def from_vehicles(self, items, now: float) -> None:
        """``(channel, bytes)`` of many vehicles at ``now``, in order."""
        for channel, data in items:
            self.from_vehicle(channel, data, now)

    def from_vehicle(self, channel: int, data: bytes, now: float) -> None:
        """Bytes a vehicle sent at ``now``; the module serving the channel hears them after the latency."""
        q = self._up[channel]
        if self._lost(channel) or len(q) >= self._limit:
            self.lost_up += 1
            return
        q.append((now + self.channel_latency.get(channel, self.latency), data))

    def receive(self, channels, now: float) -> list[tuple[int, bytes]]:
        out = []
        for ch in channels:
            q = self._up.get(ch)
            while q and q[0][0] <= now:
                out.append((ch, q.popleft()[1]))
        return out


class LoopbackLink(Link):
    """One radio module's connection to the :class:`RadioMedium`."""

    def __init__(self, medium: RadioMedium, channels, name: str = "loopback"):
        super().__init__(medium.clock, name)
        self.medium = medium
        self.channels = list(channels)
        self._inbox: collections.deque = collections.deque()

    def _send_internal(self, channel: int, data: bytes, slot=None) -> None:
        if not self.medium.transmit(self.name, channel, data, slot):
            self.stats.dropped_tx += 1

    def _recv_internal(self, timeout: float | None) -> tuple[int, bytes] | None:
        # Nothing arrives while this thread waits (the fleet runs in the same loop), so
        # the timeout is never slept: the caller's loop advances time.
        if not self._inbox:
            self._inbox.extend(self.medium.receive(self.channels, self.clock.now()))
        return self._inbox.popleft() if self._inbox else None

    def _recv_ready(self) -> list[tuple[int, bytes]]:
        """What recv() left waiting, then everything the medium has due for these channels."""
        out = list(self._inbox)
        self._inbox.clear()
        out += self.medium.receive(self.channels, self.clock.now())
        return out
