"""``microswarm report``: metrics against ground truth, eq. 10 on a synthetic log, plots of 20 vehicles."""
import argparse
import json
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.control import reference as ref_mod
from microswarm.trajectory import sequence
from microswarm.bridge.logs import report
from microswarm.bridge.daemon.scenario import Scenario
from microswarm.bridge.phases import FLYING
from microswarm.cli import main
from microswarm.config import load_config

from flights import build_flight, fly



def run_cli(module, *argv) -> int:
    parser = argparse.ArgumentParser()
    module.add_parser(parser.add_subparsers(dest="command"))
    return module.run(parser.parse_args(list(argv)))


# -- (1) a loopback formation flight against the plant's ground truth ---------------------

@pytest.fixture(scope="module")
def formation_flight(tmp_path_factory):
    """4 vehicles (one group) hover, move 0.6 m together, hover, move back, land; the plant's
    true position and the node's reference are recorded at every control tick."""
    cfg = load_config(None, n_sim=4)
    shift = np.array([0.6, 0.3, 0.2])
    plan = {}
    for v in cfg.vehicles:
        a = np.array([v.start[0], v.start[1], 1.0])
        plan[v.sysid] = sequence(ref_mod.smooth_move(a, a + shift, 0.0, 3.0),
                                 ref_mod.smooth_move(a + shift, a, 6.0, 3.0))
    flight = build_flight(tmp_path_factory.mktemp("formation") / "log", cfg=cfg, seed=5,
                          scenario=Scenario("plan", 0.0, cfg["flight"], cfg["layout"]["hover_height"], plan=plan))
    sup, fleet, log = flight.sup, flight.fleet, flight.log
    truth = {v.sysid: [] for v in cfg.vehicles}        # (t, true pos, reference pos) per active tick
    for node in sup.host.nodes:
        def tick(t, commands=(), node=node, inner=node.tick):
            inner(t, commands)
            for v in node.vehicles:
                if v.state in FLYING:
                    truth[v.sysid].append((t, *fleet.plant.pos[sup.index[v.sysid]], *node.ref_now.pos[v.index]))
        node.tick = tick
    summary = fly(flight, max_time=60).summary
    assert all(v["state"] == "disarmed" for v in summary["vehicles"].values()), summary["events"]
    assert run_cli(report, "report", str(log.dir)) == 0
    rep = json.loads((log.dir / "report" / "report.json").read_text())
    return rep, {s: np.array(x) for s, x in truth.items()}, cfg


def _in(t, spans, phase):
    sel = np.zeros(len(t), bool)
    for s in spans:
        if s["phase"] == phase:
            sel |= (t >= s["t0"] - 1e-6) & (t < s["t1"] - 1e-6)
    return sel


@pytest.mark.flight
def test_metrics_match_ground_truth_within_mocap_noise(formation_flight):
    """GIVEN a loopback formation flight of 4 vehicles in one group (hover, a 0.6 m move together,
    hover, the move back, landing), its report, and the plant's true positions and the node's
    references at every control tick (truth the report never sees: it reads the mocap samples
    of the tlogs)
    WHEN the report's phases and metrics are compared with the same quantities of the truth
    THEN each vehicle's phases are the flight's (take-off of 2.5 s, settle, hover, trajectory,
    settle, hover, trajectory, settle, landing); its hover std per axis, tracking RMS and
    maximum agree with the truth's within 3 mocap sigma (4x for the maximum), the errors being
    larger than that noise; the group's formation and local errors of eq. 10 agree with the
    truth's; every vehicle got 100 Hz of setpoints without gaps and lossless telemetry; and the
    separation is about the grid spacing, above the default safety distance, with no violation."""
    rep, truth, cfg = formation_flight
    tol = 3 * cfg["sim"]["mocap_pos_std"]          # [m] the report sees truth through this noise
    steady = {}
    for s, x in truth.items():
        v = rep["vehicles"][str(s)]
        t, err = x[:, 0], x[:, 1:4] - x[:, 4:7]
        # the phases found from the references are the flight's: take-off, hover, a move,
        # hover, a move back, landing, with take-off (2.5 s) as flown
        names = [p["phase"] for p in v["phases"]]
        assert names == ["take-off", "settle", "hover", "trajectory", "settle", "hover", "trajectory",
                         "settle", "landing"], names
        take_off = v["phases"][0]
        assert abs(take_off["t1"] - take_off["t0"] - 2.5) < 0.1
        # hover std per axis, tracking RMS and maximum agree with the truth over the same spans
        hover, moving = _in(t, v["phases"], "hover"), _in(t, v["phases"], "trajectory")
        std_true = err[hover].std(axis=0)
        norm = np.linalg.norm(err[moving], axis=1)
        print(f"vehicle {s}: hover std {np.round(1e3 * std_true, 2)} mm (truth) "
              f"{np.round(1e3 * np.array(v['hover_std_m']), 2)} mm (report); tracking rms "
              f"{1e3 * np.sqrt(np.mean(norm ** 2)):.2f} / {1e3 * v['tracking_rms_m']:.2f} mm")
        assert np.allclose(v["hover_std_m"], std_true, atol=tol)
        assert abs(v["tracking_rms_m"] - np.sqrt(np.mean(norm ** 2))) < tol
        assert abs(v["tracking_max_m"] - norm.max()) < 4 * tol
        assert std_true.max() > 2 * tol              # the errors are real, not noise-sized
        steady[s] = {round(tk, 4): e for tk, e, ok in zip(t, err, hover | moving) if ok}
    # the formation and local errors of eq. 10 agree with those of the true positions
    common = sorted(set.intersection(*(set(d) for d in steady.values())))
    e = np.array([[steady[s][tk] for s in truth] for tk in common])          # (ticks, q, 3)
    e_f = e.mean(axis=1)
    g = rep["groups"]["g1"]
    ef_true = np.sqrt(np.mean(np.sum(e_f ** 2, axis=1)))
    el_true = np.sqrt(np.mean(np.sum((e - e_f[:, None]) ** 2, axis=2)))
    print(f"e_f rms {1e3 * ef_true:.2f} / {1e3 * g['formation_error_rms_m']:.2f} mm, "
          f"e_l rms {1e3 * el_true:.2f} / {1e3 * g['local_error_rms_m']:.2f} mm")
    assert g["vehicles"] == [1, 2, 3, 4]
    assert abs(g["formation_error_rms_m"] - ef_true) < tol
    assert abs(g["local_error_rms_m"] - el_true) < tol
    # rates, separation and the rest of the contract are there
    for v in rep["vehicles"].values():
        assert abs(v["setpoint_rate_hz"] - 100.0) < 1.0 and v["max_setpoint_gap_s"] < 0.025
        assert v["telemetry"]["loss"] == 0.0 and v["time_in_state_s"]["flying"] > 10
    # (the vehicles started on the default grid; moving together they keep about its spacing,
    # which stays above the safety distance: a newcomer's first report shows no violation)
    spacing = cfg["layout"]["spacing"]
    assert spacing - 0.05 < rep["min_horizontal_separation_m"] <= spacing + 0.05
    assert rep["safety_distance_source"] == "default" and rep["safety_distance_m"] == 0.35
    assert not rep["separation_below_safety_distance"]


# -- (2) eq. 10 on a synthetic log with known offsets -------------------------------------

def write_tlog(path, records):
    """records: (unix time [s], frame bytes) in order."""
    with open(path, "wb") as f:
        for t, frame in records:
            f.write(struct.pack(">Q", int(round(t * 1e6))) + frame)


def ned(p):
    return [float(p[1]), float(p[0]), -float(p[2])]


def synthetic_log(directory, refs, errors, t, drop=None, fmt=1, epoch=1.7e9):
    """A log of vehicles holding still at refs[sysid] (ENU), mocap samples at the tick times
    t [s] with position refs + errors[sysid](t); ``drop`` {sysid: tick indices} without mocap."""
    directory.mkdir(parents=True, exist_ok=True)
    manifest = {"format": fmt, "software": "test", "started_at": "2025-01-01T00:00:00+00:00", "config": {},
                "airframe": {}, "vehicles": [{"sysid": s, "group": "a", "radio_module": "r", "channel": k}
                                             for k, s in enumerate(refs)]}
    (directory / "manifest.json").write_text(json.dumps(manifest))
    for s, r in refs.items():
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        out = []
        for k, tk in enumerate(t):
            out.append((epoch + tk, mav.position_target_local_ned_encode(
                int(round(tk * 1e3)), mavlink.MAV_FRAME_LOCAL_NED, 0, *ned(r), 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)))
            if drop is None or k not in drop.get(s, ()):
                out.append((epoch + tk, mav.att_pos_mocap_encode(
                    int(round((epoch + tk) * 1e6)), [1, 0, 0, 0], *ned(r + errors[s][k])).pack(mav)))
        write_tlog(directory / f"vehicle-{s}.tlog", out)


def test_formation_and_local_errors_of_known_offsets_come_out_exactly(tmp_path):
    """GIVEN a synthetic log of three vehicles holding still, their errors a common part c(t) that
    varies (so RMS differs from mean and max) plus a constant local part l_q with zero mean, all
    values multiples of 2^-10 m so that float32 frames carry them exactly; vehicle 2 misses 3
    mocap frames (left out for the group)
    WHEN it is reported
    THEN e_f is exactly c(t) and e_lq exactly l_q (eq. 10), over the frames all three have; each
    vehicle's hover std per ENU axis is that of c (a NED/ENU swap would exchange x and y), its
    only phase hover, no tracking RMS; and the minimum separation is the closest pair's (7 and
    2: 0.5 m apart, errors differing by 6 u in x)."""
    u = 2.0 ** -10
    t = np.arange(400) * 0.01
    c = np.stack([np.round(8 * np.sin(t)) * u, np.round(5 * np.cos(3 * t)) * u, np.full_like(t, 2 * u)], axis=1)
    local = {7: np.array([3, 0, 2]) * u, 2: np.array([-3, 1, -2]) * u, 5: np.array([0, -1, 0]) * u}
    refs = {7: np.array([1.0, 0.5, 1.0]), 2: np.array([1.5, 0.5, 1.0]), 5: np.array([1.0, 1.0, 1.25])}
    drop = {2: {10, 11, 250}}                    # frames one vehicle misses are left out for the group
    synthetic_log(tmp_path / "log", refs, {s: c + local[s] for s in refs}, t, drop)
    assert run_cli(report, "report", str(tmp_path / "log"), "--out", str(tmp_path / "out"), "--no-plots") == 0
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    keep = np.setdiff1d(np.arange(len(t)), sorted(drop[2]))
    g = rep["groups"]["a"]
    assert g["vehicles"] == [7, 2, 5] and g["frames"] == len(keep)
    assert g["formation_error_rms_m"] == pytest.approx(np.sqrt(np.mean(np.sum(c[keep] ** 2, axis=1))), abs=1e-9)
    assert g["local_error_rms_m"] == pytest.approx(np.sqrt(np.mean([l @ l for l in local.values()])), abs=1e-9)
    # the hover std per ENU axis is that of c (a NED/ENU swap would exchange x and y)
    for s in refs:
        v = rep["vehicles"][str(s)]
        kept = keep if s == 2 else np.arange(len(t))
        assert v["hover_std_m"] == pytest.approx(list(c[kept].std(axis=0)), abs=1e-9)
        assert [p["phase"] for p in v["phases"]] == ["hover"] and v["tracking_rms_m"] is None
    # the separation is the closest pair's (7 and 2: 0.5 m apart, errors differ by 6 u in x)
    sep = rep["min_horizontal_separation"]
    assert sep["pair"] == [7, 2]
    assert sep["distance_m"] == pytest.approx(np.min(np.hypot(0.5 - 6 * u, u)), abs=1e-5)


def test_newer_format_is_refused_with_exit_2(tmp_path, capsys):
    """GIVEN a synthetic log whose manifest says format 99, and a directory that does not exist
    WHEN each is reported
    THEN both exit 2, the first saying its format is newer than this reader's (1)."""
    t = np.arange(10) * 0.01
    synthetic_log(tmp_path / "log", {1: np.zeros(3) + 1}, {1: np.zeros((10, 3))}, t, fmt=99)
    assert run_cli(report, "report", str(tmp_path / "log")) == 2
    err = capsys.readouterr().err
    assert "manifest.json: format: log format 99 is newer than this reader's (1)" in err
    assert run_cli(report, "report", str(tmp_path / "nowhere")) == 2


def test_missing_tlog_is_named_and_the_rest_reported(tmp_path, capsys):
    """GIVEN a synthetic log of two vehicles holding still without error, vehicle 2's tlog deleted
    WHEN it is reported
    THEN it exits 0 naming the missing tlog, reports vehicle 1 (zero hover std) and has no hover
    std for vehicle 2."""
    t = np.arange(100) * 0.01
    synthetic_log(tmp_path / "log", {1: np.ones(3), 2: np.ones(3) + 1}, {1: np.zeros((100, 3)), 2: np.zeros((100, 3))}, t)
    (tmp_path / "log" / "vehicle-2.tlog").unlink()
    assert run_cli(report, "report", str(tmp_path / "log"), "--no-plots") == 0
    assert "vehicle-2.tlog: missing" in capsys.readouterr().err
    rep = json.loads((tmp_path / "log" / "report" / "report.json").read_text())
    assert rep["vehicles"]["1"]["hover_std_m"] == [0.0, 0.0, 0.0] and rep["vehicles"]["2"]["hover_std_m"] is None


# -- (4) plots of a 20-vehicle flight -----------------------------------------------------

def png_size(path):
    """(width, height) [px] from a PNG's signature and IHDR chunk; fails on anything else."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name}: not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.mark.flight
def test_plots_of_a_20_vehicle_flight_are_valid_images(tmp_path):
    """GIVEN a 1 s hover of 20 vehicles (4 groups) flown with `microswarm fly --fast`
    WHEN it is reported with plots
    THEN the report has the 20 vehicles and 4 groups and the five plots, each a PNG of the
    configured size (read by its header and by matplotlib) that is not blank."""
    import matplotlib.image
    log = tmp_path / "log"
    assert main(["fly", "--sim", "20", "--duration", "1", "--headless", "--fast", "--log", str(log)]) == 0
    assert run_cli(report, "report", str(log)) == 0
    rep = json.loads((log / "report" / "report.json").read_text())
    assert len(rep["vehicles"]) == 20 and len(rep["groups"]) == 4
    expected = (int(report.FIG_SIZE[0] * report.FIG_DPI), int(report.FIG_SIZE[1] * report.FIG_DPI))
    assert set(rep["plots"]) == {"trajectories", "formation_errors", "hover_std", "setpoint_rate", "latency"}
    for name, file in rep["plots"].items():
        path = log / "report" / file
        assert png_size(path) == expected, name
        img = matplotlib.image.imread(path)
        assert img.shape[:2] == (expected[1], expected[0])
        assert img[..., :3].std() > 0.05, f"{name} is blank"


def test_a_log_that_did_not_end_normally_is_flagged(tmp_path, capsys):
    """GIVEN a finished flight's log whose manifest then loses ``ended_at`` (what a killed
    daemon leaves) and gains ``log_incomplete`` (what a full disk leaves)
    WHEN ``microswarm report`` reads it
    THEN it still writes the report (exit 0) and says, one line each on stderr, that the
    flight did not end normally and that the log is incomplete (it said nothing)."""
    log = tmp_path / "f"
    assert main(["fly", "--sim", "1", "--duration", "1", "--headless", "--fast", "--log", str(log)]) == 0
    m = json.loads((log / "manifest.json").read_text())
    del m["ended_at"]
    m["log_incomplete"] = "No space left on device"
    (log / "manifest.json").write_text(json.dumps(m))
    capsys.readouterr()
    assert main(["report", str(log), "--out", str(tmp_path / "r")]) == 0
    err = capsys.readouterr().err
    assert "no ended_at: the flight did not end normally" in err
    assert "log_incomplete: No space left on device" in err
