"""What the bridge knows of each vehicle, from the vehicle's own telemetry.

Every byte a vehicle sends goes through the C parser of ``bridge/mavlink/codec`` (mavgen's
official MAVLink library, one parser state per vehicle, the same frames as pymavlink's
robust parser: tests/test_batch_codec.py): a group's bytes of a whole tick in one call
(:class:`GroupTelemetry`).  A malformed frame is counted and dropped; bytes that arrived
as one datagram are parsed as one (a broken header cannot swallow the next datagrams).
Loss is counted from MAVLink sequence numbers, and the vehicle's firmware state is taken
from its HEARTBEAT (``custom_mode``, the failsafe state of ``firmware_c``) and
COMMAND_ACKs.  Nothing here is assumed from what was sent.

The bookkeeping of a tick's frames (sequence, loss, the candidate stream, frame counts) is one
C call too (``codec/rx_book.h``), on arrays of the group that are the truth of its vehicles'
fields (:class:`_RowTelemetry` reads and writes them).  The frames whose content changes the
state (HEARTBEAT, COMMAND_ACK) and a stream switch that believes a kept HEARTBEAT come back to
the Python methods here, in arrival order; a SYS_STATUS's battery level, which touches nothing
else, is set after the pass.  ``GroupTelemetry(compiled=False)`` runs the Python bookkeeping
alone: the reference (tests/test_rx_book_differential.py).

An ArduPilot vehicle (``autopilot = "ardupilot"``) speaks the ardupilotmega dialect (SIMSTATE,
AHRS2, ESC telemetry, ...), which the C parser, built from common.xml, cannot check: its frames
would be dropped as unknown ids and their sequence numbers counted as loss.  Its bytes are
parsed by pymavlink's ardupilotmega parser instead (robust parsing, one parser per vehicle,
a few hundred frames a second at most), with the same sequence, state and acknowledgement
bookkeeping; its HEARTBEAT's ``custom_mode`` is an ArduCopter mode (:func:`copter_mode_name`),
not a firmware state, and what its session needs (parameters, pre-arm health, landed state,
its STATUSTEXTs) is kept in :class:`AutopilotState`.
"""
from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.mavlink.boundary import BASE_COMPONENT, BASE_SYSTEM, VEHICLE_COMPONENT
from microswarm.onboard import ONBOARD, FwState

FW_STATES = tuple(FwState(n) for n in ONBOARD.state_names)   # by HEARTBEAT.custom_mode (microswarm/onboard.toml)
FW_CODE = {s: k for k, s in enumerate(FwState)}    # a firmware state as a number: GroupTelemetry.fw_code
_BY_CODE = tuple(FwState)
_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
_SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
_COMMAND_ACK = mavlink.MAVLINK_MSG_ID_COMMAND_ACK
_STATEFUL = np.array([_HEARTBEAT, _SYS_STATUS, _COMMAND_ACK])
_STATEFUL_IDS = frozenset(_STATEFUL.tolist())
RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED     # a COMMAND_ACK's result: done
IN_SEQUENCE_GAP = 16    # frames a vehicle's stream may lose between two and still be one stream (a blind
                        # spoofer's guess lands in it 1 time in 16; with signing on, none is accepted)
STREAM_SWITCH = 20      # frames in a row of a new stream (a reboot) before it replaces the old one
STREAM_SILENCE = 0.3    # [s] and only once the old stream has been silent this long (a reboot's; a spoofer's
                        # burst while the vehicle still talks never is)
CONFIRM_WINDOW = 0.3    # [s] a state that stops the vehicle's setpoints is believed after this long of one
CONFIRM_FRAMES = 5      # stream saying it, at least this many frames of it and none out of its sequence
ACKS_KEPT = 16          # unread acknowledgements kept per vehicle (older ones are dropped)
TEXTS_KEPT = 32         # an ArduPilot vehicle's latest STATUSTEXTs kept (its refusals say why in them)
_COPTER_MODES = {k: e.name[len("COPTER_MODE_"):] for k, e in ardupilotmega.enums["COPTER_MODE"].items()
                 if not e.name.endswith("ENUM_END")}


def copter_mode_name(custom_mode: int) -> str:
    """ArduCopter's name of a HEARTBEAT ``custom_mode`` (ardupilotmega.xml COPTER_MODE)."""
    return _COPTER_MODES.get(int(custom_mode), f"MODE_{int(custom_mode)}")


@dataclasses.dataclass
class AutopilotState:
    """What an ArduPilot vehicle's own telemetry says, for its session (bridge/mavlink/ardupilot.py)."""

    mode: int | None = None                  # HEARTBEAT custom_mode, believed as the state is
    params: dict = dataclasses.field(default_factory=dict)   # PARAM_VALUE name -> (value, time heard)
    texts: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=TEXTS_KEPT))
    sensors_health: int | None = None        # SYS_STATUS onboard_control_sensors_health
    landed_state: int | None = None          # EXTENDED_SYS_STATE (MAV_LANDED_STATE)
    origin: tuple | None = None              # GPS_GLOBAL_ORIGIN (lat, lon [degE7], alt [mm]) it reports
    counts: collections.Counter = dataclasses.field(default_factory=collections.Counter)   # frames by type

    @property
    def mode_name(self) -> str:
        return "unknown" if self.mode is None else copter_mode_name(self.mode)

    @property
    def prearm_ok(self) -> bool | None:
        """SYS_STATUS says its pre-arm checks pass (MAV_SYS_STATUS_PREARM_CHECK), None before one."""
        if self.sensors_health is None:
            return None
        return bool(self.sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)


@dataclasses.dataclass
class VehicleTelemetry:
    sysid: int
    fw_state: FwState = FwState.UNKNOWN
    armed: bool = False
    last_frame: float | None = None
    battery_remaining: int = -1
    frames: int = 0
    lost: int = 0                            # from gaps in the vehicle's sequence numbers
    bad: int = 0                             # bytes or frames that could not be parsed, or of another system
    bad_signature: int = 0                   # with signing: frames unsigned, badly signed or replayed
    # (command, result, time) of the acknowledgements addressed to us, the newest ACKS_KEPT
    acks: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=ACKS_KEPT))
    foreign_acks: int = 0                    # COMMAND_ACKs addressed to someone else (a ground station)
    pending_arm: bool | None = None          # arm (True) or disarm (False) sent, not yet acknowledged
    unconfirmed: int = 0                     # state-changing HEARTBEATs out of the vehicle's sequence, not believed
    out_of_sequence: int = 0                 # frames that did not continue the vehicle's stream
    refuted: int = 0                         # setpoint-stopping reports withdrawn: another stream spoke meanwhile
    # [last seq, frames in a row, its latest heartbeat (base_mode, custom_mode, time) or None] of a
    # stream that may replace the vehicle's
    _candidate: list | None = None
    _seq: int | None = None
    _seq_time: float = -1e300                # when the vehicle's stream last continued
    _pending: list | None = None             # [state, armed, since, frames since] reported, not yet believed
    _alone: "GroupTelemetry | None" = dataclasses.field(default=None, repr=False, compare=False)
    ap: AutopilotState | None = None         # an ArduPilot vehicle's own state; None: microswarm firmware

    @property
    def state_text(self) -> str:
        """Its state as people read it: the firmware state, or ArduCopter's mode and whether armed."""
        if self.ap is None:
            return self.fw_state
        return f"{self.ap.mode_name} {'armed' if self.armed else 'disarmed'}"

    def feed(self, data: bytes, now: float) -> list:
        """Parse bytes from this vehicle alone (a byte stream); returns the good frames
        completed, decoded by pymavlink.  The group node uses :class:`GroupTelemetry`."""
        if self._alone is None:
            self._alone = GroupTelemetry([self.sysid], vehicles=[self])
        decoder = mavlink.MAVLink(None)
        return [decoder.decode(bytearray(frame)) for _, frame in self._alone.feed([(0, data)], now)]

    def _count_seq(self, seq: int, now: float) -> bool:
        """Take one frame's sequence number; True if it continues the vehicle's stream (at most
        IN_SEQUENCE_GAP frames lost since its last one), counting the loss.  A frame that does
        not is a candidate for a new stream (a reboot restarts it), taken as the stream once
        STREAM_SWITCH frames in a row continue each other with none of the old stream between
        and the old stream has been silent for STREAM_SILENCE: one frame injected by someone
        else, a burst, or a second talker interleaved with the vehicle cannot move the stream.
        A frame out of the stream withdraws a setpoint-stopping report not yet believed."""
        if self._seq is None:
            self._seq, self._seq_time = seq, now
            return True
        gap = (seq - self._seq - 1) % 256
        if gap <= IN_SEQUENCE_GAP:
            self.lost += gap
            self._seq, self._seq_time, self._candidate = seq, now, None
            if self._pending is not None:
                self._pending[3] += 1
            return True
        if self._pending is not None:        # two talkers on the vehicle's system: believe neither
            self._pending = None
            self.refuted += 1
        c = self._candidate
        if c is not None and (seq - c[0] - 1) % 256 <= IN_SEQUENCE_GAP:
            c[0], c[1] = seq, c[1] + 1
        else:
            c = self._candidate = [seq, 1, None, seq]
        if c[1] >= STREAM_SWITCH and now - self._seq_time >= STREAM_SILENCE:   # the vehicle's stream again, or a new one
            jump = (c[3] - self._seq - 1) % 256
            if jump < 128:                                 # a burst of loss, not a reboot: count it
                self.lost += jump
            self._seq, self._seq_time, self._candidate = seq, now, None
            if c[2] is not None:                           # what the new stream last said of its state
                self._heartbeat(c[2][0], c[2][1], True, c[2][2])
            return True
        self.out_of_sequence += 1
        return False

    def _heartbeat(self, base_mode: int, custom_mode: int, in_sequence: bool = True, now: float = 0.0) -> None:
        """A HEARTBEAT of the vehicle (component 1).  One that changes the state is believed
        only if its sequence number continues the vehicle's stream: a single spoofed HEARTBEAT
        (terminated) sent from a vehicle's address made the daemon drop a flying vehicle.  A
        state that would stop the vehicle's setpoints (terminated, failsafe, disarmed while
        armed) is believed only once confirmed (:meth:`_confirm`)."""
        armed = bool(base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if self.ap is not None:          # ArduCopter: custom_mode is its flight mode, not a failsafe state
            state = FwState.ARMED if armed else FwState.DISARMED
            if in_sequence:
                self.ap.mode = custom_mode
        else:
            state = FW_STATES[custom_mode] if custom_mode < len(FW_STATES) else FwState.UNKNOWN
        if not in_sequence:
            if self._candidate is not None:              # kept: it is the state if its stream is taken
                self._candidate[2] = (base_mode, custom_mode, now)
            if (state, armed) != (self.fw_state, self.armed):
                self.unconfirmed += 1
            return
        if (state, armed) == (self.fw_state, self.armed):
            self._pending = None                         # the stream says what is believed
            return
        if state in (FwState.TERMINATED, FwState.FAILSAFE) or (self.armed and not armed):
            p = self._pending
            if p is None or (p[0], p[1]) != (state, armed):
                self._pending = [state, armed, now, 0]
            return
        self._pending = None
        self.armed, self.fw_state = armed, state

    def _confirm(self, now: float) -> None:
        """Believe a setpoint-stopping report once one stream has said it for CONFIRM_WINDOW, with
        CONFIRM_FRAMES frames of it since and none from another talker (which withdraws it):
        a vehicle that really stopped keeps talking in its own sequence; a spoofer cannot
        silence the vehicle, whose next frame is out of the spoofer's sequence."""
        p = self._pending
        if p is not None and now - p[2] >= CONFIRM_WINDOW and p[3] >= CONFIRM_FRAMES:
            self.fw_state, self.armed, self._pending = p[0], p[1], None

    def _ack(self, command: int, result: int, now: float) -> None:
        self.acks.append((command, result, now))
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and result == mavlink.MAV_RESULT_ACCEPTED:
            if self.pending_arm is not None:   # the vehicle accepted what we asked for
                self.armed = self.pending_arm
                self.fw_state = FwState.ARMED if self.armed else FwState.DISARMED
                self.pending_arm = None
                self._pending = None

    def assume(self, armed: bool) -> None:
        """Start from what another node knew rather than from nothing: armed and flying, or
        not armed (state unknown until the vehicle's next HEARTBEAT says)."""
        self.armed = armed
        self.fw_state = FwState.FLYING if armed else FwState.UNKNOWN

    def take_arm_ack(self) -> int | None:
        """MAV_RESULT of the oldest unread acknowledgement of an arm or disarm command, or None."""
        return self.take_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)

    def take_termination_ack(self) -> int | None:
        """MAV_RESULT of the oldest unread acknowledgement of a flight termination, or None."""
        return self.take_ack(mavlink.MAV_CMD_DO_FLIGHTTERMINATION)

    def take_ack(self, command: int) -> int | None:
        """Result of the oldest unread COMMAND_ACK for ``command``, or None."""
        for k, (cmd, result, _) in enumerate(self.acks):
            if cmd == command:
                del self.acks[k]
                return result
        return None

    @property
    def loss_ratio(self) -> float:
        total = self.frames + self.lost
        return self.lost / total if total else 0.0


_STATES = tuple(FwState)      # a pending report's state as RxBook.pending holds it (its index)


class _RowList(list):
    """A list field of a :class:`_RowTelemetry` as read (a copy: what the code that holds it
    took), whose item assignments also go to the row's arrays (``c[1] += 1``)."""

    __slots__ = ("_tm", "_put")

    def __init__(self, values, tm, put):
        super().__init__(values)
        self._tm, self._put = tm, put

    def __setitem__(self, k, v):
        super().__setitem__(k, v)
        self._put(self._tm, k, v)


def _put_candidate(tm, k: int, v) -> None:
    b, i = tm._book, tm._row
    if k == 0:
        b.cand_seq[i] = v
    elif k == 1:
        b.cand_run[i] = v
    elif k == 2:
        b.cand_heard[i] = v is not None
        if v is not None:
            b.cand_base[i], b.cand_custom[i], b.cand_time[i] = v
    else:
        b.cand_first[i] = v


def _put_pending(tm, k: int, v) -> None:
    b, i = tm._book, tm._row
    if k == 0:
        b.pending[i] = _STATES.index(v)
    elif k == 1:
        b.pend_armed[i] = v
    elif k == 2:
        b.pend_since[i] = v
    else:
        b.pending_frames[i] = v


def _column(name: str, none=None):
    """A field held in the group's RxBook array ``name`` at the row (``none``: the array's
    "none" value read as None)."""
    def get(self):
        v = self._views[name][self._row]
        return None if none is not None and (v == none or v != v) else v

    def put(self, v):
        self._views[name][self._row] = none if v is None else v
    return property(get, put, doc=f"RxBook.{name} of the row")


class _RowTelemetry(VehicleTelemetry):
    """A vehicle of a compiled :class:`GroupTelemetry`: the fields the C bookkeeping keeps are its
    group's arrays (``RxBook``) at its row, read and written here as VehicleTelemetry's."""

    __slots__ = ("_book", "_views", "_row")

    def __init__(self, sysid: int, book, views: dict, row: int):
        self._book, self._views, self._row = book, views, row
        super().__init__(sysid)

    frames = _column("frames")
    # what the supervision reads of every vehicle every tick: GroupTelemetry's columns
    last_frame = _column("last_frame", math.nan)
    battery_remaining = _column("battery")

    @property
    def armed(self) -> bool:
        return bool(self._views["armed"][self._row])

    @armed.setter
    def armed(self, v) -> None:
        self._views["armed"][self._row] = 1 if v else 0

    @property
    def fw_state(self) -> FwState:
        return _BY_CODE[self._views["fw_code"][self._row]]

    @fw_state.setter
    def fw_state(self, v) -> None:
        self._views["fw_code"][self._row] = FW_CODE[FwState(v)]

    lost = _column("lost")
    out_of_sequence = _column("out_of_sequence")
    refuted = _column("refuted")
    _seq = _column("seq", -1)
    _seq_time = _column("seq_time")

    @property
    def _candidate(self):
        b, i = self._book, self._row
        if b.cand_seq[i] < 0:
            return None
        heard = (int(b.cand_base[i]), int(b.cand_custom[i]), float(b.cand_time[i])) if b.cand_heard[i] else None
        return _RowList((int(b.cand_seq[i]), int(b.cand_run[i]), heard, int(b.cand_first[i])), self, _put_candidate)

    @_candidate.setter
    def _candidate(self, c) -> None:
        if c is None:
            self._book.cand_seq[self._row], self._book.cand_heard[self._row] = -1, 0
        else:
            for k, v in enumerate(c):
                _put_candidate(self, k, v)

    @property
    def _pending(self):
        b, i = self._book, self._row
        if b.pending[i] < 0:
            return None
        return _RowList((_STATES[b.pending[i]], bool(b.pend_armed[i]), float(b.pend_since[i]),
                         int(b.pending_frames[i])), self, _put_pending)

    @_pending.setter
    def _pending(self, p) -> None:
        if p is None:
            self._book.pending[self._row] = -1
        else:
            for k, v in enumerate(p):
                _put_pending(self, k, v)


class GroupTelemetry:
    """The telemetry of a group node's vehicles (row i: ``sysids[i]``), parsed a tick at a time.

    :meth:`feed` takes every chunk that arrived, parses them in one C call and updates
    each vehicle's :class:`VehicleTelemetry` (``vehicles[i]``), the bookkeeping of the frames in
    one C call more (module docstring)."""

    def __init__(self, sysids, vehicles: list[VehicleTelemetry] | None = None, key: bytes | None = None,
                 timestamp: int = 0, autopilots=None, compiled: bool = True):
        """``key``: accept only frames signed with this MAVLink 2 key (the others are counted in
        each vehicle's ``bad_signature``), none older than ``timestamp``.  ``autopilots``: each
        row's autopilot (config ``autopilot``); "ardupilot" rows are parsed as the ardupilotmega
        dialect by pymavlink (module docstring).  ``vehicles`` (objects of the caller's) or
        ``compiled=False``: the bookkeeping in Python (the reference of the C)."""
        from microswarm.bridge.mavlink.codec import BOOK_STATEFUL, RxBook, TelemetryParser
        self.sysids = [int(s) for s in sysids]
        n = len(self.sysids)
        self.compiled = compiled and vehicles is None
        self.parser = TelemetryParser(n, key=key, timestamp=timestamp)
        if self.compiled:
            self._book = RxBook(self.sysids, IN_SEQUENCE_GAP, STREAM_SWITCH, STREAM_SILENCE, self.parser.counts)
            self._book_stateful = BOOK_STATEFUL
            # what the supervision reads every tick, as columns (conditions.measure): each vehicle's
            # last frame's time (NaN: never), battery, armed and firmware state (FW_CODE)
            self.last_frame = np.full(n, np.nan)
            self.battery = np.full(n, -1, np.int64)
            self.armed = np.zeros(n, np.uint8)
            self.fw_code = np.full(n, FW_CODE[FwState.UNKNOWN], np.int64)
            views = {name: memoryview(getattr(self._book, name)) for name, _, _ in RxBook._SHARED}
            views.update(last_frame=memoryview(self.last_frame), battery=memoryview(self.battery),
                         armed=memoryview(self.armed), fw_code=memoryview(self.fw_code))
            self.vehicles = [_RowTelemetry(s, self._book, views, i) for i, s in enumerate(self.sysids)]
            self._foreign = self._book.foreign
        else:
            self.vehicles = vehicles if vehicles is not None else [VehicleTelemetry(s) for s in self.sysids]
            self._foreign = np.zeros(n, np.int64)
        self._sysid_of = np.array(self.sysids, np.int64)
        self._bad = np.zeros(len(self.sysids), np.int64)        # what vehicles[i].bad and bad_signature hold
        self._bad_sig = np.zeros(len(self.sysids), np.int64)
        self._bad_total = 0                                     # the sum of the counts of bad frames last seen
        self._ap: dict[int, "_DialectParser"] = {}        # row -> parser of an ArduPilot vehicle
        for row, autopilot in enumerate(autopilots or ()):
            if autopilot == "ardupilot":
                self._ap[row] = _DialectParser(key, timestamp)
                self.vehicles[row].ap = AutopilotState()

    def feed(self, chunks, now: float, datagrams: bool = False) -> list[tuple[int, bytes]]:
        """``chunks``: (row, bytes) in arrival order; ``datagrams``: each chunk is one whole
        datagram.  Returns (row, frame) of every good frame of the row's own system, as
        received (for the log), in order."""
        if not chunks:
            return []
        ap_out = []
        if self._ap:
            ap_out = self._feed_dialect([c for c in chunks if c[0] in self._ap], now, datagrams)
            chunks = [c for c in chunks if c[0] not in self._ap]
            if not chunks:
                return ap_out
        out = _frames(*self._feed_c(self.parser.parse(chunks, datagrams), [r for r, _ in chunks], now))
        return ap_out + out if ap_out else out

    def feed_arrays(self, rows, offs, lens, data: bytes, now: float, datagrams: bool = False) -> list[tuple[int, bytes]]:
        """As :meth:`feed`, the chunks as arrays: chunk k is ``data[offs[k]:offs[k] + lens[k]]`` of
        row ``rows[k]`` (what :class:`~microswarm.bridge.daemon.radio.Reception` hands out)."""
        return _frames(*self.feed_records(rows, offs, lens, data, now, datagrams))

    def feed_records(self, rows, offs, lens, data: bytes, now: float, datagrams: bool = False):
        """As :meth:`feed_arrays`, the good frames as arrays over one buffer: ``(rows, raw, start,
        length)``, frame k of row ``rows[k]`` the bytes ``raw[start[k]:start[k] + length[k]]``."""
        if not len(rows):
            return _NO_RECORDS
        if self._ap:
            chunks = [(r, data[o:o + n]) for r, o, n in zip(np.asarray(rows).tolist(), np.asarray(offs).tolist(),
                                                           np.asarray(lens).tolist())]
            got = self.feed(chunks, now, datagrams)
            length = np.fromiter((len(f) for _, f in got), np.int64, len(got))
            return (np.fromiter((r for r, _ in got), np.intp, len(got)), b"".join(f for _, f in got),
                    np.cumsum(length) - length, length)
        return self._feed_c(self.parser.parse_arrays(rows, offs, lens, data, datagrams), rows, now)

    def _feed_c(self, rx, rows_in, now: float):
        """The C parser's frames ``rx`` of the chunks of rows ``rows_in``, taken in arrival order
        (a frame out of the stream withdraws a report made before it): one C pass (rx_book.h),
        which hands back the few frames of the Python methods one at a time.  At about one frame
        per vehicle a tick a loop over the frames is the work (numpy passes over the rows cost
        more: some 25 calls' fixed cost); in Python it was most of the receive path's time.
        Returns the good frames of the rows' own systems as :meth:`feed_records` does."""
        if not self.compiled:
            return self._feed_python(rx, rows_in, now)
        rec = rx.records
        out = _NO_RECORDS
        if len(rec):
            book, vehicles, m = self._book, self.vehicles, len(rec)
            book.start(rec)
            tick = book.tick
            j = book.feed(0, now)
            while j < m:                 # a frame of the Python methods, then C again after it
                r = _Record(tick.rec[j])
                tm = vehicles[r.x.row]
                if tick.stop == self._book_stateful:
                    self._stateful(tm, r, bool(tick.in_sequence), now)
                else:                    # a stream switch that believes the HEARTBEAT kept of it
                    self._frame(tm, r, now)
                j = book.feed(j + 1, now)
            rows, start, length = book.good()
            self.last_frame[rows] = now  # each vehicle heard (its last_frame), in one pass
            if tick.batteries:           # SYS_STATUS: sets the battery only, the last one wins
                b = book.batteries()
                for row, battery in zip(b[::2], b[1::2]):
                    vehicles[row].battery_remaining = battery
            for row in book.confirm_rows():
                vehicles[row]._confirm(now)
            out = (rows, rx.raw, start, length)
            if tick.bad == self._bad_total:     # no bad count moved (the total C made)
                return out
        self._update_bad(np.asarray(rows_in, np.intp))
        return out

    def _frame(self, tm: VehicleTelemetry, r, now: float) -> None:
        """One frame of the vehicle's system (record ``r``), all of its bookkeeping."""
        in_sequence = tm._count_seq(int(r["seq"]), now)   # noqa: SLF001 - one class pair, one module
        tm.frames += 1
        tm.last_frame = now
        if int(r["msgid"]) in _STATEFUL_IDS:
            self._stateful(tm, r, in_sequence, now)

    def _feed_python(self, rx, rows_in, now: float):
        """:meth:`_feed_c` in Python, one pass over the frames (the reference of the C)."""
        rec = rx.records
        vehicles = self.vehicles
        out = _NO_RECORDS
        if len(rec):
            rows, seqs = rec["row"].tolist(), rec["seq"].tolist()
            mine_ = rec["sysid"] == self._sysid_of[rec["row"]]
            own = mine_.tolist()
            msgid = rec["msgid"]
            stateful = (msgid == _HEARTBEAT) | (msgid == _SYS_STATUS) | (msgid == _COMMAND_ACK)   # _STATEFUL
            st = set(np.flatnonzero(stateful).tolist()) if stateful.any() else ()
            for k, (row, seq, mine) in enumerate(zip(rows, seqs, own)):
                tm = vehicles[row]
                if not mine:                     # another system on this vehicle's channel
                    self._foreign[row] += 1
                    continue
                in_sequence = tm._count_seq(seq, now)   # noqa: SLF001 - one class pair, one module
                tm.frames += 1
                tm.last_frame = now
                if k in st:
                    self._stateful(tm, rec[k], in_sequence, now)
            for row in set(rows):
                if vehicles[row]._pending is not None:
                    vehicles[row]._confirm(now)
            good = rec[mine_]
            out = (good["row"].astype(np.intp), rx.raw, good["offset"].astype(np.int64), good["length"].astype(np.int64))
        self._update_bad(np.asarray(rows_in, np.intp))
        return out

    def _update_bad(self, rows: np.ndarray) -> None:
        """The bad-frame counts of the rows fed (a row may come more than once), where they changed.
        The counts only grow: where their total is what it was, none changed (the usual tick)."""
        total = int(self.parser.counts[:, 1:5].sum(dtype=np.int64)) + int(self._foreign.sum())
        if total == self._bad_total:
            return
        self._bad_total = total
        c = self.parser.counts[rows].astype(np.int64)
        bad = c[:, 1:5].sum(axis=1) + self._foreign[rows]
        changed = (bad != self._bad[rows]) | (c[:, 4] != self._bad_sig[rows])
        if changed.any():
            for r, b_, s_ in zip(rows[changed].tolist(), bad[changed].tolist(), c[changed, 4].tolist()):
                self.vehicles[r].bad, self.vehicles[r].bad_signature = b_, s_
            self._bad[rows[changed]], self._bad_sig[rows[changed]] = bad[changed], c[changed, 4]

    def _feed_dialect(self, chunks, now: float, datagrams: bool) -> list[tuple[int, bytes]]:
        """The chunks of ArduPilot rows, through their pymavlink parsers: the same bookkeeping as
        the C path (sequence, state, acknowledgements), and their :class:`AutopilotState`."""
        out = []
        for row, data in chunks:
            tm, parser = self.vehicles[row], self._ap[row]
            for msg in parser.parse(data, datagrams):
                if msg.get_srcSystem() != tm.sysid:
                    self._foreign[row] += 1
                    continue
                in_sequence = tm._count_seq(msg.get_seq(), now)   # noqa: SLF001 - one class pair, one module
                tm.frames += 1
                tm.last_frame = now
                out.append((row, bytes(msg.get_msgbuf())))
                self._dialect_state(tm, msg, in_sequence, now)
            tm.bad = parser.bad + parser.bad_signature + int(self._foreign[row])
            tm.bad_signature = parser.bad_signature
            if tm._pending is not None:
                tm._confirm(now)
        return out

    @staticmethod
    def _dialect_state(tm: VehicleTelemetry, msg, in_sequence: bool, now: float) -> None:
        ap, kind = tm.ap, msg.get_type()
        ap.counts[kind] += 1
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() == VEHICLE_COMPONENT:
                tm._heartbeat(msg.base_mode, msg.custom_mode, in_sequence, now)
        elif kind == "SYS_STATUS":
            tm.battery_remaining = int(msg.battery_remaining)
            ap.sensors_health = int(msg.onboard_control_sensors_health)
        elif kind == "COMMAND_ACK":
            if msg.target_system == BASE_SYSTEM and msg.target_component == BASE_COMPONENT:
                tm._ack(int(msg.command), int(msg.result), now)
            else:
                tm.foreign_acks += 1
        elif kind == "PARAM_VALUE":
            ap.params[msg.param_id] = (float(msg.param_value), now)
        elif kind == "STATUSTEXT":
            ap.texts.append((now, int(msg.severity), msg.text))
        elif kind == "EXTENDED_SYS_STATE":
            ap.landed_state = int(msg.landed_state)
        elif kind == "GPS_GLOBAL_ORIGIN":
            ap.origin = (int(msg.latitude), int(msg.longitude), int(msg.altitude))


    @staticmethod
    def _stateful(tm: VehicleTelemetry, r, in_sequence: bool, now: float) -> None:
        """A HEARTBEAT, SYS_STATUS or COMMAND_ACK of the vehicle (record ``r``)."""
        msgid = int(r["msgid"])
        if msgid == _HEARTBEAT:
            if int(r["compid"]) == VEHICLE_COMPONENT:   # the autopilot's, not a peer's on its system
                tm._heartbeat(int(r["base_mode"]), int(r["custom_mode"]), in_sequence, now)
        elif msgid == _SYS_STATUS:
            tm.battery_remaining = int(r["battery_remaining"])
        elif int(r["target_system"]) == BASE_SYSTEM and int(r["target_component"]) == BASE_COMPONENT:
            tm._ack(int(r["command"]), int(r["result"]), now)
        else:                            # the answer to a ground station's command, not ours
            tm.foreign_acks += 1


_NO_RECORDS = (np.zeros(0, np.intp), b"", np.zeros(0, np.int64), np.zeros(0, np.int64))


class _Record:
    """A record as C holds it (cffi's msc_rx_record_t), read as a numpy record is (``r["seq"]``):
    a few times quicker than a numpy record's fields."""

    __slots__ = ("x",)

    def __init__(self, x):
        self.x = x

    def __getitem__(self, name: str):
        return getattr(self.x, name)


def _frames(rows, raw, start, length) -> list[tuple[int, bytes]]:
    """(row, frame) of records as :meth:`GroupTelemetry.feed_records` gives them."""
    return [(r, raw[a:a + n]) for r, a, n in zip(rows.tolist(), start.tolist(), length.tolist())]


class _DialectParser:
    """pymavlink's ardupilotmega parser of one vehicle: robust parsing (a bad frame is counted and
    skipped), signed frames checked with ``key`` when one is set; with ``datagrams`` the bytes of
    a frame cut at a datagram's end are dropped with it, as the C parser does."""

    def __init__(self, key: bytes | None, timestamp: int):
        self.mav = ardupilotmega.MAVLink(None)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = bytearray(key)
            self.mav.signing.timestamp = timestamp
            self.mav.signing.allow_unsigned_callback = None
        self.bad = 0
        self.bad_signature = 0

    def parse(self, data: bytes, datagrams: bool) -> list:
        out = []
        mav = self.mav
        before = mav.signing.badsig_count + mav.signing.unsigned_count
        for msg in mav.parse_buffer(data) or ():
            if msg.get_type() in ("BAD_DATA", "UNKNOWN"):
                self.bad += 1
            else:
                out.append(msg)
        self.bad_signature += mav.signing.badsig_count + mav.signing.unsigned_count - before
        if datagrams and mav.buf_len():
            self.bad += 1
            mav.buf, mav.buf_index = bytearray(), 0
        return out
