"""What ``microswarm plan`` says (issue 27 #4; planner/summary.py, planner/cli.py): a progress
line on a terminal while it solves, and a summary whose numbers are measured from the plan
and rounded to what they mean."""
import os
import pty
import re
import select
import subprocess
import sys
import time

import numpy as np
import pytest

from microswarm.cli import main
from microswarm.planner.plan import load_plan

EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")
SCENARIOS = "planner/scenarios"
NUMBER_TOO_LONG = re.compile(r"\d\.\d{5,}")        # cost 105.70753126553208


def _independent(plan, rate=1000.0):
    """Peak speed, peak acceleration per vehicle and the closest pair (eq. 15 horizontal,
    max(|dx|, |dy|)) with its time, from positions sampled at ``rate`` and finite differences:
    not the summary's code path (it reads the polynomials' derivatives)."""
    refs = {v.sysid: v.to_reference() for v in plan.vehicles}
    t0, t1 = min(r.t_start for r in refs.values()), max(r.t_end for r in refs.values())
    ts = np.arange(t0, t1 + 0.5 / rate, 1.0 / rate)
    pos = {s: r.sample(ts).pos for s, r in refs.items()}
    peaks = {}
    for s, p in pos.items():
        v = np.gradient(p, ts, axis=0)
        a = np.gradient(v, ts, axis=0)
        peaks[s] = (np.linalg.norm(v, axis=1).max(), np.linalg.norm(a[2:-2], axis=1).max())
    best = (np.inf, None, None)
    ids = sorted(pos)
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            sep = np.abs(pos[a][:, :2] - pos[b][:, :2]).max(axis=1)
            k = int(np.argmin(sep))
            if sep[k] < best[0]:
                best = (float(sep[k]), (a, b), float(ts[k]))
    return peaks, best


def test_the_summary_says_what_the_plan_does_in_numbers_rounded_to_their_meaning(tmp_path, capsys):
    """GIVEN the four vehicles crossing between two pillars (an MIQP)
    WHEN ``microswarm plan`` plans it
    THEN its summary gives the plan's duration, the solver's proven gap and solve time, the
    closest pair with its separation and time, and each vehicle's peak speed and acceleration
    (vehicles whose figures read the same on one line), each what an independent 1 kHz
    sampling of PLAN.json measures at the printed precision (1 mm, 10 ms, 0.01 m/s, 0.01 m/s^2;
    a summary of the wrong pair, time or derivative fails); and no number has more than four
    decimals, and nothing says None."""
    out = tmp_path / "plan.json"
    assert main(["plan", f"{SCENARIOS}/obstacles.toml", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert not NUMBER_TOO_LONG.search(text) and "None" not in text, text
    lines = text.splitlines()
    assert re.match(r"plan: 4 vehicles, 8\.00 s; solver miqp/\w+, cost \(eq\. 12\) [\d.]+, proven gap \d+\.\d % "
                    r"\(bound [\d.]+\), solved in \d+\.\d\d s", lines[0]), lines[0]
    peaks, (dist, pair, t) = _independent(load_plan(out))
    m = re.search(r"min separation (\d\.\d{3}) m \(horizontal, eq\. 15\) between vehicles (\d+) and (\d+) at "
                  r"t = (\d+\.\d\d) s; check ok", text)
    assert m, text
    assert abs(float(m[1]) - dist) <= 0.0011 and (int(m[2]), int(m[3])) == pair and abs(float(m[4]) - t) <= 0.011
    seen = set()
    for line in lines:
        r = re.match(r"plan:   vehicles? ([\d, -]+): (\d+\.\d\d) s, peak speed (\d+\.\d\d) m/s, "
                     r"peak acceleration (\d+\.\d\d) m/s\^2$", line)
        if r is None:
            continue
        for sysid in (int(x) for x in r[1].split(", ")):
            speed, acc = peaks[sysid]
            assert float(r[2]) == 8.0
            assert abs(float(r[3]) - speed) <= 0.006 and abs(float(r[4]) - acc) <= 0.006, (line, speed, acc)
            seen.add(sysid)
    assert seen == {1, 2, 3, 4}


def test_one_vehicle_has_no_separation_and_its_solver_is_exact(tmp_path, capsys):
    """GIVEN one vehicle through two waypoints (one convex QP)
    WHEN it is planned
    THEN the summary says there is no separation to keep and the QP is optimal, with no
    'None' (was "min separation None m")."""
    assert main(["plan", f"{SCENARIOS}/waypoints.toml", "--out", str(tmp_path / "p.json")]) == 0
    text = capsys.readouterr().out
    assert "one vehicle: no separation to keep; check ok" in text and "optimal (one convex QP)" in text
    assert "None" not in text and not NUMBER_TOO_LONG.search(text)


def _run_on_a_terminal(args, timeout=60.0) -> tuple[int, bytes]:
    """Run ``microswarm ARGS`` with stdout and stderr on a pseudo-terminal; (status, bytes)."""
    master, slave = pty.openpty()
    proc = subprocess.Popen([EXE, *args], stdin=subprocess.DEVNULL, stdout=slave, stderr=slave,
                            env={**os.environ, "COLUMNS": "200", "TERM": "xterm"})
    os.close(slave)
    out, deadline = b"", time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    data = os.read(master, 65536)
                except OSError:          # the child closed its side
                    break
                if not data:
                    break
                out += data
            elif proc.poll() is not None:
                break
        return proc.wait(timeout=10), out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)


def test_a_progress_line_is_drawn_on_a_terminal_and_plain_lines_in_a_pipe(tmp_path):
    """GIVEN the window scenario with a 1 s limit per MIQP solve (its model alone takes
    seconds to build), and the four vehicles between pillars
    WHEN the first is planned on a terminal and the second with its output piped
    THEN on the terminal a live line names the stage ("MIQP of 4 agents, solve 1 of at most
    7") and is redrawn with the time elapsed, at least three different times, whether or not
    a plan is found in that second; in the pipe no escape code is written and the solve is one
    plain line with its cost, gap and time."""
    args = ["plan", f"{SCENARIOS}/window.toml", "--out", str(tmp_path / "w.json"), "--time-limit", "1"]
    status, raw = _run_on_a_terminal(args)
    text = raw.decode("utf-8", "replace")
    assert status in (0, 1) and "Traceback" not in text, text
    stages = re.findall(r"plan: window\.toml: MIQP of 4 agents, solve 1 of at most 7 \(stops at a 1 % gap or 1 s\) "
                        r"\((\d+\.\d) s\)", text)
    assert len(set(stages)) >= 3, text[:2000]
    piped = subprocess.run([EXE, "plan", f"{SCENARIOS}/obstacles.toml", "--out", str(tmp_path / "o.json")],
                           capture_output=True, text=True, timeout=120)
    assert piped.returncode == 0 and "\x1b" not in piped.stderr + piped.stdout
    assert re.search(r"^plan: MIQP solve 1: cost [\d.]+, gap \d+\.\d %, \d+\.\d\d s; sampled check ok$",
                     piped.stderr, re.M), piped.stderr


@pytest.mark.parametrize("make, problem", [
    (lambda d: (d / "file").write_text("x") and d / "file", "exists and is not a directory"),
    (lambda d: d / "missing" / "out", "its folder does not exist"),
])
def test_an_export_that_cannot_be_written_is_refused_before_the_solve(tmp_path, capsys, make, problem):
    """GIVEN --export-crazyswarm naming a file, or a directory in a folder that does not exist
    WHEN the window scenario (an MIQP of many seconds) is planned
    THEN plan exits 2 at once with one line naming the option and the problem, and writes
    neither the plan nor a directory (was: a traceback after solving, exit 1, an empty dir)."""
    where = make(tmp_path)
    t0 = time.monotonic()
    assert main(["plan", f"{SCENARIOS}/window.toml", "--out", str(tmp_path / "w.json"),
                 "--export-crazyswarm", str(where)]) == 2
    assert time.monotonic() - t0 < 2.0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--export-crazyswarm" in err and problem in err, err
    assert not (tmp_path / "w.json").exists() and not (tmp_path / "missing").exists()
