"""The grid hover of 20 vehicles through `microswarm sim` and UDP links, in separate processes.

`microswarm sim` runs the loopback vehicles as UDP MAVLink endpoints and serves their
poses over NatNet; `microswarm fly CONFIG.toml` flies them exactly as it would fly
hardware: UDP links, mocap through libmotioncapture's OptiTrack client, group nodes as
OS processes, real time.  Judged from the tlogs like every other flight.
"""
import json
import os
import random
import subprocess
import sys

import numpy as np
import pytest

from test_closed_loop import HOVER_STD_XY, HOVER_STD_Z, error_in, hover_window, track

EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")


def fly_through_sim(tmp_path, n: int, duration: float = 10.0):
    """`microswarm sim` with n vehicles and `microswarm fly CONFIG` against it (UDP links,
    NatNet mocap through libmotioncapture), on random free ports; returns the log dir."""
    udp, natnet = random.randrange(20000, 40000, 100), random.randrange(40000, 60000, 2)
    cfg = tmp_path / "flight.toml"
    cfg.write_text(f"[layout]\nvehicles = {n}\n[daemon]\nudp_base = {udp}\n"
                   f"[mocap]\nsystem = \"optitrack\"\nhostname = \"127.0.0.1\"\nport = {natnet}\n")
    sim = subprocess.Popen([EXE, "sim", "--vehicles", str(n), "--udp-base", str(udp), "--natnet-port", str(natnet)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "NatNet" in sim.stdout.readline()          # serving
        log = tmp_path / "log"
        fly = subprocess.run([EXE, "fly", str(cfg), "--duration", str(duration), "--headless", "--log", str(log),
                              "--socket", str(tmp_path / "ctl.sock")],
                             capture_output=True, text=True, timeout=120)
        assert fly.returncode == 0, fly.stdout[-2000:] + fly.stderr[-2000:]
    finally:
        sim.terminate()
        sim.wait(timeout=10)
    return log


@pytest.mark.realtime
def test_twenty_vehicles_through_microswarm_sim_and_udp(tmp_path):
    """GIVEN `microswarm sim` running 20 loopback vehicles as UDP MAVLink endpoints and serving their
    poses over NatNet, and `microswarm fly CONFIG` flying them as hardware (UDP links, mocap
    through libmotioncapture, group nodes as processes, real time) for a 10 s hover, on random ports
    WHEN every vehicle's tlog is read back
    THEN each got its setpoints at 100 Hz (median gap within 2 ms of 10 ms) and at least 85 % of
    14 s worth of them, and the worst hover std meets the single-vehicle bounds of
    test_closed_loop; the margins hold on a loaded machine (simulator, daemon and a busy loop on
    two cores), since the setpoints follow the 100 Hz mocap frames, not a fixed wall-clock rate."""
    n = 20
    log = fly_through_sim(tmp_path, n)
    summary = json.loads((log / "manifest.json").read_text())["summary"]
    worst = np.zeros(3)
    for sysid in range(1, n + 1):
        mocap, ref, sp = track(log, sysid)
        worst = np.maximum(worst, error_in(mocap, ref, *hover_window(ref)).std(axis=0))
        gaps = np.diff(sp)
        # margins for a loaded machine (the simulator, the daemon and a busy loop on two
        # cores): the setpoints follow the 100 Hz mocap frames, not a fixed wall-clock rate
        assert abs(np.median(gaps) - 0.01) < 0.002, f"vehicle {sysid}: setpoints not at 100 Hz"
        assert len(sp) > 100 * 14 * 0.85, f"vehicle {sysid}: {len(sp)} setpoints"
    print(f"sim + UDP, {n} vehicles: worst hover std {np.round(100 * worst, 2)} cm; "
          f"latency {summary.get('latency_ms')}")
    assert worst[0] <= HOVER_STD_XY and worst[1] <= HOVER_STD_XY and worst[2] <= HOVER_STD_Z
