"""The onboard facts file (microswarm/onboard.toml, microswarm/onboard.py) against the
firmware built from it: the parameter table through the binding and over MAVLink, the
states and the tick rate the loopback uses, and the loader's errors on malformed files.
"""
import dataclasses
import tomllib

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from microswarm import onboard
from microswarm.airframe import GRAVITY, load_airframe
from microswarm.errors import ConfigError
from microswarm.onboard import DEFAULT_ONBOARD, ONBOARD, load_onboard, onboard_from_dict

fw = pytest.importorskip("microswarm.bridge.loopback.firmware")

AF = load_airframe()
README = DEFAULT_ONBOARD.parents[1] / "firmware_c" / "README.md"


def f32(v):
    return float(np.float32(v))




def raw_toml():
    return tomllib.loads(DEFAULT_ONBOARD.read_text())


# ---------------- the firmware equals the file ----------------

def test_c_parameter_table_equals_the_toml(core):
    """GIVEN the firmware's host library built from onboard.toml
    WHEN its parameter table is read through the binding
    THEN names, order, writability, defaults (airframe ones resolved against micro75) and
    ranges are the file's, to float32 rounding."""
    table = core.param_table()
    defaults = ONBOARD.defaults(AF)
    assert [p["name"] for p in table] == list(ONBOARD.param_names)
    for c, p in zip(table, ONBOARD.params):
        assert c["writable"] == p.writable, p.name
        assert c["default"] == pytest.approx(f32(defaults[p.name]), rel=1e-6), p.name
        if p.writable:
            assert (c["min"], c["max"]) == (f32(p.min), f32(p.max)), p.name
        else:
            assert c["min"] == c["max"] == c["default"], p.name   # read-only: the value itself


def test_param_request_list_reports_the_toml_defaults():
    """GIVEN a freshly booted loopback vehicle (system 1)
    WHEN the base station sends PARAM_REQUEST_LIST and lets it tick until every reply is out
    THEN it lists every parameter of onboard.toml once, with param_count the table size and
    each value the file's default."""
    vehicles = fw.FirmwareFleet([1])
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = mavlink.MAVLink(None)
    vehicles.rx(0, gcs.param_request_list_encode(1, 1).pack(gcs))
    data = bytearray()
    for _ in range(2 * len(ONBOARD.params)):     # one PARAM_VALUE per tick, with slack
        vehicles.step(np.zeros((1, 3)), [[0.0, 0.0, GRAVITY]])
        data += vehicles.tx(0)
    values = [m for m in rx.parse_buffer(bytes(data)) or [] if m.get_type() == "PARAM_VALUE"]
    assert [m.param_id for m in values] == list(ONBOARD.param_names)
    assert {m.param_count for m in values} == {len(ONBOARD.params)}
    defaults = ONBOARD.defaults(AF)
    for m in values:
        assert m.param_value == pytest.approx(defaults[m.param_id], rel=1e-6), m.param_id
        assert m.param_type == mavlink.MAV_PARAM_TYPE_REAL32


def test_estimator_defaults_come_from_the_table_and_ranges_are_enforced(core):
    """GIVEN the binding's estimator step with no gains given (the firmware's defaults)
    WHEN it is compared with the same step given the TOML's estimator defaults by name,
    and then given EST_KP above its max
    THEN the two steps agree bit for bit, and the out-of-range gain raises ValueError naming it."""
    est = {p.name: p.default for p in ONBOARD.params if p.name.startswith("EST_")}
    args = ([1, 0, 0, 0], np.zeros(3), True)
    sensors = ([0.1, -0.2, 0.05], [0.5, 0.0, GRAVITY])
    q_default, *_ = core.estimator_step(*args, None, *sensors)
    q_named, *_ = core.estimator_step(*args, est, *sensors)
    np.testing.assert_array_equal(q_default, q_named)
    # a default-blind binding (say one that zeroes unnamed gains) would not tilt at all here
    assert np.abs(q_default[1:]).max() > 0
    with pytest.raises(ValueError, match="EST_KP"):
        core.estimator_step(*args, {"EST_KP": ONBOARD.param("EST_KP").max * 2}, *sensors)


def test_states_and_rates_reach_c_and_the_loopback():
    """GIVEN onboard.toml's states and tick rate
    WHEN the generated C header and the loopback's constants are read
    THEN the enum carries each state's value, and STATES, FW_RATE_HZ, IMU_RATE_HZ are the file's."""
    from microswarm.bridge.loopback import fleet, sensors

    header = onboard.c_header(ONBOARD)
    for s in ONBOARD.states:
        assert f"FW_STATE_{s.name.upper()} = {s.value}" in header
    assert f"#define FW_RATE_HZ {ONBOARD.tick_hz}" in header
    assert fw.STATES == ONBOARD.state_names == ("disarmed", "armed", "flying", "failsafe", "terminated")
    assert fleet.FW_RATE_HZ == sensors.IMU_RATE_HZ == ONBOARD.tick_hz == 600


def test_readme_table_is_generated_from_the_toml(tmp_path):
    """GIVEN firmware_c/README.md as committed
    WHEN its parameter table is checked against onboard.toml, then a copy is edited by hand
    THEN the committed one is current, and the edited copy is reported stale by the CLI
    (exit 1) and restored by it."""
    assert onboard.update_readme(ONBOARD, README, check=True)
    copy = tmp_path / "README.md"
    copy.write_text(README.read_text().replace("| `EST_KP` | rad/s | 0.3 |", "| `EST_KP` | rad/s | 1.0 |"))
    assert onboard.main(["readme", str(copy), "--check"]) == 1
    assert onboard.main(["readme", str(copy)]) == 0
    assert copy.read_text() == README.read_text()


# ---------------- malformed files ----------------

def test_missing_key_names_file_and_key(tmp_path):
    """GIVEN an onboard file whose EST_KI has no max
    WHEN it is loaded
    THEN ConfigError names the file and param.EST_KI.max."""
    text = DEFAULT_ONBOARD.read_text()
    block = text.index('name = "EST_KI"')
    cut = text.index("max = 10.0\n", block)
    bad = tmp_path / "onboard.toml"
    bad.write_text(text[:cut] + text[cut + len("max = 10.0\n"):])
    with pytest.raises(ConfigError) as exc:
        load_onboard(bad)
    assert exc.value.file == str(bad) and exc.value.key == "param.EST_KI.max"
    assert str(bad) in str(exc.value) and "missing" in str(exc.value)


def test_default_outside_range_names_the_key():
    """GIVEN a file whose EST_KP default (60) is above its max (50)
    WHEN it is read
    THEN ConfigError names param.EST_KP.default and says the range."""
    raw = raw_toml()
    next(p for p in raw["param"] if p["name"] == "EST_KP")["default"] = 60.0
    with pytest.raises(ConfigError, match=r"x\.toml: param\.EST_KP\.default: 60 is outside \[0, 50\]"):
        onboard_from_dict(raw, "x.toml")


def test_airframe_default_outside_range_is_caught_when_resolved():
    """GIVEN the shipped file and an airframe whose attitude K_R about b1 (20) exceeds
    ATT_KR_X's max (10), which the file alone cannot know
    WHEN the defaults are resolved against it
    THEN ConfigError names param.ATT_KR_X.default."""
    stiff = dataclasses.replace(AF, attitude_kr=(20.0, 0.097, 0.03))
    with pytest.raises(ConfigError) as exc:
        ONBOARD.defaults(stiff)
    assert exc.value.key == "param.ATT_KR_X.default" and "outside [0, 10]" in exc.value.problem


@pytest.mark.parametrize("edit, key", [
    (lambda r: r["param"][0].pop("field"), "param.ATT_KR_X.field"),                  # missing
    (lambda r: r["param"][-1].update(min=0.0), "param.AF_MAX_THRUST.min"),           # read-only has no range
    (lambda r: r["param"][6].update(type="INT32"), "param.EST_KP.type"),
    (lambda r: r["param"][1].update(name="ATT_KR_X"), "param.ATT_KR_X.name"),        # duplicate
    (lambda r: r["param"][0].update(default={"airframe": "attitude_kr"}), "param.ATT_KR_X.default.index"),
    (lambda r: r["state"][1].update(value=3), "state.armed.value"),                 # values 0..n-1 in order
    (lambda r: r["rates"]["tick"].pop("unit"), "rates.tick.unit"),
    (lambda r: r.pop("rates"), "rates"),
])
def test_malformed_entries_name_their_key(edit, key):
    """GIVEN the shipped file with one entry broken
    WHEN it is read
    THEN ConfigError names that key (and the file)."""
    raw = raw_toml()
    edit(raw)
    with pytest.raises(ConfigError) as exc:
        onboard_from_dict(raw, "bad.toml")
    assert (exc.value.file, exc.value.key) == ("bad.toml", key)
