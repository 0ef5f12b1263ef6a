"""``microswarm export LOGDIR --mcap FILE``: a flight read back from its MCAP file with the `mcap`
reader and protobuf decoded from the file's own schemas, against the tlogs read with pymavlink."""
import collections
import json

import numpy as np
import pytest
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from microswarm.bridge.mavlink.boundary import ned_to_enu
from microswarm.cli import main

from flights import FAULT_AT, build_flight, fly
from tlogs import read_tlog

N = 3
BLIND = 3            # vehicle 3 goes unseen by mocap at FAULT_AT: its failsafe events go into /events


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A 3-vehicle hover whose vehicle 3 goes unseen at FAULT_AT, exported through the command line."""
    d = tmp_path_factory.mktemp("mcap")
    f = fly(build_flight(d / "log", N, duration=3.0, blind={BLIND - 1: FAULT_AT}))
    assert main(["export", str(f.log_dir), "--mcap", str(d / "flight.mcap")]) == 0
    return f, d / "flight.mcap"


class JsonDecoders(McapDecoderFactory):
    """JSON messages decoded with json (mcap's reader brings none for them)."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def _messages(path):
    """{topic: [(log_time [ns], schema name, encoding, decoded)]} of every message, by the mcap reader."""
    out = collections.defaultdict(list)
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory(), JsonDecoders()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            out[channel.topic].append((message.log_time, schema.name, channel.message_encoding, decoded))
    return out


@pytest.mark.flight
def test_every_channel_holds_one_message_per_tlog_frame_of_its_kind(exported):
    """GIVEN a logged 3-vehicle flight with failsafe events, exported to MCAP
    WHEN the MCAP file is read back with the mcap reader and each tlog with pymavlink
    THEN every expected topic is there with Foxglove's schema, and each vehicle's pose, reference,
    setpoint, telemetry and state channels hold exactly as many messages as its tlog holds
    ATT_POS_MOCAP, POSITION_TARGET_LOCAL_NED, SET_ATTITUDE_TARGET, vehicle frames and vehicle
    HEARTBEATs; /events as many as the bridge's STATUSTEXTs (each a whole text)."""
    f, path = exported
    got = _messages(path)
    schemas = {"/room": "foxglove.SceneUpdate", "/scene": "foxglove.SceneUpdate", "/events": "foxglove.Log"}
    texts = 0
    for s in range(1, N + 1):
        frames = read_tlog(f.log_dir / f"vehicle-{s}.tlog")
        base = collections.Counter(m.get_type() for m in frames if m.get_srcSystem() == 255)
        own = [m for m in frames if m.get_srcSystem() == s]
        chunks = [m for m in frames if m.get_srcSystem() == 255 and m.get_type() == "STATUSTEXT"]
        texts += sum(1 for m in chunks if m.id == 0 or m.chunk_seq == 0)
        expect = {f"/vehicle{s}/pose": base["ATT_POS_MOCAP"],
                  f"/vehicle{s}/reference": base["POSITION_TARGET_LOCAL_NED"],
                  f"/vehicle{s}/setpoint": base["SET_ATTITUDE_TARGET"],
                  f"/vehicle{s}/telemetry": len(own),
                  f"/vehicle{s}/state": sum(1 for m in own if m.get_type() == "HEARTBEAT")}
        for topic, n in expect.items():
            assert n > 0, topic
            assert len(got[topic]) == n, topic
        schemas.update({f"/vehicle{s}/pose": "foxglove.PoseInFrame", f"/vehicle{s}/reference": "foxglove.PoseInFrame",
                        f"/vehicle{s}/setpoint": "microswarm.Setpoint", f"/vehicle{s}/telemetry": "microswarm.Telemetry",
                        f"/vehicle{s}/state": "microswarm.State"})
        # the telemetry channel is the vehicle's frames in order: names and sequence numbers as pymavlink reads them
        tel = [d for *_, d in sorted(got[f"/vehicle{s}/telemetry"], key=lambda m: m[0])]
        assert [(d["msg"], d["seq"]) for d in tel] == [(m.get_type(), m.get_seq()) for m in own]
    assert texts > 0                                   # the blind vehicle's events
    assert len(got["/events"]) == texts
    assert set(got) == set(schemas)
    for topic, name in schemas.items():
        assert {m[1] for m in got[topic]} == {name}, topic
    assert len(got["/room"]) == 1


@pytest.mark.flight
def test_poses_are_the_mocap_samples_in_enu_at_their_record_times(exported):
    """GIVEN the exported flight
    WHEN vehicle 1's /vehicle1/pose messages are compared with its ATT_POS_MOCAP frames (pymavlink, NED)
    THEN each message's log time is its record's time (to 1 us) and its position the frame's,
    turned to ENU (x east = NED y, z up = -NED z: a wrong frame change would swap or negate them)."""
    f, path = exported
    got = sorted(_messages(path)["/vehicle1/pose"], key=lambda m: m[0])
    frames = [m for m in read_tlog(f.log_dir / "vehicle-1.tlog", ("ATT_POS_MOCAP",))]
    t = np.array([m[0] for m in got]) * 1e-9
    assert np.allclose(t, [m._timestamp for m in frames], atol=2e-6, rtol=0)
    p = np.array([[d.pose.position.x, d.pose.position.y, d.pose.position.z] for *_, d in got])
    ned = np.array([[m.x, m.y, m.z] for m in frames])
    assert np.allclose(p, ned_to_enu(ned), atol=1e-6)
    assert p[:, 2].max() > 0.9                          # it flew at the hover height, z up
    assert {d.frame_id for *_, d in got} == {"world"}


@pytest.mark.flight
def test_the_scene_draws_the_room_every_vehicle_and_its_trail(exported):
    """GIVEN the exported flight
    WHEN the /room and /scene SceneUpdates are decoded
    THEN the room is the configured one (its 12 edges span -3..3 m, 0..2.5 m), the scene comes at
    10 Hz of flight time, and in mid-flight every vehicle is an entity with a box, a reference
    sphere and a trail, the unseen vehicle without its box after FAULT_AT + 0.5 s."""
    f, path = exported
    got = _messages(path)
    room = got["/room"][0][3].entities[0].lines[0]
    pts = np.array([[p.x, p.y, p.z] for p in room.points])
    assert len(pts) == 24
    assert np.allclose(pts.min(axis=0), [-3, -3, 0]) and np.allclose(pts.max(axis=0), [3, 3, 2.5])
    scene = sorted(got["/scene"], key=lambda m: m[0])
    dt = np.diff([m[0] for m in scene]) * 1e-9
    assert np.allclose(dt, 0.1, atol=1e-6)
    t0 = f.sup.clock.wall_epoch
    mid = min(scene, key=lambda m: abs(m[0] * 1e-9 - t0 - (FAULT_AT - 1.0)))[3]
    assert [e.id for e in mid.entities] == [f"vehicle{s}" for s in range(1, N + 1)]
    for e in mid.entities:
        assert len(e.cubes) == 1 and len(e.spheres) == 1 and len(e.lines[0].points) > 10
    late = min(scene, key=lambda m: abs(m[0] * 1e-9 - t0 - (FAULT_AT + 1.0)))[3]
    assert [len(e.cubes) for e in late.entities] == [1, 1, 0]


@pytest.mark.flight
def test_setpoints_and_states_are_plain_json_a_plot_panel_reads(exported):
    """GIVEN the exported flight
    WHEN vehicle 1's setpoint and state channels are read
    THEN setpoints carry a unit quaternion and a thrust in 0..1, and the states go from disarmed
    through flying back to disarmed, armed only in between."""
    _, path = exported
    got = _messages(path)
    sp = [d for *_, d in got["/vehicle1/setpoint"]]
    q = np.array([s["q"] for s in sp])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    assert all(0.0 <= s["thrust"] <= 1.0 for s in sp)
    states = [d for *_, d in sorted(got["/vehicle1/state"], key=lambda m: m[0])]
    names = [s["state"] for s in states]
    assert names[0] == "disarmed" and names[-1] == "disarmed" and "flying" in names
    assert all(s["armed"] for s in states if s["state"] == "flying")


def test_export_of_a_directory_without_a_log_is_one_line_and_exit_2(tmp_path, capsys):
    """GIVEN an empty directory, and an MCAP path that exists
    WHEN exported
    THEN exit 2 with one line naming the directory (the file) and nothing is written."""
    assert main(["export", str(tmp_path), "--mcap", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(tmp_path) in err[0]
    assert not (tmp_path / "x.mcap").exists()
    (tmp_path / "manifest.json").write_text('{"format": 1, "vehicles": []}')
    (tmp_path / "there.mcap").write_text("keep")
    assert main(["export", str(tmp_path), "--mcap", str(tmp_path / "there.mcap")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert (tmp_path / "there.mcap").read_text() == "keep"
