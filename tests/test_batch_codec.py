"""The batched C codec (bridge/mavlink/codec) against pymavlink, the codec it replaces.

Packing: every frame must equal pymavlink's ``*_encode(...).pack(mav)`` byte for byte,
with mav = MAVLink(None, srcSystem=255, srcComponent=<the stream's component>) whose seq
is the row's, for random fields (zeros, signed zeros, subnormals, float32's extremes,
infinities, NaNs with payloads, rounding ties) and random starting sequence numbers.

Parsing: the records of one batch call must equal what one pymavlink robust parser per
vehicle returns for the same bytes in the same chunks (fields, seq, source, the frame's
bytes), and the counters must equal pymavlink's BAD_DATA / MAVLink_unknown, for streams
of pymavlink's own frames split at random points, corrupted at random bytes and mixed
with random garbage.
"""
from __future__ import annotations

import math
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.mavlink import codec as bc

ROOT = Path(__file__).resolve().parents[1]
FLT_MAX = float(np.finfo(np.float32).max)
PT_NO_YAW = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def _f64(bits: int) -> float:
    return struct.unpack("<d", struct.pack("<Q", bits))[0]


# NaNs of both signs, a signalling one and one with a payload: pymavlink's struct.pack('<f')
# and C's (float) must agree on every bit of each
NANS = [math.nan, -math.nan, _f64(0x7FF0000000000001), _f64(0xFFF4DEADBEEF0001)]
SPECIAL = [math.inf, -math.inf, FLT_MAX, -FLT_MAX, 2.0 ** -149, -2.0 ** -149, 2.0 ** -150, 1e-50,
           1.0 + 2.0 ** -24,                  # a tie: rounds to even (1.0), truncation agrees
           1.0 + 2.0 ** -24 + 2.0 ** -40,     # just past the tie: rounds up, truncation does not
           -(1.0 + 3 * 2.0 ** -24)]           # a tie that rounds up to even, away from zero
FIELD = st.one_of(st.just(0.0), st.just(-0.0), st.floats(-FLT_MAX, FLT_MAX), st.floats(-3.0, 3.0),
                  st.sampled_from(SPECIAL + NANS))
SEQ = st.one_of(st.integers(0, 255), st.sampled_from([254, 255]))
COMPONENT = st.one_of(st.sampled_from([190, 191, 0, 1, 255]), st.integers(0, 255))
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _pack(mav: mavlink.MAVLink, msg) -> bytes:
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return buf


class Reference:
    """pymavlink's side of a BatchCodec: two MAVLink objects per row (its link and log streams)."""

    def __init__(self, sysids, link_comp, log_comp, link_seq, log_seq):
        self.sysids = list(sysids)
        self.link = [mavlink.MAVLink(None, srcSystem=255, srcComponent=link_comp) for _ in sysids]
        self.log = [mavlink.MAVLink(None, srcSystem=255, srcComponent=log_comp) for _ in sysids]
        for m, s in zip(self.link, link_seq):
            m.seq = int(s)
        for m, s in zip(self.log, log_seq):
            m.seq = int(s)

    def control(self, r, ms, q, w, thrust, p, v, a):
        link, log = self.link[r], self.log[r]
        sp = _pack(link, link.set_attitude_target_encode(ms, self.sysids[r], 1, 0, list(q), w[0], w[1], w[2], thrust))
        lg = _pack(log, log.position_target_local_ned_encode(ms, mavlink.MAV_FRAME_LOCAL_NED, PT_NO_YAW, *p, *v, *a,
                                                             0.0, 0.0))
        return sp, lg

    def mocap(self, r, usec, p, q, to_vehicle):
        mav = self.link[r] if to_vehicle else self.log[r]
        return _pack(mav, mav.att_pos_mocap_encode(usec, list(q), *p, [math.nan] + [0.0] * 20))

    def seqs(self):
        return [m.seq for m in self.link], [m.seq for m in self.log]


def _codec_and_reference(data):
    n = data.draw(st.integers(1, 10), label="n")
    sysids = data.draw(st.lists(st.integers(1, 250), min_size=n, max_size=n), label="sysids")
    link_comp, log_comp = data.draw(COMPONENT, label="link_comp"), data.draw(COMPONENT, label="log_comp")
    link_seq = data.draw(st.lists(SEQ, min_size=n, max_size=n), label="link_seq")
    log_seq = data.draw(st.lists(SEQ, min_size=n, max_size=n), label="log_seq")
    codec = bc.BatchCodec(sysids, 255, link_comp, log_comp)
    codec.link_seq[:] = link_seq
    codec.log_seq[:] = log_seq
    return n, codec, Reference(sysids, link_comp, log_comp, link_seq, log_seq)


# ---- packing ----

@SETTINGS
@given(st.data())
def test_control_frames_are_pymavlinks_byte_for_byte(data):
    """GIVEN a group with random ids, components and starting sequence numbers (254/255 often:
    the wrap), and batches naming rows in any order, some twice, some not at all, with random
    fields (hypothesis)
    WHEN each tick's SET_ATTITUDE_TARGET and POSITION_TARGET_LOCAL_NED frames are packed in one
    call
    THEN each frame is pymavlink's, byte for byte, in the order of rows, and the link and log
    sequence numbers advanced as pymavlink's did."""
    n, codec, ref = _codec_and_reference(data)
    for _ in range(data.draw(st.integers(1, 3), label="ticks")):
        rows = data.draw(st.lists(st.integers(0, n - 1), max_size=2 * n), label="rows")
        k = len(rows)
        v = np.array(data.draw(st.lists(FIELD, min_size=17 * k, max_size=17 * k), label="fields"),
                     dtype=np.float64).reshape(k, 17)
        ms = data.draw(st.one_of(st.integers(0, 2 ** 32 - 1), st.just(0)), label="ms")
        sp, lg = codec.control(rows, ms, v[:, 0:4], v[:, 4:7], v[:, 7], v[:, 8:11], v[:, 11:14], v[:, 14:17])
        assert len(sp) == len(lg) == k
        for i, r in enumerate(rows):
            want = ref.control(r, ms, v[i, 0:4].tolist(), v[i, 4:7].tolist(), float(v[i, 7]),
                               v[i, 8:11].tolist(), v[i, 11:14].tolist(), v[i, 14:17].tolist())
            assert (sp[i], lg[i]) == want, f"row {r}"
        assert (codec.link_seq.tolist(), codec.log_seq.tolist()) == ref.seqs()


@SETTINGS
@given(st.data())
def test_att_pos_mocap_frames_are_pymavlinks_on_the_chosen_stream(data):
    """GIVEN a random group, rows in any order, random poses and times (0 and up to 2^64 - 1), each
    frame bound for the vehicle or for the log at random (hypothesis)
    WHEN the ATT_POS_MOCAP frames are packed in one call
    THEN each is pymavlink's on the chosen stream, and both streams' sequence numbers
    advanced as pymavlink's did."""
    n, codec, ref = _codec_and_reference(data)
    for _ in range(data.draw(st.integers(1, 3), label="calls")):
        rows = data.draw(st.lists(st.integers(0, n - 1), max_size=2 * n), label="rows")
        k = len(rows)
        v = np.array(data.draw(st.lists(FIELD, min_size=7 * k, max_size=7 * k), label="fields"),
                     dtype=np.float64).reshape(k, 7)
        usec = data.draw(st.lists(st.one_of(st.integers(0, 2 ** 64 - 1), st.just(0)), min_size=k, max_size=k))
        to_vehicle = data.draw(st.lists(st.booleans(), min_size=k, max_size=k), label="to_vehicle")
        frames = codec.att_pos_mocap(rows, usec, v[:, 0:3], v[:, 3:7], to_vehicle)
        assert len(frames) == k
        for i, r in enumerate(rows):
            assert frames[i] == ref.mocap(r, usec[i], v[i, 0:3].tolist(), v[i, 3:7].tolist(), to_vehicle[i])
        assert (codec.link_seq.tolist(), codec.log_seq.tolist()) == ref.seqs()


def test_every_sequence_number_and_its_wrap():
    """GIVEN 256 rows whose link streams start at 0..255 and log streams at 255..0, so that every
    value is packed once on each stream and one row of each wraps 255 -> 0
    WHEN one control tick is packed for all rows, then row 7 alone 256 more times
    THEN every frame is pymavlink's, each header carries its row's sequence byte, every
    counter advanced by one mod 256, and row 7 is back where it was after going round."""
    sysids = [1 + i % 250 for i in range(256)]
    codec = bc.BatchCodec(sysids, log_component=191)
    codec.link_seq[:] = np.arange(256)
    codec.log_seq[:] = np.arange(256)[::-1]
    ref = Reference(sysids, 190, 191, range(256), range(255, -1, -1))
    rows = np.arange(256)
    q, w, z = np.tile([1.0, 0, 0, 0], (256, 1)), np.full((256, 3), 0.1), np.zeros((256, 3))
    sp, lg = codec.control(rows, 42, q, w, np.full(256, 0.5), z, z, z)
    for r in rows:
        assert (sp[r], lg[r]) == ref.control(r, 42, [1.0, 0, 0, 0], [0.1] * 3, 0.5, [0.0] * 3, [0.0] * 3, [0.0] * 3)
        assert sp[r][4] == r and lg[r][4] == 255 - r       # the seq byte of the header
    assert codec.link_seq.tolist() == [(s + 1) % 256 for s in range(256)]
    assert codec.log_seq.tolist() == [(s + 1) % 256 for s in range(255, -1, -1)]
    for _ in range(256):
        codec.control([7], 0, q[:1], w[:1], [0.5], z[:1], z[:1], z[:1])
    assert codec.link_seq[7] == 8 and codec.log_seq[7] == (255 - 7 + 1) % 256


def test_python_packers_share_the_sequence_numbers():
    """GIVEN a codec whose row 1 has sent two setpoints
    WHEN pymavlink packs a COMMAND_LONG on its link stream and a STATUSTEXT on its log stream,
    then the codec packs a tick, and Python writes row 0's link counter
    THEN each stream stays gap-free across the two packers (2, 3 on both), and the counter
    written from Python is the one C packs next (200, then 201)."""
    codec = bc.BatchCodec([3, 4])
    one = ([1.0, 0, 0, 0],), ([0.0] * 3,), [0.5], ([0.0] * 3,), ([0.0] * 3,), ([0.0] * 3,)
    codec.control([1], 0, *one)
    codec.control([1], 10, *one)
    arm = codec.pack_link(1, codec.mav_link.command_long_encode(4, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                                0, 1.0, 0, 0, 0, 0, 0, 0))
    text = codec.pack_log(1, codec.mav_log.statustext_encode(mavlink.MAV_SEVERITY_INFO, b"v4: armed"))
    sp, lg = codec.control([1], 20, *one)
    assert [arm[4], sp[0][4]] == [2, 3] and [text[4], lg[0][4]] == [2, 3]
    assert codec.link_seq.tolist() == [0, 4] and codec.log_seq.tolist() == [0, 4]
    codec.link_seq[0] = 200
    assert codec.control([0], 0, *one)[0][0][4] == 200 and codec.link_seq[0] == 201


def test_nan_and_out_of_range_floats():
    """GIVEN NaN in every float field (the caller guards it), then a finite value beyond float32
    WHEN packed
    THEN NaN passes through exactly as pymavlink packs it and decodes to NaN; the value beyond
    float32 becomes inf (where pymavlink's struct.pack raises OverflowError)."""
    codec = bc.BatchCodec([5])
    ref = Reference([5], 190, 190, [0], [0])
    nan_q = [math.nan, 0.0, -math.nan, 1.0]
    sp, lg = codec.control([0], 1, [nan_q], [[math.nan] * 3], [math.nan], [[math.nan] * 3], [[0.0] * 3], [[0.0] * 3])
    assert (sp[0], lg[0]) == ref.control(0, 1, nan_q, [math.nan] * 3, math.nan, [math.nan] * 3, [0.0] * 3, [0.0] * 3)
    m = mavlink.MAVLink(None).decode(bytearray(sp[0]))
    assert math.isnan(m.q[0]) and math.isnan(m.thrust)
    # a finite value beyond float32 becomes inf, where pymavlink raises OverflowError
    with pytest.raises(OverflowError):
        struct.pack("<f", 1e39)
    sp, _ = codec.control([0], 2, [[1e39, 0, 0, 0]], [[0.0] * 3], [0.5], [[0.0] * 3], [[0.0] * 3], [[0.0] * 3])
    assert mavlink.MAVLink(None).decode(bytearray(sp[0])).q[0] == math.inf


def test_float32_rounding_is_to_nearest_even():
    """GIVEN thrusts between two float32 neighbours, where truncation and rounding differ: past a
    tie, on a tie rounding down and up to even, negative, and into the smallest subnormal; the
    expected bits are written out, not taken from struct.pack, whose rounding follows the
    process's floating-point mode like the C conversion does
    WHEN packed in a SET_ATTITUDE_TARGET
    THEN the thrust field holds exactly the round-to-nearest-even bits."""
    cases = {1.0 + 2.0 ** -24 + 2.0 ** -40: 0x3F800001,     # past the tie: up
             1.0 + 2.0 ** -24: 0x3F800000,                  # the tie, to even: down
             1.0 + 3 * 2.0 ** -24: 0x3F800002,              # the tie, to even: up
             -(1.0 + 2.0 ** -24 + 2.0 ** -40): 0xBF800001,  # away from zero when negative too
             2.0 ** -150 + 2.0 ** -170: 0x00000001}         # into the smallest subnormal
    codec = bc.BatchCodec([1] * len(cases))
    k = len(cases)
    sp, _ = codec.control(range(k), 0, np.tile([1.0, 0, 0, 0], (k, 1)), np.zeros((k, 3)), list(cases),
                          np.zeros((k, 3)), np.zeros((k, 3)), np.zeros((k, 3)))
    thrust_at = 10 + 32                                     # header + the field's payload offset
    assert [struct.unpack_from("<I", f, thrust_at)[0] for f in sp] == list(cases.values())


def test_bad_rows_and_arguments_raise_and_pack_nothing():
    """GIVEN a codec of two rows
    WHEN it packs for row 2 or row -1, is built with system id 0, or packs a time of 2^32 ms,
    and packs an empty batch
    THEN IndexError, ValueError and OverflowError are raised with no sequence number advanced,
    and the empty batch packs nothing."""
    codec = bc.BatchCodec([1, 2])
    z = np.zeros((1, 3))
    with pytest.raises(IndexError):
        codec.control([2], 0, [[1.0, 0, 0, 0]], z, [0.0], z, z, z)
    with pytest.raises(IndexError):
        codec.att_pos_mocap([-1], [0], z, [[1.0, 0, 0, 0]])
    assert codec.link_seq.tolist() == [0, 0] and codec.log_seq.tolist() == [0, 0]
    with pytest.raises(ValueError):
        bc.BatchCodec([0])
    with pytest.raises(OverflowError):
        codec.control([0], 2 ** 32, [[1.0, 0, 0, 0]], z, [0.0], z, z, z)
    assert codec.control([], 0, np.zeros((0, 4)), *[np.zeros((0, 3))] * 5) == ([], [])


def test_missing_library_is_a_clear_error(monkeypatch, tmp_path):
    """GIVEN the codec library's path pointing where nothing is built
    WHEN a codec is made
    THEN CodecNotBuilt is raised, telling to run "make codec"."""
    monkeypatch.setattr(bc._library, "path", tmp_path / "libmscodec.so")   # not built: nothing there
    monkeypatch.setattr(bc._library, "_lib", None)
    with pytest.raises(bc.CodecNotBuilt, match="make codec"):
        bc.BatchCodec([1])


# ---- parsing ----

U8 = st.one_of(st.just(0), st.integers(0, 255))


@st.composite
def vehicle_stream(draw, sysid: int) -> bytes:
    """Bytes a vehicle might send: pymavlink's frames (truncated payloads, MAVLink 1, signed),
    frames of unknown ids, bad CRCs, corrupted bytes and garbage."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=draw(st.sampled_from([1, 1, 0, 200])))
    mav.seq = draw(SEQ)
    out = bytearray()
    for kind in draw(st.lists(st.sampled_from(["hb", "sys", "ack", "att", "v1", "signed", "signed_bad_crc",
                                               "unknown", "bad_crc", "corrupt", "garbage"]), max_size=10)):
        hb = mav.heartbeat_encode(draw(U8), draw(U8), draw(U8), draw(st.one_of(st.just(0), st.integers(0, 2 ** 32 - 1))),
                                  draw(U8), draw(U8))
        if kind in ("hb", "bad_crc", "corrupt"):
            f = bytearray(_pack(mav, hb))
            if kind == "bad_crc":
                f[-1] ^= draw(st.integers(1, 255))
            elif kind == "corrupt":                     # anything: STX, length, flags, id, payload
                f[draw(st.integers(0, len(f) - 1))] = draw(st.integers(0, 255))
        elif kind == "sys":
            f = _pack(mav, mav.sys_status_encode(*[draw(st.one_of(st.just(0), st.integers(0, 2 ** 31 - 1))) for _ in range(3)],
                                                 draw(st.integers(0, 1000)), draw(st.integers(0, 65535)),
                                                 draw(st.integers(-32768, 32767)), draw(st.integers(-128, 127)),
                                                 *[draw(st.integers(0, 65535)) for _ in range(6)]))
        elif kind == "ack":
            f = _pack(mav, mav.command_ack_encode(draw(st.integers(0, 65535)), draw(U8), draw(U8),
                                                  draw(st.integers(-2 ** 31, 2 ** 31 - 1)), draw(U8), draw(U8)))
        elif kind == "att":
            f = _pack(mav, mav.attitude_quaternion_encode(draw(st.integers(0, 2 ** 32 - 1)),
                                                          *[draw(st.floats(-2, 2)) for _ in range(7)]))
        elif kind == "v1":
            f = hb.pack(mav, force_mavlink1=True)
            mav.seq = (mav.seq + 1) % 256
        elif kind in ("signed", "signed_bad_crc"):
            mav.signing.secret_key = bytes(32)
            mav.signing.sign_outgoing = True
            f = bytearray(_pack(mav, hb))
            mav.signing.secret_key, mav.signing.sign_outgoing = None, False
            if kind == "signed_bad_crc":                # mavgen reports these twice
                f[-14] ^= draw(st.integers(1, 255))
        elif kind == "unknown":                        # a well-formed frame of an id common.xml lacks
            payload = draw(st.binary(min_size=1, max_size=40))
            msgid = draw(st.sampled_from([1000, 42424, 0xFFFFFF]))
            assert msgid not in mavlink.mavlink_map
            f = bytes([253, len(payload), 0, 0, mav.seq, sysid, 1]) + msgid.to_bytes(3, "little") + payload + b"\x12\x34"
            mav.seq = (mav.seq + 1) % 256
        else:
            f = draw(st.binary(max_size=24))
        out += f
    return bytes(out)


@st.composite
def group_traffic(draw):
    """(n, chunks): each vehicle's stream cut at random points, the pieces of all vehicles
    interleaved in a random order that keeps each vehicle's own order."""
    n = draw(st.integers(1, 5))
    pieces = []
    for r in range(n):
        s = draw(vehicle_stream(draw(st.integers(1, 250))))
        cuts = sorted(draw(st.lists(st.integers(0, len(s)), max_size=6)))
        bounds = [0] + cuts + [len(s)]
        pieces.append([s[a:b] for a, b in zip(bounds, bounds[1:])])
    order = draw(st.permutations([r for r in range(n) for _ in pieces[r]]))
    nxt = [0] * n
    chunks = []
    for r in order:
        chunks.append((r, pieces[r][nxt[r]]))
        nxt[r] += 1
    return n, chunks


FIELDS = {mavlink.MAVLINK_MSG_ID_HEARTBEAT: ("type", "autopilot", "base_mode", "custom_mode", "system_status"),
          mavlink.MAVLINK_MSG_ID_SYS_STATUS: ("battery_remaining", "voltage_battery"),
          mavlink.MAVLINK_MSG_ID_COMMAND_ACK: ("command", "result", "target_system", "target_component")}
ALL_FIELDS = sorted({f for fs in FIELDS.values() for f in fs})


def _ref_frame(row, m):
    msgid = m.get_msgId()
    fields = {f: getattr(m, f) for f in FIELDS.get(msgid, ())}
    return (row, msgid, m.get_seq(), m.get_srcSystem(), m.get_srcComponent(), bytes(m.get_msgbuf()),
            tuple(fields.get(f, 0) for f in ALL_FIELDS))


def _batch_frames(res: bc.RxFrames):
    raw = res.frames()
    return [(int(r["row"]), int(r["msgid"]), int(r["seq"]), int(r["sysid"]), int(r["compid"]), raw[i],
             tuple(int(r[f]) for f in ALL_FIELDS)) for i, r in enumerate(res.records)]


class PymavlinkGroup:
    """One robust pymavlink parser per row (bridge/mavlink/telemetry.py), with the batch parser's counters."""

    def __init__(self, n):
        self.n = n
        self.parsers = [self._new() for _ in range(n)]
        self.counts = np.zeros((n, len(bc.COUNTS)), np.int64)     # bc.COUNTS columns (unsigned: no bad signature)

    @staticmethod
    def _new():
        p = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        p.robust_parsing = True
        return p

    def feed(self, row, data, datagram=False):
        out = []
        for m in self.parsers[row].parse_buffer(data) or []:
            if isinstance(m, mavlink.MAVLink_unknown):
                self.counts[row, 2] += 1
            elif isinstance(m, mavlink.MAVLink_bad_data):
                if m.reason.startswith("invalid MAVLink CRC"):
                    self.counts[row, 1] += 1
                else:                                 # "Bad prefix", "invalid incompat_flags"
                    self.counts[row, 3] += len(m.data)
            else:
                self.counts[row, 0] += 1
                out.append(_ref_frame(row, m))
        if datagram:                                   # the datagram's partial frame is lost
            self.counts[row, 3] += self.parsers[row].buf_len()
            self.parsers[row] = self._new()
        return out

    def pending(self, row):
        return self.parsers[row].buf_len()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(group_traffic(), st.integers(1, 4))
def test_parse_equals_pymavlink_on_a_byte_stream(traffic, calls):
    """GIVEN a group's random traffic (pymavlink frames truncated, MAVLink 1, signed, corrupt,
    garbage; each vehicle's stream cut at random points and the pieces interleaved), fed in 1..4
    batch calls so a frame may span calls (hypothesis)
    WHEN each call is parsed as a byte stream and the same chunks fed to one robust pymavlink
    parser per row
    THEN the same frames come out in the same order, byte for byte, with the same fields, and
    the same counters, counting as bad what pymavlink still holds in a frame it will drop for
    its incompat_flags (the batch parser counts it at once)."""
    n, chunks = traffic
    parser, ref = bc.TelemetryParser(n), PymavlinkGroup(n)
    got, want = [], []
    cut = np.linspace(0, len(chunks), calls + 1).astype(int)
    for a, b in zip(cut, cut[1:]):
        got += _batch_frames(parser.parse(chunks[a:b]))
        want += [f for r, d in chunks[a:b] for f in ref.feed(r, d)]
    assert got == want
    held = np.array([parser.pending(r) for r in range(n)])
    ref_held = np.array([ref.pending(r) for r in range(n)])
    assert parser.counts[:, :3].tolist() == ref.counts[:, :3].tolist()
    assert (parser.bad_bytes + held).tolist() == (ref.counts[:, 3] + ref_held).tolist()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(group_traffic())
def test_parse_of_datagrams_equals_a_new_pymavlink_parser_per_datagram(traffic):
    """GIVEN the same random group traffic, each chunk a whole datagram (hypothesis)
    WHEN parsed with datagrams=True
    THEN the frames and counters equal those of a new pymavlink parser per datagram, and
    nothing is left pending."""
    n, chunks = traffic
    parser, ref = bc.TelemetryParser(n), PymavlinkGroup(n)
    got = _batch_frames(parser.parse(chunks, datagrams=True))
    want = [f for r, d in chunks for f in ref.feed(r, d, datagram=True)]
    assert got == want
    assert parser.counts.tolist() == ref.counts.tolist()
    assert all(parser.pending(r) == 0 for r in range(n))


def _vehicle(sysid, seq=0):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.seq = seq
    return mav


def test_decoded_fields_of_truncated_frames():
    """GIVEN frames whose trailing zero fields MAVLink 2 drops (SYS_STATUS' extensions and more; a
    HEARTBEAT of all zeros keeps one payload byte), sequence numbers from 250
    WHEN parsed
    THEN the parser zero-fills: the message ids, sequences, ids and every decoded field
    (heartbeat, battery, command ack) are the ones packed, and the frames come back whole."""
    mav = _vehicle(9, 250)
    frames = [_pack(mav, mav.heartbeat_encode(0, 0, 0, 0, 0, 0)),
              _pack(mav, mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                                              mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 2, mavlink.MAV_STATE_ACTIVE)),
              _pack(mav, mav.sys_status_encode(0, 0, 0, 0, 3700, -1, 87, 0, 0, 0, 0, 0, 0)),
              _pack(mav, mav.command_ack_encode(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_ACCEPTED,
                                                0, 0, 255, 190)),
              _pack(mav, mav.command_ack_encode(400, 0, 0, 0, 0, 0))]
    assert [len(f) for f in frames] == [13, 21, 12 + 31, 12 + 10, 12 + 2]   # payloads trimmed
    res = bc.TelemetryParser(1).parse([(0, b"".join(frames))])
    r = res.records
    assert r["msgid"].tolist() == [0, 0, 1, 77, 77] and r["seq"].tolist() == [250, 251, 252, 253, 254]
    assert (r["sysid"] == 9).all() and (r["compid"] == 1).all() and (r["row"] == 0).all()
    assert [r[f][0] for f in ("type", "autopilot", "base_mode", "custom_mode", "system_status")] == [0] * 5
    assert [r[f][1] for f in ("type", "autopilot", "base_mode", "custom_mode", "system_status")] == \
        [mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 2,
         mavlink.MAV_STATE_ACTIVE]
    assert (r["battery_remaining"][2], r["voltage_battery"][2]) == (87, 3700)
    assert [r[f][3] for f in ("command", "result", "target_system", "target_component")] == \
        [mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_ACCEPTED, 255, 190]
    assert (r["command"][4], r["result"][4]) == (400, 0)
    assert res.frames() == frames and res.frame(3) == frames[3]


def test_bad_crc_and_garbage_are_counted_and_dropped_alone():
    """GIVEN garbage, a frame with one payload bit flipped (only the CRC notices), a good frame, a
    frame of an unknown id, a good frame
    WHEN fed byte by byte to row 1 of two
    THEN the two good frames come out, each bad thing is counted in its own column (frames,
    bad CRC, unknown, bad bytes = the garbage), and row 0 counts nothing."""
    mav = _vehicle(3)
    good = [_pack(mav, mav.heartbeat_encode(2, 3, 4, 5, 6)) for _ in range(3)]
    bad = bytearray(good[1])
    bad[12] ^= 0x01                                          # a payload bit: only the CRC notices
    unknown = bytes([253, 2, 0, 0, 9, 3, 1, 0xE8, 0x03, 0x00, 7, 7, 0, 0])
    stream = b"\x00\x01garbage" + bytes(bad) + good[0] + unknown + good[2]
    p = bc.TelemetryParser(2)
    res = p.parse([(1, stream[i:i + 1]) for i in range(len(stream))])
    assert res.frames() == [good[0], good[2]]
    assert p.counts[1].tolist() == [2, 1, 1, len(b"\x00\x01garbage"), 0]
    assert p.counts[0].tolist() == [0, 0, 0, 0, 0]


def test_a_signed_frame_with_a_bad_crc_counts_once():
    """GIVEN a signed HEARTBEAT (accepted when whole, signature unchecked), then the same frame
    with its CRC's high byte wrong (mavgen's parser returns BAD_CRC at the CRC and again after
    the 13 signature bytes), split across two calls, then a good frame
    WHEN parsed
    THEN one bad CRC is counted, no bad bytes, and the good frame comes out."""
    mav = _vehicle(8)
    mav.signing.secret_key, mav.signing.sign_outgoing = bytes(32), True
    signed = bytearray(_pack(mav, mav.heartbeat_encode(2, 3, 4, 5, 6)))
    mav.signing.secret_key, mav.signing.sign_outgoing = None, False
    good = _pack(mav, mav.heartbeat_encode(2, 3, 4, 5, 6))
    p = bc.TelemetryParser(1)
    assert p.parse([(0, bytes(signed))]).frames() == [bytes(signed)]   # valid: accepted, signature unchecked
    signed[-14] ^= 0xFF                                      # the CRC's high byte
    res = p.parse([(0, bytes(signed[:-1])), (0, signed[-1:] + good)])
    assert p.bad_crc[0] == 1 and res.frames() == [good] and p.bad_bytes[0] == 0


def _announces_255():
    """A MAVLink 2 header announcing a 255-byte payload, of a known id, then nothing."""
    return bytes([253, 255, 0, 0, 0, 4, 1, 0, 0, 0]) + b"\x01\x02"


def test_a_255_byte_header_swallows_the_next_frames_of_a_byte_stream():
    """GIVEN a datagram that ends 12 bytes into a frame announcing 255 payload bytes, then 30
    datagrams of one HEARTBEAT each (21 bytes)
    WHEN parsed as a byte stream
    THEN, as pymavlink does, the broken frame takes 267 bytes: the 12 it has and the next 255,
    all of the first 12 heartbeats and 3 bytes of the 13th (12 * 21 + 3 = 255) as payload, then
    fails its CRC; scanning resumes inside the 13th, which is lost too: one bad CRC, 17 frames
    from the 14th on, 18 bad bytes."""
    mav = _vehicle(4)
    frames = [_pack(mav, mav.heartbeat_encode(2, 3, 4, k, 6)) for k in range(30)]
    chunks = [(0, _announces_255())] + [(0, f) for f in frames]
    p, ref = bc.TelemetryParser(1), PymavlinkGroup(1)
    got = _batch_frames(p.parse(chunks))
    # THEN, as pymavlink does, the broken frame takes 267 bytes: the 12 it has and the
    # next 255, all of the first 12 heartbeats and 3 bytes of the 13th (12 * 21 + 3 = 255)
    # as payload, then fails its CRC; scanning resumes inside the 13th, which is lost too
    assert got == [f for r, d in chunks for f in ref.feed(r, d)]
    assert p.bad_crc[0] == 1 and len(got) == 30 - 13
    assert [rec[1] for rec in got] == [0] * 17 and got[0][5] == frames[13]
    assert p.bad_bytes[0] == 21 - 3


@pytest.mark.parametrize("recover", ["datagrams", "reset"])
def test_a_255_byte_header_loses_only_its_datagram(recover):
    """GIVEN the same broken header followed by 30 heartbeats, recovered either by parsing whole
    datagrams (datagrams=True) or by the caller resetting the row after the broken datagram
    WHEN parsed
    THEN every later frame is found with no bad CRC; the broken datagram's 12 bytes are counted
    as bad in datagram mode, and nothing is counted after a reset."""
    mav = _vehicle(4)
    frames = [_pack(mav, mav.heartbeat_encode(2, 3, 4, k, 6)) for k in range(30)]
    p = bc.TelemetryParser(2)
    if recover == "datagrams":
        res = p.parse([(1, _announces_255())] + [(1, f) for f in frames], datagrams=True)
    else:
        first = p.parse([(1, _announces_255())])
        assert len(first) == 0 and p.pending(1) == 12
        p.reset(1)
        res = p.parse([(1, f) for f in frames])
    assert res.frames() == frames
    assert p.bad_crc[1] == 0
    assert p.bad_bytes[1] == (12 if recover == "datagrams" else 0)   # reset(row) counts nothing


def test_unknown_incompat_flags_drop_the_whole_announced_frame_as_pymavlink_does():
    """GIVEN a frame whose incompat_flags has a bit MAVLink 2 does not define, whose payload holds
    a valid HEARTBEAT (mavgen alone would find the inner one), then a valid HEARTBEAT
    WHEN parsed
    THEN the result is pymavlink's: only the second heartbeat, the whole announced frame
    counted as bad bytes."""
    mav = _vehicle(6)
    inner = _pack(mav, mav.heartbeat_encode(1, 1, 1, 1, 1))
    outer = bytes([253, len(inner), 0x02, 0, 0, 6, 1, 0, 0, 0]) + inner + b"\x00\x00"
    after = _pack(mav, mav.heartbeat_encode(2, 2, 2, 2, 2))
    p, ref = bc.TelemetryParser(1), PymavlinkGroup(1)
    got = _batch_frames(p.parse([(0, outer + after)]))
    assert got == ref.feed(0, outer + after)
    assert [g[5] for g in got] == [after] and p.bad_bytes[0] == len(outer)


def test_parse_rejects_unknown_rows_without_consuming():
    """GIVEN a parser of two rows
    WHEN a batch names row 2 after a valid chunk for row 0, and empty batches are parsed
    THEN IndexError is raised before anything is consumed or counted, and empty input gives
    no records."""
    p = bc.TelemetryParser(2)
    mav = _vehicle(1)
    f = _pack(mav, mav.heartbeat_encode(1, 1, 1, 1, 1))
    with pytest.raises(IndexError):
        p.parse([(0, f[:5]), (2, f)])
    assert p.pending(0) == 0 and p.counts.sum() == 0
    assert len(p.parse([])) == 0 and len(p.parse([(0, b"")])) == 0


# ---- C ----

CC = shutil.which("cc") or shutil.which("gcc")


def test_header_is_pedantic_c99_on_its_own(tmp_path):
    """GIVEN a C file that only includes batch_codec.h (which has no mavgen types)
    WHEN it is compiled with -std=c99 -Wall -Wextra -Werror -pedantic, without -isystem
    THEN it compiles without a warning."""
    src = tmp_path / "use.c"
    src.write_text('#include "batch_codec.h"\nint main(void) { msc_tx_t t; (void)t; return (int)msc_parser_size(0) * 0; }\n')
    subprocess.run([CC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-fsyntax-only",
                    f"-I{ROOT / 'bridge' / 'mavlink' / 'codec'}", str(src)], check=True, capture_output=True, text=True)


def test_codec_source_compiles_without_warnings():
    """GIVEN the compiler and mavgen's headers from ``make setup`` (missing, this fails)
    WHEN batch_codec.c is compiled with -std=c99 -Wall -Wextra -Werror -pedantic
    THEN it compiles without a warning."""
    mav = ROOT / "firmware_c" / "build" / "mavlink"
    assert CC is not None and (mav / "common" / "mavlink.h").exists(), "run `make setup`"
    subprocess.run([CC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-fsyntax-only",
                    "-isystem", str(mav), str(ROOT / "bridge" / "mavlink" / "codec" / "batch_codec.c")],
                   check=True, capture_output=True, text=True)
