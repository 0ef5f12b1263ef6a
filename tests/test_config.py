"""Configuration: every bad key or value names the file and the key (DESIGN.md exit status 2)."""
from pathlib import Path

import pytest

from microswarm.airframe import load_airframe
from microswarm.config import SCHEMA, VEHICLE_KEYS, grid_layout, load_config
from microswarm.errors import ConfigError

README = Path(__file__).resolve().parents[1] / "README.md"


def write(tmp_path, text):
    p = tmp_path / "flight.toml"
    p.write_text(text)
    return p


def test_defaults_give_grid_of_n_vehicles_in_groups_of_five():
    """GIVEN no config file and 12 simulated vehicles (not a multiple of five, so the last group
    is short)
    WHEN the default config is loaded
    THEN the vehicles are 1..12, g1 has five of them and the last is in g3, and no two share a
    (radio module, channel) pair."""
    cfg = load_config(None, n_sim=12)
    assert [v.sysid for v in cfg.vehicles] == list(range(1, 13))
    assert [v.group for v in cfg.vehicles].count("g1") == 5 and cfg.vehicles[-1].group == "g3"
    # channels are unique within each radio module
    pairs = {(v.radio_module, v.channel) for v in cfg.vehicles}
    assert len(pairs) == 12


def test_grid_layout_spacing_is_35_cm_and_centred():
    """GIVEN four start points on a 0.35 m grid
    WHEN the layout is computed
    THEN the x columns are at -0.175 and +0.175 m (centred on the origin) and every point is on
    the floor (z = 0)."""
    pts = grid_layout(4, 0.35)
    xs = sorted({p[0] for p in pts})
    assert xs == pytest.approx([-0.175, 0.175])
    assert all(p[2] == 0.0 for p in pts)


@pytest.mark.parametrize("text, key", [
    ("[room]\nmin = [0, 0]\n", "room.min"),
    ("[control]\nkp = [1, 2, 'x']\n", "control.kp"),
    ("[flight]\ntakeoff_tim = 2.0\n", "flight.takeoff_tim"),
    ("[link]\nloss = 1.5\n", "link.loss"),
    ("[sim]\nground_effect = 1\n", "sim.ground_effect"),
    ("[colour]\nx = 1\n", "colour"),
    ("[[vehicles]]\nid = 1\n", "vehicles[0].start"),
    ("[[vehicles]]\nid = 1\nstart = [0,0,0]\n[[vehicles]]\nid = 1\nstart = [1,0,0]\n", "vehicles[1].id"),
    ("[room]\nmin = [0, 0, 0]\nmax = [1, -1, 1]\n", "room.max"),
])
def test_bad_key_or_value_names_file_and_key(tmp_path, text, key):
    """GIVEN a flight.toml with one fault each: too few coordinates, a non-number in a list, a
    misspelt key, a probability above 1, a wrong type, an unknown section, a vehicle with no
    start, a repeated vehicle id, a room whose max is below its min
    WHEN it is loaded
    THEN ConfigError is raised whose ``file`` and ``key`` are that file and the offending key
    (with the index of the vehicle), and both are in the message."""
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(p)
    assert err.value.file == str(p) and err.value.key == key
    assert str(p) in str(err.value) and key in str(err.value)


def test_not_toml_names_the_file(tmp_path):
    """GIVEN a flight.toml that is not valid TOML (an unclosed table header)
    WHEN it is loaded
    THEN ConfigError says "not valid TOML"."""
    p = write(tmp_path, "[room\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)


def test_every_config_key_is_documented_in_the_readme():
    """GIVEN every key of the config schema and of a vehicle entry
    WHEN the README is searched for each, in backquotes
    THEN none is missing."""
    text = README.read_text()
    keys = [f"{s}.{k}" for s, ks in SCHEMA.items() for k in ks] + [f"vehicles[].{k}" for k in VEHICLE_KEYS]
    missing = [k for k in keys if f"`{k}`" not in text]
    assert not missing, f"README lacks {missing}"


@pytest.mark.parametrize("make, problem", [
    (lambda d: d / "missing.toml", "config file not found"),
    (lambda d: d, "is a directory, not a config file"),
    (lambda d: (d / "latin1.toml").write_bytes(b'[flight]\nname = "caf\xe9"\n') and d / "latin1.toml", "not UTF-8 text"),
    (lambda d: (d / "bad.toml").write_text("[flight\n") and d / "bad.toml", "not valid TOML"),
    (lambda d: Path("/dev/zero"), "larger than 1 MiB"),
])
def test_every_unreadable_config_is_one_clear_error(tmp_path, make, problem):
    """GIVEN a config path that is missing, a directory, Latin-1 text, broken TOML, or
    /dev/zero (endless: a reader without a bound would grow until the kernel kills it)
    WHEN it is loaded, as a config and as an airframe
    THEN each is a ConfigError naming the file and the problem, never a traceback, and
    the same reader serves both kinds of file."""
    path = make(tmp_path)
    with pytest.raises(ConfigError, match=problem) as e:
        load_config(path)
    assert e.value.file == str(path)
    with pytest.raises(ConfigError, match=problem.replace("config", "airframe")):
        load_airframe(path)


def _airframe_variant(tmp_path, old: str, new: str) -> Path:
    from microswarm.airframe import DEFAULT_AIRFRAME
    text = DEFAULT_AIRFRAME.read_text()
    assert old in text
    path = tmp_path / "variant.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize("spin, why", [
    ("[1.0, 1.0, 1.0, 1.0]", "two each way"),              # no yaw moment without a net one
    ("[1.0, 1.0, -1.0, -1.0]", "allocation matrix of eq. 2 is singular"),   # yaw row in the span of the others
])
def test_rotor_spins_that_make_eq_2_singular_are_refused(tmp_path, spin, why):
    """GIVEN the built-in airframe with its spins changed to all alike, or to two adjacent
    pairs (for the plus frame the yaw row of eq. 2 is then a combination of the roll and
    pitch rows: the matrix has rank 3, although every spin is +1 or -1 and they sum to 0)
    WHEN it is loaded
    THEN it is a ConfigError naming spin.value, not a mixer built from a singular matrix."""
    path = _airframe_variant(tmp_path, "value = [1.0, -1.0, 1.0, -1.0]", f"value = {spin}")
    with pytest.raises(ConfigError, match=why) as e:
        load_airframe(path)
    assert e.value.key == "spin.value"


def test_an_airframe_the_firmware_was_not_built_from_is_refused_for_loopback(tmp_path, capsys):
    """GIVEN a config naming an airframe file identical to the built-in one but for k_F
    (1.5e-7 instead of 1.23e-7: 22 % more thrust per rotor speed)
    WHEN `fly --sim 1 --fast` is asked to fly it
    THEN it exits 2 with one line naming the airframe file and k_f: the loopback firmware's
    mixer was generated from the built-in airframe, so the plant and the mixer would
    disagree; the built-in airframe itself passes the same check."""
    from microswarm.airframe import load_airframe as load
    from microswarm.bridge.loopback.firmware import check_airframe
    from microswarm.cli import main
    af_path = _airframe_variant(tmp_path, "value = 1.23e-7", "value = 1.5e-7")
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[airframe]\nfile = "{af_path}"\n')
    assert main(["fly", str(cfg), "--sim", "1", "--fast", "--headless", "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(af_path) in err[0] and "k_f.value" in err[0] and "firmware build" in err[0]
    check_airframe(load())
