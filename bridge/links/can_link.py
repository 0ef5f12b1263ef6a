"""CAN link (python-can) to radio modules on one bus; the protocol is ``docs/radio-can.md``.

A message (one or more whole MAVLink frames, up to 512 bytes) travels as up to 64
classic CAN frames with 29-bit extended identifiers::

    bit  28   | 27..23 | 22..15  | 14..9  | 8..3  |   2   |  1   |  0
         DIR  | MODULE | CHANNEL | MSGSEQ | INDEX | FIRST | LAST | 0

DIR 0 is bridge -> module, 1 module -> bridge (so setpoints win arbitration); MSGSEQ
counts messages per (DIR, MODULE, CHANNEL) modulo 64; INDEX numbers the segments of
a message from 0; FIRST is set on index 0, LAST on the final segment.  Every segment
but the last carries 8 bytes; the last carries 1..8, which fixes the message length.
Since every sender owns distinct identifiers (the bridge DIR 0, module m DIR 1 with
MODULE m), no two nodes ever arbitrate with the same identifier.

:class:`Reassembler` rebuilds messages per (DIR, MODULE, CHANNEL), so segments of
different channels and modules may interleave freely; a gap, a reorder, a new FIRST
before LAST or a pause longer than the reassembly timeout abandons the partial
message, counted; an exact repeat of the segment just received (a CAN controller's
double delivery) is ignored.  :func:`segment` and :class:`Reassembler` serve both
ends, the bridge's :class:`CanLink` and a module's (tests and firmware reference).
"""
from __future__ import annotations

import dataclasses
import errno
import time
from typing import NamedTuple

import can

from microswarm.bridge.links.base import Link, LinkStats
from microswarm.bridge.links.udp import PayloadSizeError
from microswarm.clock import Clock
from microswarm.errors import LinkError

DOWN, UP = 0, 1               # bridge -> module, module -> bridge
MAX_SEGMENTS = 64
MAX_PAYLOAD = 8 * MAX_SEGMENTS          # [bytes] per message
REASSEMBLY_TIMEOUT = 0.02               # [s] longest pause between two segments of a message
_DRAIN_LIMIT = 4096                     # frames one recv call may consume without completing one

_DIR_SHIFT, _MODULE_SHIFT, _CHANNEL_SHIFT, _SEQ_SHIFT, _INDEX_SHIFT = 28, 23, 15, 9, 3
_FIRST, _LAST, _RESERVED = 1 << 2, 1 << 1, 1 << 0
MODULE_MASK = 0x1F << _MODULE_SHIFT
DIR_MASK = 1 << _DIR_SHIFT


class SegmentId(NamedTuple):
    """The fields of one segment's 29-bit identifier."""

    direction: int
    module: int
    channel: int
    msgseq: int
    index: int
    first: bool
    last: bool

    def pack(self) -> int:
        return (self.direction << _DIR_SHIFT | self.module << _MODULE_SHIFT
                | self.channel << _CHANNEL_SHIFT | self.msgseq << _SEQ_SHIFT
                | self.index << _INDEX_SHIFT | _FIRST * self.first | _LAST * self.last)

    @classmethod
    def unpack(cls, can_id: int) -> "SegmentId":
        return cls((can_id >> _DIR_SHIFT) & 1, (can_id >> _MODULE_SHIFT) & 0x1F,
                   (can_id >> _CHANNEL_SHIFT) & 0xFF, (can_id >> _SEQ_SHIFT) & 0x3F,
                   (can_id >> _INDEX_SHIFT) & 0x3F, bool(can_id & _FIRST), bool(can_id & _LAST))


def segment(direction: int, module: int, channel: int, msgseq: int, data: bytes) -> list[can.Message]:
    """The CAN frames of one message, in sending order."""
    if not 0 < len(data) <= MAX_PAYLOAD:
        raise PayloadSizeError(f"CAN message must be 1..{MAX_PAYLOAD} bytes, not {len(data)}")
    if not (direction in (DOWN, UP) and 0 <= module <= 31 and 0 <= channel <= 255):
        raise ValueError(f"direction {direction}, module {module} (0..31), channel {channel} (0..255)")
    n = (len(data) + 7) // 8
    return [can.Message(arbitration_id=SegmentId(direction, module, channel, msgseq & 0x3F, i,
                                                 i == 0, i == n - 1).pack(),
                        is_extended_id=True, data=data[8 * i:8 * i + 8])
            for i in range(n)]


@dataclasses.dataclass
class CanLinkStats(LinkStats):
    malformed: int = 0        # frames breaking the layout (reserved bit, DLC, flags, remote)
    out_of_order: int = 0     # segments not the one expected next (their message is abandoned)
    orphans: int = 0          # later segments of an abandoned message, discarded
    duplicates: int = 0       # exact repeats of the segment just received, ignored
    timeouts: int = 0         # partial messages abandoned after REASSEMBLY_TIMEOUT
    lost_messages: int = 0    # partial messages abandoned for any reason (also in dropped_rx)
    seq_gaps: int = 0         # messages of which not even the first segment arrived (MSGSEQ)
    foreign: int = 0          # frames for another direction/module, standard-id or error frames


@dataclasses.dataclass
class _Partial:
    msgseq: int
    data: bytearray
    last_at: float            # clock time of the latest segment [s]
    last_segment: bytes
    broken: bool = False      # abandoned: swallow its remaining segments quietly


class Reassembler:
    """Rebuilds messages from segments, one partial message per (direction, module, channel).

    ``feed`` takes one CAN frame that passed the caller's direction/module check and
    returns ``(channel, data)`` when it completes a message.  Counters go to ``stats``
    (a :class:`CanLinkStats`): a fault is counted once per message (the segments that
    follow a gap in the same message are ``orphans``); abandoned messages and
    malformed frames also go to ``stats.dropped_rx``.  There is one partial message
    per (direction, module, channel), so memory is bounded whatever the bus carries.

    Pauses are measured on the frames' arrival stamps (``msg.timestamp``: the kernel's for
    SocketCAN, the sender's for python-can's virtual bus), not on when the receiver reads
    them: a reader descheduled for more than the timeout in the middle of a message whose
    segments all sit in the queue must not abandon it (the lost frames of loaded runs).
    Frames without a stamp (0) are stamped with ``clock`` as they are fed.
    """

    def __init__(self, clock: Clock, stats: CanLinkStats, timeout: float = REASSEMBLY_TIMEOUT) -> None:
        self.clock, self.stats, self.timeout = clock, stats, timeout
        self._partial: dict[tuple[int, int, int], _Partial] = {}
        self._last_seq: dict[tuple[int, int, int], int] = {}
        self._bus_now: float | None = None    # the latest arrival stamp fed (None: unstamped frames)

    def _abandon(self, part: _Partial) -> None:
        if not part.broken:
            part.broken = True
            self.stats.lost_messages += 1
            self.stats.dropped_rx += 1

    def expire(self, now: float | None = None) -> None:
        """Drop partial messages whose last segment arrived more than the timeout before
        ``now`` (default: the latest arrival stamp fed, or the clock's time for a bus that
        does not stamp its frames)."""
        if now is None:
            now = self._bus_now if self._bus_now is not None else self.clock.now()
        for key in [k for k, p in self._partial.items() if now - p.last_at > self.timeout]:
            part = self._partial.pop(key)
            if not part.broken:
                self.stats.timeouts += 1
                self._abandon(part)

    def feed(self, msg: can.Message) -> tuple[int, bytes] | None:
        sid = SegmentId.unpack(msg.arbitration_id)
        data = bytes(msg.data)
        if (msg.is_remote_frame or msg.arbitration_id & _RESERVED or sid.first != (sid.index == 0)
                or not 1 <= len(data) <= 8 or (not sid.last and len(data) != 8)):
            self.stats.malformed += 1
            self.stats.dropped_rx += 1
            return None
        key = sid[:3]
        if msg.timestamp > 0:
            now = self._bus_now = max(msg.timestamp, self._bus_now or msg.timestamp)
        else:
            now = self.clock.now()
        self.expire(now)
        part = self._partial.get(key)
        if sid.first:
            if part is not None:
                if not part.broken:           # the previous message never got its LAST
                    self.stats.out_of_order += 1
                    self._abandon(part)
            prev = self._last_seq.get(key)
            if prev is not None:
                self.stats.seq_gaps += (sid.msgseq - prev - 1) & 0x3F
            self._last_seq[key] = sid.msgseq
            part = self._partial[key] = _Partial(sid.msgseq, bytearray(), now, b"")
        elif part is not None and part.broken and part.msgseq == sid.msgseq:
            self.stats.orphans += 1           # the rest of a message already given up
            part.last_at = now
            if sid.last:
                del self._partial[key]
            return None
        elif part is None or part.msgseq != sid.msgseq or sid.index != len(part.data) // 8:
            if (part is not None and part.msgseq == sid.msgseq
                    and sid.index == len(part.data) // 8 - 1 and data == part.last_segment):
                self.stats.duplicates += 1    # a controller's double delivery: harmless
                return None
            self.stats.out_of_order += 1
            if part is not None:
                self._abandon(part)
            if sid.last:
                self._partial.pop(key, None)
            else:                             # swallow the rest of this segment's message
                self._partial[key] = _Partial(sid.msgseq, bytearray(), now, b"", broken=True)
            return None
        part.data += data
        part.last_at, part.last_segment = now, data
        if sid.last:
            del self._partial[key]
            return sid.channel, bytes(part.data)
        if len(part.data) >= MAX_PAYLOAD:     # 64 full segments and still no LAST
            self.stats.malformed += 1
            self._abandon(part)
        return None


class CanLink(Link):
    """Bridge side of radio module ``module_id`` (0..31) on a python-can bus.

    The caller owns ``bus`` (this link never shuts it down) and gives each CanLink a
    bus object of its own: python-can buses, like SocketCAN sockets, each see every
    frame, so several modules on one physical bus are several CanLinks.  With
    ``set_filters`` the link installs an acceptance filter for its module's uplink
    frames (in the kernel or controller where the interface supports it).

    ``send`` never waits longer than ``send_timeout`` [s] per segment; a segment the
    interface refuses (transmit queue full) abandons the rest of the message, counted
    in ``stats.dropped_tx`` (the module's reassembly discards the partial message).
    Raises :class:`~microswarm.errors.LinkError` when the bus fails or is shut down
    and after ``close``; :class:`PayloadSizeError` for empty data or more than 512 bytes.
    """

    def __init__(self, clock: Clock, bus: can.BusABC, module_id: int, *,
                 reassembly_timeout: float = REASSEMBLY_TIMEOUT, send_timeout: float = 0.0,
                 set_filters: bool = True, name: str | None = None) -> None:
        if not 0 <= module_id <= 31:
            raise ValueError(f"CAN module id must be 0..31, not {module_id}")
        super().__init__(clock, name or f"can-module{module_id}")
        self.bus, self.module_id, self.send_timeout = bus, module_id, send_timeout
        self.stats = CanLinkStats()
        self._reasm = Reassembler(clock, self.stats, reassembly_timeout)
        self._tx_seq: dict[int, int] = {}
        self._up_id = UP << _DIR_SHIFT | module_id << _MODULE_SHIFT
        if set_filters:
            bus.set_filters([{"can_id": self._up_id, "can_mask": DIR_MASK | MODULE_MASK,
                              "extended": True}])

    def _send_internal(self, channel: int, data: bytes, slot: tuple[float, float] | None = None) -> None:
        # ``slot`` (air time) only matters to emulated air; a real radio keeps its own slots.
        seq = self._tx_seq.get(channel, 0)
        frames = segment(DOWN, self.module_id, channel, seq, data)
        self._tx_seq[channel] = (seq + 1) & 0x3F
        for msg in frames:
            try:
                self.bus.send(msg, timeout=self.send_timeout)
            except can.CanError as e:
                if not (isinstance(e, can.CanTimeoutError)
                        or getattr(e, "error_code", None) in (errno.ENOBUFS, errno.EAGAIN)):
                    raise LinkError(f"{self.name}: CAN send failed: {e}") from e
                self.stats.dropped_tx += 1
                return

    def _recv_internal(self, timeout: float | None) -> tuple[int, bytes] | None:
        # In virtual time no thread may block on the clock: poll.
        wait = 0.0 if self.clock.virtual else timeout
        deadline = None if wait is None else time.monotonic() + wait
        self._reasm.expire()
        for _ in range(_DRAIN_LIMIT):
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                msg = self.bus.recv(remaining)
            except can.CanError as e:
                raise LinkError(f"{self.name}: CAN receive failed: {e}") from e
            if msg is None:
                return None
            if (msg.is_error_frame or not msg.is_extended_id
                    or msg.arbitration_id & (DIR_MASK | MODULE_MASK) != self._up_id):
                self.stats.foreign += 1
                continue
            item = self._reasm.feed(msg)
            if item is not None:
                return item
        return None   # a flood of frames that complete nothing: give the caller its turn

    def close(self) -> None:
        """Stop using the bus (which stays open: the caller owns it); idempotent."""
        super().close()
