"""Flight configuration: a TOML file validated against a schema that names every key.

The schema below is the documentation: every key has a type, a default and a line
of text, and the README's configuration table lists the same keys (a test keeps
them in step).  Any unknown key, wrong type or out-of-range value raises
:class:`ConfigError` naming the file and the dotted key.
"""
from __future__ import annotations

import dataclasses
import ipaddress
import math
import re
from pathlib import Path
from typing import Any, Callable

import numpy as np

from microswarm.errors import ConfigError, read_toml


@dataclasses.dataclass(frozen=True)
class Key:
    """One configuration key: its kind, default, allowed range and meaning."""

    kind: str                      # "float", "int", "bool", "str", "vec3", "points", "ints", "strs"
    default: Any
    doc: str
    lo: float | None = None        # inclusive bounds for numbers (each element for vectors)
    hi: float | None = None
    choices: tuple | None = None


AUTOPILOTS = ("microswarm", "ardupilot")    # what flies a vehicle (DESIGN.md, "Autopilots")
UDPIN = "udpin:"                            # vehicles[].udp prefix: the daemon listens, the vehicle sends first

# section -> key -> Key.  Vehicles are a list of tables, checked by VEHICLE_KEYS.
SCHEMA: dict[str, dict[str, Key]] = {
    "room": {
        "min": Key("vec3", [-3.0, -3.0, 0.0], "room corner with the smallest coordinates, world ENU [m]"),
        "max": Key("vec3", [3.0, 3.0, 2.5], "room corner with the largest coordinates, world ENU [m]"),
    },
    "signing": {
        "key_file": Key("str", "", "MAVLink 2 signing: a file of 64 hex digits (32 bytes), mode 0600, relative to "
                    "this config; every frame to and from the vehicles is signed and unsigned ones dropped "
                    "(empty: no signing)"),
    },
    "airframe": {
        "file": Key("str", "", "airframe TOML file, relative to this config; empty: the built-in 75 g micro quadrotor"),
    },
    "layout": {
        "vehicles": Key("int", 0, "without [[vehicles]]: this many vehicles in the grid (--sim N overrides)", 0, 250),
        "spacing": Key("float", 0.5, "grid spacing of the default start layout [m]: hovering neighbours stay 15 cm "
                       "above the 0.35 m safety distance of eq. 15 (the paper's tightest grid, Fig. 12a, is 0.35)",
                       0.05, 10.0),
        "hover_height": Key("float", 1.0, "height of the hover scenario and of take-off [m]", 0.2, 10.0),
        "group_size": Key("int", 5, "vehicles per group (one group node each) in the default layout", 1, 250),
        "module_size": Key("int", 5, "vehicles per radio module in the default layout (a group has one or more modules)", 1, 250),
        "autopilot": Key("str", "microswarm", "the autopilot of the vehicles that do not name one (vehicles[].autopilot): "
                         "microswarm (its own firmware) or ardupilot (ArduCopter, flown in GUIDED_NOGPS; README, "
                         "\"Flying ArduPilot vehicles\")", choices=AUTOPILOTS),
    },
    "control": {
        "rate_hz": Key("float", 100.0, "position control and setpoint rate [Hz]", 10.0, 500.0),
        "kp": Key("vec3", None, "position gains K_p of eq. 5 [N/m]; default: from the airframe's mass", 0.0, 1e3),
        "kv": Key("vec3", None, "velocity gains K_v of eq. 5 [N s/m]; default: from the airframe's mass", 0.0, 1e3),
        "ki": Key("vec3", None, "integral gains [N/(m s)]; default: from the airframe's mass", 0.0, 1e3),
        "max_tilt_deg": Key("float", 35.0, "largest tilt the position controller commands [deg]", 1.0, 89.0),
        "drag_feedforward": Key("bool", False, "add the airframe's drag at the reference velocity (linear and rotor "
                                "drag, Faessler et al. 2018) to eq. 5's feed-forward; off: the paper's controller"),
    },
    "flight": {
        "takeoff_time": Key("float", 2.5, "duration of the take-off reference [s]", 0.5, 60.0),
        "land_time": Key("float", 2.5, "duration of the landing reference [s]", 0.5, 60.0),
        "settle_time": Key("float", 2.0, "hover after take-off before the scenario starts [s]", 0.0, 60.0),
        "step_size": Key("float", 0.5, "size of the x and z steps of the step scenario [m]", 0.0, 5.0),
        "arm_timeout": Key("float", 0.3, "wait for COMMAND_ACK after an arm command [s]", 0.01, 10.0),
        "arm_retries": Key("int", 5, "arm commands sent before a vehicle is declared failed", 1, 100),
        "mocap_to_vehicle_hz": Key("float", 10.0, "rate of ATT_POS_MOCAP sent to each vehicle for its yaw [Hz]", 0.0, 100.0),
        "disarm_delay": Key("float", 10.0, "a vehicle armed on the floor (by a ground station or `ctl arm`) idles with "
                            "setpoints flowing this long before it is disarmed, unless it takes off [s] (ArduPilot's "
                            "DISARM_DELAY, PX4's COM_DISARM_PRFLT)", 1.0, 600.0),
        "battery_land_percent": Key("int", 10, "land a flying vehicle whose SYS_STATUS reports this charge or less [%]; "
                                    "0: never", 0, 100),
    },
    "mocap": {
        "system": Key("str", "", "motion-capture system for hardware flights: optitrack, vicon, qualisys, vrpn, ... "
                      "(libmotioncapture's names); empty: the loopback simulation's mocap"),
        "hostname": Key("str", "127.0.0.1", "address of the mocap system (`microswarm sim` serves NatNet on 127.0.0.1)"),
        "port": Key("int", 1510, "OptiTrack NatNet command port (data on port + 1)", 1, 65535),
        "axis_up": Key("str", "z", "the mocap system's up axis; its frame is turned into ENU at the source",
                       choices=("z", "y")),
        "connect_timeout": Key("float", 5.0, "give up connecting to the mocap system after this long [s]", 0.1, 120.0),
        "latency": Key("float", 0.0, "latency assumed when the system reports none [s]", 0.0, 1.0),
    },
    "daemon": {
        "nodes": Key("str", "auto", "where group nodes run: process (a pool of worker processes; in real time the "
                     "loopback world runs in a simulator process of its own), inline (all in the supervisor), auto "
                     "(process in real time, inline with --fast)", choices=("auto", "process", "inline")),
        "udp_base": Key("int", 0, "UDP port of vehicle 1 (vehicle k: base + k - 1): loopback vehicles serving process "
                        "nodes (0: a free range), and hardware vehicles without vehicles[].udp", 0, 65000),
        "workers": Key("int", 0, "worker processes the groups are shared over in real time (0: one per CPU the "
                       "daemon may use)", 0, 250),
        "cpus": Key("ints", [], "CPUs the daemon (supervisor and workers) is pinned to, e.g. [1]; empty: not pinned",
                    0, 4095),
        "realtime": Key("bool", False, "ask for SCHED_RR scheduling (needs CAP_SYS_NICE or an rtprio limit; "
                        "refused: daemon.nice instead); what was applied is in the manifest's summary"),
        "nice": Key("int", 0, "nice value added to the daemon's processes when not SCHED_RR (negative needs "
                    "privileges)", -20, 19),
        "udp_host": Key("str", "", "hardware flights: the address of vehicles without vehicles[].udp, vehicle k on "
                        "port udp_base + k - 1 (udp_base 0: 14560, `microswarm sim`'s; `sim --host ADDR`)"),
    },
    "gcs": {
        "endpoints": Key("strs", [], "ground-station endpoints in MAVProxy's syntax: udpout:HOST:PORT (QGroundControl "
                         "listens on 14550), udpin:HOST:PORT, tcpin:HOST:PORT (`fly --gcs URL` adds one)"),
        "commands": Key("str", "", "who may command the vehicles through a ground-station endpoint: signed (only frames "
                        "signed with the [signing] key), off (read-only: every command is DENIED), any (every peer, "
                        "with a warning); empty: signed with a [signing] key, off without (docs/trust.md)",
                        choices=("", "signed", "off", "any")),
    },
    "network": {
        "listen": Key("strs", [], "supervisor: zenoh endpoints workers on other hosts connect to, e.g. "
                      "[\"tls/10.0.0.1:7447\"] (empty: every group on this host)"),
        "connect": Key("strs", [], "worker: the supervisor's zenoh endpoints (`worker --connect` overrides)"),
        "remote_groups": Key("strs", [], "supervisor: the groups it leaves to workers on other hosts and waits for"),
        "join_timeout": Key("float", 30.0, "how long the supervisor waits for its remote groups, and a worker for "
                            "the supervisor [s]", 1.0, 3600.0),
        "lease": Key("float", 0.3, "zenoh link lease [s]: a worker or supervisor whose session goes silent this long "
                     "is gone (the 0.5 s liveness report needs it under 0.5)", 0.05, 60.0),
        "prefix": Key("str", "microswarm", "the key-expression prefix of this flight (two flights on one network "
                      "need two prefixes)"),
        "ca_file": Key("str", "", "zenoh TLS: the certificate authority (PEM, relative to this config) that signed "
                       "every host's certificate; a peer without one it signed gets no session (docs/network.md)"),
        "cert_file": Key("str", "", "zenoh TLS: this host's certificate (PEM, signed by ca_file)"),
        "key_file": Key("str", "", "zenoh TLS: this host's private key (PEM, mode 0600)"),
        "insecure": Key("bool", False, "allow plain tcp/ endpoints: anyone on the network may join as a worker "
                        "(a warning is printed); without it only tls/ endpoints are accepted"),
    },
    "radio": {
        "slot_time": Key("float", 0.0018, "air time of one vehicle's visit in the hop cycle [s] (paper 6.1: 5 vehicles at 100 Hz)", 1e-5, 1.0),
        "tune_time": Key("float", 0.0002, "time a radio module needs to retune to the next channel [s]", 0.0, 1.0),
    },
    "link": {
        "latency": Key("float", 0.002, "loopback link one-way latency [s]", 0.0, 1.0),
        "loss": Key("float", 0.0, "loopback link frame loss probability, each way", 0.0, 1.0),
    },
    "sim": {
        "seed": Key("int", 1, "seed of every random draw of the loopback simulation", 0, 2**63 - 1),
        "ground_effect": Key("bool", False, "model ground effect, eq. 9"),
        "ceiling_effect": Key("bool", False, "model the ceiling effect (paper 4.3.2, Fig. 8) under a ceiling at "
                              "room.max's z (docs/physics.md)"),
        "inflow": Key("bool", False, "rotor thrust from eq. 7-8 at the rotor's climb or descent speed through the "
                      "air, instead of k_F w^2 (docs/physics.md)"),
        "downwash": Key("bool", False, "model the vehicles' wakes (turbulent round jets) acting on vehicles below, "
                        "the air they entrain and draw in acting beside and above, and their recirculation "
                        "raising the room's air disturbance (docs/physics.md)"),
        "rotor_drag": Key("bool", False, "model rotor drag: a force in each rotor's plane against the air's "
                          "velocity through it, proportional to the rotor speeds (Faessler et al. 2018; the "
                          "airframe's rotor_drag_coefficient; docs/physics.md)"),
        "wake_trail": Key("bool", False, "with sim.downwash, each wake is a trail of puffs released along the "
                          "vehicle's path, carried by their jet and the air and decaying with age, instead of a jet "
                          "at the vehicle's present position (docs/physics.md)"),
        "battery": Key("bool", False, "model each vehicle's 2S Li-Po discharging: the rotor speed a command gives "
                       "falls with its voltage (docs/physics.md)"),
        "battery_charge": Key("float", 1.0, "state of charge of every pack at the start, with sim.battery (0..1)",
                              0.0, 1.0),
        "disturbance": Key("bool", True, "model the room's air currents (see bridge/loopback/plant.py)"),
        "mocap_rate_hz": Key("float", 100.0, "motion-capture sample rate [Hz] (paper 3.3)", 10.0, 1000.0),
        "mocap_latency": Key("float", 0.008, "motion-capture latency [s]", 0.0, 0.5),
        "mocap_pos_std": Key("float", 0.0003, "motion-capture position noise, 1 sigma per axis [m]", 0.0, 0.1),
        "mocap_att_std": Key("float", 0.003, "motion-capture attitude noise, 1 sigma [rad]", 0.0, 0.5),
        "mocap_dropout": Key("float", 0.002, "probability that a vehicle's mocap sample is lost", 0.0, 0.9),
        "cpus": Key("ints", [], "CPUs the real-time loopback simulator process is pinned to, e.g. [0]; empty: "
                    "not pinned", 0, 4095),
        "mocap_markers": Key("bool", False, "simulate raw marker clouds (noise, occlusion, ghosts, swaps) and fit "
                             "each vehicle's pose to them (mocap/pose_fit.py) instead of simulated poses"),
    },
}

VEHICLE_KEYS: dict[str, Key] = {
    "id": Key("int", None, "MAVLink system id of the vehicle (1..250)", 1, 250),
    "start": Key("vec3", None, "start position on the floor, world ENU [m]"),
    "group": Key("str", "", "group name; default: from layout.group_size"),
    "radio_module": Key("str", "", "radio module serving the vehicle; default: one per group"),
    "channel": Key("int", -1, "radio channel of the vehicle; default: the lowest channel no other vehicle uses", -1, 255),
    "udp": Key("str", "", "hardware flights: the vehicle's MAVLink UDP address host:port, a vehicle that listens "
               "(WiFi vehicles, `microswarm sim`), or udpin:HOST:PORT, where the daemon listens for a vehicle that "
               "sends first (ArduPilot SITL, WiFi bridges) and answers where its frames come from"),
    "autopilot": Key("str", "", "the vehicle's autopilot: microswarm or ardupilot; default: layout.autopilot",
                     choices=("",) + AUTOPILOTS),
    "rigid_body": Key("str", "", "hardware flights: the vehicle's rigid-body name in the mocap system; default vehicle<id>"),
    "markers": Key("points", [], "the vehicle's marker pattern, [[x, y, z], ...] body FLU [m] (at least 3, not collinear), "
                   "for the marker-based pose fit; default: the 4-marker pattern of mocap/markers.py"),
}


@dataclasses.dataclass(frozen=True)
class VehicleSpec:
    sysid: int
    start: tuple[float, float, float]
    group: str
    radio_module: str
    channel: int
    udp: str = ""
    rigid_body: str = ""
    markers: tuple = ()
    autopilot: str = "microswarm"

    @property
    def udp_address(self) -> tuple | None:
        """``(host, port)`` of a vehicle that listens, ``(host, port, "udpin")`` of one that
        sends first (bridge/links/udp.py: LISTEN), or None."""
        if not self.udp:
            return None
        listen = self.udp.startswith(UDPIN)
        host, _, port = self.udp[len(UDPIN) if listen else 0:].rpartition(":")
        return (host, int(port), "udpin") if listen else (host, int(port))


@dataclasses.dataclass(frozen=True)
class Config:
    """A validated configuration: ``values[section][key]`` and the vehicles."""

    values: dict
    vehicles: tuple[VehicleSpec, ...]
    source: str

    def __getitem__(self, section: str) -> dict:
        return self.values[section]

    def _beside(self, f: str) -> Path | None:
        """A file named in the config: relative to the config's own directory; "" is none."""
        if not f:
            return None
        p = Path(f)
        return p if p.is_absolute() or self.source == "<built-in>" else Path(self.source).parent / p

    @property
    def airframe_path(self) -> Path | None:
        return self._beside(self.values["airframe"]["file"])

    @property
    def signing_key_path(self) -> Path | None:
        return self._beside(self.values["signing"]["key_file"])

    @property
    def network_tls_paths(self) -> tuple[Path | None, Path | None, Path | None]:
        """[network] ca_file, cert_file, key_file, relative to the config (None: not set)."""
        n = self.values["network"]
        return tuple(self._beside(n[k]) for k in ("ca_file", "cert_file", "key_file"))

    def signing_key(self) -> bytes | None:
        """The signing key of [signing] key_file, or None; a ConfigError for a bad key file."""
        from microswarm.signing import load_key
        path = self.signing_key_path
        return load_key(path) if path is not None else None

    def gcs_commands(self) -> str:
        """Who commands through ground-station endpoints: ``gcs.commands``, or by default
        "signed" with a [signing] key and "off" without (DESIGN.md "Ground-station commands")."""
        given = self.values["gcs"]["commands"]
        return given or ("signed" if self.values["signing"]["key_file"] else "off")

    def as_dict(self) -> dict:
        """The configuration in full (defaults filled in), as written to the flight log."""
        out = {s: dict(v) for s, v in self.values.items()}
        out["vehicles"] = [dataclasses.asdict(v) for v in self.vehicles]
        return out


def load_config(path: str | Path | None, n_sim: int | None = None) -> Config:
    """Read and validate a config file (None: the built-in defaults).

    ``n_sim`` (``fly --sim N``) asks for N vehicles in the grid layout when the file
    lists none.  Raises ConfigError(file, key, problem).
    """
    source = "<built-in>"
    raw: dict = {}
    if path is not None:
        source = str(path)
        raw = read_toml(path, "config")
    values = _check_sections(raw, source)
    vehicles = _check_vehicles(raw.get("vehicles", []), values, source, n_sim)
    if "room" not in raw and not raw.get("vehicles"):
        _room_around_grid(values, vehicles)
    lo, hi = values["room"]["min"], values["room"]["max"]
    if any(a >= b for a, b in zip(lo, hi)):
        raise ConfigError(source, "room.max", "must be larger than room.min on every axis")
    _check_cpus(values, source)
    _check_network(values, source)
    if values["sim"]["wake_trail"] and not values["sim"]["downwash"]:
        raise ConfigError(source, "sim.wake_trail", "a trail is the wakes' path: it needs sim.downwash = true")
    if values["gcs"]["commands"] == "signed" and not values["signing"]["key_file"]:
        raise ConfigError(source, "gcs.commands", "\"signed\" needs a [signing] key_file (the key ground stations "
                          "sign with); set one, or commands = \"off\"")
    return Config(values=values, vehicles=vehicles, source=source)


def _check_cpus(values: dict, source: str) -> None:
    """``daemon.cpus`` and ``sim.cpus`` name CPUs this process may run on (a CPU that does
    not exist would fail the pinning silently, in every worker)."""
    import os
    try:
        usable = os.sched_getaffinity(0)
    except (AttributeError, OSError):
        return
    for key in ("daemon.cpus", "sim.cpus"):
        section, name = key.split(".")
        bad = sorted(set(values[section][name]) - usable)
        if bad:
            raise ConfigError(source, key, f"CPU {bad[0]} is not one this machine lets the daemon use "
                              f"(usable: {', '.join(map(str, sorted(usable)))})")


ENDPOINT_PROTOCOLS = ("tls", "tcp")      # zenoh links a flight may use; tcp only with network.insecure
_LABEL = r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"          # one label of a host name (RFC 1123)
_HOST_NAME = re.compile(rf"(?=.{{1,253}}$){_LABEL}(\.{_LABEL})*")


def endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with a zenoh endpoint, or None: PROTO/ADDR:PORT, PROTO tls or tcp, ADDR
    an IPv4 address, a bracketed IPv6 address or a host name, PORT 1..65535."""
    form = f"{endpoint!r}: expected tls/ADDR:PORT (e.g. tls/10.0.0.1:7447)"
    proto, slash, rest = endpoint.partition("/")
    host, colon, port = rest.rpartition(":")
    if not slash or proto not in ENDPOINT_PROTOCOLS:
        return f"{form}; the protocol is one of {', '.join(ENDPOINT_PROTOCOLS)}"
    if not colon or not host or not (port.isascii() and port.isdigit()) or not 0 < int(port) < 65536:
        return f"{form}, PORT 1..65535"
    try:
        if host.startswith("["):
            if not host.endswith("]"):
                raise ValueError(host)
            ipaddress.IPv6Address(host[1:-1])
        elif host.replace(".", "").isdigit():
            ipaddress.IPv4Address(host)
        elif not _HOST_NAME.fullmatch(host):
            raise ValueError(host)
    except ValueError:
        return f"{form}: {host!r} is not an IPv4 address, [IPv6] address or host name"
    return None


def check_network_endpoints(network: dict, endpoints, source: str, key: str) -> None:
    """Endpoints the flight's zenoh session may use (``key`` names where they come from):
    well formed; ``tcp/`` only with ``network.insecure``; ``tls/`` only with the three files."""
    for ep in endpoints:
        problem = endpoint_problem(ep)
        if problem:
            raise ConfigError(source, key, problem)
        proto, _, rest = ep.partition("/")
        if proto == "tcp" and not network["insecure"]:
            raise ConfigError(source, key, f"{ep} is plain TCP, where anyone on the network can join the flight: "
                              f"use tls/{rest} with network.ca_file, cert_file and key_file (docs/network.md), "
                              f"or set network.insecure = true")
        unset = [k for k in ("ca_file", "cert_file", "key_file") if not network[k]]
        if proto == "tls" and unset:
            raise ConfigError(source, f"network.{unset[0]}", f"{ep} needs network.ca_file, cert_file and key_file "
                              f"(PEM files, docs/network.md); {unset[0]} is not set")


def _check_network(values: dict, source: str) -> None:
    """``network.listen``/``connect`` (see check_network_endpoints) and ``network.prefix``: one
    chunk path of a zenoh key expression, never a wildcard that would reach other flights' keys."""
    n = values["network"]
    for key in ("listen", "connect"):
        check_network_endpoints(n, n[key], source, f"network.{key}")
    p = n["prefix"]
    if not p or p.startswith("/") or p.endswith("/") or "//" in p:
        raise ConfigError(source, "network.prefix", f"{p!r}: a key-expression prefix is one or more non-empty "
                          "chunks joined by '/', with no '/' at either end (e.g. \"lab1/microswarm\")")
    bad = sorted(set(p) & set("*$?#"))
    if bad:
        raise ConfigError(source, "network.prefix", f"{p!r}: {' '.join(map(repr, bad))} not allowed: no wildcards "
                          "(* $) or selector characters (? #) in a key-expression prefix")


def _check_sections(raw: dict, source: str) -> dict:
    unknown = sorted(set(raw) - set(SCHEMA) - {"vehicles"})
    if unknown:
        raise ConfigError(source, unknown[0], f"unknown section or key (known: {', '.join(sorted(SCHEMA))}, vehicles)")
    values = {}
    for section, keys in SCHEMA.items():
        given = raw.get(section, {})
        if not isinstance(given, dict):
            raise ConfigError(source, section, "must be a table")
        for k in sorted(set(given) - set(keys)):
            raise ConfigError(source, f"{section}.{k}", f"unknown key (known: {', '.join(keys)})")
        values[section] = {k: _check(source, f"{section}.{k}", spec, given[k]) if k in given else spec.default
                           for k, spec in keys.items()}
    return values


def _check_vehicles(raw: list, values: dict, source: str, n_sim: int | None) -> tuple[VehicleSpec, ...]:
    if not isinstance(raw, list):
        raise ConfigError(source, "vehicles", "must be an array of tables ([[vehicles]])")
    group_size = values["layout"]["group_size"]
    if not raw:
        n = n_sim if n_sim is not None else values["layout"]["vehicles"]
        starts = grid_layout(n, values["layout"]["spacing"])
        raw = [{"id": i + 1, "start": list(p)} for i, p in enumerate(starts)]
    elif n_sim is not None and n_sim != len(raw):
        raise ConfigError(source, "vehicles", f"--sim {n_sim} asks for {n_sim} vehicles but the file lists {len(raw)}")
    specs, seen, listening = [], set(), {}
    for i, entry in enumerate(raw):
        where = f"vehicles[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError(source, where, "must be a table")
        for k in sorted(set(entry) - set(VEHICLE_KEYS)):
            raise ConfigError(source, f"{where}.{k}", f"unknown key (known: {', '.join(VEHICLE_KEYS)})")
        v = {}
        for k, spec in VEHICLE_KEYS.items():
            if k in entry:
                v[k] = _check(source, f"{where}.{k}", spec, entry[k])
            elif spec.default is None:
                raise ConfigError(source, f"{where}.{k}", "missing")
            else:
                v[k] = spec.default
        if v["id"] in seen:
            raise ConfigError(source, f"{where}.id", f"system id {v['id']} used twice")
        seen.add(v["id"])
        g = i // group_size
        group = v["group"] or f"g{g + 1}"
        module_size = values["layout"]["module_size"]
        k = (i % group_size) // module_size if not v["group"] else 0
        module = v["radio_module"] or (f"radio-{group}" if group_size <= module_size or v["group"] else f"radio-{group}-{k + 1}")
        if not v["udp"] and values["daemon"]["udp_base"] and n_sim is None:
            v["udp"] = f"{values['daemon']['udp_host'] or '127.0.0.1'}:{values['daemon']['udp_base'] + v['id'] - 1}"
        if v["udp"]:
            listen = v["udp"].startswith(UDPIN)
            host, _, port = v["udp"][len(UDPIN) if listen else 0:].rpartition(":")
            if not host or ":" in host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ConfigError(source, f"{where}.udp", f"expected host:port or udpin:host:port, found {v['udp']!r}")
            if listen and v["udp"] in listening:
                raise ConfigError(source, f"{where}.udp", f"{v['udp']} is listened on for vehicle "
                                  f"{listening[v['udp']]} already: one port per vehicle that sends first")
            if listen:
                listening[v["udp"]] = v["id"]
        specs.append(VehicleSpec(v["id"], tuple(v["start"]), group, module, v["channel"], v["udp"],
                                 v["rigid_body"] or f"vehicle{v['id']}", tuple(map(tuple, v["markers"])),
                                 v["autopilot"] or values["layout"]["autopilot"]))
    counts = {len(s.markers) for s in specs if s.markers}
    if len(counts) > 1 or (counts and any(not s.markers for s in specs)):
        raise ConfigError(source, "vehicles[].markers", "give every vehicle a pattern with the same number of markers, "
                          "or none (the default pattern)")
    return tuple(_assign_channels(specs))


def _assign_channels(specs: list[VehicleSpec]) -> list[VehicleSpec]:
    """Give each vehicle without a channel the lowest channel no other vehicle uses.

    Channels are radio frequencies, shared by every module in the room: two modules
    sending on one channel in the same slot collide, so by default no two vehicles
    share one (paper 6.1: each vehicle operates on a separate channel).
    """
    taken = {s.channel for s in specs if s.channel >= 0}
    out = []
    for s in specs:
        if s.channel < 0:
            ch = next(c for c in range(256) if c not in taken)
            taken.add(ch)
            s = dataclasses.replace(s, channel=ch)
        out.append(s)
    return out


GRID_ROOM_MARGIN = 1.0   # [m] the default room reaches at least this far beyond the grid's outer vehicles


def _room_around_grid(values: dict, vehicles) -> None:
    """Without a [room] table, the default room grows (in x and y) to hold the default grid
    with GRID_ROOM_MARGIN to spare: a large swarm is not started outside its own room."""
    if not vehicles:
        return
    reach = max(max(abs(v.start[0]), abs(v.start[1])) for v in vehicles) + GRID_ROOM_MARGIN
    room = values["room"]
    room["min"] = [min(room["min"][0], -reach), min(room["min"][1], -reach), room["min"][2]]
    room["max"] = [max(room["max"][0], reach), max(room["max"][1], reach), room["max"][2]]


def grid_layout(n: int, spacing: float) -> list[tuple[float, float, float]]:
    """n start positions on the floor in a near-square grid centred on the origin [m]."""
    if n <= 0:
        return []
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    out = []
    for i in range(n):
        r, c = divmod(i, cols)
        out.append(((c - (cols - 1) / 2) * spacing, (r - (rows - 1) / 2) * spacing, 0.0))
    return out


def _points(v, fail) -> list:
    """A marker pattern: >= 3 finite [x, y, z], not collinear."""
    try:
        return pattern_from_config(v).tolist()
    except ConfigError as exc:
        fail(exc.problem)


def _check(source: str, key: str, spec: Key, value: Any) -> Any:
    def fail(problem: str):
        raise ConfigError(source, key, problem)

    def number(v, integer=False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            fail(f"expected {'an integer' if integer else 'a number'}, found {v!r}")
        if not math.isfinite(v):
            fail(f"must be finite, found {v!r}")
        if (spec.lo is not None and v < spec.lo) or (spec.hi is not None and v > spec.hi):
            fail(f"{v!r} is outside [{spec.lo}, {spec.hi}]")
        return v

    kinds: dict[str, Callable[[Any], Any]] = {
        "float": lambda v: float(number(v)),
        "int": lambda v: int(number(v, integer=True)),
        "bool": lambda v: v if isinstance(v, bool) else fail(f"expected true or false, found {v!r}"),
        "str": lambda v: v if isinstance(v, str) else fail(f"expected a string, found {v!r}"),
        "vec3": lambda v: [float(number(x)) for x in v] if isinstance(v, list) and len(v) == 3
        else fail(f"expected a list of 3 numbers, found {v!r}"),
        "points": lambda v: _points(v, fail),
        "ints": lambda v: [int(number(x, integer=True)) for x in v] if isinstance(v, list)
        else fail(f"expected a list of integers, found {v!r}"),
        "strs": lambda v: list(v) if isinstance(v, list) and all(isinstance(x, str) and x for x in v)
        else fail(f"expected a list of non-empty strings, found {v!r}"),
    }
    out = kinds[spec.kind](value)
    if spec.choices is not None and out not in spec.choices:
        fail(f"must be one of {', '.join(map(str, spec.choices))}")
    return out


def pattern_from_config(value, where: str = "mocap.markers") -> np.ndarray:
    """A marker pattern from a config value: a list of >= 3 [x, y, z] body FLU [m]; a
    ConfigError naming ``where`` otherwise."""
    try:
        b = np.asarray(value, float)
    except (TypeError, ValueError):
        raise ConfigError(None, where, "must be a list of [x, y, z] marker positions [m]") from None
    if b.ndim != 2 or b.shape[1] != 3 or len(b) < 3 or not np.isfinite(b).all():
        raise ConfigError(None, where, f"must be at least 3 finite [x, y, z] positions [m], got shape {b.shape}")
    if np.linalg.matrix_rank(b - b.mean(axis=0), tol=1e-3) < 2:
        raise ConfigError(None, where, "markers are collinear: the attitude about their line is unobservable")
    return b


SAFETY_DISTANCE = 0.35      # [m] eq. 15's separation of the paper's vehicles (Fig. 12a's tightest grid)
CEILING_CLEARANCE = 0.3     # [m] a hover this far below the ceiling at least (a vehicle's size and overshoot)


def check_flyable(cfg: Config) -> None:
    """Refuse a configuration that cannot fly safely, with the file and the key: no vehicle,
    a start outside the room, two starts closer than SAFETY_DISTANCE (they would touch on
    take-off), a hover height above the ceiling less CEILING_CLEARANCE or below the floor.
    ``load_config`` checks each value; this checks how they fit together."""
    source = cfg.source
    if not cfg.vehicles:
        raise ConfigError(source, "vehicles", "no vehicle to fly: list [[vehicles]], set layout.vehicles, "
                          "or give --sim N")
    lo, hi = np.asarray(cfg["room"]["min"], float), np.asarray(cfg["room"]["max"], float)
    for k, v in enumerate(cfg.vehicles):
        p = np.asarray(v.start, float)
        if (p < lo).any() or (p > hi).any():
            raise ConfigError(source, f"vehicles[{k}].start", f"vehicle {v.sysid} starts at {p.tolist()}, outside "
                              f"the room {lo.tolist()} .. {hi.tolist()}")
    starts = np.array([v.start for v in cfg.vehicles], float)
    if len(starts) > 1:
        d = np.linalg.norm(starts[:, None, :2] - starts[None, :, :2], axis=2) + np.diag(np.full(len(starts), np.inf))
        i, j = np.unravel_index(np.argmin(d), d.shape)
        if d[i, j] < SAFETY_DISTANCE - 1e-9:     # a 0.35 m grid is 0.35 m apart, not 0.3499999
            a, b = cfg.vehicles[min(i, j)], cfg.vehicles[max(i, j)]
            raise ConfigError(source, f"vehicles[{max(i, j)}].start",
                              f"vehicles {a.sysid} and {b.sysid} start {d[i, j]:.2f} m apart, closer than the "
                              f"{SAFETY_DISTANCE} m safety distance (eq. 15; layout.spacing sets the default grid)")
    h = cfg["layout"]["hover_height"]
    if not lo[2] < h <= hi[2] - CEILING_CLEARANCE:
        raise ConfigError(source, "layout.hover_height", f"{h} m: the room's floor is at {lo[2]:g} m and its ceiling at "
                          f"{hi[2]:g} m; hover at most {hi[2] - CEILING_CLEARANCE:g} m (ceiling less "
                          f"{CEILING_CLEARANCE} m)")
