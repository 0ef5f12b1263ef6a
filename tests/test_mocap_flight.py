"""Loopback flights with the mocap of issue 7, and the mocap node's handling of bad input.

- 4 vehicles through ``microswarm sim`` (NatNet server) and ``microswarm fly`` (mocap read
  by libmotioncapture's OptiTrack client), UDP links, real time;
- 4 vehicles in virtual time whose mocap is raw markers (noise, occlusion, ghosts, swaps)
  fitted by mocap/pose_fit.py (``MarkerMocapSource`` in place of the fleet's pose model);
- malformed frames, NaN coordinates, unknown rigid bodies and a stopped source fed to a
  MocapNode: each a clear event, never an exception.

Flights are judged from their tlogs against the closed-loop hover bounds
(tests/test_closed_loop.py).
"""
import json

import numpy as np
import pytest

from microswarm.bridge.daemon.scenario import Scenario
from microswarm.config import load_config
from microswarm.mocap.frame import MocapBatch
from microswarm.mocap.markers import MarkerMocapSource, MarkerNoise
from microswarm.mocap.node import MocapNode
from microswarm.mocap.pose_bus import PoseBus

from flights import build_flight, fly
from test_closed_loop import HOVER_STD_XY, HOVER_STD_Z, error_in, hover_window, track
from test_sim_udp import fly_through_sim



def worst_hover_std(log, sysids):
    worst = np.zeros(3)
    for s in sysids:
        mocap, ref, _ = track(log, s)
        worst = np.maximum(worst, error_in(mocap, ref, *hover_window(ref)).std(axis=0))
    return worst


@pytest.mark.realtime
def test_four_vehicles_with_natnet_mocap_through_motioncapture(tmp_path):
    """GIVEN ``microswarm sim`` serving 4 vehicles' poses over NatNet, and ``microswarm fly``
    reading them with libmotioncapture's OptiTrack client (as it would read Motive), UDP
    links, in real time
    WHEN the flight is flown
    THEN every vehicle ends disarmed and the worst hover std meets the closed-loop bounds."""
    n = 4
    log = fly_through_sim(tmp_path, n)
    summary = json.loads((log / "manifest.json").read_text())["summary"]
    assert all(v["state"] == "disarmed" for v in summary["vehicles"].values())
    worst = worst_hover_std(log, range(1, n + 1))
    print(f"\nNatNet + motioncapture, {n} vehicles: worst hover std {np.round(100 * worst, 2)} cm")
    assert worst[0] <= HOVER_STD_XY and worst[1] <= HOVER_STD_XY and worst[2] <= HOVER_STD_Z


@pytest.mark.flight
def test_four_vehicles_with_raw_marker_mocap_through_the_pose_fit(tmp_path):
    """GIVEN 4 loopback vehicles in the 35 cm grid with identical marker patterns (so identity
    comes only from tracking), whose only mocap is the marker cloud (0.4 mm noise, 5 %
    occluded markers, ghosts, label swaps) fitted by the pose fit from the configured start
    positions, yaw 0; seed 11, a 10 s hover in virtual time
    WHEN the flight is flown
    THEN the mocap node reads the marker source, every vehicle ends disarmed and meets the
    hover bounds, the fit saw ghosts and outliers but refused no motion (no jump, no flip),
    and more than 95 % of the vehicle-frames were fitted."""
    n = 4
    cfg = load_config(None, n_sim=n)
    made = {}

    def markers(fleet, rng):                     # the fleet captures clouds at 100 Hz
        made["source"] = MarkerMocapSource(n, rng, [v.start for v in cfg.vehicles], noise=MarkerNoise())
        return made["source"]

    flight = build_flight(tmp_path / "log", cfg=cfg, seed=11, mocap=markers,
                          scenario=Scenario("hover", 10.0, cfg["flight"], cfg["layout"]["hover_height"]))
    source, sup, log = made["source"], flight.sup, flight.log
    assert sup.mocap.source is source
    summary = fly(flight, max_time=60).summary
    assert all(v["state"] == "disarmed" for v in summary["vehicles"].values()), summary["events"]
    worst = worst_hover_std(log.dir, [v.sysid for v in cfg.vehicles])
    st = source.fitter.stats
    print(f"\nraw markers + pose fit, {n} vehicles: worst hover std {np.round(100 * worst, 2)} cm; "
          f"fit stats {st}; node events {list(sup.mocap.events)[:3]}")
    assert worst[0] <= HOVER_STD_XY and worst[1] <= HOVER_STD_XY and worst[2] <= HOVER_STD_Z
    assert st["ghosts"] > 0 and st["outliers"] > 0 and st["jump"] == st["flip"] == 0
    assert st["fits"] > 0.95 * n * st["frames"]


class ScriptedSource:
    """Hands the node one scripted item per 10 ms tick: a frame, a bad object, or nothing."""

    def __init__(self, n, script):
        self.n, self.script, self.k = n, script, 0

    def ready(self, t):
        if self.k >= len(self.script):
            return []                                                       # stopped sending
        item = self.script[self.k]
        self.k += 1
        if isinstance(item, Exception):
            raise item
        return [item(t)] if callable(item) else []


def good(t, n=3, rows=None):
    rows = np.arange(n) if rows is None else rows
    b = MocapBatch(t, t, np.full((max(n, rows.max() + 1), 3), np.nan), np.full((max(n, rows.max() + 1), 4), np.nan),
                   np.zeros(max(n, rows.max() + 1), bool))
    b.pos[rows], b.quat[rows], b.valid[rows] = [0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], True
    return b


def test_mocap_node_reports_bad_input_and_a_stopped_source_without_crashing():
    """GIVEN a mocap node over 3 vehicles and a source that sends, among good frames: a frame
    that is no frame, a frame of the wrong shape, a NaN t_sample, NaN coordinates of vehicle 1,
    a row 7 (a rigid body no vehicle is mapped to), a source exception, then nothing at all
    WHEN the node ticks 1 s at 100 Hz (the script ends at 0.16 s)
    THEN each problem is one clear event and one count (3 malformed, 1 non-finite, 1 unknown
    naming row 7, 1 source error naming its cause, 1 stall) plus tracking lost; the good rows
    were still used (35 samples), and once stalled every pose on the bus is invalid and
    tracking lost: the failsafes' cue."""
    def nan_pos(t):
        b = good(t)
        b.pos[1] = np.nan
        return b

    def wrong_shape(t):
        b = good(t)
        return MocapBatch(t, t, b.pos[:2], b.quat, b.valid)

    script = ([good] * 5 + [lambda t: object(), wrong_shape, lambda t: good(float("nan")), nan_pos,
                            lambda t: good(t, rows=np.array([0, 1, 2, 7])), RuntimeError("socket closed")]
              + [good] * 5)
    bus = PoseBus(3)
    try:
        node = MocapNode(ScriptedSource(3, script), 3, bus)
        for k in range(100):                       # 1 s at 100 Hz; the script ends at 0.16 s
            node.tick(0.01 * k)
        kinds = [e[1] for e in node.events]
        print("\n" + "\n".join(f"  {t:.2f} s {kind}: {text}" for t, kind, text in node.events))
        assert node.stats == dict(malformed=3, nonfinite=1, unknown=1, source_error=1, stalls=1)
        for kind in ("malformed", "nonfinite", "unknown", "source_error", "stalled", "tracking_lost"):
            assert kind in kinds, kind
        assert "socket closed" in next(e[2] for e in node.events if e[1] == "source_error")
        assert "[7]" in next(e[2] for e in node.events if e[1] == "unknown")
        assert node.samples == 10 * 3 + 2 + 3       # 10 good frames, vehicle 1 dropped once, row 7 ignored
        assert node.stalled
        poses = bus.read([0, 1, 2])
        assert poses.tracking_lost.all() and not poses.valid.any()   # the failsafes' cue
    finally:
        bus.close()
