"""Airframe parameters: one TOML file per airframe, loaded into a frozen dataclass.

Every value in the file is a table ``{value, unit, note}``; a missing or extra key
is a :class:`ConfigError` naming the file and the key.  The allocation matrix of
eq. 2 is derived here, from the rotor geometry, and nowhere else: the plant uses
it directly and the C mixer gets the same numbers through the header written by
:func:`write_c_header`.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from microswarm.errors import ConfigError, read_toml

GRAVITY = 9.81  # [m/s^2], the value used throughout (plant, controller, firmware)

DEFAULT_AIRFRAME = Path(__file__).with_name("airframes") / "micro75.toml"

# key -> (expected unit, python type, vector length or None)
_SCHEMA: dict[str, tuple[str, type, int | None]] = {
    "mass": ("kg", float, None),
    "prop_radius": ("m", float, None),
    "tip_to_tip": ("m", float, None),
    "arm_length": ("m", float, None),
    "configuration": ("-", str, None),
    "spin": ("-", float, 4),
    "inertia": ("kg m^2", float, 3),
    "k_f": ("N s^2/rad^2", float, None),
    "k_m": ("N m s^2/rad^2", float, None),
    "rotor_speed_min": ("rad/s", float, None),
    "rotor_speed_max": ("rad/s", float, None),
    "motor_time_constant": ("s", float, None),
    "drag_coefficient": ("N s/m", float, None),
    "gyro_range": ("rad/s", float, 3),
    "accel_range": ("m/s^2", float, None),
    "attitude_kr": ("N m/rad", float, 3),
    "attitude_kw": ("N m s/rad", float, 3),
    # Plant physics beyond eq. 1-4 (bridge/loopback/plant.py, docs/physics.md).  Used only by
    # the loopback plant; every airframe file must still give them (no defaults for physics).
    # How each scales with the characteristic length L of a smaller or larger airframe
    # (paper sect. 2; R ~ L):
    #   air_density              same for every size (the room's air, 1.225 kg/m^3)
    #   blade_count              the propeller's, usually 2 at any size
    #   blade_chord              ~ R (geometrically similar propellers: about 0.175 R)
    #   blade_lift_slope         ~ same (5.0 /rad at Re ~ 2e4; up to 5.7 for Re > 1e5, larger props)
    #   ceiling_effect_k1, _k2   dimensionless (k2 in units of R): the same for every size
    #   battery_cells            the pack's series cells (2S here; 3S-4S above ~0.5 kg)
    #   battery_capacity         ~ mass ~ L^3 (the battery is a third of the mass at every size)
    #   battery_cell_resistance  ~ 1 / capacity (same C-rating)
    #   battery_ocv              the chemistry's curve (Li-Po): the same for every size
    #   battery_cutoff_voltage   per cell, the same for every Li-Po
    #   drive_efficiency         grows with size (0.45 brushed micro motors .. 0.7 brushless)
    #   avionics_power           about constant (the same boards)
    #   motor_reference_voltage  ~ battery_cells (a fresh pack's voltage at hover current)
    #   rotor_drag_coefficient   ~ R^3 (a rotor's in-plane H-force per rotor speed and air speed)
    "air_density": ("kg/m^3", float, None),
    "blade_count": ("-", float, None),
    "blade_chord": ("m", float, None),
    "blade_lift_slope": ("1/rad", float, None),
    "ceiling_effect_k1": ("-", float, None),
    "ceiling_effect_k2": ("-", float, None),
    "battery_cells": ("-", float, None),
    "battery_capacity": ("A h", float, None),
    "battery_cell_resistance": ("ohm", float, None),
    "battery_ocv": ("V", float, 6),
    "battery_cutoff_voltage": ("V", float, None),
    "drive_efficiency": ("-", float, None),
    "avionics_power": ("W", float, None),
    "motor_reference_voltage": ("V", float, None),
    "rotor_drag_coefficient": ("kg/rad", float, None),
}

# Rotor azimuths of the supported frames, measured from b1 towards b2 [rad].
_ROTOR_AZIMUTH = {
    "plus": (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi),   # paper Fig. 4
    "x": (0.25 * math.pi, 0.75 * math.pi, 1.25 * math.pi, 1.75 * math.pi),
}


@dataclasses.dataclass(frozen=True)
class Airframe:
    """Physical parameters of one airframe, SI units (see the TOML file for provenance)."""

    name: str
    mass: float
    prop_radius: float
    tip_to_tip: float
    arm_length: float
    configuration: str
    spin: tuple[float, ...]
    inertia: tuple[float, ...]
    k_f: float
    k_m: float
    rotor_speed_min: float
    rotor_speed_max: float
    motor_time_constant: float
    drag_coefficient: float
    gyro_range: tuple[float, ...]
    accel_range: float
    attitude_kr: tuple[float, ...]
    attitude_kw: tuple[float, ...]
    air_density: float
    blade_count: float
    blade_chord: float
    blade_lift_slope: float
    ceiling_effect_k1: float
    ceiling_effect_k2: float
    battery_cells: float
    battery_capacity: float
    battery_cell_resistance: float
    battery_ocv: tuple[float, ...]
    battery_cutoff_voltage: float
    drive_efficiency: float
    avionics_power: float
    motor_reference_voltage: float
    rotor_drag_coefficient: float
    source: str = ""
    notes: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)

    @property
    def rotor_positions(self) -> np.ndarray:
        """(4, 2) rotor axis positions in the body plane (b1, b2) [m]."""
        az = np.array(_ROTOR_AZIMUTH[self.configuration])
        xy = self.arm_length * np.stack([np.cos(az), np.sin(az)], axis=1)
        xy[np.abs(xy) < 1e-12 * self.arm_length] = 0.0  # exact zeros on the axes of a plus frame
        return xy

    @property
    def allocation_matrix(self) -> np.ndarray:
        """Eq. 2: [u1, u2, u3, u4] = A @ w^2, u1 [N], moments about b1, b2, b3 [N m].

        Row 2 is the moment about b1 of a thrust at y, row 3 the moment about b2
        of a thrust at x (r x F with F along b3 gives (y F, -x F, 0)); for the plus
        frame this is exactly the matrix of eq. 2.
        """
        xy = self.rotor_positions
        kf, km = self.k_f, self.k_m
        return np.array([
            [kf] * 4,
            kf * xy[:, 1],
            -kf * xy[:, 0],
            km * np.asarray(self.spin),
        ])

    @property
    def allocation_inverse(self) -> np.ndarray:
        """Inverse of eq. 2: w^2 = A^-1 @ u."""
        inv = np.linalg.inv(self.allocation_matrix)
        inv[np.abs(inv) < 1e-12 * np.abs(inv).max()] = 0.0  # round-off of the exact zeros
        return inv

    @property
    def max_thrust(self) -> float:
        """Collective thrust with every rotor at full speed [N]; normalised thrust 1.0."""
        return 4.0 * self.k_f * self.rotor_speed_max**2

    @property
    def hover_rotor_speed(self) -> float:
        """Rotor speed that balances gravity with four equal rotors [rad/s]."""
        return math.sqrt(self.mass * GRAVITY / (4.0 * self.k_f))

    @property
    def hover_thrust_normalised(self) -> float:
        """Normalised thrust (0..1, MAVLink's convention) needed to hover."""
        return self.mass * GRAVITY / self.max_thrust

    @property
    def blade_constant(self) -> float:
        """rho a b c R^3 / 4 of eq. 8 [N s^2/rad^2 per rad of pitch]: F = K w^2 (theta_tip - (V + v)/(w R))."""
        return self.air_density * self.blade_lift_slope * self.blade_count * self.blade_chord \
            * self.prop_radius**3 / 4.0

    @property
    def hover_inflow_ratio(self) -> float:
        """v / (w R) of a rotor at rest in still air (V = 0): eq. 7 with F = k_F w^2 gives
        v = w sqrt(k_F / (2 rho A)), the same ratio at every rotor speed."""
        area = math.pi * self.prop_radius**2
        return math.sqrt(self.k_f / (2.0 * self.air_density * area)) / self.prop_radius

    @property
    def blade_pitch_tip(self) -> float:
        """theta_tip of eq. 8 [rad], derived so that eq. 7-8 give F = k_F w^2 at V = 0 for
        every w: k_F = K (theta_tip - lambda_0), lambda_0 = ``hover_inflow_ratio``."""
        return self.k_f / self.blade_constant + self.hover_inflow_ratio

    def as_dict(self) -> dict:
        """The airframe in full, values with units and notes, as written to a flight log."""
        out = {"name": self.name, "source": self.source}
        for key, (unit, _, _) in _SCHEMA.items():
            value = getattr(self, key)
            out[key] = {"value": list(value) if isinstance(value, tuple) else value,
                        "unit": unit, "note": self.notes.get(key, "")}
        return out


def load_airframe(path: str | Path = DEFAULT_AIRFRAME) -> Airframe:
    """Read an airframe TOML file; raises ConfigError naming the file and the key."""
    raw = read_toml(path, "airframe")
    return airframe_from_dict(raw, str(path))


def airframe_from_dict(raw: dict, source: str) -> Airframe:
    """Build an Airframe from the parsed file; ``source`` names it in errors."""
    extra = sorted(set(raw) - set(_SCHEMA) - {"name"})
    if extra:
        raise ConfigError(source, extra[0], "unknown airframe key")
    if not isinstance(raw.get("name"), str):
        raise ConfigError(source, "name", "missing or not a string")
    values, notes = {}, {}
    for key, (unit, kind, length) in _SCHEMA.items():
        if key not in raw:
            raise ConfigError(source, key, "missing airframe key")
        entry = raw[key]
        if not isinstance(entry, dict) or set(entry) != {"value", "unit", "note"}:
            raise ConfigError(source, key, "must be a table with exactly value, unit and note")
        if entry["unit"] != unit:
            raise ConfigError(source, f"{key}.unit", f"expected {unit!r}, found {entry['unit']!r}")
        values[key] = _check_value(source, key, entry["value"], kind, length)
        notes[key] = entry["note"]
    af = Airframe(name=raw["name"], source=source, notes=notes, **values)
    _check_physics(af, source)
    return af


def _check_value(source, key, value, kind, length):
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(source, f"{key}.value", "must be a string")
        return value
    items = value if length is not None else [value]
    if length is not None and (not isinstance(value, list) or len(value) != length):
        raise ConfigError(source, f"{key}.value", f"must be a list of {length} numbers")
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(source, f"{key}.value", f"not a finite number: {v!r}")
    return tuple(float(v) for v in items) if length is not None else float(value)


def _check_physics(af: Airframe, source: str) -> None:
    positive = ["mass", "prop_radius", "arm_length", "k_f", "k_m", "rotor_speed_max",
                "motor_time_constant", "accel_range", "air_density", "blade_count", "blade_chord",
                "blade_lift_slope", "ceiling_effect_k1", "ceiling_effect_k2", "battery_cells",
                "battery_capacity", "drive_efficiency", "battery_cutoff_voltage",
                "motor_reference_voltage"]
    for key in positive:
        if getattr(af, key) <= 0:
            raise ConfigError(source, f"{key}.value", "must be positive")
    if any(v <= 0 for v in af.inertia + af.gyro_range):
        raise ConfigError(source, "inertia.value" if min(af.inertia) <= 0 else "gyro_range.value",
                          "must be positive")
    if af.battery_cell_resistance < 0 or af.avionics_power < 0:
        raise ConfigError(source, "battery_cell_resistance.value" if af.battery_cell_resistance < 0
                          else "avionics_power.value", "must not be negative")
    if af.ceiling_effect_k1 * af.ceiling_effect_k2 ** 2 <= 1.0:
        raise ConfigError(source, "ceiling_effect_k2.value", "K1 K2^2 must exceed 1 (else the ceiling effect "
                          "diverges before contact)")
    if af.drive_efficiency > 1.0:
        raise ConfigError(source, "drive_efficiency.value", "must be at most 1")
    if af.configuration not in _ROTOR_AZIMUTH:
        raise ConfigError(source, "configuration.value", f"must be one of {sorted(_ROTOR_AZIMUTH)}")
    if not 0 <= af.rotor_speed_min < af.rotor_speed_max:
        raise ConfigError(source, "rotor_speed_min.value", "must be in [0, rotor_speed_max)")
    if af.max_thrust <= af.mass * GRAVITY:
        raise ConfigError(source, "rotor_speed_max.value", "maximum thrust does not lift the mass")
    if any(abs(s) != 1.0 for s in af.spin) or sum(af.spin) != 0.0:
        raise ConfigError(source, "spin.value", f"{list(af.spin)}: each rotor spins +1 or -1 and two each "
                          "way, or no yaw moment can be made without a net one (eq. 2)")
    if np.linalg.cond(af.allocation_matrix / np.abs(af.allocation_matrix).max(axis=1, keepdims=True)) > 1e6:
        raise ConfigError(source, "spin.value", f"{list(af.spin)}: the allocation matrix of eq. 2 is singular "
                          "for these spins (thrust and the three moments cannot be set apart)")


def check_against_firmware(af: Airframe, built: dict[str, float]) -> None:
    """Refuse an airframe whose numbers differ from the ones the firmware was built with
    (``built``: the firmware's read-only AF_* parameters): the onboard mixer would invert a
    different eq. 2 than the plant flies.  Float32 rounding is allowed for."""
    mine = {"AF_MASS": ("mass", af.mass), "AF_K_F": ("k_f", af.k_f), "AF_K_M": ("k_m", af.k_m),
            "AF_ARM_LEN": ("arm_length", af.arm_length), "AF_W_MIN": ("rotor_speed_min", af.rotor_speed_min),
            "AF_W_MAX": ("rotor_speed_max", af.rotor_speed_max)}
    for name, (key, value) in mine.items():
        if name in built and not math.isclose(value, built[name], rel_tol=1e-6):
            raise ConfigError(af.source, f"{key}.value", f"{value:g} differs from the firmware build ({built[name]:g}, "
                              f"from {DEFAULT_AIRFRAME.name}): the onboard mixer would not match; rebuild the "
                              "firmware from this airframe or fly the built one")


def _c_float(v: float) -> str:
    text = f"{v:.9g}"
    return text + ("f" if any(c in text for c in ".e") else ".0f")


def write_c_header(af: Airframe, path: str | Path) -> None:
    """Write the firmware's airframe header: the numbers of this file and eq. 2's inverse."""
    inv = af.allocation_inverse
    f = _c_float
    vec = lambda vs: "{" + ", ".join(f(v) for v in vs) + "}"  # noqa: E731
    lines = [
        f"/* Generated from {Path(af.source).name} by microswarm.airframe.write_c_header. Do not edit. */",
        "#ifndef AIRFRAME_GEN_H",
        "#define AIRFRAME_GEN_H",
        "",
        f'#define AIRFRAME_NAME "{af.name}"',
        f"#define AIRFRAME_MASS_KG {f(af.mass)}",
        f"#define AIRFRAME_GRAVITY {f(GRAVITY)}",
        f"#define AIRFRAME_K_F {f(af.k_f)}",
        f"#define AIRFRAME_K_M {f(af.k_m)}",
        f"#define AIRFRAME_ARM_LENGTH_M {f(af.arm_length)}",
        f"#define AIRFRAME_ROTOR_SPEED_MIN {f(af.rotor_speed_min)}",
        f"#define AIRFRAME_ROTOR_SPEED_MAX {f(af.rotor_speed_max)}",
        f"#define AIRFRAME_MAX_THRUST_N {f(af.max_thrust)}",
        f"#define AIRFRAME_HOVER_THRUST_NORM {f(af.hover_thrust_normalised)}   /* m g / max thrust */",
        f"#define AIRFRAME_INERTIA {vec(af.inertia)}",
        f"#define AIRFRAME_GYRO_RANGE {vec(af.gyro_range)}",
        f"#define AIRFRAME_ACCEL_RANGE {f(af.accel_range)}",
        f"#define AIRFRAME_ATTITUDE_KR {vec(af.attitude_kr)}",
        f"#define AIRFRAME_ATTITUDE_KW {vec(af.attitude_kw)}",
        "/* the gains' components as constants (static initialisers, microswarm.onboard) */",
        *(f"#define AIRFRAME_{key.upper()}_{i} {f(v)}"
          for key in ("attitude_kr", "attitude_kw") for i, v in enumerate(getattr(af, key))),
        "/* the battery (core/battery.c): series cells, each cell's resistance [ohm] and open-circuit curve */",
        f"#define AIRFRAME_BATTERY_CELLS {f(af.battery_cells)}",
        f"#define AIRFRAME_BATTERY_CELL_RESISTANCE {f(af.battery_cell_resistance)}",
        *(f"#define AIRFRAME_BATTERY_OCV_{i} {f(v)}" for i, v in enumerate(af.battery_ocv)),
        "/* eq. 2, A: rows u1 [N], u2, u3, u4 [N m]; columns rotor 1..4 (w_i^2) */",
        "#define AIRFRAME_ALLOCATION {" + ", ".join(vec(r) for r in af.allocation_matrix) + "}",
        "/* inverse of eq. 2: w_i^2 = sum_j A_inv[i][j] u_j */",
        "#define AIRFRAME_ALLOCATION_INV {" + ", ".join(vec(r) for r in inv) + "}",
        "",
        "#endif",
        "",
    ]
    Path(path).write_text("\n".join(lines))


if __name__ == "__main__":  # python -m microswarm.airframe OUT.h [AIRFRAME.toml]
    import sys
    write_c_header(load_airframe(*sys.argv[2:3]), sys.argv[1])
