"""``microswarm report LOGDIR --out DIR`` writes the report or fails with one line (issue 23 #7).

Exit 2 for a usage error (LOGDIR holds no log, --out is a file or on a read-only disk), 1 for
a failure at run time (no tlog holds a record, the disk fills while writing); never a
traceback, and never a half-written report: the files are written into a directory of their
own inside --out and moved in when all are whole (bridge/logs/report.py).  The disks are real
tmpfs mounts (root only; those tests are skipped otherwise).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from microswarm.cli import main

EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")
PLOTS = {"trajectories.png", "formation_errors.png", "hover_std.png", "setpoint_rate.png", "latency.png"}


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory):
    """The log of a 1 s hover of 2 vehicles (`microswarm fly --fast`)."""
    log = tmp_path_factory.mktemp("flight") / "log"
    assert main(["fly", "--sim", "2", "--duration", "1", "--headless", "--fast", "--log", str(log)]) == 0
    return log


def report(*argv) -> subprocess.CompletedProcess:
    return subprocess.run([EXE, "report", *map(str, argv)], capture_output=True, text=True, timeout=120)


def one_line(res: subprocess.CompletedProcess) -> str:
    """The single stderr line of a failed report (no traceback, no warnings)."""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0].startswith("microswarm report: "), lines
    return lines[0]


@pytest.fixture
def tmpfs(tmp_path):
    """mount(size, options) -> a tmpfs at a new directory under tmp_path; all unmounted at the end."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mounted = []

    def mount(size: int, options: str = "") -> "os.PathLike":
        where = tmp_path / f"disk{len(mounted)}"
        where.mkdir()
        res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}{options}", "tmpfs", str(where)],
                             capture_output=True, text=True)
        if res.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
        mounted.append(where)
        return where
    yield mount
    for where in mounted:
        if subprocess.run(["umount", str(where)]).returncode != 0:
            subprocess.run(["umount", "-l", str(where)])


def test_a_directory_without_a_log_is_a_usage_error(tmp_path):
    """GIVEN an empty directory (no manifest.json, no vehicle-*.tlog)
    WHEN `microswarm report DIR --out OUT` runs
    THEN it exits 2 with one line naming DIR and saying it holds no flight log, and OUT is
    not created (before: exit 1 with an empty report.json and five blank plots)."""
    empty, out = tmp_path / "empty", tmp_path / "out"
    empty.mkdir()
    res = report(empty, "--out", out)
    assert res.returncode == 2, res.stdout + res.stderr
    assert one_line(res) == f"microswarm report: {empty}: LOGDIR: holds no flight log (no manifest.json, no vehicle-*.tlog)"
    assert not out.exists() and os.listdir(empty) == []


def test_a_log_without_a_readable_record_fails_without_a_report(flight_log, tmp_path):
    """GIVEN a copy of the flight log's manifest alone (both tlogs missing)
    WHEN it is reported
    THEN it exits 1 with one line naming the missing tlogs and "no report written", and
    nothing is written."""
    log, out = tmp_path / "log", tmp_path / "out"
    log.mkdir()
    (log / "manifest.json").write_bytes((flight_log / "manifest.json").read_bytes())
    res = report(log, "--out", out)
    assert res.returncode == 1, res.stdout + res.stderr
    line = one_line(res)
    assert "vehicle-1.tlog: missing" in line and "vehicle-2.tlog: missing" in line and "no report written" in line
    assert not out.exists()


@pytest.mark.parametrize("where", ["a file", "under a file"])
def test_an_out_that_is_a_file_is_a_usage_error(flight_log, tmp_path, where):
    """GIVEN --out naming a regular file, or a path under one
    WHEN the flight log is reported there
    THEN it exits 2 with one line naming that path, --out and what is wrong, and the file is
    untouched."""
    file = tmp_path / "file"
    file.write_text("keep")
    out = file if where == "a file" else file / "report"
    res = report(flight_log, "--out", out)
    assert res.returncode == 2, res.stdout + res.stderr
    line = one_line(res)
    assert line.startswith(f"microswarm report: {out}: --out: ")
    assert ("is a file, not a directory" if where == "a file" else "Not a directory") in line
    assert file.read_text() == "keep"


def test_an_out_on_a_read_only_disk_is_a_usage_error(flight_log, tmpfs):
    """GIVEN --out on a tmpfs mounted read-only (root ignores file modes, not a read-only mount)
    WHEN the flight log is reported there
    THEN it exits 2 with one line naming the path, --out and "Read-only file system"."""
    out = tmpfs(1 << 20, ",ro") / "report"
    res = report(flight_log, "--out", out)
    assert res.returncode == 2, res.stdout + res.stderr
    assert one_line(res) == f"microswarm report: {out}: --out: cannot write there: Read-only file system"


@pytest.mark.parametrize("free_kb", [0, 60])
def test_a_disk_that_fills_while_writing_leaves_no_half_report(flight_log, tmpfs, free_kb):
    """GIVEN --out on a 1 MB tmpfs holding an earlier report.json ("old") and filled by a
    filler file to its last 0 or 60 kB (none of the report's ~180 kB fits; at 60 kB the
    first plot does)
    WHEN the flight log is reported there
    THEN it exits 1 with one line "cannot write the report in OUT: No space left on device;
    no file of it was left"; OUT holds the earlier report.json unchanged and nothing else of
    ours (no PNG, no empty report.json, no staging directory)."""
    disk = tmpfs(1 << 20)
    out = disk / "report"
    out.mkdir()
    (out / "report.json").write_text("old")
    st = os.statvfs(disk)
    with open(disk / "filler", "wb") as f:
        f.write(bytes(max(st.f_bavail * st.f_frsize - (free_kb << 10), 0)))
    res = report(flight_log, "--out", out)
    assert res.returncode == 1, res.stdout + res.stderr
    assert one_line(res) == (f"microswarm report: cannot write the report in {out}: No space left on device; "
                             "no file of it was left")
    assert sorted(os.listdir(out)) == ["report.json"] and (out / "report.json").read_text() == "old"


def test_a_report_with_room_is_written_whole_and_leaves_no_staging(flight_log, tmp_path):
    """GIVEN the flight log and an --out that does not exist yet
    WHEN it is reported there
    THEN it exits 0, OUT holds exactly report.json and the five plots, report.json parses and
    lists those plots, and no staging directory is left."""
    out = tmp_path / "a" / "b"
    res = report(flight_log, "--out", out)
    assert res.returncode == 0, res.stdout + res.stderr
    assert set(os.listdir(out)) == PLOTS | {"report.json"}
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["plots"].values()) == PLOTS and set(rep["vehicles"]) == {"1", "2"}
