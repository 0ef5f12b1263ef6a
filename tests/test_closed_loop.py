"""Closed-loop loopback flights, judged only from their tlogs read back with pymavlink.

Every flight here is the real thing: `microswarm fly --sim N --fast` with the numpy plant,
the C firmware at 600 Hz and MAVLink bytes both ways, default noise and air disturbance.
The figures are computed from ATT_POS_MOCAP (what the bridge measured) against
POSITION_TARGET_LOCAL_NED (the reference it flew), both NED in the log.
"""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tlogs import read_tlog
from microswarm.cli import main

HOVER_STD_XY = 0.010   # [m] issue bound; the paper's hardware: about 0.0075 (Fig. 6a)
HOVER_STD_Z = 0.005    # [m] issue bound; the paper's hardware: about 0.002


def fly(log_dir, *args):
    rc = main(["fly", *args, "--headless", "--fast", "--log", str(log_dir)])
    assert rc == 0, f"flight {args} exited {rc}"
    return log_dir


def track(log_dir, sysid):
    """(mocap t, pos ENU), (reference t, pos ENU, vel ENU), setpoint times, from one tlog."""
    msgs = read_tlog(log_dir / f"vehicle-{sysid}.tlog",
                     ("ATT_POS_MOCAP", "POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET"))
    mocap = np.array([(m.time_usec * 1e-6, m.y, m.x, -m.z) for m in msgs if m.get_type() == "ATT_POS_MOCAP"])
    ref = np.array([(m._timestamp, m.y, m.x, -m.z, m.vy, m.vx, -m.vz)
                    for m in msgs if m.get_type() == "POSITION_TARGET_LOCAL_NED"])
    sp = np.array([m._timestamp for m in msgs if m.get_type() == "SET_ATTITUDE_TARGET"])
    return mocap, ref, sp


def error_in(mocap, ref, t0, t1):
    """Position error [m] (k, 3) of the mocap samples taken in [t0, t1] against the reference."""
    sel = (mocap[:, 0] >= t0) & (mocap[:, 0] <= t1)
    r = np.stack([np.interp(mocap[sel, 0], ref[:, 0], ref[:, k]) for k in (1, 2, 3)], axis=1)
    return mocap[sel, 1:] - r


def hover_window(ref, hover_z=1.0, length=10.0):
    """The last ``length`` s of the longest hold at hover height (the settled hover)."""
    still = (np.abs(ref[:, 4:7]).max(axis=1) < 1e-9) & (np.abs(ref[:, 3] - hover_z) < 1e-9)
    t = ref[still, 0]
    assert len(t) and t[-1] - t[0] >= length, "no hover of the expected length in the log"
    return t[-1] - length, t[-1]


@pytest.fixture(scope="module")
def one_hover(tmp_path_factory):
    return fly(tmp_path_factory.mktemp("hover1") / "log", "--sim", "1", "--duration", "10")


@pytest.mark.flight
def test_single_vehicle_hover_meets_paper_order_bounds(one_hover):
    """GIVEN one vehicle hovering at 1.0 m with the default noise and air disturbance
    (``microswarm fly --sim 1 --fast``)
    WHEN the last 10 s of the settled hover are read back from its tlog (mocap against the
    logged reference)
    THEN there are more than 950 samples (100 Hz, few dropouts), the error std is at most
    1.0 cm in x, y and 0.5 cm in z (the paper's Fig. 6a order), at least 1 mm in x, y (the
    disturbance is real: a noiseless simulation would be far below the hardware) and the mean
    error is under 5 mm."""
    mocap, ref, _ = track(one_hover, 1)
    t0, t1 = hover_window(ref)
    err = error_in(mocap, ref, t0, t1)
    assert len(err) > 950                         # 100 Hz mocap, few dropouts
    std = err.std(axis=0)
    print(f"hover std x {100 * std[0]:.2f} cm, y {100 * std[1]:.2f} cm, z {100 * std[2]:.2f} cm")
    assert std[0] <= HOVER_STD_XY and std[1] <= HOVER_STD_XY and std[2] <= HOVER_STD_Z
    # the disturbance is real: a controller that did nothing would not be this close, and a
    # simulation without noise would give a std far below the paper's hardware
    assert std[:2].min() > 0.001
    assert np.abs(err.mean(axis=0)).max() < 0.005


@pytest.mark.flight
def test_flight_sequence_is_read_from_telemetry(one_hover):
    """GIVEN the same one-vehicle hover
    WHEN its tlog and manifest are read back
    THEN the vehicle acknowledged its arm and disarm commands (result 0), reported flying
    (custom mode 2) in its heartbeats and disarmed (0) last, the summary says disarmed, and the
    mocap shows it above 0.95 m and back within 3 cm of the floor."""
    msgs = read_tlog(one_hover / "vehicle-1.tlog", ("COMMAND_ACK", "HEARTBEAT"))
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
    assert [a.result for a in acks][:2] == [0, 0]
    states = [m.custom_mode for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1]
    assert 2 in states and states[-1] == 0          # flying, then disarmed
    summary = json.loads((one_hover / "manifest.json").read_text())["summary"]
    assert summary["vehicles"]["1"]["state"] == "disarmed"
    mocap, _, _ = track(one_hover, 1)
    assert abs(mocap[-1, 3]) < 0.03 and mocap[:, 3].max() > 0.95


def step_metrics(t, y, t_step, y0, y1):
    """Rise time 10-90 %, settling time, overshoot fraction, of a step y0 -> y1.

    Settled means within 5 % of the step or within 3 sigma of the hover error measured
    in the 2 s before the step, whichever is wider: the air disturbance moves a hovering
    vehicle by about 1 cm, so a 2.5 cm band alone would time the room's drafts."""
    before = (t >= t_step - 2.0) & (t < t_step)
    band = max(0.05, 3.0 * np.std(y[before]) / abs(y1 - y0))
    s = (y - y0) / (y1 - y0)
    after = t >= t_step
    t, s = t[after] - t_step, s[after]
    rise = t[np.argmax(s >= 0.9)] - t[np.argmax(s >= 0.1)]
    outside = np.flatnonzero(np.abs(s - 1.0) > band)
    settle = t[outside[-1] + 1] if len(outside) else 0.0
    return rise, settle, max(0.0, s.max() - 1.0)


@pytest.mark.flight
def test_position_steps_in_x_and_z_have_bounded_overshoot(tmp_path):
    """GIVEN one hovering vehicle and the step scenario: the reference steps 0.5 m in x and
    then 0.5 m in z (Fig. 6b)
    WHEN the two steps are found in the logged reference and timed on the mocap
    THEN each response overshoots by at most 15 %, rises (10-90 %) in 0.1..2 s, and settles
    (5 % band, or 3 sigma of the hover before the step) within 3.5 s, inside its hold."""
    log = fly(tmp_path / "log", "--sim", "1", "--scenario", "step", "--duration", "8")
    mocap, ref, _ = track(log, 1)
    x0 = ref[0, 1]
    jumps = np.flatnonzero(np.abs(np.diff(ref[:, 1:4], axis=0)).max(axis=1) > 0.4)
    assert len(jumps) == 2, "expected one x step and one z step in the reference"
    tx, tz = ref[jumps[0] + 1, 0], ref[jumps[1] + 1, 0]
    mx = mocap[mocap[:, 0] < tz]                 # the x step's hold ends at the z step
    rx, sx, ox = step_metrics(mx[:, 0], mx[:, 1], tx, x0, x0 + 0.5)
    mz = mocap[mocap[:, 0] < tz + 4.0]
    rz, sz, oz = step_metrics(mz[:, 0], mz[:, 3], tz, 1.0, 1.5)
    print(f"x step: rise {rx:.2f} s, settling {sx:.2f} s, overshoot {100 * ox:.1f} %")
    print(f"z step: rise {rz:.2f} s, settling {sz:.2f} s, overshoot {100 * oz:.1f} %")
    assert ox <= 0.15 and oz <= 0.15
    assert 0.1 < rx < 2.0 and 0.1 < rz < 2.0
    assert sx < 3.5 and sz < 3.5


@pytest.mark.flight
@pytest.mark.parametrize("n", [4, 20])
def test_grid_of_vehicles_hovers_with_setpoints_at_100_hz(tmp_path, n):
    """GIVEN n = 4 and n = 20 vehicles in the 35 cm grid, hovering 10 s
    WHEN their tlogs are read back
    THEN the manifest lists systems 1..n, every vehicle's setpoints come every 10 ms (median
    10 ms, every gap within 9.5..10.5 ms) and the worst hover std meets the single-vehicle
    bounds."""
    log = fly(tmp_path / "log", "--sim", str(n), "--duration", "10")
    manifest = json.loads((log / "manifest.json").read_text())
    assert [v["sysid"] for v in manifest["vehicles"]] == list(range(1, n + 1))
    worst = np.zeros(3)
    for sysid in range(1, n + 1):
        mocap, ref, sp = track(log, sysid)
        t0, t1 = hover_window(ref)
        worst = np.maximum(worst, error_in(mocap, ref, t0, t1).std(axis=0))
        gaps = np.diff(sp)
        assert np.median(gaps) == pytest.approx(0.01, abs=1e-4)
        assert gaps.max() < 0.0105 and gaps.min() > 0.0095, f"vehicle {sysid}: setpoint gap out of 100 Hz"
    print(f"{n} vehicles: worst hover std x {100 * worst[0]:.2f} y {100 * worst[1]:.2f} z {100 * worst[2]:.2f} cm")
    assert worst[0] <= HOVER_STD_XY and worst[1] <= HOVER_STD_XY and worst[2] <= HOVER_STD_Z


@pytest.mark.realtime
def test_log_of_a_killed_daemon_reads_back_to_its_last_100_ms(tmp_path):
    """GIVEN a real-time one-vehicle flight (``microswarm fly`` in a subprocess, on the wall clock)
    that has logged more than 20 kB
    WHEN the daemon is killed with SIGKILL half a second later
    THEN the manifest is whole JSON without an end time, and the tlog reads back with
    pymavlink up to shortly before the kill (the writer flushes every 50 ms of flight time;
    the bound allows a starved daemon, see the comment)."""
    log = tmp_path / "log"
    exe = os.path.join(os.path.dirname(sys.executable), "microswarm")
    proc = subprocess.Popen([exe, "fly", "--sim", "1", "--duration", "30", "--headless", "--log", str(log),
                             "--socket", str(tmp_path / "ctl.sock")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 30
        tlog = log / "vehicle-1.tlog"
        while not (tlog.exists() and tlog.stat().st_size > 20000):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the flight never started logging"
            time.sleep(0.05)
        time.sleep(0.5)
        killed_at = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    manifest = json.loads((log / "manifest.json").read_text())
    assert manifest["format"] == 1 and "ended_at" not in manifest
    msgs = read_tlog(log / "vehicle-1.tlog")
    assert msgs, "nothing read back"
    # The writer flushes whole records every 50 ms of flight time, so an idle machine loses
    # under 100 ms; on a loaded one the daemon may be starved before the kill (it then
    # logs nothing, and loses nothing).  A wall-clock bound of 0.1 s would time the
    # scheduler, so the bound is 10x: it still fails a writer that buffers whole seconds.
    assert killed_at - msgs[-1]._timestamp <= 1.0


def run_cli(*args):
    exe = os.path.join(os.path.dirname(sys.executable), "microswarm")
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("case", ["corrupt config", "unknown scenario", "missing log parent", "bad key",
                                  "unresolvable udp", "config is a directory", "endless duration",
                                  "two vehicles on a channel", "plan rate", "plan out is a directory"])
def test_user_errors_exit_2_with_one_clear_line(tmp_path, case):
    """GIVEN a user error each: a config that is not TOML, a bad value (control.rate_hz a
    string), an unknown scenario, a log directory whose parent does not exist, a vehicle's
    UDP host that does not resolve, a directory as the config, a duration of 1e300 s, two
    vehicles on one channel of a module, `plan --rate 1e9` (numpy was asked for 89 GiB after
    the solve) and `plan --out` a directory (the plan was lost after the solve)
    WHEN ``microswarm fly`` (or ``plan``) is run on it as a process
    THEN it exits with status 2 and prints exactly one line on stderr that names the culprit
    (the file, the key, the scenario or "does not exist"), with no traceback."""
    cfg = tmp_path / "flight.toml"
    if case == "corrupt config":
        cfg.write_text("[room\nmin = 1\n")
        args, expect = ["fly", str(cfg), "--sim", "1"], str(cfg)
    elif case == "bad key":
        cfg.write_text("[control]\nrate_hz = 'fast'\n")
        args, expect = ["fly", str(cfg), "--sim", "1"], "control.rate_hz"
    elif case == "unknown scenario":
        args, expect = ["fly", "--sim", "1", "--scenario", "loop-the-loop"], "loop-the-loop"
    elif case == "unresolvable udp":
        cfg.write_text('[mocap]\nsystem = "optitrack"\n[[vehicles]]\nid = 1\nstart = [0.0, 0.0, 0.0]\n'
                       'udp = "nohost.invalid:14560"\n')
        args, expect = ["fly", str(cfg), "--headless", "--socket", str(tmp_path / "s.sock")], "vehicles[0].udp"
    elif case == "config is a directory":
        args, expect = ["fly", str(tmp_path), "--sim", "1"], "is a directory"
    elif case == "endless duration":
        args, expect = ["fly", "--sim", "1", "--duration", "1e300"], "--duration"
    elif case == "two vehicles on a channel":
        cfg.write_text("[[vehicles]]\nid = 1\nstart = [0.0, 0.0, 0.0]\nchannel = 3\n"
                       "[[vehicles]]\nid = 2\nstart = [1.0, 0.0, 0.0]\nchannel = 3\n")
        args, expect = ["fly", str(cfg), "--sim", "2", "--fast", "--headless"], f"{cfg}: vehicles[1].channel"
    elif case == "plan rate":
        args, expect = ["plan", "planner/scenarios/window.toml", "--out", str(tmp_path / "p.json"),
                        "--export-csv", str(tmp_path / "p.csv"), "--rate", "1e9"], "--rate"
    elif case == "plan out is a directory":
        args, expect = ["plan", "planner/scenarios/window.toml", "--out", str(tmp_path)], "is a directory"
    else:
        args, expect = ["fly", "--sim", "1", "--fast", "--log", str(tmp_path / "no" / "such" / "dir")], "does not exist"
    r = run_cli(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.flight
def test_a_flight_log_is_never_written_over(tmp_path, capsys):
    """GIVEN a finished 1-vehicle flight logged to a directory
    WHEN a second flight is asked to log into the same directory
    THEN it exits 2 with one line naming the directory and what it holds, and the first
    flight's tlog is byte for byte as it was (before, its tlogs were truncated, silently:
    586 kB of a flight became 175 kB of the next)."""
    log = tmp_path / "f"
    assert main(["fly", "--sim", "1", "--duration", "1", "--headless", "--fast", "--log", str(log)]) == 0
    before = (log / "vehicle-1.tlog").read_bytes()
    capsys.readouterr()
    assert main(["fly", "--sim", "1", "--duration", "1", "--headless", "--fast", "--log", str(log)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(log) in err[0] and "already holds a flight log" in err[0]
    assert (log / "vehicle-1.tlog").read_bytes() == before and len(before) > 10_000


@pytest.mark.parametrize("where", ["a file", "under a file", "in /proc"])
def test_a_log_directory_that_cannot_be_written_is_refused_before_anything_flies(tmp_path, capsys, where):
    """GIVEN a --log path that cannot hold a flight log: an existing regular file, a path under
    a regular file, a directory of /proc (where nobody, root included, may create one: as
    root a mode cannot keep the daemon out)
    WHEN `fly --sim 1` is asked to log there
    THEN it exits 2 with one line naming --log and the path, no traceback, before the flight."""
    blocker = tmp_path / "plain"
    blocker.write_text("not a directory")
    path = {"a file": blocker, "under a file": blocker / "log", "in /proc": "/proc/self/log"}[where]
    assert main(["fly", "--sim", "1", "--duration", "1", "--headless", "--fast", "--log", str(path)]) == 2
    out = capsys.readouterr()
    err = out.err.strip().splitlines()
    assert len(err) == 1 and "--log" in err[0] and "Traceback" not in out.err
    assert "flight of" not in out.out


def test_a_flight_log_records_every_parameter_and_its_times_match_the_manifest(tmp_path):
    """GIVEN `fly --sim 2 --fast --log` (virtual time: the flight clock runs ahead of the wall
    clock, 13 s of flight in about 2 s)
    WHEN the log is read back by pymavlink
    THEN each vehicle's tlog holds a PARAM_VALUE of every onboard parameter (all 32 names of
    the table, param_count 32) within 0.5 s of its first arm command: the log says which gains
    flew; and
    every record's stamp lies within [started_at, ended_at] of the manifest, the last one at
    ended_at within 50 ms (the stamps ran 2.3 s past ended_at when the manifest took the wall
    clock's)."""
    import datetime
    import json
    from microswarm.onboard import ONBOARD
    from tlogs import read_tlog
    log = tmp_path / "f"
    assert main(["fly", "--sim", "2", "--duration", "3", "--headless", "--fast", "--log", str(log)]) == 0
    manifest = json.loads((log / "manifest.json").read_text())
    start, end = (datetime.datetime.fromisoformat(manifest[k]).timestamp() for k in ("started_at", "ended_at"))
    names = {p.name for p in ONBOARD.params}
    for sysid in (1, 2):
        msgs = read_tlog(log / f"vehicle-{sysid}.tlog")
        t_arm = next(m._timestamp for m in msgs if m.get_type() == "COMMAND_LONG")
        values = [m for m in msgs if m.get_type() == "PARAM_VALUE" and m._timestamp <= t_arm + 0.5]
        assert {m.param_id for m in values} == names and all(m.param_count == len(names) for m in values)
        stamps = [m._timestamp for m in msgs]
        assert start - 1e-3 <= min(stamps) and max(stamps) <= end + 1e-3
        assert end - max(stamps) < 0.05


def test_pymavlink_counts_no_loss_in_a_clean_flight_log(tmp_path):
    """GIVEN a clean loopback flight's log (`fly --sim 2 --fast --log`: nothing is lost)
    WHEN pymavlink reads each tlog to the end and is asked its packet loss (what mavloss.py,
    mavlogdump.py --show-loss and MAVExplorer report)
    THEN it reports 0 %: the log-only frames (mocap samples, targets, events) have their own
    component, so they never interleave with the sequence numbers of the frames sent to the
    vehicle (98.6-98.9 % "loss" when they shared 255/190).  pymavlink's mmap tlog reader
    decodes the first frame of each message type while it indexes the file, out of order,
    and counts those jumps as loss (17 % of this log, whatever the log): its counters are
    started afresh after opening, as mavloss.py's own hook does."""
    from pymavlink import mavutil
    log = tmp_path / "f"
    assert main(["fly", "--sim", "2", "--duration", "3", "--headless", "--fast", "--log", str(log)]) == 0
    for sysid in (1, 2):
        conn = mavutil.mavlink_connection(str(log / f"vehicle-{sysid}.tlog"), dialect="common")
        conn.mav_loss, conn.mav_count, conn.last_seq = 0, 0, {}
        n = 0
        while conn.recv_match() is not None:
            n += 1
        assert n > 1000 and conn.packet_loss() == 0.0, (sysid, conn.packet_loss())
        conn.close()
