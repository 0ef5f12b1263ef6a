"""Onboard facts of the firmware: tick rate, failsafe states, parameters (``onboard.toml``).

One declarative file, loaded into a frozen :class:`Onboard`; a missing, extra or
ill-formed key is a :class:`ConfigError` naming the file and the key (``param.EST_KP.min``).
From the same file this module generates

- the firmware's C header (:func:`c_header`, ``firmware_c/build/gen/onboard_gen.h``): the
  rates, the ``fw_state_t`` enum and the parameter table as an X-macro that
  ``firmware_c/core/params.c`` expands into its table and its defaults;
- the Python enum of the firmware states (:func:`fw_state_enum`, ``onboard.FwState``: a
  ``StrEnum`` whose members compare equal to the names, plus ``UNKNOWN`` for a vehicle not
  heard yet), which the daemon compares states with;
- the parameter table of ``firmware_c/README.md``, between marker comments
  (:func:`update_readme`; ``make -C firmware_c test`` fails when it is stale).

Defaults derived from the airframe (the gains of eq. 6, the failsafe thrust, the read-only
airframe constants) are references ``{airframe = KEY, index, scale}``, resolved against an
``Airframe`` by :meth:`Onboard.defaults` in Python and against ``airframe_gen.h`` in C, so
the airframe file stays their one source.

Bottom layer: imports only the standard library and :mod:`microswarm.errors` (the airframe
is passed in, never imported).

    python -m microswarm.onboard header OUT.h [ONBOARD.toml]
    python -m microswarm.onboard readme README.md [--check] [ONBOARD.toml]
"""
from __future__ import annotations

import dataclasses
import enum
import math
import re
import sys
from pathlib import Path

from microswarm.errors import ConfigError, read_toml

DEFAULT_ONBOARD = Path(__file__).with_name("onboard.toml")

README_BEGIN = "<!-- onboard-params:begin (generated from microswarm/onboard.toml by `make -C firmware_c readme`; do not edit) -->"
README_END = "<!-- onboard-params:end -->"

_RW, _RO = "read-write", "read-only"
_PARAM_KEYS = {
    _RW: ("name", "access", "field", "type", "unit", "default", "min", "max", "note"),
    _RO: ("name", "access", "type", "unit", "default", "note"),
}
_PARAM_TYPES = ("REAL32",)
_NAME_RE = re.compile(r"[A-Z][A-Z0-9_]{0,15}")            # MAVLink param_id: at most 16 chars
UNKNOWN_STATE = "unknown"                                # the daemon's state of a vehicle not heard yet
_STATE_RE = re.compile(r"[a-z][a-z0-9_]*")
_FIELD_RE = re.compile(r"[a-z_][a-z0-9_]*(\.[a-z_][a-z0-9_]*|\[[0-9]+\])*")   # C member designator

# Airframe keys a default may reference -> the airframe_gen.h constant ({i}: the index).
_AIRFRAME_C = {
    "mass": "AIRFRAME_MASS_KG",
    "k_f": "AIRFRAME_K_F",
    "k_m": "AIRFRAME_K_M",
    "arm_length": "AIRFRAME_ARM_LENGTH_M",
    "rotor_speed_min": "AIRFRAME_ROTOR_SPEED_MIN",
    "rotor_speed_max": "AIRFRAME_ROTOR_SPEED_MAX",
    "max_thrust": "AIRFRAME_MAX_THRUST_N",
    "hover_thrust_normalised": "AIRFRAME_HOVER_THRUST_NORM",
    "attitude_kr": "AIRFRAME_ATTITUDE_KR_{i}",
    "attitude_kw": "AIRFRAME_ATTITUDE_KW_{i}",
}
_AIRFRAME_VECTORS = {"attitude_kr": 3, "attitude_kw": 3}


@dataclasses.dataclass(frozen=True)
class AirframeRef:
    """A default taken from the airframe: ``scale * airframe.<key>[index]``."""

    key: str
    index: int | None = None
    scale: float = 1.0

    def resolve(self, airframe) -> float:
        """The value for ``airframe`` (anything with the :class:`Airframe` attributes)."""
        v = getattr(airframe, self.key)
        return self.scale * float(v if self.index is None else v[self.index])

    def c_expr(self) -> str:
        """The same value as a C constant expression over airframe_gen.h."""
        name = _AIRFRAME_C[self.key].format(i=self.index)
        return name if self.scale == 1.0 else f"({_c_float(self.scale)} * {name})"

    def describe(self) -> str:
        ref = f"airframe `{self.key}`" + ("" if self.index is None else f"[{self.index}]")
        return ref if self.scale == 1.0 else f"{self.scale:g} x {ref}"


@dataclasses.dataclass(frozen=True)
class Param:
    """One onboard parameter (a PARAM_* entry); SI units."""

    name: str                     # MAVLink param_id
    writable: bool                # False: a read-only airframe constant
    field: str | None             # member of fw_params_t (read-write only)
    type: str                     # MAVLink parameter type ("REAL32")
    unit: str
    default: float | AirframeRef
    min: float | None             # writable range, inclusive (read-write only)
    max: float | None
    note: str

    def default_value(self, airframe=None) -> float:
        """The default; an airframe reference needs ``airframe``."""
        if isinstance(self.default, AirframeRef):
            if airframe is None:
                raise ValueError(f"{self.name}: the default comes from the airframe; pass one")
            return self.default.resolve(airframe)
        return self.default


@dataclasses.dataclass(frozen=True)
class State:
    """One firmware state; ``value`` is HEARTBEAT ``custom_mode``."""

    name: str
    value: int
    note: str


@dataclasses.dataclass(frozen=True)
class Onboard:
    """The firmware's onboard facts, as declared in ``onboard.toml``."""

    source: str
    tick_hz: int                  # [Hz] the one onboard tick
    heartbeat_hz: int             # [Hz] MAVLink HEARTBEAT
    states: tuple[State, ...]     # in value order, values 0..n-1
    params: tuple[Param, ...]     # in PARAM_* index order

    @property
    def tick_dt(self) -> float:
        """[s] one tick."""
        return 1.0 / self.tick_hz

    @property
    def state_names(self) -> tuple[str, ...]:
        """State names indexed by their value (HEARTBEAT custom_mode)."""
        return tuple(s.name for s in self.states)

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    def param(self, name: str) -> Param:
        """The parameter called ``name``; KeyError if there is none."""
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(name)

    def defaults(self, airframe) -> dict[str, float]:
        """Every parameter's default for ``airframe``, by name, in table order.

        Raises ConfigError (naming this file and the key) if an airframe-derived default
        falls outside its writable range.
        """
        out = {}
        for p in self.params:
            v = p.default_value(airframe)
            if p.writable and not p.min <= v <= p.max:
                raise ConfigError(self.source, f"param.{p.name}.default",
                                  f"{p.default.describe()} = {v:g} is outside [{p.min:g}, {p.max:g}]")
            out[p.name] = v
        return out


# ---- loading ----

def load_onboard(path: str | Path = DEFAULT_ONBOARD) -> Onboard:
    """Read an onboard TOML file; raises ConfigError naming the file and the key."""
    raw = read_toml(path, "onboard")
    return onboard_from_dict(raw, str(path))


def onboard_from_dict(raw: dict, source: str) -> Onboard:
    """Build an Onboard from the parsed file; ``source`` names it in errors."""
    _exact_keys(raw, ("rates", "state", "param"), source, None)
    rates = raw["rates"]
    if not isinstance(rates, dict):
        raise ConfigError(source, "rates", "must be a table")
    _exact_keys(rates, ("tick", "heartbeat"), source, "rates")
    hz = {}
    for key in ("tick", "heartbeat"):
        entry = rates[key]
        where = f"rates.{key}"
        if not isinstance(entry, dict):
            raise ConfigError(source, where, "must be a table with value, unit and note")
        _exact_keys(entry, ("value", "unit", "note"), source, where)
        if entry["unit"] != "Hz":
            raise ConfigError(source, f"{where}.unit", f"expected 'Hz', found {entry['unit']!r}")
        v = entry["value"]
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ConfigError(source, f"{where}.value", f"must be a positive integer, found {v!r}")
        hz[key] = v
    if hz["heartbeat"] > hz["tick"]:
        raise ConfigError(source, "rates.heartbeat.value", "must not exceed the tick rate")
    states = _states(raw["state"], source)
    params = _params(raw["param"], source)
    return Onboard(source=source, tick_hz=hz["tick"], heartbeat_hz=hz["heartbeat"],
                   states=states, params=params)


def _exact_keys(table: dict, keys, source, where, why: str = "") -> None:
    prefix = f"{where}." if where else ""
    for k in keys:
        if k not in table:
            raise ConfigError(source, prefix + k, "missing key" + why)
    extra = [k for k in table if k not in keys]
    if extra:
        raise ConfigError(source, prefix + str(extra[0]), "unknown key" + why)


def _tables(value, source, key) -> list:
    if not isinstance(value, list) or not value or not all(isinstance(t, dict) for t in value):
        raise ConfigError(source, key, f"must be one or more [[{key}]] tables")
    return value


def _states(value, source) -> tuple[State, ...]:
    out = []
    for i, t in enumerate(_tables(value, source, "state")):
        name = t.get("name")
        where = f"state.{name}" if isinstance(name, str) else f"state[{i}]"
        _exact_keys(t, ("name", "value", "note"), source, where)
        if not isinstance(name, str) or not _STATE_RE.fullmatch(name):
            raise ConfigError(source, f"{where}.name", "must be a lower-case identifier")
        if t["value"] != i or isinstance(t["value"], bool):
            raise ConfigError(source, f"{where}.value",
                              f"must be {i}: states are listed in value order from 0, found {t['value']!r}")
        if not isinstance(t["note"], str):
            raise ConfigError(source, f"{where}.note", "must be a string")
        if name in (s.name for s in out):
            raise ConfigError(source, f"{where}.name", "duplicate state")
        if name == UNKNOWN_STATE:
            raise ConfigError(source, f"{where}.name", f"{UNKNOWN_STATE!r} is reserved (a vehicle not heard yet)")
        out.append(State(name=name, value=i, note=t["note"]))
    return tuple(out)


def _number(v, source, key) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(source, key, f"not a finite number: {v!r}")
    return float(v)


def _default(v, source, key) -> float | AirframeRef:
    if not isinstance(v, dict):
        return _number(v, source, key)
    if "airframe" not in v:
        raise ConfigError(source, f"{key}.airframe", "missing key (a table default names an airframe key)")
    extra = [k for k in v if k not in ("airframe", "index", "scale")]
    if extra:
        raise ConfigError(source, f"{key}.{extra[0]}", "unknown key (allowed: airframe, index, scale)")
    af_key = v["airframe"]
    if af_key not in _AIRFRAME_C:
        raise ConfigError(source, f"{key}.airframe", f"{af_key!r} is not one of {sorted(_AIRFRAME_C)}")
    n = _AIRFRAME_VECTORS.get(af_key)
    index = v.get("index")
    if n is None and index is not None:
        raise ConfigError(source, f"{key}.index", f"airframe {af_key!r} is a scalar: no index")
    if n is not None and (isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < n):
        raise ConfigError(source, f"{key}.index", f"airframe {af_key!r} needs an index 0..{n - 1}")
    scale = _number(v.get("scale", 1.0), source, f"{key}.scale")
    return AirframeRef(key=af_key, index=index, scale=scale)


def _params(value, source) -> tuple[Param, ...]:
    out: list[Param] = []
    for i, t in enumerate(_tables(value, source, "param")):
        name = t.get("name")
        where = f"param.{name}" if isinstance(name, str) else f"param[{i}]"
        access = t.get("access")
        if "access" not in t:
            raise ConfigError(source, f"{where}.access", "missing key")
        if access not in _PARAM_KEYS:
            raise ConfigError(source, f"{where}.access", f"must be {_RW!r} or {_RO!r}, found {access!r}")
        _exact_keys(t, _PARAM_KEYS[access], source, where, f" for a {access} parameter")
        if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
            raise ConfigError(source, f"{where}.name", "must be 1..16 characters A-Z, 0-9, _ (MAVLink param_id)")
        if name in (p.name for p in out):
            raise ConfigError(source, f"{where}.name", "duplicate parameter")
        if t["type"] not in _PARAM_TYPES:
            raise ConfigError(source, f"{where}.type", f"must be one of {_PARAM_TYPES}, found {t['type']!r}")
        for k in ("unit", "note"):
            if not isinstance(t[k], str):
                raise ConfigError(source, f"{where}.{k}", "must be a string")
        default = _default(t["default"], source, f"{where}.default")
        field = lo = hi = None
        if access == _RW:
            field = t["field"]
            if not isinstance(field, str) or not _FIELD_RE.fullmatch(field):
                raise ConfigError(source, f"{where}.field", "must be a C member designator of fw_params_t")
            if field in (p.field for p in out):
                raise ConfigError(source, f"{where}.field", "duplicate field")
            lo, hi = _number(t["min"], source, f"{where}.min"), _number(t["max"], source, f"{where}.max")
            if lo > hi:
                raise ConfigError(source, f"{where}.min", f"min {lo:g} exceeds max {hi:g}")
            if not isinstance(default, AirframeRef) and not lo <= default <= hi:
                raise ConfigError(source, f"{where}.default", f"{default:g} is outside [{lo:g}, {hi:g}]")
        out.append(Param(name=name, writable=access == _RW, field=field, type=t["type"], unit=t["unit"],
                         default=default, min=lo, max=hi, note=t["note"]))
    return tuple(out)


# ---- generators ----

def _c_float(v: float) -> str:
    text = f"{v:.9g}"
    return text + ("f" if any(c in text for c in ".e") else ".0f")


def _c_comment(text: str) -> str:
    return text.replace("*/", "* /")


def c_header(ob: Onboard) -> str:
    """The firmware's onboard header (rates, fw_state_t, the parameter table X-macro)."""
    n_rw = sum(p.writable for p in ob.params)
    lines = [
        f"/* Generated from {Path(ob.source).name} by microswarm.onboard. Do not edit. */",
        "#ifndef ONBOARD_GEN_H",
        "#define ONBOARD_GEN_H",
        '#include "airframe_gen.h"   /* airframe-derived parameter defaults */',
        "",
        f"#define FW_RATE_HZ {ob.tick_hz}   /* [Hz] the one onboard tick */",
        f"#define FW_HEARTBEAT_HZ {ob.heartbeat_hz}   /* [Hz] MAVLink HEARTBEAT, fixed */",
        "",
        "/* firmware states; the value is HEARTBEAT custom_mode */",
        "typedef enum {",
    ]
    for i, s in enumerate(ob.states):
        comma = "," if i < len(ob.states) - 1 else ""
        lines.append(f"    FW_STATE_{s.name.upper()} = {s.value}{comma}   /* {_c_comment(s.note)} */")
    lines += [
        "} fw_state_t;",
        f"#define FW_STATE_COUNT {len(ob.states)}",
        "",
        "/* The parameter table in PARAM_* index order, for core/params.c:",
        " *   RW(name, member of fw_params_t, default, min, max)   writable within [min, max]",
        " *   RO(name, value)                                      read-only airframe constant */",
        f"#define ONBOARD_PARAM_COUNT {len(ob.params)}",
        f"#define ONBOARD_PARAM_RW_COUNT {n_rw}",
        "#define ONBOARD_PARAMS(RW, RO) \\",
    ]
    for p in ob.params:
        d = p.default.c_expr() if isinstance(p.default, AirframeRef) else _c_float(p.default)
        if p.writable:
            lines.append(f'    RW("{p.name}", {p.field}, {d}, {_c_float(p.min)}, {_c_float(p.max)}) \\')
        else:
            lines.append(f'    RO("{p.name}", {d}) \\')
    lines += ["", "#endif", ""]
    return "\n".join(lines)


def fw_state_enum(ob: Onboard) -> type[enum.StrEnum]:
    """The firmware states as an enum (``FwState.FAILSAFE == "failsafe"``), in value order,
    then ``UNKNOWN``; a state renamed in the TOML fails where the daemon names it."""
    members = [(st.name.upper(), st.name) for st in ob.states] + [(UNKNOWN_STATE.upper(), UNKNOWN_STATE)]
    return enum.StrEnum("FwState", members, module=__name__)


def write_c_header(ob: Onboard, path: str | Path) -> None:
    Path(path).write_text(c_header(ob))


def _md(text: str) -> str:
    return text.replace("|", "\\|")


def readme_table(ob: Onboard) -> str:
    """The Markdown parameter table of firmware_c/README.md (without the markers)."""
    rows = ["| name | unit | default | writable range | note |", "| --- | --- | --- | --- | --- |"]
    for p in ob.params:
        d = p.default.describe() if isinstance(p.default, AirframeRef) else f"{p.default:g}"
        rng = f"{p.min:g} .. {p.max:g}" if p.writable else "read-only"
        rows.append(f"| `{p.name}` | {_md(p.unit)} | {_md(d)} | {rng} | {_md(p.note)} |")
    return "\n".join(rows)


def update_readme(ob: Onboard, path: str | Path, check: bool = False) -> bool:
    """Put the parameter table between the README's markers.

    Returns True if the file was already up to date. With ``check`` the file is never
    written. Raises ConfigError if the markers are missing.
    """
    path = Path(path)
    text = path.read_text()
    begin, end = text.find(README_BEGIN), text.find(README_END)
    if begin < 0 or end < begin:
        raise ConfigError(str(path), None, f"markers {README_BEGIN!r} ... {README_END!r} not found")
    new = text[:begin + len(README_BEGIN)] + "\n" + readme_table(ob) + "\n" + text[end:]
    if new == text:
        return True
    if not check:
        path.write_text(new)
    return False


def main(argv: list[str]) -> int:
    """CLI: ``header OUT.h [ONBOARD.toml]`` or ``readme README.md [--check] [ONBOARD.toml]``."""
    args = [a for a in argv if a != "--check"]
    if len(args) < 2 or args[0] not in ("header", "readme"):
        print(__doc__.strip().splitlines()[-2].strip(), file=sys.stderr)
        return 2
    try:
        ob = load_onboard(*args[2:3])
        if args[0] == "header":
            write_c_header(ob, args[1])
            return 0
        check = "--check" in argv
        if update_readme(ob, args[1], check=check):
            return 0
        if check:
            print(f"{args[1]}: parameter table is stale against {ob.source}; "
                  "run `make -C firmware_c readme`", file=sys.stderr)
            return 1
        print(f"{args[1]}: parameter table regenerated from {ob.source}")
        return 0
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


# the onboard facts as shipped (the loopback reads them from here)
ONBOARD = load_onboard()
FwState = fw_state_enum(ONBOARD)

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
