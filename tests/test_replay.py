"""``microswarm replay --headless`` of whole, truncated and corrupted logs."""
import argparse
import shutil

import numpy as np
import pytest

from microswarm.bridge.logs import replay
from microswarm.bridge.logs.reader import find_records, read_log
from microswarm.cli import main

pytestmark = pytest.mark.flight     # every test reads the module's loopback flight (fly --fast)


def run_replay(log, capsys):
    parser = argparse.ArgumentParser()
    replay.add_parser(parser.add_subparsers(dest="command"))
    rc = replay.run(parser.parse_args(["replay", str(log), "--headless"]))
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    log = tmp_path_factory.mktemp("replay") / "log"
    assert main(["fly", "--sim", "3", "--duration", "2", "--headless", "--fast", "--log", str(log)]) == 0
    return log


def test_headless_replay_of_a_whole_log(flight, capsys):
    """GIVEN the log of a 2 s hover of 3 vehicles flown with `microswarm fly --fast`
    WHEN it is replayed headless, and its snapshot at 5 s of flight time is taken
    THEN replay exits 0 without errors and prints the flight (3 vehicles in 1 group, disarmed,
    0 lost); mid-flight every vehicle is flying, at 95-105 Hz of setpoints, within 5 cm of its
    reference, with its link up, and the group has a formation error."""
    rc, out, err = run_replay(flight, capsys)
    assert rc == 0 and err == ""
    assert "microswarm replay log" in out and "disarmed" in out
    assert "flight of 3 vehicles in 1 group," in out and "0 lost" in out
    # the snapshots mid-flight show what the operator saw: flying, about 100 Hz of setpoints
    r = replay.Replay(read_log(flight))
    mid = r.snapshot(int(np.searchsorted(r.times, 5.0)))
    assert {v.state for v in mid.vehicles} == {"flying"}
    assert all(95 <= v.setpoint_hz <= 105 and v.error_m < 0.05 and not v.link_lost for v in mid.vehicles)
    assert mid.groups[0].formation_error_m is not None


def test_replay_of_a_log_truncated_at_a_random_byte(flight, tmp_path, capsys):
    """GIVEN a copy of that log whose vehicle-2.tlog is cut at a random byte inside a record (a
    killed daemon)
    WHEN it is replayed headless
    THEN it completes (exit 0), saying in stderr and in its output at which byte the file was cut
    and where the last whole record starts, and every whole record before the cut was read."""
    log = tmp_path / "log"
    shutil.copytree(flight, log)
    path = log / "vehicle-2.tlog"
    data = path.read_bytes()
    starts, _, _ = find_records(data)
    cut = int(np.random.default_rng(11).integers(len(data) // 3, len(data) - 1))
    if cut in set(starts.tolist()):
        cut += 1                                   # inside a record, not on a boundary
    path.write_bytes(data[:cut])
    rc, out, err = run_replay(log, capsys)
    assert rc == 0
    whole = int(starts[starts < cut][-1])
    assert f"vehicle-2.tlog: cut at byte {whole} of {cut}, inside a record" in err
    assert "at flight time" in err and "log problem: vehicle-2.tlog: cut" in out
    # every whole record before the cut was read (the cut one is not)
    assert read_log(log).vehicles[2].records == int((starts < cut).sum()) - 1


@pytest.mark.parametrize("where", ["payload", "length"])
def test_replay_of_a_log_with_a_corrupted_frame(flight, tmp_path, capsys, where):
    """GIVEN a copy of that log with one byte of one frame of vehicle-1.tlog flipped: in its payload
    (the CRC catches it) or in its length byte (the next record boundary is lost and must be
    found again)
    WHEN it is replayed headless
    THEN it completes (exit 0) and names one corrupt frame skipped, and at most that one frame is
    lost."""
    log = tmp_path / "log"
    shutil.copytree(flight, log)
    path = log / "vehicle-1.tlog"
    data = bytearray(path.read_bytes())
    starts, _, _ = find_records(bytes(data))
    k = len(starts) // 2
    offset = int(starts[k]) + (8 + 10 + 1 if where == "payload" else 9)
    data[offset] ^= 0x5A
    path.write_bytes(bytes(data))
    rc, out, err = run_replay(log, capsys)
    assert rc == 0
    assert "vehicle-1.tlog: 1 corrupt frame(s) skipped (bad CRC or length)" in err
    # only the damaged frame is lost
    assert read_log(log).vehicles[1].records >= len(starts) - 1


def test_missing_manifest_and_newer_format(flight, tmp_path, capsys):
    """GIVEN a copy of that log without its manifest, then with a manifest of format 2
    WHEN each is replayed headless
    THEN the first completes (exit 0), naming the missing manifest, and still shows the flight of 3
    vehicles; the second is refused with exit 2 as newer than this reader."""
    log = tmp_path / "log"
    shutil.copytree(flight, log)
    (log / "manifest.json").unlink()
    rc, out, err = run_replay(log, capsys)
    assert rc == 0 and "manifest.json: missing" in err and "flight of 3 vehicles" in out
    (log / "manifest.json").write_text('{"format": 2}')
    rc, out, err = run_replay(log, capsys)
    assert rc == 2 and "newer than this reader" in err
