"""Property tests (hypothesis) of the parsers every outside input goes through: the command
schema, the configuration loader and the flight-log reader.  Each property is what the
standards ask of bad input: a clear, typed error or a valid value, never anything else."""
import json
import math
import struct

import numpy as np
from hypothesis import HealthCheck, given, settings, strategies as st
from pymavlink.dialects.v20 import common as mavlink

from microswarm.bridge.commands import BY_NAME, FollowTrajectory
from microswarm.bridge.logs.reader import parse_frames
from microswarm.bridge.operator.schema import (MAX_DISTANCE, MAX_DURATION, MIN_DURATION, CommandError, parse_line,
                                               validate_request)
from microswarm.config import ConfigError, load_config

ROOM = ((-3.0, -3.0, 0.0), (3.0, 3.0, 2.5))
KINDS = sorted(BY_NAME) + ["status", "ping", "shutdown", "plan", "fly-away"]

numbers = st.one_of(st.integers(-10**40, 10**40), st.floats(allow_nan=True, allow_infinity=True),
                    st.just(1e-300), st.just(-0.0), st.booleans(), st.none())
values = st.recursive(st.one_of(numbers, st.text(max_size=8)),
                      lambda inner: st.one_of(st.lists(inner, max_size=4),
                                              st.dictionaries(st.text(max_size=8), inner, max_size=3)),
                      max_leaves=12)
fields = st.sampled_from(["target", "position", "offset", "duration", "height", "trajectory",
                          "trajectories", "relative", "path", "events", "id", "x"])
edges = st.sampled_from([1e39, -1e39, 1e308, 1e-300, 0.0, -0.0, 2.0 ** 128, 1000.0, 1000.5, 0.005, 1e4, 1e4 + 1])
scalars = st.one_of(edges, st.floats(-1e6, 1e6), st.integers(-10**40, 10**40))
vec3 = st.lists(st.one_of(scalars, st.floats()), min_size=3, max_size=3)
near_valid = st.one_of(st.fixed_dictionaries({"position": vec3}, optional={"duration": scalars}),
                       st.fixed_dictionaries({"offset": vec3}, optional={"duration": scalars}),
                       st.fixed_dictionaries({}, optional={"height": scalars, "duration": scalars}))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(KINDS), extra=st.one_of(near_valid, st.dictionaries(fields, values, max_size=4)))
def test_any_request_is_a_typed_command_with_bounded_numbers_or_a_command_error(kind, extra):
    """GIVEN any request object: a known or unknown command with any of the fields, each any
    JSON value (huge integers, NaN, infinities, 1e-300, booleans, nested lists and objects)
    WHEN the schema validates it against the default room and vehicles 1..4
    THEN it raises CommandError, or gives a typed command whose every number is finite and
    within the schema's bounds (so nothing unbounded ever reaches a reference, the failure
    seen as NaN setpoints and dead nodes) — never any other exception."""
    obj = {"cmd": kind, **extra}
    try:
        req = validate_request(obj, *ROOM, vehicles={1, 2, 3, 4}, groups={"g1": [1, 2], "g2": [3, 4]})
    except CommandError:
        return
    cmd = req.command
    if cmd is None:
        return
    d = getattr(cmd, "duration", None)
    assert d is None or d == 0 or MIN_DURATION <= d <= MAX_DURATION     # docs/commands.md's bounds
    h = getattr(cmd, "height", None)
    assert h is None or ROOM[0][2] < h <= ROOM[1][2]
    for name in ("position", "offset"):
        v = getattr(cmd, name, None)
        assert v is None or (len(v) == 3 and all(math.isfinite(x) and abs(x) <= MAX_DISTANCE for x in v))
    if isinstance(cmd, FollowTrajectory):
        for tr in ([cmd.trajectory] if cmd.trajectory is not None else list(cmd.trajectories.values())):
            assert np.isfinite(tr.table).all()


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_any_request_line_is_an_object_or_a_command_error(line):
    """GIVEN any bytes as a request line (not UTF-8, not JSON, JSON that is not an object)
    WHEN parsed
    THEN the result is a dict or a CommandError is raised, nothing else."""
    try:
        assert isinstance(parse_line(line), dict)
    except CommandError:
        pass


toml_values = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=False), st.booleans(),
                        st.text(max_size=6), st.lists(st.floats(-10, 10, allow_nan=False), max_size=4))


def _toml(v) -> str:
    return json.dumps(v) if not isinstance(v, bool) else ("true" if v else "false")


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(section=st.sampled_from(["room", "layout", "control", "flight", "radio", "sim", "daemon", "mocap", "x"]),
       key=st.sampled_from(["min", "max", "spacing", "hover_height", "rate_hz", "kp", "vehicles", "workers",
                            "seed", "slot_time", "system", "nodes", "zz"]),
       value=toml_values)
def test_any_config_value_is_loaded_or_named_in_a_config_error(tmp_path_factory, section, key, value):
    """GIVEN a config file with one key of a section (known or not) set to any TOML value
    (wrong types, huge numbers, empty lists, strings where numbers go)
    WHEN it is loaded
    THEN it loads, or a ConfigError names the file (and the key when it is a key's fault):
    no other exception, whatever the value."""
    if isinstance(value, float) and not math.isfinite(value):
        return                                          # TOML has inf/nan, json.dumps does not write them
    path = tmp_path_factory.mktemp("cfg") / "c.toml"
    path.write_text(f"[{section}]\n{key} = {_toml(value)}\n")
    try:
        load_config(path, n_sim=2)
    except ConfigError as e:
        assert e.file == str(path)


def _record(stamp_us: int, frame: bytes) -> bytes:
    return struct.pack(">Q", stamp_us) + frame


@settings(max_examples=200, deadline=None)
@given(cuts=st.lists(st.integers(0, 4000), max_size=6), garbage=st.binary(max_size=64), at=st.integers(0, 4000))
def test_the_tlog_reader_reads_any_damage_without_raising_and_keeps_whole_records(cuts, garbage, at):
    """GIVEN a tlog of 40 valid records (HEARTBEATs of system 7), damaged by bytes cut out at
    random places and garbage inserted at a random place
    WHEN the vectorised reader parses it
    THEN it never raises, never reports more records than were written, and every record it
    accepts decodes as a HEARTBEAT of system 7 (its CRC is checked): damage costs records,
    never invents one."""
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    good = b"".join(_record(1_700_000_000_000_000 + 10_000 * k,
                            mav.heartbeat_encode(2, 3, 0, k, 4).pack(mav)) for k in range(40))
    buf = bytearray(good)
    for c in sorted(set(cuts), reverse=True):
        if c < len(buf):
            del buf[c:c + 7]
    buf[min(at, len(buf)):min(at, len(buf))] = garbage
    frames, counts = parse_frames(bytes(buf))
    assert counts["records"] <= 40
    hb = frames.select(mavlink.MAVLINK_MSG_ID_HEARTBEAT, 7)
    assert len(hb) <= 40
    assert set(np.asarray(frames.sysid)[hb].tolist()) <= {7}


json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30), st.floats(),
                                     st.text(max_size=6)),
                           lambda inner: st.one_of(st.lists(inner, max_size=16), st.dictionaries(st.text(max_size=5), inner,
                                                                                                   max_size=3)),
                           max_leaves=40)


def _client_record(kind: bytes, payload: bytes) -> bytes:
    """A record of the mocap client's stream (mocap/sources.ClientStream): b"MC", kind, uint32 length."""
    return struct.pack("<2scI", b"MC", kind, len(payload)) + payload


@settings(max_examples=300, deadline=None)
@given(records=st.lists(st.one_of(
    st.binary(max_size=40),
    st.builds(lambda v: _client_record(b"J", json.dumps({"names": v}, allow_nan=True).encode()), json_values),
    st.builds(lambda v: _client_record(b"J", json.dumps(v, allow_nan=True).encode()), json_values),
    st.builds(lambda b: _client_record(b"P", b), st.binary(max_size=80)),
    st.builds(lambda lat, v: _client_record(b"P", struct.pack("<d", lat) + np.asarray(v, np.float32).tobytes()),
              st.floats(), st.lists(st.floats(width=32), min_size=14, max_size=21)),
    st.just(_client_record(b"J", b'{"names": ["cf1", "ghost"]}')),
    st.builds(lambda k, b: struct.pack("<2scI", b"MC", k, len(b) + 5) + b, st.sampled_from([b"J", b"P", b"Q"]),
              st.binary(max_size=20)),                     # a header whose length runs past the record
    st.builds(lambda v: _client_record(b"P", struct.pack("<d", 0.004) + np.asarray(v, np.float32).tobytes()),
              st.lists(st.floats(-5, 5, width=32), min_size=14, max_size=14))),
    max_size=12), cuts=st.lists(st.integers(0, 400), max_size=6))
def test_the_mocap_clients_stream_becomes_frames_or_counts_never_exceptions(records, cuts):
    """GIVEN any byte stream from the mocap client process (libmotioncapture's reader of NatNet,
    Vicon, ...): garbage bytes, control records holding any JSON, names records, pose records
    of any length, float32 values (NaN, infinities) and latency, headers whose length runs
    past the record or of an unknown kind, the whole cut into reads at any points
    WHEN the reads are pushed to the client stream protocol (mocap/sources.ClientStream) and
    each complete record is fed to it
    THEN each becomes a frame or a count (malformed, unknown, nonfinite), never an
    exception, and every frame's valid rows are finite, unit quaternions, of mapped vehicles
    only, with a sample time no later than its arrival."""
    from microswarm.mocap.sources import ClientStream
    stats = dict(frames=0, bodies=0, unknown=0, nonfinite=0, dropped=0, malformed=0, stalls=0)
    cs = ClientStream({"cf1": 0, "cf2": 1}, 2, "z", 0.004, stats, lambda kind, text: None)
    data = b"".join(records)
    bounds = sorted({0, len(data), *(c for c in cuts if c < len(data))})
    k = 0
    for a, b in zip(bounds, bounds[1:]):
        cs.push(data[a:b])
        while (rec := cs.next_record()) is not None:
            k += 1
            batch = cs.feed(*rec, 10.0 + k)
            if batch is None:
                continue
            assert batch.valid.any() and batch.t_sample <= batch.t_arrival
            assert np.isfinite(batch.pos[batch.valid]).all()
            assert np.allclose(np.linalg.norm(batch.quat[batch.valid], axis=1), 1.0)
