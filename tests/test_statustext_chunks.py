"""Events whole in the tlogs (issue 27 #5): a bridge event longer than one STATUSTEXT goes to
the vehicle's tlog as chunks of one id, as MAVLink 2 defines (STATUSTEXT.id, chunk_seq), and
the log reader joins them (bridge/mavlink/boundary.py GroupCodec.statustext,
bridge/logs/reader.py statustexts).  pymavlink's own parser reads the tlog: it does not join
chunks, so the test joins them by the rule of the message definition."""
import numpy as np
import pytest

from tlogs import read_tlog
from microswarm.bridge.logs.reader import read_vehicle, statustexts
from microswarm.bridge.logs.writer import FlightLog
from microswarm.bridge.mavlink.boundary import GroupCodec

# lengths around the chunk size with the 4-byte prefix "v7: ": 46 -> 50 bytes, one frame;
# 47 -> 51, two chunks; 96 -> 100, two full chunks and an empty one that ends the text; a
# two-byte character across the first boundary; 1200 -> cut at 20 chunks (999 bytes)
TEXTS = ["short", "x" * 46, "y" * 47, "z" * 96, "a" * 45 + "é" + "b" * 30,
         "landing: mocap of vehicle 7 lost for 0.50 s, the fence's 0.30 m margin crossed at (1.20, -0.40, 0.95)",
         "w" * 1200]


def _joined(frames):
    """Texts of pymavlink STATUSTEXT messages by the rule of common.xml: id 0 alone, else the
    chunks of one id in chunk_seq order up to one shorter than 50 bytes."""
    out, parts = [], {}
    for m in frames:
        # the text's bytes from the frame (pymavlink decodes each chunk alone: a character cut
        # in two by a chunk boundary comes out as two replacement characters)
        buf = m.get_msgbuf()
        payload = bytes(buf[10:10 + buf[1]]).ljust(54, b"\0")   # severity, text[50], id, chunk_seq
        text = payload[1:51].split(b"\0", 1)[0]
        assert text.decode("utf-8", "replace").startswith(m.text[:10].rstrip("\ufffd")) or m.chunk_seq
        if m.id == 0:
            out.append(text)
            continue
        parts.setdefault(m.id, []).append((m.chunk_seq, text))
        if len(text) < 50:
            out.append(b"".join(t for _, t in sorted(parts.pop(m.id))))
    return out, parts


def test_long_events_are_chunked_in_the_tlog_and_read_back_whole(tmp_path):
    """GIVEN a group codec for vehicle 7 and a flight log, and events of 5 to 1200 characters
    WHEN each event's STATUSTEXT frames are recorded, one tlog record each, and the log closed
    THEN pymavlink reads every frame (good CRC, the log stream's sequence numbers gapless);
    an event of up to 50 bytes with its prefix is one frame of id 0, a longer one chunks of
    one id (not 0, each event its own) with chunk_seq 0, 1, ..., every chunk 50 bytes but the
    last, which is shorter (empty after a full one); joined, the chunks are the prefix and the
    text, cut at 20 chunks (999 bytes, the last chunk short); microswarm's reader gives the
    same texts, whole."""
    codec = GroupCodec([7])
    log = FlightLog(tmp_path, None, [7])
    t0 = 1.7e9
    counts = []
    for k, text in enumerate(TEXTS):
        frames = codec.statustext(0, text)
        counts.append(len(frames))
        for f in frames:
            log.record(7, t0 + 0.1 * k, f)
    log.close()
    assert counts == [1, 1, 2, 3, 2, 3, 20]
    msgs = read_tlog(tmp_path / "vehicle-7.tlog", ("STATUSTEXT",))
    assert len(msgs) == sum(counts)
    seqs = [m.get_seq() for m in msgs]
    assert seqs == [(seqs[0] + k) % 256 for k in range(len(seqs))]
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in msgs} == {(255, GroupCodec.LOG_COMPONENT)}
    ids = [m.id for m in msgs]
    assert ids[:2] == [0, 0] and len({i for i in ids if i}) == 5
    for i in {i for i in ids if i}:
        chunks = [m for m in msgs if m.id == i]
        assert [m.chunk_seq for m in chunks] == list(range(len(chunks)))
    joined, left = _joined(msgs)
    want = [(f"v7: {t}".encode())[:999] for t in TEXTS]
    assert joined == want and not left
    v = read_vehicle(tmp_path / "vehicle-7.tlog", 7, "g1")
    assert [text for _, text in v.events] == [w.decode()[4:] for w in want]
    assert [t for t, _ in v.events] == pytest.approx([t0 + 0.1 * k for k in range(len(TEXTS))])


def test_a_text_whose_last_chunk_is_missing_is_kept_and_marked():
    """GIVEN the payloads of a chunked text whose last chunk never came (a log cut there),
    then a one-frame text
    WHEN the reader joins them
    THEN both are read, in time order: the cut one with " [...]" after what came, stamped
    with its first chunk's time."""
    dt = np.dtype([("severity", "u1"), ("text", "S50"), ("id", "<u2"), ("chunk_seq", "u1")])
    m = np.array([(4, b"a" * 50, 9, 0), (4, b"b" * 50, 9, 1), (4, b"done", 0, 0)], dt)
    assert statustexts(np.array([1.0, 1.1, 2.0]), m) == [(1.0, "a" * 50 + "b" * 50 + " [...]"), (2.0, "done")]


@pytest.mark.flight
def test_a_flight_logs_its_long_event_whole(tmp_path):
    """GIVEN one loopback vehicle whose pack starts at 5 % (sim.battery), below the 10 % at
    which the daemon lands it
    WHEN it flies (``fly --sim 1 --fast --log``)
    THEN the event "battery low: 5 % left (at or below 10 %), landing" (53 bytes with its
    "v1: " prefix) is in the tlog as two STATUSTEXT chunks of one id, chunk_seq 0 and 1, read
    by pymavlink, and whole in the flight log reader's events (was: cut after "land")."""
    from microswarm.bridge.logs.reader import read_log
    from microswarm.cli import main
    cfg = tmp_path / "battery.toml"
    cfg.write_text("[sim]\nbattery = true\nbattery_charge = 0.05\n")
    log = tmp_path / "log"
    assert main(["fly", str(cfg), "--sim", "1", "--duration", "4", "--fast", "--headless", "--log", str(log)]) == 1
    text = "battery low: 5 % left (at or below 10 %), landing"
    msgs = [m for m in read_tlog(log / "vehicle-1.tlog", ("STATUSTEXT",)) if m.id != 0]
    assert [m.chunk_seq for m in msgs] == [0, 1] and len({m.id for m in msgs}) == 1
    assert "".join(m.text for m in msgs) == f"v1: {text}"
    assert text in [t for _, t in read_log(log).vehicles[1].events]


def test_ground_stations_get_the_same_chunks_as_the_tlogs():
    """GIVEN the ground-station codec (bridge/mavlink/gcs.py) for vehicle 7
    WHEN events of 5 to 1200 bytes go out as STATUSTEXT, parsed back by pymavlink
    THEN each is as many frames as the tlog's chunking gives (at most 20: a 1000-byte text
    once made a 21st, empty chunk) and, joined by common.xml's rule, the text cut at 999 bytes."""
    from pymavlink.dialects.v20 import common as mavlink
    from microswarm.bridge.mavlink.gcs import GcsCodec
    gcs = GcsCodec([7])
    texts = ["short", "x" * 50, "y" * 51, "z" * 100, "q" * 1000, "w" * 1200]
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    counts, frames = [], []
    for text in texts:
        got = parser.parse_buffer(gcs.statustext(7, text)) or []
        assert all(m.get_type() == "STATUSTEXT" for m in got)
        counts.append(len(got))
        frames += got
    assert counts == [1, 1, 2, 3, 20, 20]
    joined, left = _joined(frames)
    assert joined == [t.encode()[:999] for t in texts] and not left
