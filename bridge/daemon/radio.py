"""Radio modules that frequency-hop between the vehicles they serve (paper 6.1).

A module serves several vehicles, each on its own channel.  Every frame (10 ms,
100 Hz) it visits each vehicle's channel once: tune, send that vehicle's newest
setpoint (and any queued command frames), hop on.  Setpoints never queue: a slot
sends the newest one and counts those it superseded.  Telemetry is received on the
module's second transceiver at any time (the paper's modules have two) and handed
out by channel.

How many vehicles a module can serve follows from its timing: a frame fits
``floor(frame / (tune + slot))`` visits.  The paper's module serves 5 at 100 Hz,
which the defaults reproduce (0.2 ms tune + 1.8 ms slot = 2 ms a visit).

Per vehicle the module measures the setpoint rate, the setpoint's age at its
transmit slot and the telemetry rate; loss is counted from MAVLink sequence
numbers by the telemetry parser (``bridge/mavlink/telemetry.py``).
"""
from __future__ import annotations

import bisect
import collections
import dataclasses
import math

import numpy as np

from microswarm.bridge.links.base import Link
from microswarm.errors import ConfigError

MAX_QUEUED_COMMANDS = 8   # command frames (arm, termination, mocap) waiting for one channel's slot


@dataclasses.dataclass(frozen=True)
class RadioTiming:
    """Timing of one radio module's hop cycle [s]."""

    frame: float = 0.010       # one visit of every channel (the 100 Hz setpoint rate)
    slot: float = 0.0018       # air time of one visit: setpoint out, acknowledgement window
    tune: float = 0.0002       # retuning the transceiver to the next channel

    @property
    def capacity(self) -> int:
        """Vehicles one module can serve at one setpoint per frame."""
        return int(math.floor(self.frame / (self.tune + self.slot) + 1e-9))


@dataclasses.dataclass
class ChannelStats:
    """What a module measured for one vehicle's channel."""

    sent: int = 0              # setpoints transmitted
    superseded: int = 0        # setpoints replaced by a newer one before their slot
    commands_sent: int = 0     # other frames transmitted in the slot
    commands_dropped: int = 0  # command frames dropped because the queue was full
    telemetry: int = 0         # telemetry chunks received
    last_age: float = math.nan         # setpoint age at transmit [s]
    ages: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=500))
    sent_times: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=200))
    rx_times: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=400))

    def rate(self, times, now: float, window: float = 1.0) -> float:
        """Events per second over the ``window`` s that end at now, or at the latest event
        if that is later (slot times lie a little after the frame's start)."""
        if not times:
            return 0.0
        end = max(now, times[-1])
        # times are in order: count those after end - window by bisection (C speed, not a
        # Python loop over the deque: status is taken for hundreds of vehicles)
        return (len(times) - bisect.bisect_right(times, end - window)) / window


class RadioModule:
    """The hopper of one radio module: a link plus the channels of its vehicles."""

    def __init__(self, name: str, link, channels, timing: RadioTiming = RadioTiming()):
        channels = [int(c) for c in channels]
        if len(set(channels)) != len(channels):
            raise ConfigError(None, f"radio module {name}", "two vehicles on one channel")
        if len(channels) > timing.capacity:
            raise ConfigError(None, f"radio module {name}", (
                f"{len(channels)} vehicles do not fit: a {1e3 * timing.frame:g} ms frame holds "
                f"{timing.capacity} visits of {1e3 * timing.tune:g} ms tune + {1e3 * timing.slot:g} ms slot"))
        self.name, self.link, self.timing = name, link, timing
        self.channels = channels
        self.stats = {c: ChannelStats() for c in channels}
        self._latest: dict[int, tuple[bytes, float]] = {}
        self._queued = {c: collections.deque() for c in channels}

    def submit_setpoint(self, channel: int, frame: bytes, t: float) -> None:
        """Offer the newest setpoint for ``channel`` (made at flight time t); replaces an unsent one."""
        if channel in self._latest:
            self.stats[channel].superseded += 1
        self._latest[channel] = (frame, t)

    def queue(self, channel: int, frame: bytes) -> None:
        """A command frame for ``channel``'s next slot (arm, termination, mocap); never superseded."""
        q = self._queued[channel]
        if len(q) >= MAX_QUEUED_COMMANDS:
            self.stats[channel].commands_dropped += 1
            return
        q.append(frame)

    def run_frame(self, t0: float) -> list[tuple[int, list, float, bool]]:
        """One hop cycle starting at flight time t0: each channel's slot, in order.  Returns what
        went on the air, for the log: ``(channel, frames, t_slot, with_setpoint)`` per slot used
        (the setpoint last among the frames)."""
        tune, slot = self.timing.tune, self.timing.slot
        visit = tune + slot
        queued, stats, latest_by_ch = self._queued, self.stats, self._latest
        send = self.link.send
        sent = []
        for k, ch in enumerate(self.channels):
            start = t0 + k * visit + tune
            q = queued[ch]
            if q:
                parts = list(q)
                q.clear()
            else:
                parts = []
            latest = latest_by_ch.pop(ch, None)
            if latest is not None:
                st = stats[ch]
                parts.append(latest[0])
                st.sent += 1
                st.last_age = age = start - latest[1]
                st.ages.append(age)
                st.sent_times.append(start)
                if len(parts) > 1:
                    st.commands_sent += len(parts) - 1
                    data = b"".join(parts)
                else:
                    data = parts[0]
                    if type(data) is not bytes:     # as b"".join would give it
                        data = b"".join(parts)
            elif not parts:
                continue
            else:
                stats[ch].commands_sent += len(parts)
                data = b"".join(parts)
            send(ch, data, slot=(start, start + slot))
            sent.append((ch, parts, start, latest is not None))
        return sent

    def receive(self, now: float) -> list[tuple[int, bytes]]:
        """Telemetry that has arrived, as (channel, bytes), for this module's channels."""
        out = []
        for ch, data in self.link.recv_all():
            st = self.stats.get(ch)
            if st is None:
                self.link.stats.dropped_rx += 1
                continue
            st.telemetry += 1
            st.rx_times.append(now)
            out.append((ch, data))
        return out

    def age_percentiles(self, channel: int, q=(50, 99)) -> list[float]:
        ages = self.stats[channel].ages
        return list(np.percentile(np.fromiter(ages, float), q)) if ages else [math.nan] * len(q)


class Reception:
    """The telemetry of several radio modules, read in one call per link a tick (modules that
    share a link, :class:`~microswarm.bridge.links.udp.UdpLinkView`, in one call for all) and
    handed out as arrays by row: ``rows`` maps ``(module name, channel)`` to the row of the
    vehicle there (a group node's vehicle index).  Each module's channel statistics are kept
    as :meth:`RadioModule.receive` keeps them; an item on a channel of none of the modules is
    counted in its link's ``stats.dropped_rx``, one on a module's channel with no row is dropped."""

    def __init__(self, modules, rows: dict):
        self._sources = []               # per link read: [link, row by channel (-1: none), channel known,
                                         #   its ChannelStats, table size (the last entry: beyond it)]
        by_link: dict[int, list] = {}
        for m in modules:
            link = getattr(m.link, "shared", None) or m.link
            by_link.setdefault(id(link), [link, []])[1].append(m)
        for link, mods in by_link.values():
            channels = [c for m in mods for c in m.channels]
            if len(set(channels)) != len(channels):       # two modules on one channel of one link
                for m in mods:
                    self._sources.append(self._source(m.link, [m], rows))
            else:
                self._sources.append(self._source(link, mods, rows))

    @staticmethod
    def _source(link, mods, rows) -> list:
        if type(link)._recv_batch is Link._recv_batch:    # no batch read of its own: items, as they come
            return [link, {c: rows.get((m.name, c)) for m in mods for c in m.channels},
                    {c: m.stats[c] for m in mods for c in m.channels}, None, None]
        top = max((c for m in mods for c in m.channels), default=-1) + 1
        row_of = np.full(top + 1, -1, np.int64)          # the last entry: channels beyond the table
        known = np.zeros(top + 1, bool)
        stats = [None] * (top + 1)
        for m in mods:
            for c in m.channels:
                known[c], stats[c] = True, m.stats[c]
                row_of[c] = rows.get((m.name, c), -1)
        return [link, row_of, known, stats, top]

    def receive(self, now: float) -> list[tuple]:
        """What arrived, for each kind of link (datagram links apart from byte streams), in arrival
        order on each link: ``(datagrams, rows, off, length, data)``, item k the bytes
        ``data[off[k]:off[k] + length[k]]`` of the vehicle of row ``rows[k]``, from links that read
        a batch into one buffer (UDP); ``(datagrams, chunks)``, ``(row, bytes)`` items, from the
        others (a few vehicles each: numpy's fixed cost would be more than the items')."""
        parts: dict[bool, list] = {}
        chunks: dict[bool, list] = {}
        for link, row_of, known, stats, top in self._sources:
            if top is None:                        # row_of, known: dicts by channel (rows, stats)
                into = chunks.setdefault(bool(link.datagrams), [])
                for ch, data in link.recv_all():
                    st = known.get(ch)
                    if st is None:
                        link.stats.dropped_rx += 1
                        continue
                    st.telemetry += 1
                    st.rx_times.append(now)
                    row = row_of[ch]
                    if row is not None:
                        into.append((row, data))
                continue
            got = link.recv_batch()
            if not len(got):
                continue
            ch = np.minimum(got.channels, top)
            ch[got.channels < 0] = top
            ok = known[ch]
            if not ok.all():
                link.stats.dropped_rx += int((~ok).sum())
            for c in ch[ok].tolist():              # per item: its channel's count and arrival time
                st = stats[c]
                st.telemetry += 1
                st.rx_times.append(now)
            rows = row_of[ch]
            keep = rows >= 0
            item = (rows, got.off, got.length, got.data) if keep.all() else \
                (rows[keep], got.off[keep], got.length[keep], got.data)
            parts.setdefault(bool(link.datagrams), []).append(item)
        out = []
        for datagrams, items in parts.items():
            if len(items) == 1:
                out.append((datagrams, *items[0]))
                continue
            base = np.cumsum([0] + [len(d) for *_, d in items[:-1]])
            out.append((datagrams, np.concatenate([r for r, *_ in items]),
                        np.concatenate([o.astype(np.int64) + b for (_, o, _, _), b in zip(items, base)]),
                        np.concatenate([n for _, _, n, _ in items]), b"".join(d for *_, d in items)))
        out += [(datagrams, items) for datagrams, items in chunks.items() if items]
        return out
