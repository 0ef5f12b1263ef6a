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
transmit slot and the telemetry rate (numpy columns, :class:`ChannelTable`); loss is
counted from MAVLink sequence numbers by the telemetry parser
(``bridge/mavlink/telemetry.py``).

A group node's modules hop in one pass (:class:`HopCycles`): the tick's setpoints leave
as one buffer, in one call per link where the link sends batches (UDP), each slot's
time and figures computed as arrays; links without batches go by ``run_frame``.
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


class Rings:
    """The latest ``size`` values of each of n rows, in one (n, size) array (NaN where none yet):
    the channels' setpoint ages and send times, pushed for many rows at once."""

    def __init__(self, n: int, size: int):
        self.data = np.full((n, size), np.nan)
        self.next = np.zeros(n, np.int64)         # where each row's next value goes

    def push(self, rows, values) -> None:
        """Append values[k] to row rows[k] (the rows distinct)."""
        nxt = self.next[rows]
        self.data[rows, nxt] = values
        self.next[rows] = (nxt + 1) % self.data.shape[1]

    def latest(self, rows) -> np.ndarray:
        return self.data[rows, (self.next[rows] - 1) % self.data.shape[1]]

    def values(self, row: int) -> list[float]:
        """Row's values, oldest first."""
        k = int(self.next[row])
        v = np.concatenate([self.data[row, k:], self.data[row, :k]])
        return v[~np.isnan(v)].tolist()

    def rate(self, rows, now: float, window: float = 1.0) -> np.ndarray:
        """(len(rows),) events per second over the ``window`` s that end at now, or at the row's
        latest event if that is later (slot times lie a little after the frame's start)."""
        end = np.fmax(now, self.latest(rows))
        return (self.data[rows] > (end - window)[:, None]).sum(axis=1) / window

    def copy_rows(self, other: "Rings", src, dst) -> None:
        self.data[dst], self.next[dst] = other.data[src], other.next[src]


class Arrivals:
    """How many items each of n rows received at each of the latest ``size`` instants (a tick's
    telemetry reads: one column a read time, the reads of one time added up), for the rate over
    the last second: one column written a tick, not one value per item."""

    def __init__(self, n: int, size: int = 512):
        self.counts = np.zeros((n, size), np.int32)
        self.times = np.full(size, np.nan)      # each column's time
        self._last = -1                         # the column written last

    def add(self, counts: np.ndarray, now: float) -> None:
        """counts (n,): the items of each row that arrived at ``now``."""
        if self._last >= 0 and self.times[self._last] == now:
            self.counts[:, self._last] += counts
            return
        self._last = (self._last + 1) % len(self.times)
        self.counts[:, self._last] = counts
        self.times[self._last] = now

    def add_rows(self, rows, now: float) -> None:
        """One item for every entry of rows (a row may come several times) at ``now``."""
        self.add(np.bincount(np.asarray(rows, np.int64), minlength=len(self.counts)), now)

    def copy_rows(self, other: "Arrivals", src, dst) -> None:
        """Rows src of other's arrivals as rows dst of these, column by column, oldest first."""
        order = np.roll(np.arange(len(other.times)), -(other._last + 1))
        for j in order[~np.isnan(other.times[order])].tolist():
            counts = np.zeros(len(self.counts), np.int32)
            counts[dst] = other.counts[src, j]
            self.add(counts, float(other.times[j]))

    def values(self, row: int) -> list[float]:
        """Row's arrival times, oldest first (a time once per item)."""
        order = np.roll(np.arange(len(self.times)), -(self._last + 1))
        return np.repeat(self.times[order], self.counts[row, order]).tolist()

    def rate(self, rows, now: float, window: float = 1.0) -> np.ndarray:
        """(len(rows),) items per second over the ``window`` s that end at now, or at the row's
        latest item if that is later."""
        # a window ends at now or later: columns up to now - window never count
        cols = np.flatnonzero(self.times > now - window)
        c, t = self.counts[np.ix_(np.asarray(rows), cols)], self.times[cols]
        later = t > now
        if not later.any():
            return c.sum(axis=1) / window
        latest = np.where(c[:, later] > 0, t[later], -np.inf).max(axis=1)
        end = np.maximum(now, latest)
        return np.where(t > (end - window)[:, None], c, 0).sum(axis=1) / window


class ChannelTable:
    """What radio modules measured for their channels, as numpy columns, a row per channel (one
    module's, or every module of a group node's: :meth:`RadioModule.share`), so that a hop cycle
    over hundreds of vehicles counts in one pass."""

    COUNTERS = ("sent",               # setpoints transmitted
                "superseded",         # setpoints replaced by a newer one before their slot
                "commands_sent",      # other frames transmitted in the slot
                "commands_dropped",   # command frames dropped because the queue was full
                "telemetry",          # telemetry chunks received
                "queued")             # command frames waiting for the slot now
    SIZES = {"ages": 500, "sent_times": 200}     # the rings' lengths

    def __init__(self, n: int):
        self.n = n
        for name in self.COUNTERS:
            setattr(self, name, np.zeros(n, np.int64))
        self.waiting = np.zeros(n, bool)              # a setpoint offered (submit_setpoint), not yet sent
        self.last_age = np.full(n, np.nan)            # setpoint age at transmit [s]
        self.ages = Rings(n, self.SIZES["ages"])                  # setpoint ages at transmit [s]
        self.sent_times = Rings(n, self.SIZES["sent_times"])      # slot starts of the setpoints sent
        self.rx_times = Arrivals(n)                               # telemetry arrivals

    def copy_rows(self, other: "ChannelTable", src, dst) -> None:
        """Rows src of other into rows dst of this table."""
        for name in self.COUNTERS + ("waiting", "last_age"):
            getattr(self, name)[dst] = getattr(other, name)[src]
        for name in self.SIZES:
            getattr(self, name).copy_rows(getattr(other, name), src, dst)
        self.rx_times.copy_rows(other.rx_times, src, dst)

    def sent_setpoints(self, rows, slots: np.ndarray, made) -> None:
        """Setpoints made at flight time ``made`` went out in slots starting at ``slots`` on the
        channels of table rows ``rows`` (distinct)."""
        age = slots - made
        self.sent[rows] += 1
        self.last_age[rows] = age
        self.ages.push(rows, age)
        self.sent_times.push(rows, slots)


def _column(name: str, kind):
    return property(lambda self: kind(getattr(self._module.table, name)[self._module.row[self._channel]]),
                    doc=f"this channel's {name} (its module's ChannelTable)")


class ChannelStats:
    """What a module measured for one vehicle's channel: a row of its module's ChannelTable."""

    def __init__(self, module: "RadioModule", channel: int):
        self._module, self._channel = module, channel

    sent = _column("sent", int)
    superseded = _column("superseded", int)
    commands_sent = _column("commands_sent", int)
    commands_dropped = _column("commands_dropped", int)
    telemetry = _column("telemetry", int)
    last_age = _column("last_age", float)

    def _ring(self, name: str) -> list[float]:
        return getattr(self._module.table, name).values(self._module.row[self._channel])

    ages = property(lambda self: self._ring("ages"), doc="the latest setpoint ages [s], oldest first")
    sent_times = property(lambda self: self._ring("sent_times"), doc="the latest setpoints' slot starts")
    rx_times = property(lambda self: self._ring("rx_times"), doc="the latest telemetry arrival times")

    @staticmethod
    def rate(times, now: float, window: float = 1.0) -> float:
        """Events per second over the ``window`` s that end at now, or at the latest event
        if that is later (times in order)."""
        if not times:
            return 0.0
        end = max(now, times[-1])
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
        self.table = ChannelTable(len(channels))      # its channels' figures (rows self.row[channel])
        self.row = {c: k for k, c in enumerate(channels)}
        self.stats = {c: ChannelStats(self, c) for c in channels}
        self._latest: dict[int, tuple[bytes, float]] = {}
        self._queued = {c: collections.deque() for c in channels}

    def share(self, table: ChannelTable, rows) -> None:
        """Keep this module's channel figures in rows ``rows`` of ``table`` (its channels in order;
        a node's modules in one table, for the batched hop cycle); what was counted moves there."""
        rows = np.asarray(rows, np.int64)
        table.copy_rows(self.table, np.array([self.row[c] for c in self.channels], np.int64), rows)
        self.table, self.row = table, dict(zip(self.channels, rows.tolist()))

    def submit_setpoint(self, channel: int, frame: bytes, t: float) -> None:
        """Offer the newest setpoint for ``channel`` (made at flight time t); replaces an unsent one."""
        r = self.row[channel]
        if channel in self._latest:
            self.table.superseded[r] += 1
        self._latest[channel] = (frame, t)
        self.table.waiting[r] = True

    def queue(self, channel: int, frame: bytes) -> None:
        """A command frame for ``channel``'s next slot (arm, termination, mocap); never superseded."""
        q = self._queued[channel]
        r = self.row[channel]
        if len(q) >= MAX_QUEUED_COMMANDS:
            self.table.commands_dropped[r] += 1
            return
        q.append(frame)
        self.table.queued[r] += 1

    def take_commands(self, channel: int) -> list:
        """The command frames waiting for ``channel``'s slot, taken (and counted sent): the caller
        sends them, then the setpoint, in the slot."""
        q = self._queued[channel]
        parts = list(q)
        q.clear()
        r = self.row[channel]
        self.table.queued[r] = 0
        self.table.commands_sent[r] += len(parts)
        return parts

    def run_frame(self, t0: float) -> list[tuple[int, list, float, bool]]:
        """One hop cycle starting at flight time t0: each channel's slot, in order.  Returns what
        went on the air, for the log: ``(channel, frames, t_slot, with_setpoint)`` per slot used
        (the setpoint last among the frames)."""
        tune, slot = self.timing.tune, self.timing.slot
        visit = tune + slot
        queued, latest_by_ch, row, table = self._queued, self._latest, self.row, self.table
        send = self.link.send
        sent = []
        setpoints = []                     # (table row, slot start, made at) of the setpoints sent
        for k, ch in enumerate(self.channels):
            start = t0 + k * visit + tune
            q = queued[ch]
            if q:
                parts = list(q)
                q.clear()
                table.queued[row[ch]] = 0
            else:
                parts = []
            latest = latest_by_ch.pop(ch, None)
            if latest is not None:
                parts.append(latest[0])
                setpoints.append((row[ch], start, latest[1]))
                if len(parts) > 1:
                    table.commands_sent[row[ch]] += len(parts) - 1
                    data = b"".join(parts)
                else:
                    data = parts[0]
                    if type(data) is not bytes:     # as b"".join would give it
                        data = b"".join(parts)
            elif not parts:
                continue
            else:
                table.commands_sent[row[ch]] += len(parts)
                data = b"".join(parts)
            send(ch, data, slot=(start, start + slot))
            sent.append((ch, parts, start, latest is not None))
        if setpoints:
            rows, starts, made = (np.array(c) for c in zip(*setpoints))
            table.waiting[rows] = False
            table.sent_setpoints(rows, starts, made)
        return sent

    def receive(self, now: float) -> list[tuple[int, bytes]]:
        """Telemetry that has arrived, as (channel, bytes), for this module's channels."""
        out, rows = [], []
        for ch, data in self.link.recv_all():
            r = self.row.get(ch)
            if r is None:
                self.link.stats.dropped_rx += 1
                continue
            rows.append(r)
            out.append((ch, data))
        if rows:
            np.add.at(self.table.telemetry, rows, 1)
            self.table.rx_times.add_rows(rows, now)
        return out

    def age_percentiles(self, channel: int, q=(50, 99)) -> list[float]:
        ages = self.stats[channel].ages
        return list(np.percentile(np.array(ages), q)) if ages else [math.nan] * len(q)


def shared_table(modules) -> ChannelTable:
    """One ChannelTable for every channel of ``modules`` (theirs if they share one already), so
    that their figures are columns over all of them."""
    modules = list(modules)
    tables = {id(m.table): m.table for m in modules}
    if len(tables) == 1:
        return next(iter(tables.values()))
    table = ChannelTable(sum(len(m.channels) for m in modules))
    base = 0
    for m in modules:
        m.share(table, np.arange(base, base + len(m.channels)))
        base += len(m.channels)
    return table


class Reception:
    """The telemetry of several radio modules, read in one call per link a tick (modules that
    share a link, :class:`~microswarm.bridge.links.udp.UdpLinkView`, in one call for all) and
    handed out as arrays by row: ``rows`` maps ``(module name, channel)`` to the row of the
    vehicle there (a group node's vehicle index).  Each module's channel statistics are kept
    as :meth:`RadioModule.receive` keeps them; an item on a channel of none of the modules is
    counted in its link's ``stats.dropped_rx``, one on a module's channel with no row is dropped."""

    def __init__(self, modules, rows: dict):
        self._sources = []               # per link read: [link, row by channel (-1: none), channel known,
                                         #   its ChannelTable row, table size (the last entry: beyond it),
                                         #   the modules' ChannelTable]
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
        table = shared_table(mods)
        if type(link)._recv_batch is Link._recv_batch:    # no batch read of its own: items, as they come
            return [link, {c: rows.get((m.name, c)) for m in mods for c in m.channels},
                    {c: m.row[c] for m in mods for c in m.channels}, None, None, table]
        top = max((c for m in mods for c in m.channels), default=-1) + 1
        row_of = np.full(top + 1, -1, np.int64)          # the last entry: channels beyond the table
        known = np.zeros(top + 1, bool)
        stat_row = np.zeros(top + 1, np.int64)
        for m in mods:
            for c in m.channels:
                known[c], stat_row[c] = True, m.row[c]
                row_of[c] = rows.get((m.name, c), -1)
        return [link, row_of, known, stat_row, top, table]

    def receive(self, now: float) -> list[tuple]:
        """What arrived, for each kind of link (datagram links apart from byte streams), in arrival
        order on each link: ``(datagrams, rows, off, length, data)``, item k the bytes
        ``data[off[k]:off[k] + length[k]]`` of the vehicle of row ``rows[k]``, from links that read
        a batch into one buffer (UDP); ``(datagrams, chunks)``, ``(row, bytes)`` items, from the
        others (a few vehicles each: numpy's fixed cost would be more than the items')."""
        parts: dict[bool, list] = {}
        chunks: dict[bool, list] = {}
        for link, row_of, known, stat_row, top, table in self._sources:
            if top is None:                        # row_of, known: dicts by channel (rows, table rows)
                into = chunks.setdefault(bool(link.datagrams), [])
                counted = []
                for ch, data in link.recv_all():
                    r = known.get(ch)
                    if r is None:
                        link.stats.dropped_rx += 1
                        continue
                    counted.append(r)
                    row = row_of[ch]
                    if row is not None:
                        into.append((row, data))
                if counted:
                    np.add.at(table.telemetry, counted, 1)
                    table.rx_times.add_rows(counted, now)
                continue
            got = link.recv_batch()
            if not len(got):
                continue
            ch = np.minimum(got.channels, top)
            ch[got.channels < 0] = top
            ok = known[ch]
            if not ok.all():
                link.stats.dropped_rx += int((~ok).sum())
            counts = np.bincount(stat_row[ch[ok]], minlength=table.n)   # items per channel: count, arrival times
            table.telemetry += counts
            table.rx_times.add(counts, now)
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


class HopCycles:
    """The hop cycles of a group node's radio modules in one pass, the common case batched.

    Each tick every vehicle's setpoint goes out in its channel's slot.  :meth:`submit` takes the
    tick's setpoints of k vehicle rows as one buffer with offsets and lengths.  A row whose
    module's link sends batches (``send_batch``: UDP) and whose channel has no setpoint offered
    through the module is sent by :meth:`run` with the others, one call per link, its slot start
    ``t0 + k (tune + slot) + tune`` and its statistics computed as arrays; where command frames
    wait (arm, termination, mocap, parameters: a few rows a tick) they are taken in Python and go
    first, the setpoint last, in one datagram.  Every other row (links without batches: loopback
    air, serial, CAN) goes through its module's :meth:`RadioModule.run_frame`, so what goes on
    the air and what is counted are the same.

    ``rows`` maps ``(module name, channel)`` to the vehicle row there.  The modules' channel
    figures move into one :class:`ChannelTable` (``table``; vehicle row i's is ``stat_row[i]``),
    so build this before a :class:`Reception` of the same modules.
    """

    def __init__(self, modules, rows: dict):
        self.modules = list(modules)
        self.table = shared_table(self.modules)
        n = max(rows.values(), default=-1) + 1
        self.stat_row = np.zeros(n, np.int64)           # vehicle row -> its channel's table row
        self._module = np.zeros(n, np.int64)            # vehicle row -> its module (index in modules)
        self._channel = np.zeros(n, np.int64)
        self._offset = np.zeros(n)                      # k (tune + slot) of its slot k in the cycle
        self._tune = np.zeros(n)
        self._target = np.full(n, -1, np.int64)         # the batch link it goes out on (-1: none)
        self._module_of_row = np.zeros(self.table.n, np.int64)   # table row -> module
        self.batch_links: list = []
        links: dict[int, object] = {}
        index = {m.name: j for j, m in enumerate(self.modules)}
        for j, m in enumerate(self.modules):
            self._module_of_row[[m.row[c] for c in m.channels]] = j
            link = getattr(m.link, "shared", None) or m.link
            links.setdefault(id(link), link)
        self.links = list(links.values())               # corked and flushed once a tick each
        for (name, ch), i in rows.items():
            j = index[name]
            m = self.modules[j]
            self.stat_row[i], self._module[i], self._channel[i] = m.row[ch], j, ch
            self._offset[i] = m.channels.index(ch) * (m.timing.tune + m.timing.slot)
            self._tune[i] = m.timing.tune
            link = getattr(m.link, "shared", None) or m.link
            if callable(getattr(link, "send_batch", None)):
                if link not in self.batch_links:
                    self.batch_links.append(link)
                self._target[i] = self.batch_links.index(link)
        self._batch = None                              # (rows, made, data, off, length, all) of submit
        self._sent_stats = None                         # (table rows, slots, made) of run's batch, for account
        # the usual tick: every vehicle, all on one batch link, nothing offered to a module
        self._n = n
        self._batchable = self._target >= 0
        self._all_batchable = bool(self._batchable.all())
        self._everyone = np.ones(n, bool)

    def submit(self, rows: np.ndarray, made: float, data: bytes, off: np.ndarray, length: np.ndarray) -> np.ndarray:
        """The newest setpoints of vehicle ``rows`` (k, distinct), made at flight time ``made``:
        row rows[j]'s frame is ``data[off[j]:off[j] + length[j]]``.  Returns the (k,) mask of the
        rows the batch sends; the others were offered to their modules (submit_setpoint)."""
        if self._batch is not None:                    # a batch not sent: its rows wait in the modules
            self._spill()
        everyone = len(rows) == self._n                # rows are distinct: then rows == 0..n-1
        waiting = self.table.waiting.any()
        if everyone and self._all_batchable and not waiting:
            self._batch = (rows, made, data, off, length, True)
            return self._everyone
        fast = self._batchable[rows]
        if waiting:
            fast &= ~self.table.waiting[self.stat_row[rows]]
        if not fast.all():
            view = memoryview(data)
            for j in np.flatnonzero(~fast).tolist():
                i, o = int(rows[j]), int(off[j])
                self.modules[self._module[i]].submit_setpoint(int(self._channel[i]), bytes(view[o:o + int(length[j])]), made)
        self._batch = (rows[fast], made, data, off[fast], length[fast], False)
        return fast

    def _spill(self) -> None:
        rows, made, data, off, length, _ = self._batch
        self._batch = None
        for i, o, n in zip(rows.tolist(), off.tolist(), length.tolist()):
            self.modules[self._module[i]].submit_setpoint(int(self._channel[i]), data[o:o + n], made)

    def cork(self) -> None:
        for link in self.links:
            link.cork()

    def flush(self) -> None:
        for link in self.links:
            link.flush()

    def run(self, t0: float) -> tuple[np.ndarray, np.ndarray, dict, list]:
        """One hop cycle of every module starting at flight time t0.  Returns what went on the
        air, for the log: ``(rows, slots, commands, sent)``: the vehicle rows the batch sent a
        setpoint to and their slot starts, ``{j: [command frames]}`` of those (rows[j]) whose
        datagram carried command frames before the setpoint, and ``[(module name, run_frame's list)]`` of
        the modules that had anything else to send."""
        table = self.table
        batch, self._batch = self._batch, None
        rows = np.zeros(0, np.int64) if batch is None else batch[0]
        slots, commands = np.zeros(0), {}
        if len(rows):
            rows, made, data, off, length, everyone = batch
            if everyone:                                 # rows == 0..n-1: the columns as they are
                srow, slots = self.stat_row, t0 + self._offset + self._tune
            else:
                srow, slots = self.stat_row[rows], t0 + self._offset[rows] + self._tune[rows]
            self._sent_stats = (srow, slots, made)          # counted once the datagrams are out (account)
            plain = table.queued[srow] == 0 if table.queued.any() else None
            if plain is not None and not plain.all():    # command frames first, then the setpoint
                modules, module, channel = self.modules, self._module, self._channel
                extra = []
                for j in np.flatnonzero(~plain).tolist():
                    i, o = int(rows[j]), int(off[j])
                    parts = commands[j] = modules[module[i]].take_commands(int(channel[i]))
                    extra.append(b"".join(parts) + data[o:o + int(length[j])])
                with_commands = rows[~plain]
                extra_len = np.fromiter(map(len, extra), np.int64, len(extra))
                extra_off = np.concatenate([[0], np.cumsum(extra_len[:-1])]).astype(np.int64)
                self._send(with_commands, b"".join(extra), extra_off, extra_len)
                rows_plain = rows[plain]
                self._send(rows_plain, data, off[plain], length[plain])
            else:
                self._send(rows, data, off, length)
        sent = []
        if table.queued.any() or table.waiting.any():     # rows of the modules' own path
            busy = np.flatnonzero((table.queued > 0) | table.waiting)
            for j in np.unique(self._module_of_row[busy]).tolist():
                m = self.modules[j]
                sent.append((m.name, m.run_frame(t0)))
        return rows, slots, commands, sent

    def account(self) -> None:
        """The statistics of the last :meth:`run`'s batch (ChannelTable.sent_setpoints), after the
        links' flush: bookkeeping, kept off the pose-to-link path."""
        stats, self._sent_stats = self._sent_stats, None
        if stats is not None:
            self.table.sent_setpoints(*stats)

    def sent_times(self, rows: np.ndarray) -> np.ndarray:
        """time.monotonic() at which the batch's datagram of each of vehicle ``rows`` was handed to
        the kernel in the last flush (its batch link's ``sent_times``; NaN: none sent yet)."""
        out = np.full(len(rows), np.nan)
        if not len(rows):
            return out
        target = self._target[rows]
        for k, link in enumerate(self.batch_links):    # every batch link is a UdpLink (send_batch)
            on = target == k
            if on.any():
                out[on] = link.sent_times(self._channel[rows[on]])
        return out

    def _send(self, rows: np.ndarray, data, off: np.ndarray, length: np.ndarray) -> None:
        """Datagram k, ``data[off[k]:off[k] + length[k]]``, to vehicle row rows[k]: one call per link."""
        if not len(rows):
            return
        if len(self.batch_links) == 1:
            self.batch_links[0].send_batch(self._channel[rows], data, off, length)
            return
        target = self._target[rows]
        first = int(target[0])
        if (target == first).all():
            self.batch_links[first].send_batch(self._channel[rows], data, off, length)
            return
        for k in np.unique(target).tolist():
            on = target == k
            self.batch_links[k].send_batch(self._channel[rows[on]], data, off[on], length[on])
