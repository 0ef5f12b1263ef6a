"""The daemon always ends (issue 24): statuses and commands between the supervisor and its
workers travel over a Channel that never blocks, and a worker that dies in the middle of a
message, a large status or its final report, costs that message, not the flight's end."""
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from microswarm.bridge.daemon.workers import Channel

EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")


def _write_then_die(channel: Channel) -> None:
    channel.writer_side()
    channel.chunk = 1000
    channel.put(("status", b"x" * 10_000), die_mid=True)     # SIGKILLed after the first of 10 chunks
    os._exit(0)                                               # not reached


def test_a_writer_killed_in_mid_message_costs_that_message_and_blocks_nobody():
    """GIVEN a Channel and a writer process that sends the first chunk of a 10-chunk message
    and is then SIGKILLed (multiprocessing.Queue's reader blocks forever on such a message)
    WHEN the reader takes what has arrived, and a 3 MB message is then sent (from a thread)
    THEN the take returns at once with nothing; the writer died by SIGKILL; the big message
    comes back whole and equal to what was sent (64 chunks), and the torn one is forgotten."""
    ch = Channel()
    p = mp.get_context("fork").Process(target=_write_then_die, args=(ch,))
    p.start()
    p.join(timeout=10)
    assert p.exitcode == -signal.SIGKILL
    t0 = time.monotonic()
    assert ch.take() == [] and time.monotonic() - t0 < 0.1
    big = bytes(range(256)) * (3 << 12)                      # 3 MB: this process writes too, from a thread
    done = []
    writer = threading.Thread(target=lambda: done.append(ch.put(("final", big), timeout=10.0)))
    writer.start()
    got = []
    end = time.monotonic() + 10.0
    while not got and time.monotonic() < end:
        got = ch.take()
    writer.join()
    assert done == [True] and got == [("final", big)]
    assert ch._parts == {}                                   # noqa: SLF001 - the torn message is gone
    ch.close()


def test_a_writer_whose_reader_stopped_reading_drops_instead_of_blocking():
    """GIVEN a Channel nobody reads
    WHEN 64 kB messages are put until one does not fit, with a 0.05 s wait each
    THEN put returns False within its wait (the buffer holds some megabytes first), and counts
    the drop; the messages that fit are then taken whole and in order."""
    ch = Channel()
    sent = 0
    t0 = time.monotonic()
    while ch.put(("status", sent, b"y" * 65536), timeout=0.05):
        sent += 1
        assert sent < 10_000
    assert time.monotonic() - t0 < 30 and ch.dropped == 1 and sent >= 2
    got = []
    while True:
        batch = ch.take()
        if not batch:
            break
        got += batch
    assert [m[1] for m in got] == list(range(sent))
    ch.close()


@pytest.mark.realtime
@pytest.mark.parametrize("fault", ["die-mid-final", "die-mid-status"])
def test_a_worker_killed_while_sending_a_large_report_leaves_a_flight_that_ends(tmp_path, fault):
    """GIVEN `fly --sim 4 --duration 2` in real time (a simulator process, a worker process)
    whose worker is SIGKILLed after the first chunk of a large message: its final report at
    the end of the flight, or a status at t = 1 s (in flight)
    WHEN the flight runs
    THEN fly exits 1 within 2 s of the last record its tlogs hold (it once waited forever on
    the half-written message), its manifest is whole (ended_at, a summary naming the dead
    worker), and every tlog reads back."""
    log = tmp_path / "log"
    env = dict(os.environ, MICROSWARM_FAULT=fault)
    t0 = time.time()
    r = subprocess.run([EXE, "fly", "--sim", "4", "--duration", "2", "--headless", "--log", str(log)],
                       capture_output=True, text=True, timeout=120, env=env)
    t_exit = time.time()
    assert r.returncode == 1, r.stdout[-2000:] + r.stderr[-2000:]
    manifest = json.loads((log / "manifest.json").read_text())
    assert "ended_at" in manifest and "summary" in manifest
    texts = [e["text"] for e in manifest["summary"]["events"]]
    assert any("worker process died" in t for t in texts), texts
    from microswarm.bridge.logs.reader import read_log
    data = read_log(log)
    last = max(v.end_t for v in data.vehicles.values())
    assert t0 < last and t_exit - last < 2.0, (t_exit - last)
    assert all(not v.problems or all("cut" in p for p in v.problems) for v in data.vehicles.values())


@pytest.mark.realtime
def test_a_worker_stuck_in_a_loop_at_real_time_priority_leaves_a_flight_that_ends(tmp_path):
    """GIVEN `fly --sim 2 --duration 2` in real time with `[daemon] realtime = true`, the daemon and
    the simulator pinned to one CPU, whose worker loops for good at t = 1 s without blocking
    (MICROSWARM_FAULT=spin), at the control path's real-time priority
    WHEN the flight runs
    THEN fly ends by itself (exit 1, the flight failed) with its manifest whole: the supervisor,
    at the worker's priority, still gets the CPU (round-robin; at SCHED_FIFO the stuck worker
    would hold it for good and the daemon would never end)."""
    from microswarm import scheduling
    probe = subprocess.run([sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(1))"],
                           capture_output=True, text=True)
    if probe.returncode:
        pytest.skip("real-time scheduling not permitted here")
    cpu = min(os.sched_getaffinity(0))
    cfg = tmp_path / "stuck.toml"
    cfg.write_text(f"[daemon]\nrealtime = true\ncpus = [{cpu}]\n[sim]\ncpus = [{cpu}]\n")
    log = tmp_path / "log"
    t0 = time.monotonic()
    proc = subprocess.Popen([EXE, "fly", str(cfg), "--sim", "2", "--duration", "2", "--headless", "--log", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
                            env=dict(os.environ, MICROSWARM_FAULT="spin"))
    try:
        out, _ = proc.communicate(timeout=120)
    finally:                      # a daemon that did not end: its stuck worker must not outlive the test
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert proc.returncode == 1, out[-3000:]
    manifest = json.loads((log / "manifest.json").read_text())
    assert "ended_at" in manifest and "summary" in manifest
    assert manifest["summary"]["scheduling"]["supervisor"]["policy"] == f"SCHED_RR {scheduling.REALTIME_PRIORITY}"
    print(f"ended in {time.monotonic() - t0:.1f} s")
