"""``microswarm report LOGDIR [--out DIR]``: the paper's metrics and plots from a flight log.

Reads the log only through its documented format (``bridge/logs/reader.py``) and writes
``report.json``, PNG plots (matplotlib, Agg) and a short table.  Positions ENU [m], times
flight time [s] (Unix time of the record minus the flight's epoch).

Definitions (every error is a mocap sample minus the reference at the sample's time):

- reference at a mocap sample's time t: the latest control tick's reference (p, v, a) at
  or before t, carried forward as p + v dt + a dt^2 / 2; samples more than 1.5 ticks after
  the last reference (the vehicle not under control) have none.
- phases, from the references alone (each tick labelled, then grouped into spans):
  take-off: the first moving stretch of a control block when it starts on the floor
  (z <= ``FLOOR_Z``) and ends above it, with the still reference on the floor before it; landing: a moving stretch that ends on the floor,
  and the still reference on the floor after it; trajectory: any other moving stretch
  (velocity or acceleration non-zero); hover: the reference still and above the floor;
  settle: the first ``SETTLE_S`` of a hover that follows a take-off, a trajectory or a
  step (a jump of the reference position), while the vehicle converges.
- ``hover_std_m``: standard deviation per axis of the error over the hover phases (Fig. 6a,
  12a); ``tracking_rms_m`` / ``tracking_max_m``: RMS and maximum of |e| over the trajectory
  phases; null when the flight has no such phase.  ``yaw_tracking_rms_rad`` / ``_max_rad``:
  the same of the heading error (mocap yaw less the logged reference psi_T, wrapped).
- per group, at the mocap frames in which every vehicle of the group has a sample in a
  hover or trajectory phase (eq. 10, Fig. 11b): e_f(t) = mean over the group of e_pq(t),
  e_lq(t) = e_pq(t) - e_f(t); ``formation_error_rms_m`` = RMS of |e_f|,
  ``local_error_rms_m`` = RMS of |e_lq| over the frames and the vehicles.
- ``setpoint_rate_hz``: SET_ATTITUDE_TARGET frames sent per second between the first and
  the last; ``max_setpoint_gap_s``: the largest interval between two of them (record times,
  i.e. transmit slots).
- latency (what the log can show): ``mocap_to_setpoint``: from a mocap sample's time
  (ATT_POS_MOCAP time_usec) to the transmit slot of the first setpoint logged after it;
  ``setpoint_age``: from the control tick that computed a setpoint (its time_boot_ms,
  1 ms resolution) to its transmit slot.
- telemetry loss: frames from the vehicle missing from its MAVLink sequence numbers.
- ``min_horizontal_separation_m``: the smallest xy distance between two vehicles' mocap
  samples of the same frame while at least one of the pair is under control, against the
  ``safety_distance`` of the configuration if it has one, else ``DEFAULT_SAFETY_DISTANCE``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from microswarm.bridge.logs.reader import FlightLogData, LogFormatError, VehicleLog, read_log, yaw_errors
from microswarm.bridge.control.formation import formation_errors
from microswarm.onboard import ONBOARD
from microswarm.bridge.mavlink.telemetry import copter_mode_name
from microswarm.errors import ConfigError

REPORT_FORMAT = 1
FLOOR_Z = 0.1                   # [m] a reference at or below this is on the floor
SETTLE_S = 1.0                  # [s] of hover after a move or step left out of the hover statistics
STILL_EPS = 1e-9                # [m/s, m/s^2] a reference with |v|, |a| below this is still
JUMP_M = 0.01                   # [m] a reference position jump beyond v dt: a step
DEFAULT_SAFETY_DISTANCE = 0.35  # [m] horizontal, eq. 15; the planner's default scenarios use it
FW_STATES = ONBOARD.state_names    # firmware states by HEARTBEAT.custom_mode (microswarm/onboard.toml)
MAV_AUTOPILOT_ARDUPILOTMEGA = 3    # HEARTBEAT.autopilot of ArduPilot: custom_mode is its flight mode
PHASES = ("take-off", "settle", "hover", "trajectory", "landing")
FIG_SIZE = (12.0, 7.0)          # [in] every plot; at FIG_DPI: 1200 x 700 pixels
FIG_DPI = 100
STEADY = ("hover", "trajectory")
CM = 100.0                      # errors are shown in cm everywhere (table, plots, dashboard, ctl status)
GAP_FACTOR = 5.0                # a step over this many median sample intervals is drawn as a gap, not a line
MIN_HIST_SPAN_MS = 1.0          # [ms] a histogram spans at least this (a --fast flight's intervals are all 10 ms)


# -- analysis -------------------------------------------------------------------------

def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where ``mask`` is True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def label_phases(t: np.ndarray, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """Phase index into PHASES for every reference tick (flight time t [s], ENU pos/vel/acc)."""
    n = len(t)
    labels = np.full(n, PHASES.index("hover"), np.int8)
    if n == 0:
        return labels
    dt = float(np.median(np.diff(t))) if n > 1 else 0.01
    moving = (np.abs(vel) > STILL_EPS).any(axis=1) | (np.abs(acc) > STILL_EPS).any(axis=1)
    predicted = pos[:-1] + vel[:-1] * np.diff(t)[:, None]
    jump = np.concatenate([[False], np.linalg.norm(pos[1:] - predicted, axis=1) > JUMP_M])
    breaks = np.concatenate([[0], np.flatnonzero(np.diff(t) > max(5 * dt, 0.1)) + 1, [n]])
    floor = pos[:, 2] <= FLOOR_Z
    for a, b in zip(breaks[:-1], breaks[1:]):        # control blocks (a vehicle under control)
        settle_from = []                             # tick indices where a settle starts
        runs = [(a + s, a + e) for s, e in _runs(moving[a:b])]
        for k, (s, e) in enumerate(runs):
            if k == 0 and floor[s] and not floor[e - 1]:
                name = "take-off"
            elif floor[e - 1] and not floor[s]:
                name = "landing"
                labels[e:b][floor[e:b]] = PHASES.index("landing")
            else:
                name = "trajectory"
            labels[s:e] = PHASES.index(name)
            settle_from.append(e)
        settle_from += list(np.flatnonzero(jump[a:b]) + a)
        still_air = ~moving & ~floor
        for s in settle_from:
            sel = np.arange(s, b)
            sel = sel[(t[sel] < t[min(s, b - 1)] + SETTLE_S) & still_air[sel]]
            labels[sel] = PHASES.index("settle")
        # still on the floor: waiting to take off before the first move, landed after it
        first_move = runs[0][0] if runs else b
        ground = np.flatnonzero(~moving[a:b] & floor[a:b] & (labels[a:b] == PHASES.index("hover"))) + a
        labels[ground[ground < first_move]] = PHASES.index("take-off")
        labels[ground[ground >= first_move]] = PHASES.index("landing")
    return labels


def phase_spans(t: np.ndarray, labels: np.ndarray) -> list[dict]:
    """Consecutive ticks of one phase as {"phase", "t0", "t1"} [s] (t1: the last tick's end)."""
    if len(t) == 0:
        return []
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.01
    cut = np.flatnonzero((np.diff(labels) != 0) | (np.diff(t) > max(5 * dt, 0.1))) + 1
    return [{"phase": PHASES[labels[s]], "t0": round(float(t[s]), 4), "t1": round(float(t[e - 1] + dt), 4)}
            for s, e in zip(np.concatenate([[0], cut]), np.concatenate([cut, [len(t)]]))]


@dataclasses.dataclass
class VehicleTrack:
    """A vehicle's errors at its mocap samples.  t flight time [s]; pos, ref, err ENU [m]."""
    sysid: int
    t: np.ndarray
    key: np.ndarray          # the sample's time_usec, to match frames across vehicles
    pos: np.ndarray
    ref: np.ndarray          # reference at the sample time (NaN: none)
    err: np.ndarray
    phase: np.ndarray        # index into PHASES, -1 without a reference
    ref_t: np.ndarray        # reference ticks, flight time [s]
    ref_phase: np.ndarray


def track(v: VehicleLog, epoch: float) -> VehicleTrack:
    """Errors of one vehicle's mocap samples against its references (see the module docstring)."""
    rt = v.ref_t - epoch
    labels = label_phases(rt, v.ref_pos, v.ref_vel, v.ref_acc)
    mt = v.mocap_t - epoch
    ref = np.full_like(v.mocap_pos, np.nan)
    phase = np.full(len(mt), -1, np.int8)
    if len(rt):
        tick = float(np.median(np.diff(rt))) if len(rt) > 1 else 0.01
        j = np.searchsorted(rt, mt + 1e-5, side="right") - 1    # 10 us: record stamps are truncated to 1 us
        dt = mt - rt[np.maximum(j, 0)]
        ok = (j >= 0) & (dt <= 1.5 * tick)
        jj, d = j[ok], dt[ok, None]
        ref[ok] = v.ref_pos[jj] + v.ref_vel[jj] * d + 0.5 * v.ref_acc[jj] * d * d
        phase[ok] = labels[jj]
    return VehicleTrack(v.sysid, mt, np.round(v.mocap_t * 1e6).astype(np.int64), v.mocap_pos, ref,
                        v.mocap_pos - ref, phase, rt, labels)


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(x ** 2))) if len(x) else None


def _pct(x: np.ndarray) -> dict:
    """p50, p99, max [ms] of durations [s]."""
    if not len(x):
        return {}
    p = np.percentile(x, [50, 99, 100]) * 1e3
    return {"p50_ms": round(float(p[0]), 3), "p99_ms": round(float(p[1]), 3), "max_ms": round(float(p[2]), 3),
            "n": int(len(x))}


def setpoint_latency(v: VehicleLog, epoch: float) -> tuple[np.ndarray, np.ndarray]:
    """(mocap sample -> setpoint sent, setpoint age at its slot) [s] per setpoint (module docstring)."""
    if not len(v.sp_t):
        return np.zeros(0), np.zeros(0)
    j = np.searchsorted(v.mocap_order, v.sp_order) - 1
    mocap = v.sp_t[j >= 0] - v.mocap_t[j[j >= 0]]
    return mocap, v.sp_t - (epoch + v.sp_boot)


def _state_name(v: VehicleLog, k: int) -> str:
    """The name of HEARTBEAT k's custom_mode: ArduCopter's mode for an ArduPilot vehicle (its
    AUTO 3 and GUIDED 4 are not the firmware's failsafe and terminated), else the firmware state."""
    code = int(v.hb_state[k])
    if len(v.hb_autopilot) and v.hb_autopilot[k] == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return copter_mode_name(code)
    return FW_STATES[code] if 0 <= code < len(FW_STATES) else f"state {code}"


def state_times(v: VehicleLog) -> dict:
    """Seconds in each firmware state, from the HEARTBEATs (each state lasts to the next one)."""
    if not len(v.hb_t):
        return {}
    dur = np.diff(np.concatenate([v.hb_t, [max(v.end_t, v.hb_t[-1])]]))
    out = {}
    for code in np.unique(v.hb_state):
        name = _state_name(v, int(np.flatnonzero(v.hb_state == code)[0]))
        out[name] = round(float(dur[v.hb_state == code].sum()), 3)
    return out


def failsafe_events(v: VehicleLog, epoch: float) -> list[dict]:
    """The bridge's events (STATUSTEXT) and the firmware's entries into failsafe or termination."""
    out = [{"t": round(t - epoch, 3), "source": "bridge", "text": text} for t, text in v.events]
    prev = np.concatenate([[-1], v.hb_state[:-1]])
    ardupilot = v.hb_autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA if len(v.hb_autopilot) == len(v.hb_state) else False
    for k in np.flatnonzero((v.hb_state != prev) & np.isin(v.hb_state, (3, 4)) & ~ardupilot):
        out.append({"t": round(float(v.hb_t[k] - epoch), 3), "source": "firmware",
                    "text": f"reports {FW_STATES[v.hb_state[k]]}"})
    return sorted(out, key=lambda e: e["t"])


def group_errors(tracks: list[VehicleTrack]) -> dict:
    """e_f(t) and e_lq(t) of eq. 10 on the frames every vehicle of the group has in a steady phase.

    Returns t [s] (m,), e_f (m, 3) [m], e_l (m, q, 3) [m], and the RMS values."""
    steady = [np.isin(tr.phase, [PHASES.index(p) for p in STEADY]) for tr in tracks]
    keys = None
    for tr, s in zip(tracks, steady):
        keys = tr.key[s] if keys is None else np.intersect1d(keys, tr.key[s], assume_unique=True)
    if keys is None or not len(keys):
        return {"t": np.zeros(0), "e_f": np.zeros((0, 3)), "e_l": np.zeros((0, len(tracks), 3)),
                "formation_error_rms_m": None, "local_error_rms_m": None}
    e = np.stack([tr.err[np.searchsorted(tr.key, keys)] for tr in tracks], axis=1)   # (m, q, 3)
    e_f, e_l = formation_errors(e)
    t = tracks[0].t[np.searchsorted(tracks[0].key, keys)]
    return {"t": t, "e_f": e_f, "e_l": e_l,
            "formation_error_rms_m": _rms(np.linalg.norm(e_f, axis=1)),
            "local_error_rms_m": _rms(np.linalg.norm(e_l, axis=2).ravel())}


def min_separation(tracks: list[VehicleTrack], chunk: int = 2000) -> dict:
    """Smallest horizontal distance [m] between two vehicles in one mocap frame, while at least
    one of the two is under control (has a reference), with its flight time [s] and pair."""
    best = {"distance_m": None, "t": None, "pair": None}
    if len(tracks) < 2:
        return best
    keys = np.unique(np.concatenate([tr.key for tr in tracks]))
    n = len(tracks)
    xy = np.full((len(keys), n, 2), np.nan)
    ctl = np.zeros((len(keys), n), bool)
    times = np.full(len(keys), np.nan)
    for q, tr in enumerate(tracks):
        k = np.searchsorted(keys, tr.key)
        xy[k, q] = tr.pos[:, :2]
        ctl[k, q] = tr.phase >= 0
        times[k] = tr.t
    iu = np.triu_indices(n, 1)
    lo = np.inf
    for a in range(0, len(keys), chunk):
        p, c = xy[a:a + chunk], ctl[a:a + chunk]
        d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=3)[:, iu[0], iu[1]]   # (m, pairs)
        d[~(c[:, iu[0]] | c[:, iu[1]]) | np.isnan(d)] = np.inf
        k = np.unravel_index(np.argmin(d), d.shape)
        if d[k] < lo:
            lo = d[k]
            best = {"distance_m": round(float(d[k]), 5), "t": round(float(times[a + k[0]]), 3),
                    "pair": [int(tracks[iu[0][k[1]]].sysid), int(tracks[iu[1][k[1]]].sysid)]}
    return best


def _find_key(tree, key: str):
    """The first value of ``key`` anywhere in nested dicts/lists, or None."""
    if isinstance(tree, dict):
        if key in tree and isinstance(tree[key], (int, float)):
            return tree[key]
        tree = list(tree.values())
    if isinstance(tree, list):
        for item in tree:
            if (found := _find_key(item, key)) is not None:
                return found
    return None


def analyse(log: FlightLogData) -> tuple[dict, dict]:
    """The report's JSON and the series its plots need (tracks, group errors, latencies)."""
    tracks = {s: track(v, log.epoch) for s, v in log.vehicles.items()}
    vehicles, series = {}, {"tracks": tracks, "groups": {}, "latency": {}, "intervals": {}, "rates": {}}
    for s, v in log.vehicles.items():
        tr = tracks[s]
        hov = tr.err[tr.phase == PHASES.index("hover")]
        trk = np.linalg.norm(tr.err[tr.phase == PHASES.index("trajectory")], axis=1)
        yaw = np.abs(yaw_errors(v)[tr.phase == PHASES.index("trajectory")])     # flown vs reference heading
        yaw = yaw[np.isfinite(yaw)]
        gaps = np.diff(v.sp_t)
        mocap_lat, age = setpoint_latency(v, log.epoch)
        series["latency"][s], series["intervals"][s] = (mocap_lat, age), gaps
        if len(v.sp_t) > 1:
            edges = np.arange(np.floor(v.sp_t[0]) + 1, np.floor(v.sp_t[-1]))       # whole seconds only
            series["rates"][s] = ((edges[:-1] - log.epoch, np.histogram(v.sp_t, edges)[0]) if len(edges) > 1
                                  else (np.zeros(0), np.zeros(0)))
        lost = v.telemetry_lost()
        vehicles[str(s)] = {
            "group": v.group,
            "hover_std_m": [round(float(x), 9) for x in hov.std(axis=0)] if len(hov) > 1 else None,
            "hover_samples": int(len(hov)),
            "tracking_rms_m": None if not len(trk) else round(_rms(trk), 9),
            "tracking_max_m": None if not len(trk) else round(float(trk.max()), 9),
            "tracking_samples": int(len(trk)),
            "yaw_tracking_rms_rad": None if not len(yaw) else round(_rms(yaw), 6),
            "yaw_tracking_max_rad": None if not len(yaw) else round(float(yaw.max()), 6),
            "setpoint_rate_hz": round((len(v.sp_t) - 1) / (v.sp_t[-1] - v.sp_t[0]), 3) if len(v.sp_t) > 1 else None,
            "max_setpoint_gap_s": round(float(gaps.max()), 5) if len(gaps) else None,
            "setpoints": int(len(v.sp_t)),
            "latency": {"mocap_to_setpoint": _pct(mocap_lat), "setpoint_age": _pct(age)},
            "telemetry": {"frames": int(len(v.tm_t)), "lost": lost,
                          "loss": round(lost / (lost + len(v.tm_t)), 5) if lost + len(v.tm_t) else None},
            "mocap_samples": int(len(v.mocap_t)),
            "time_in_state_s": state_times(v),
            "failsafe_events": failsafe_events(v, log.epoch),
            "phases": phase_spans(tr.ref_t, tr.ref_phase),
            "log": {"bytes": v.bytes, "records": v.records, "bad_crc": v.bad_crc, "cut_at_byte": v.cut,
                    "problems": v.problems},
        }
    groups = {}
    for name, members in log.groups.items():
        g = group_errors([tracks[s] for s in members])
        series["groups"][name] = g
        groups[name] = {"vehicles": members,
                        "formation_error_rms_m": None if g["formation_error_rms_m"] is None
                        else round(g["formation_error_rms_m"], 9),
                        "local_error_rms_m": None if g["local_error_rms_m"] is None
                        else round(g["local_error_rms_m"], 9),
                        "frames": int(len(g["t"]))}
    sep = min_separation(list(tracks.values()))
    safety = _find_key(log.manifest.get("config", {}), "safety_distance")
    report = {
        "format": REPORT_FORMAT,
        "log": {"directory": str(log.directory), "format": log.manifest.get("format"),
                "software": log.manifest.get("software"), "started_at": log.manifest.get("started_at"),
                "bytes": log.bytes, "flight_epoch_unix_s": log.epoch, "duration_s": round(log.duration, 3),
                "problems": log.messages()},
        "vehicles": vehicles,
        "groups": groups,
        "min_horizontal_separation_m": sep["distance_m"],
        "min_horizontal_separation": sep,
        "safety_distance_m": float(safety) if safety is not None else DEFAULT_SAFETY_DISTANCE,
        "safety_distance_source": "config" if safety is not None else "default",
        "definitions": "see bridge/logs/report.py's docstring; errors: mocap minus reference, ENU, metres",
    }
    report["separation_below_safety_distance"] = (sep["distance_m"] is not None
                                                  and sep["distance_m"] < report["safety_distance_m"])
    return report, series


# -- plots ----------------------------------------------------------------------------

def gapped(t: np.ndarray, *series: np.ndarray):
    """``t`` and each series (rows along t) with a NaN row inserted at every step of t over
    GAP_FACTOR median intervals, so that a line stops there instead of joining across the gap."""
    if len(t) < 2:
        return (t, *series)
    dt = np.diff(t)
    cut = np.flatnonzero(dt > GAP_FACTOR * np.median(dt)) + 1
    if not len(cut):
        return (t, *series)
    out_t = np.insert(np.asarray(t, float), cut, np.nan)
    return (out_t, *(np.insert(np.asarray(y, float), cut, np.nan, axis=0) for y in series))


def hist_bins(x: np.ndarray, n: int = 60) -> np.ndarray | int:
    """n bins over x's range, widened to MIN_HIST_SPAN_MS around it (values in ms): identical
    values give a readable axis, not one of width 1e-12 with an offset."""
    if not len(x):
        return n
    lo, hi = float(np.min(x)), float(np.max(x))
    if hi - lo < MIN_HIST_SPAN_MS:
        mid = (lo + hi) / 2
        lo, hi = mid - MIN_HIST_SPAN_MS / 2, mid + MIN_HIST_SPAN_MS / 2
    return np.linspace(lo, hi, n + 1)


def _figure(plt, ncols=1, nrows=1, **kw):
    fig, axes = plt.subplots(nrows, ncols, figsize=FIG_SIZE, dpi=FIG_DPI, squeeze=False, **kw)
    return fig, axes.ravel()


def plot_all(report: dict, series: dict, out: Path) -> dict:
    """Write the PNGs into ``out``; returns {name: file name}.  Every figure is FIG_SIZE at FIG_DPI."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    plt.rcParams.update({"font.size": 10, "axes.grid": True, "grid.alpha": 0.3,
                         "axes.formatter.useoffset": False})   # ticks read as the values they are
    tracks = series["tracks"]
    files = {}
    colours = plt.get_cmap("tab20")

    def save(fig, name, title):
        fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(out / f"{name}.png", dpi=FIG_DPI)
        plt.close(fig)
        files[name] = f"{name}.png"

    # Fig. 11a: desired (dashed) and actual (solid) per vehicle, top view and height over time
    fig, (ax_xy, ax_z) = _figure(plt, 2)
    for k, (s, tr) in enumerate(tracks.items()):
        c = colours(k % 20)
        t, pos, ref = gapped(tr.t, tr.pos, tr.ref)
        ax_xy.plot(ref[:, 0], ref[:, 1], "--", color=c, lw=0.8)
        ax_xy.plot(pos[:, 0], pos[:, 1], "-", color=c, lw=0.8, label=f"{s}" if len(tracks) <= 20 else None)
        ax_z.plot(t, ref[:, 2], "--", color=c, lw=0.8)
        ax_z.plot(t, pos[:, 2], "-", color=c, lw=0.8)
    ax_xy.set(xlabel="x [m] (ENU)", ylabel="y [m] (ENU)", title="top view: desired (dashed), actual (solid)")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_z.set(xlabel="flight time [s]", ylabel="z [m]", title="height: desired (dashed), actual (solid)")
    if len(tracks) <= 20:
        ax_xy.legend(title="vehicle", fontsize=7, ncol=2, loc="best")
    save(fig, "trajectories", "Desired and actual trajectories (cf. Fig. 11a)")

    # Fig. 11b: |e_f| and |e_lq| over time, the groups with the largest formation error first
    groups = sorted(series["groups"].items(), key=lambda kv: -(report["groups"][kv[0]]["formation_error_rms_m"] or 0))
    shown = groups[:4]
    fig, axes = _figure(plt, 1, max(len(shown), 1), sharex=True)
    for ax, (name, g) in zip(axes, shown):
        t, e_l, e_f = gapped(g["t"], CM * np.linalg.norm(g["e_l"], axis=2), CM * np.linalg.norm(g["e_f"], axis=1))
        for q, s in enumerate(report["groups"][name]["vehicles"]):
            ax.plot(t, e_l[:, q], lw=0.6, color=colours(q % 20), label=f"e_l{s}" if q < 10 else None)
        ax.plot(t, e_f, "k", lw=1.4, label="e_f")
        ax.set(ylabel="error [cm]", title=f"group {name}: formation error |e_f| and local errors |e_lq| (eq. 10)")
        ax.legend(fontsize=7, ncol=6, loc="upper right")
    axes[-1].set_xlabel("flight time [s] (hover and trajectory phases)")
    more = f" ({len(shown)} of {len(groups)} groups, largest e_f first)" if len(groups) > len(shown) else ""
    save(fig, "formation_errors", "Formation and local errors (cf. Fig. 11b)" + more)

    # Fig. 12a: hover standard deviation per vehicle and axis
    fig, (ax,) = _figure(plt)
    ids = [s for s, v in report["vehicles"].items() if v["hover_std_m"] is not None]
    std = np.array([report["vehicles"][s]["hover_std_m"] for s in ids]).reshape(-1, 3)
    x = np.arange(len(ids))
    for a, axis in enumerate("xyz"):
        ax.bar(x + (a - 1) * 0.27, CM * std[:, a], 0.27, label=axis)
    ax.set_xticks(x, ids, fontsize=8 if len(ids) <= 40 else 5)
    ax.set(xlabel="vehicle (system id)", ylabel="standard deviation of the position error [cm]",
           title="over the hover phases (take-off, settling and landing excluded)")
    ax.legend(title="axis")
    save(fig, "hover_std", "Hover standard deviation per vehicle and axis (cf. Fig. 12a)")

    # setpoint rate against time (when it dropped, not only how far) and intervals
    fig, (a1, a2) = _figure(plt, 2)
    rates = {s: r for s, r in series["rates"].items() if len(r[0])}
    if len(rates) <= 10:
        for k, (s, (t, r)) in enumerate(rates.items()):
            t, r = gapped(t, r.astype(float))
            a1.step(t, r, where="post", lw=0.8, color=colours(k % 20), label=str(s))
        if rates:
            a1.legend(title="vehicle", fontsize=7, ncol=2, loc="lower right")
    else:                      # many vehicles: the spread over them, second by second
        grid = np.unique(np.concatenate([t for t, _ in rates.values()]))
        table = np.full((len(rates), len(grid)), np.nan)
        for k, (t, r) in enumerate(rates.values()):
            table[k, np.searchsorted(grid, t)] = r
        lo, mid, hi = np.nanmin(table, axis=0), np.nanmedian(table, axis=0), np.nanmax(table, axis=0)
        a1.fill_between(grid, lo, hi, step="post", color="C0", alpha=0.3, label="min..max over vehicles")
        a1.step(grid, mid, where="post", color="C0", lw=1.0, label="median")
        a1.legend(fontsize=7, loc="lower right")
    a1.set(xlabel="flight time [s]", ylabel="setpoints sent in that second [Hz]", title="setpoint rate against time")
    gaps = np.concatenate([g for g in series["intervals"].values()] or [np.zeros(0)]) * 1e3
    a2.hist(gaps, bins=hist_bins(gaps), color="C1", log=True)
    a2.set(xlabel="interval between consecutive setpoints [ms]", ylabel="setpoints (log scale)",
           title="setpoint intervals (largest = largest gap)")
    save(fig, "setpoint_rate", "Setpoint rate and gaps, all vehicles")

    # latency histograms
    fig, (a1, a2) = _figure(plt, 2)
    lat = np.concatenate([m for m, _ in series["latency"].values()] or [np.zeros(0)]) * 1e3
    age = np.concatenate([a for _, a in series["latency"].values()] or [np.zeros(0)]) * 1e3
    a1.hist(lat, bins=hist_bins(lat), color="C2")
    a1.set(xlabel="mocap sample time to setpoint transmit slot [ms]", ylabel="setpoints",
           title="latency: mocap sample -> setpoint on the air")
    a2.hist(age, bins=hist_bins(age), color="C3")
    a2.set(xlabel="setpoint age at its transmit slot [ms] (1 ms resolution)", ylabel="setpoints",
           title="setpoint age: control tick -> transmit slot")
    save(fig, "latency", "Latency histograms, all vehicles")
    return files


# -- table and command line ------------------------------------------------------------

def _cm(x) -> str:
    """An error [m] in cm, 0.1 mm shown (errors are in cm everywhere)."""
    return "-" if x is None else f"{CM * x:.2f}"


def _ms(x) -> str:
    return "-" if x is None else f"{1e3 * x:.1f}"


def print_table(report: dict, file=None) -> None:
    """A short summary: one row per vehicle, one per group, the separation."""
    from rich.console import Console
    from rich.table import Table
    console = Console(file=file or sys.stdout, width=140)
    t = Table(title="vehicles (errors in cm)", box=None, padding=(0, 1))
    # "\\[ms]": rich takes a bare [ms] for markup and drops it
    for h in ("id", "group", "hover σx", "σy", "σz", "track rms", "max", "sp [Hz]", "gap \\[ms]", "loss [%]", "events"):
        t.add_column(h, justify="left" if h == "group" else "right")
    for s, v in report["vehicles"].items():
        std = v["hover_std_m"] or [None] * 3
        loss = v["telemetry"]["loss"]
        t.add_row(s, v["group"], *map(_cm, std), _cm(v["tracking_rms_m"]), _cm(v["tracking_max_m"]),
                  "-" if v["setpoint_rate_hz"] is None else f"{v['setpoint_rate_hz']:.1f}",
                  _ms(v["max_setpoint_gap_s"]), "-" if loss is None else f"{100 * loss:.1f}",
                  str(len(v["failsafe_events"])))
    console.print(t)
    g = Table(title="groups (eq. 10, errors in cm)", box=None, padding=(0, 1))
    for h in ("group", "vehicles", "e_f rms", "e_l rms"):
        g.add_column(h, justify="left" if h == "group" else "right")
    for name, v in report["groups"].items():
        g.add_row(name, str(len(v["vehicles"])), _cm(v["formation_error_rms_m"]), _cm(v["local_error_rms_m"]))
    console.print(g)
    sep = report["min_horizontal_separation"]
    if sep["distance_m"] is not None:
        flag = "BELOW" if report["separation_below_safety_distance"] else "above"
        console.print(f"min horizontal separation {sep['distance_m']:.3f} m at t = {sep['t']:.2f} s, vehicles "
                      f"{sep['pair'][0]} and {sep['pair'][1]}: {flag} the safety distance "
                      f"{report['safety_distance_m']:.2f} m ({report['safety_distance_source']})")


class ReportError(Exception):
    """The report could not be written (exit status 1); the message is one line."""


_NO_ROOM = (errno.ENOSPC, errno.EDQUOT)    # a full disk is a failure at run time, not a usage error


def _staging(out: Path) -> Path:
    """A new directory inside ``out`` (made if missing) for the report's files until they are
    all written.  Raises ConfigError (--out cannot hold files) or ReportError (a full disk)."""
    if out.exists() and not out.is_dir():
        raise ConfigError(str(out), "--out", "is a file, not a directory")
    existed = out.is_dir()
    try:
        out.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=".report-", dir=out))
    except OSError as exc:
        if not existed:
            with contextlib.suppress(OSError):
                out.rmdir()
        if exc.errno in _NO_ROOM:
            raise ReportError(f"cannot write the report in {out}: {exc.strerror}") from None
        raise ConfigError(str(out), "--out", f"cannot write there: {exc.strerror or exc}") from None


def write_report(log_dir, out=None, plots: bool = True, table_file=None) -> dict:
    """Read the log, write report.json (and the plots) into ``out`` (default LOGDIR/report).  Blocks.

    The files are written into a directory of their own inside ``out`` and moved into it once
    all are whole (report.json last): a failure leaves none of them, and any earlier report
    there as it was.  Raises ConfigError for a LOGDIR without a flight log or an ``out`` that
    cannot hold files, ReportError when no tlog holds a record or the disk fills."""
    log_dir = Path(log_dir)
    log = read_log(log_dir)
    if not (log_dir / "manifest.json").exists() and not log.vehicles:
        raise ConfigError(str(log_dir), "LOGDIR", "holds no flight log (no manifest.json, no vehicle-*.tlog)")
    if not any(v.records for v in log.vehicles.values()):
        why = log.messages() or ["no vehicles listed"]
        raise ReportError(f"no readable record in {log_dir} ({'; '.join(why[:3])}{'; ...' if len(why) > 3 else ''}): "
                          "no report written")
    out = Path(out) if out is not None else log_dir / "report"
    existed = out.is_dir()
    report, series = analyse(log)
    stage = _staging(out)
    written = False
    try:
        if plots:
            report["plots"] = plot_all(report, series, stage)
            report["plot_size_px"] = [int(FIG_SIZE[0] * FIG_DPI), int(FIG_SIZE[1] * FIG_DPI)]
        (stage / "report.json").write_text(json.dumps(report, indent=1) + "\n")
        for name in [*report.get("plots", {}).values(), "report.json"]:
            os.replace(stage / name, out / name)
        stage.rmdir()
        written = True
    except OSError as exc:
        raise ReportError(f"cannot write the report in {out}: {exc.strerror or exc}; no file of it was left") from None
    finally:                          # also on Ctrl-C: nothing half-written stays
        if not written:
            shutil.rmtree(stage, ignore_errors=True)
            if not existed:
                with contextlib.suppress(OSError):
                    out.rmdir()       # only if empty: the directory made for this report
    return report


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("report", help="metrics and plots of a recorded flight",
                              description="Write report.json and PNG plots of a flight log (hover std, tracking "
                              "error, formation and local errors of eq. 10, setpoint rate, latency, telemetry loss, "
                              "separation) and print a short table.",
                              epilog="example: microswarm report flights/20250101-120000")
    p.add_argument("logdir", metavar="LOGDIR", help="flight log directory (manifest.json, vehicle-*.tlog)")
    p.add_argument("--out", metavar="DIR", default=None, help="where to write (default: LOGDIR/report)")
    p.add_argument("--no-plots", action="store_true", help="report.json and the table only")


def run(args) -> int:
    """``microswarm report``: 0 written; 2 usage error (no such LOGDIR or no log in it, a newer
    format, an --out that cannot hold files); 1 nothing readable or the report could not be
    written (a full disk).  Every failure is one line on stderr and leaves no file of the report."""
    try:
        report = write_report(args.logdir, args.out, plots=not getattr(args, "no_plots", False))
    except (LogFormatError, ConfigError) as exc:
        print(f"microswarm report: {exc}", file=sys.stderr)
        return 2
    except ReportError as exc:
        print(f"microswarm report: {exc}", file=sys.stderr)
        return 1
    for line in report["log"]["problems"]:
        print(f"microswarm report: {line}", file=sys.stderr)
    print_table(report)
    out = Path(args.out) if args.out else Path(args.logdir) / "report"
    print(f"report: {out / 'report.json'}" + (f", {len(report.get('plots', {}))} plots" if report.get("plots") else ""))
    return 0
