"""The swarm daemon end to end: the paper's team of 20 in 4 groups, radio loss, collisions, dashboard.

Flights are judged from their tlogs, read back with pymavlink, with the helpers and the
hover bounds of tests/test_closed_loop.py.
"""
import json

import numpy as np
import pytest

from microswarm.bridge.operator.dashboard import render_text
from microswarm.config import load_config
from test_closed_loop import HOVER_STD_XY, HOVER_STD_Z, error_in, fly as fly_cli, hover_window, track
from flights import FAULT_AT, fly

pytestmark = pytest.mark.flight     # every test flies loopback vehicles in virtual time


def hover_std(log_dir, sysid):
    """(x, y, z) std [m] of the error over the settled 10 s hover, and the setpoint times."""
    mocap, ref, sp = track(log_dir, sysid)
    t0, t1 = hover_window(ref)
    return error_in(mocap, ref, t0, t1).std(axis=0), sp


def test_20_vehicles_in_4_groups_hover_with_the_groups_on_worker_processes(tmp_path):
    """GIVEN the paper's team: 20 vehicles, 4 groups of 5, one radio module each, the groups shared
    over worker processes reading the pose bus in shared memory (`microswarm fly --fast --nodes
    process`, a 10 s hover)
    WHEN the manifest and each tlog are read back
    THEN the groups and modules are as laid out; the workers really were processes (each reported
    its own latency figures, and between them they hosted every group once); every vehicle got
    its setpoints every 10 ms (every gap within 0.5 ms) through the hopper and met the
    single-vehicle hover bounds of test_closed_loop; and all end disarmed."""
    log = fly_cli(tmp_path / "log", "--sim", "20", "--nodes", "process", "--duration", "10")
    manifest = json.loads((log / "manifest.json").read_text())
    groups = {}
    for v in manifest["vehicles"]:
        groups.setdefault(v["group"], []).append(v["sysid"])
    assert {g: len(s) for g, s in groups.items()} == {"g1": 5, "g2": 5, "g3": 5, "g4": 5}
    assert len({v["radio_module"] for v in manifest["vehicles"]}) == 4
    # the workers really were processes: each reported its own latency figures at the end,
    # and between them they hosted every group once
    nodes = manifest["summary"]["nodes"]
    assert sorted(manifest["summary"]["latency_ms"]) == sorted(nodes) and 1 <= len(nodes) <= 4
    assert sorted(g for n in nodes.values() for g in n["groups"]) == ["g1", "g2", "g3", "g4"]
    # every vehicle got its setpoints every 10 ms through the hopper and met the
    # single-vehicle hover bounds
    worst, rates = np.zeros(3), []
    for sysid in range(1, 21):
        std, sp = hover_std(log, sysid)
        worst = np.maximum(worst, std)
        gaps = np.diff(sp)
        rates.append(1.0 / np.median(gaps))
        assert gaps.max() < 0.0105 and gaps.min() > 0.0095, f"vehicle {sysid}: setpoint gap out of 100 Hz"
        assert std[0] <= HOVER_STD_XY and std[1] <= HOVER_STD_XY and std[2] <= HOVER_STD_Z, (sysid, std)
    lat = manifest["summary"]["latency_ms"]
    print(f"20 vehicles, process nodes: setpoints {min(rates):.1f}..{max(rates):.1f} Hz, worst hover std "
          f"x {100 * worst[0]:.2f} y {100 * worst[1]:.2f} z {100 * worst[2]:.2f} cm; mocap-to-setpoint p50/p99 "
          + ", ".join(f"{g} {v['p50']:.2f}/{v['p99']:.2f} ms" for g, v in sorted(lat.items())))
    assert all(v["state"] == "disarmed" for v in manifest["summary"]["vehicles"].values())


def test_20_percent_radio_loss_on_one_channel_keeps_that_vehicle_within_twice_its_bound(loopback_flight):
    """GIVEN 5 vehicles hovering for 10 s in a loopback flight, with 20 % loss each way on vehicle
    3's channel only
    WHEN they fly
    THEN the loss is real (15-25 %, measured from the vehicle's MAVLink sequence numbers), that
    vehicle stays within 2x the hover bounds without losing its link, and the others meet the
    bounds, loss-free; all end disarmed."""
    lossy = 3
    f = loopback_flight(n=5, duration=10.0)
    ch = next(v.channel for v in f.cfg.vehicles if v.sysid == lossy)
    f.medium.set_channel(ch, loss=0.2)
    fly(f)
    stds = {s: hover_std(f.log_dir, s)[0] for s in range(1, 6)}
    v = f.summary["vehicles"][str(lossy)]
    measured = v["telemetry_lost"] / (v["telemetry_frames"] + v["telemetry_lost"])
    s = stds[lossy]
    others = np.max([stds[k] for k in stds if k != lossy], axis=0)
    print(f"20 % loss on channel {ch}: telemetry loss measured {100 * measured:.1f} %; vehicle {lossy} hover std "
          f"x {100 * s[0]:.2f} y {100 * s[1]:.2f} z {100 * s[2]:.2f} cm; others worst "
          f"x {100 * others[0]:.2f} y {100 * others[1]:.2f} z {100 * others[2]:.2f} cm")
    assert 0.15 < measured < 0.25
    assert s[0] <= 2 * HOVER_STD_XY and s[1] <= 2 * HOVER_STD_XY and s[2] <= 2 * HOVER_STD_Z
    assert v["state"] == "disarmed" and not f.events(lossy, "link lost")
    for k in stds:
        if k != lossy:
            assert f.summary["vehicles"][str(k)]["telemetry_lost"] == 0
            assert stds[k][0] <= HOVER_STD_XY and stds[k][1] <= HOVER_STD_XY and stds[k][2] <= HOVER_STD_Z
            assert f.summary["vehicles"][str(k)]["state"] == "disarmed"


def test_a_channel_collision_configured_on_purpose_is_detected_and_reported(tmp_path, loopback_flight):
    """GIVEN two vehicles of different radio modules (groups a, b) both given channel 3, each the
    first vehicle of its module, so their slots coincide in every frame; vehicle 3 in group b
    on channel 4 is the control.  One module alone could not be given this (it refuses two
    vehicles on one channel): it takes two modules sharing the air
    WHEN the flight runs for 3 s
    THEN the air counted collisions on channel 3 only (at least 5: while arming a slot carries
    the arm commands, retried every 0.3 s), the summary has the same count, and the operator is
    told early (within 50 ms) and rate-limited (at most 4 events) by an event naming the
    channel and both modules; vehicle 3 was unaffected (arm acknowledged within 0.1 s, no
    telemetry lost, no event), and vehicle 1 never heard its arm commands."""
    cfg_file = tmp_path / "collide.toml"
    cfg_file.write_text("""
[[vehicles]]
id = 1
start = [0.0, 0.0, 0.0]
group = "a"
channel = 3

[[vehicles]]
id = 2
start = [0.5, 0.0, 0.0]
group = "b"
channel = 3

[[vehicles]]
id = 3
start = [0.0, 0.5, 0.0]
group = "b"
channel = 4
""")
    cfg = load_config(cfg_file)
    assert {v.sysid: (v.radio_module, v.channel) for v in cfg.vehicles} == {
        1: ("radio-a", 3), 2: ("radio-b", 3), 3: ("radio-b", 4)}
    f = fly(loopback_flight(cfg=cfg, duration=2.0), max_time=3.0)
    print(f"collisions by channel: {dict(f.medium.collisions)}; events: "
          + "; ".join(f"{e['t']:.2f} s {e['text']}" for e in f.events(contains="collision")))
    # (while arming, a slot carries only the arm commands, retried every 0.3 s: a few a second)
    assert set(f.medium.collisions) == {3} and f.medium.collisions[3] >= 5
    assert f.summary["radio_collisions"] == {3: f.medium.collisions[3]}
    ev = f.events(contains="radio collisions on channel 3")
    assert ev and "radio-a" in ev[0]["text"] and "radio-b" in ev[0]["text"]
    assert ev[0]["t"] <= 0.05                              # at the first frames, not at the end
    assert len(ev) <= 4                                    # rate-limited: not one per frame
    # the vehicle on its own channel was unaffected: its arm was acknowledged at once, its
    # telemetry came in without loss; the two on channel 3 never heard their arm commands
    acks = [m for m in f.tlog(3, ("COMMAND_ACK",)) if m.result == 0]
    assert acks and f.t_of(acks[0]._timestamp) < 0.1
    assert f.summary["vehicles"]["3"]["telemetry_lost"] == 0 and not f.events(3)
    assert [e["text"] for e in f.events(1)] == ["no acknowledgement after 5 arm commands"]


def test_dashboard_text_of_a_20_vehicle_flight_shows_every_vehicle_group_and_failsafe(loopback_flight):
    """GIVEN 20 vehicles hovering, vehicle 13 blinded from FAULT_AT (its failsafe and its disarm),
    flown to 1.5 s past it
    WHEN the final status is rendered to text at the default width (160)
    THEN every vehicle has exactly one row (id, group, module, channel; a missing vehicle or one
    shown twice fails), 13 disarmed and flagged TRACK and all others flying, every group its
    line with 5 vehicles, and both failsafe events of vehicle 13 are shown with their times."""
    f = fly(loopback_flight(n=20, duration=10.0, blind={12: FAULT_AT}), max_time=FAULT_AT + 1.5)
    status = f.sup.status()
    text = render_text(status, 160)
    print(text)
    lines = text.splitlines()
    rows = [ln.split() for ln in lines if ln.split()[:1] and ln.split()[0].isdigit() and len(ln.split()) > 5]
    by_id = {int(r[0]): r for r in rows}
    assert sorted(by_id) == list(range(1, 21)) and len(rows) == 20
    for v in f.cfg.vehicles:
        r = by_id[v.sysid]
        assert r[1] == v.group and r[2] == v.radio_module and r[3] == str(v.channel)
    assert by_id[13][4] == "disarmed" and all(by_id[s][4] == "flying" for s in by_id if s != 13)
    assert "TRACK" in by_id[13] and not any("TRACK" in by_id[s] for s in by_id if s != 13)
    for g in ("g1", "g2", "g3", "g4"):
        assert any(ln.split()[:2] == [g, "5"] for ln in lines), f"group {g} missing"
    failsafes = [e for e in status.events if e.source == "vehicle 13"]
    assert [e.text for e in failsafes] == ["unseen by mocap for 100 ms: level, descending",
                                           "unseen by mocap for 1.0 s: disarming"]
    for e in failsafes:
        assert any(f"{e.t:.2f}" in ln and "vehicle 13" in ln and e.text[:30] in ln for ln in lines), e
