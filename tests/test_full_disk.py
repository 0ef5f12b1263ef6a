"""A flight log on a disk that fills in flight (issue 23 #7): the tlogs stop where the disk is
full, the manifest is still finished with its summary (bridge/logs/writer.py reserves its
blocks at open, ``manifest.json.reserve``, and writes the final manifest into them).

The disk is a real tmpfs of a few hundred kB mounted for the test (root only; skipped
otherwise), so the kernel refuses the writes with ENOSPC as a full disk does.  The file size
limit variant (RLIMIT_FSIZE, EFBIG) is tests/test_failsafes.py's
``test_a_full_disk_stops_the_logging_with_an_event_not_the_flight``.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from microswarm.bridge.logs.writer import RESERVE, FlightLog
from microswarm.errors import ConfigError

from tlogs import read_tlog

EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")
DISK = 384 << 10          # [bytes] the tmpfs: less than 2 vehicles log in 4 s of hover (~480 kB)


@pytest.fixture
def small_disk(tmp_path):
    """A tmpfs of DISK bytes at tmp_path/disk, unmounted at the end."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    where = tmp_path / "disk"
    where.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK}", "tmpfs", str(where)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    try:
        yield where
    finally:
        if subprocess.run(["umount", str(where)]).returncode != 0:
            subprocess.run(["umount", "-l", str(where)])


def fill(disk, leave: int) -> None:
    """Fill the disk up to ``leave`` bytes free (a filler file, written until ENOSPC)."""
    st = os.statvfs(disk)
    free = st.f_bavail * st.f_frsize
    with open(disk / "filler", "wb") as f:
        f.write(bytes(max(free - leave, 0)))
    assert os.statvfs(disk).f_bavail * st.f_frsize <= leave + st.f_frsize


@pytest.mark.flight
@pytest.mark.parametrize("nodes", ["inline", "process"])
def test_a_disk_that_fills_in_flight_still_gets_the_whole_manifest(small_disk, nodes):
    """GIVEN `microswarm fly --sim 2 --fast` (4 s of hover, ~240 kB of tlog per vehicle) logging
    to a 384 kB tmpfs, nodes inline and in a worker process
    WHEN the tlogs fill the disk in flight (ENOSPC)
    THEN the flight goes on and both vehicles land disarmed; manifest.json parses as JSON and
    is the final one: `ended_at`, its summary (vehicles, the event "logging stopped, the flight
    goes on") and `log_incomplete` naming "No space left on device"; no reserve or temporary
    file is left; each tlog is cut at the full disk and reads back; the exit status is 1 with
    the one line saying the log is incomplete, no traceback.  Before, the final manifest did not
    fit and the first one (no `ended_at`, no summary) was all that was left."""
    log = small_disk / "log"
    res = subprocess.run([EXE, "fly", "--sim", "2", "--scenario", "hover", "--duration", "4", "--fast",
                          "--headless", "--nodes", nodes, "--log", str(log)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    assert f"the flight log in {log} is incomplete" in res.stderr, res.stderr
    manifest = json.loads((log / "manifest.json").read_text())
    assert "ended_at" in manifest and "No space left on device" in manifest["log_incomplete"]
    summary = manifest["summary"]
    assert sorted(summary["vehicles"]) == ["1", "2"]
    assert all(v["state"] == "disarmed" for v in summary["vehicles"].values()), summary["events"]
    assert [e for e in summary["events"] if "logging stopped, the flight goes on" in e["text"]]
    if nodes == "process":       # the worker's own tlogs' error, by worker
        assert any("No space left on device" in why for why in summary["log_incomplete"].values())
    assert sorted(p.name for p in log.iterdir()) == ["manifest.json", "vehicle-1.tlog", "vehicle-2.tlog"]
    for sysid in (1, 2):
        path = log / f"vehicle-{sysid}.tlog"
        assert 50_000 < path.stat().st_size < 240_000       # cut by the full disk, not empty
        assert read_tlog(path)


def _events(n: int) -> list[dict]:
    return [{"t": round(0.01 * k, 2), "source": f"vehicle {1 + k % 4}", "text": f"event {k}: " + "x" * 80}
            for k in range(n)]


def test_a_summary_larger_than_the_reserve_is_cut_to_fit_a_full_disk(small_disk):
    """GIVEN a FlightLog of 4 vehicles opened on the tmpfs, which a filler file then fills to
    the last 4 kB, closed with a summary of 20,000 events (~2 MB, far past the reserve)
    WHEN the final manifest is written
    THEN manifest.json parses and holds `ended_at`, the summary's vehicles, the first and the
    last events in order (as many as the reserve holds, more than 100), `events_omitted`
    counting the rest, and `log_incomplete` saying how many events were left out (also what
    the log reports as incomplete); it is no larger than the reserve and no reserve file is left."""
    log = FlightLog(small_disk / "log", {"config": {}, "airframe": {}, "vehicles": [{"sysid": s} for s in range(1, 5)]},
                    [1, 2, 3, 4])
    reserved = (small_disk / "log" / RESERVE).stat().st_size
    assert reserved == log.reserved > 64 << 10
    fill(small_disk, 4096)
    events = _events(20_000)
    log.close({"vehicles": {str(s): {"state": "disarmed"} for s in range(1, 5)}, "events": events})
    path = small_disk / "log" / "manifest.json"
    manifest = json.loads(path.read_text())
    assert path.stat().st_size <= reserved and not (small_disk / "log" / RESERVE).exists()
    assert "ended_at" in manifest and set(manifest["summary"]["vehicles"]) == {"1", "2", "3", "4"}
    kept = manifest["summary"]["events"]
    omitted = manifest["summary"]["events_omitted"]
    assert len(kept) > 100 and len(kept) + omitted == len(events)
    half = len(kept) // 2
    assert kept[:half] == events[:half] and kept[-half:] == events[-half:]
    assert f"manifest: {omitted} of {len(events)} events left out (no space)" in manifest["log_incomplete"]
    assert log.incomplete == manifest["log_incomplete"]       # what `fly` reports, exiting 1


def test_a_summary_that_fits_the_reserve_is_written_whole_on_a_full_disk(small_disk):
    """GIVEN a FlightLog of 4 vehicles on the tmpfs filled to the last 4 kB after it opened
    WHEN it is closed with a summary of 50 events (well inside the reserve)
    THEN manifest.json is the whole final manifest, as indented JSON: every event, no
    `events_omitted`, no `log_incomplete` (nothing of the log was lost)."""
    log = FlightLog(small_disk / "log", {"config": {}, "airframe": {}, "vehicles": [{"sysid": s} for s in range(1, 5)]},
                    [1, 2, 3, 4])
    fill(small_disk, 4096)
    summary = {"vehicles": {str(s): {"state": "disarmed"} for s in range(1, 5)}, "events": _events(50)}
    log.close(summary)
    text = (small_disk / "log" / "manifest.json").read_text()
    manifest = json.loads(text)
    assert manifest["summary"] == summary and "log_incomplete" not in manifest
    assert text.startswith("{\n")
    assert log.incomplete is None and log.write_error is None


def test_a_disk_without_room_for_the_reserve_is_refused_before_the_flight(small_disk):
    """GIVEN the tmpfs filled to its last 32 kB (room for the first manifest, ~10 kB, not for
    the reserve of its final one)
    WHEN `microswarm fly --sim 2 --fast --log` is started there
    THEN it exits 2 before flying with one line naming the log directory, --log and "No space
    left on device", no traceback, and leaves no reserve file."""
    fill(small_disk, 32 << 10)
    log = small_disk / "log"
    res = subprocess.run([EXE, "fly", "--sim", "2", "--duration", "1", "--fast", "--headless", "--log", str(log)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert str(log) in res.stderr and "--log" in res.stderr and "No space left on device" in res.stderr
    assert not (log / RESERVE).exists() and not (log / "manifest.json").exists()
    with pytest.raises(ConfigError):
        FlightLog(small_disk / "log2", {"config": {}, "airframe": {}, "vehicles": []}, [])
