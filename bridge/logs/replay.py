"""``microswarm replay LOGDIR [--speed X] [--headless]``: the flight's dashboard rebuilt from its log.

The log is read once (``bridge/logs/reader.py``) and analysed as ``microswarm report`` does
(errors against the references, phases, eq. 10 per group); then one
:class:`~microswarm.bridge.status.FlightStatus` is rebuilt every ``SNAPSHOT_S`` of flight
time from the records up to that time, and handed to the live
:class:`~microswarm.bridge.operator.dashboard.Dashboard` at ``--speed`` times real time.
``--headless`` builds the same snapshots without waiting or drawing and prints the last
one (``render_text``) and the flight's totals.

What a snapshot holds, from the records at or before its time t:

- state: the firmware's failsafe / terminated state from its HEARTBEAT; else, while the
  bridge sends references (the vehicle under control), the phase of the reference
  (take-off: "taking off", landing: "landing", otherwise "flying"); else "armed" or
  "disarmed" from the HEARTBEAT;
- position: the latest mocap sample logged; error |r - r_T| at that sample; formation
  error |e_f| and local error max_q |e_lq| of eq. 10 at the group's latest common frame;
- rates over the last second (setpoints sent, telemetry frames received), telemetry loss
  from the sequence numbers so far, setpoint age at its slot, battery from SYS_STATUS;
- link lost: no telemetry for ``LINK_LOST`` s; tracking lost: no mocap sample for
  ``TRACKING_LOST`` s while under control (the thresholds of bridge/supervision/limits.py);
- events: the bridge's STATUSTEXTs and the firmware's entries into failsafe/termination.

Not in a log, so shown as 0: the group nodes' tick time and CPU use.
"""
from __future__ import annotations

import sys
import time

import numpy as np

from microswarm.bridge.logs.reader import FlightLogData, LogFormatError, read_log
from microswarm.bridge.logs.report import FW_STATES, MAV_AUTOPILOT_ARDUPILOTMEGA, PHASES, analyse
from microswarm.bridge.mavlink.telemetry import copter_mode_name
from microswarm.bridge.status import Event, FlightStatus, GroupStatus, VehicleStatus
from microswarm.errors import ConfigError

SNAPSHOT_S = 0.2          # [s] of flight time between snapshots (the daemon's status rate is ~5 Hz)
LINK_LOST = 0.5           # [s] telemetry silent (bridge/supervision/limits.py LINK_LOST)
TRACKING_LOST = 0.1       # [s] unseen by mocap (bridge/supervision/limits.py MOCAP_FAILSAFE)
RATE_WINDOW = 1.0         # [s] rates are counted over the last second
_PHASE_STATE = {"take-off": "taking off", "landing": "landing"}    # other phases: "flying"


def _latest(times: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Index of the last element of sorted ``times`` at or before each of ``at``; -1 for none."""
    return np.searchsorted(times, at, side="right") - 1


def _count_in(times: np.ndarray, at: np.ndarray, window: float) -> np.ndarray:
    """How many of ``times`` fall in (at - window, at]."""
    return np.searchsorted(times, at, side="right") - np.searchsorted(times, at - window, side="right")


class Replay:
    """Snapshots of a flight rebuilt from its log; ``snapshot(k)`` is the k-th, at ``times[k]``."""

    def __init__(self, log: FlightLogData, period: float = SNAPSHOT_S):
        """Analyses the whole log at once (vectorised over snapshots); blocks while doing so."""
        self.log = log
        self.report, series = analyse(log)
        self.times = np.arange(0.0, max(log.duration, 0.0) + period, period)   # flight time [s]
        at = self.times + log.epoch                                            # Unix [s]
        self._rows = {}
        for s, v in log.vehicles.items():
            tr = series["tracks"][s]
            r = {}
            m = _latest(v.mocap_rec_t, at)
            k = _latest(v.ref_t, at)
            under = (k >= 0) & (at - v.ref_t[np.maximum(k, 0)] <= 0.05) if len(v.ref_t) else np.zeros(len(at), bool)
            phase = np.where(under, tr.ref_phase[np.maximum(k, 0)] if len(v.ref_t) else 0, -1)
            h = _latest(v.hb_t, at)
            fw = np.where(h >= 0, v.hb_state[np.maximum(h, 0)] if len(v.hb_t) else 0, -1)
            r["m"], r["under"], r["phase"], r["fw"] = m, under, phase, fw
            r["ardupilot"] = bool(len(v.hb_autopilot) and (v.hb_autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA).any())
            err = np.linalg.norm(tr.err, axis=1)
            r["err"] = np.where((m >= 0) & under, err[np.maximum(m, 0)] if len(err) else np.nan, np.nan)
            seen = v.mocap_rec_t[np.maximum(m, 0)] if len(m) and len(v.mocap_rec_t) else np.full(len(at), -np.inf)
            r["tracking_lost"] = under & (m >= 0) & (at - seen > TRACKING_LOST)
            r["sp_hz"] = _count_in(v.sp_t, at, RATE_WINDOW) / RATE_WINDOW
            r["tm_hz"] = _count_in(v.tm_t, at, RATE_WINDOW) / RATE_WINDOW
            t_idx = _latest(v.tm_t, at)
            gaps = (np.diff(v.tm_seq) - 1) % 256
            lost = np.concatenate([[0], np.cumsum(np.where(gaps < 128, gaps, 0))])
            got = t_idx + 1
            lost_now = lost[np.maximum(t_idx, 0)] * (t_idx >= 0)
            r["loss"] = np.where(got + lost_now > 0, lost_now / np.maximum(got + lost_now, 1), 0.0)
            last_tm = v.tm_t[np.maximum(t_idx, 0)] if len(v.tm_t) else np.full(len(at), -np.inf)
            r["link_lost"] = (self.times > LINK_LOST) & ((t_idx < 0) | (at - last_tm > LINK_LOST))
            sp = _latest(v.sp_t, at)
            age = v.sp_t - (log.epoch + v.sp_boot)
            r["age"] = np.where(sp >= 0, age[np.maximum(sp, 0)] * 1e3 if len(age) else np.nan, np.nan)
            b = _latest(v.batt_t, at)
            r["batt"] = np.where(b >= 0, v.batt[np.maximum(b, 0)] if len(v.batt) else -1, -1)
            r["mocap_n"] = _count_in(v.mocap_t, at, RATE_WINDOW)
            self._rows[s] = r
        self._groups = {}
        for name, g in series["groups"].items():
            j = _latest(g["t"], self.times)
            fresh = (j >= 0) & (self.times - g["t"][np.maximum(j, 0)] <= TRACKING_LOST) if len(g["t"]) else \
                np.zeros(len(at), bool)
            ef = np.linalg.norm(g["e_f"], axis=1)
            el = np.linalg.norm(g["e_l"], axis=2).max(axis=1) if g["e_l"].shape[1] else np.zeros(len(ef))
            self._groups[name] = (fresh, ef[np.maximum(j, 0)] if len(ef) else None,
                                  el[np.maximum(j, 0)] if len(el) else None)
        events = [(e["t"], f"vehicle {s}", e["text"] if e["source"] == "bridge" else f"firmware {e['text']}")
                  for s, v in self.report["vehicles"].items() for e in v["failsafe_events"]]
        self.events = [Event(t, src, text) for t, src, text in sorted(events)]
        self._event_t = np.array([e.t for e in self.events])

    def __len__(self) -> int:
        return len(self.times)

    def _state(self, r: dict, k: int) -> tuple[str, str]:
        fw = int(r["fw"][k])
        if r["ardupilot"]:               # its custom_mode is ArduCopter's flight mode
            mode = copter_mode_name(fw) if fw >= 0 else "unknown"
            if r["under"][k]:
                return _PHASE_STATE.get(PHASES[r["phase"][k]], "flying"), mode
            return "disarmed", mode
        fw_state = FW_STATES[fw] if 0 <= fw < len(FW_STATES) else "unknown"
        if fw_state in ("failsafe", "terminated"):
            return fw_state, fw_state
        if r["under"][k]:
            return _PHASE_STATE.get(PHASES[r["phase"][k]], "flying"), fw_state
        return ("armed" if fw_state in ("armed", "flying") else "disarmed"), fw_state

    def snapshot(self, k: int) -> FlightStatus:
        """The flight as the dashboard showed it at flight time ``times[k]``."""
        t = float(self.times[k])
        groups, mocap = [], 0
        for name, members in self.log.groups.items():
            out = []
            for s in members:
                v, r = self.log.vehicles[s], self._rows[s]
                state, fw_state = self._state(r, k)
                m = int(r["m"][k])
                err, age = r["err"][k], r["age"][k]
                mocap = max(mocap, int(r["mocap_n"][k]))
                out.append(VehicleStatus(
                    sysid=s, group=name, radio_module=v.radio_module, channel=v.channel, state=state,
                    fw_state=fw_state, pos=tuple(float(x) for x in v.mocap_pos[m]) if m >= 0 else None,
                    error_m=None if np.isnan(err) else float(err), setpoint_hz=float(r["sp_hz"][k]),
                    telemetry_hz=float(r["tm_hz"][k]), loss=float(r["loss"][k]),
                    setpoint_age_ms=None if np.isnan(age) else float(age), battery=int(r["batt"][k]),
                    link_lost=bool(r["link_lost"][k]), tracking_lost=bool(r["tracking_lost"][k])))
            fresh, ef, el = self._groups[name]
            groups.append(GroupStatus(name, out, float(ef[k]) if fresh[k] else None,
                                      float(el[k]) if fresh[k] else None, 0.0, 0.0, t))
        n_events = int(np.searchsorted(self._event_t, t, side="right")) if len(self._event_t) else 0
        return FlightStatus(t, mocap / RATE_WINDOW, groups, self.events[:n_events],
                            title=f"microswarm replay {self.log.directory.name}")


def totals(replay: Replay) -> str:
    """The flight's totals as text: duration, per vehicle setpoints, gaps, loss, mocap, states, events."""
    rep = replay.report
    nv, ng = len(rep["vehicles"]), len(rep["groups"])
    lines = [f"flight of {nv} vehicle{'' if nv == 1 else 's'} in {ng} group{'' if ng == 1 else 's'}, "
             f"{rep['log']['duration_s']:.2f} s of flight time, {rep['log']['bytes'] / 1e6:.2f} MB of log"]
    for s, v in rep["vehicles"].items():
        gap = v["max_setpoint_gap_s"]
        states = ", ".join(f"{k} {x:.1f} s" for k, x in v["time_in_state_s"].items())
        lines.append(f"  vehicle {s:>3} [{v['group']}]: setpoints {v['setpoints']:6d} (largest gap "
                     f"{'-' if gap is None else f'{1e3 * gap:.1f} ms'}), telemetry {v['telemetry']['frames']} frames, "
                     f"{v['telemetry']['lost']} lost, mocap samples {v['mocap_samples']}, "
                     f"{len(v['failsafe_events'])} events; firmware: {states or '-'}")
    sep = rep["min_horizontal_separation"]
    if sep["distance_m"] is not None:
        lines.append(f"  min horizontal separation {sep['distance_m']:.3f} m at t = {sep['t']:.2f} s "
                     f"(vehicles {sep['pair'][0]}, {sep['pair'][1]}; safety distance {rep['safety_distance_m']:.2f} m)")
    return "\n".join(lines)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("replay", help="replay a recorded flight on the dashboard",
                              description="Drive the flight dashboard from a flight log: states, errors, rates, "
                              "losses, failsafe events and groups as the operator saw them.",
                              epilog="example: microswarm replay flights/20250101-120000 --speed 4")
    p.add_argument("logdir", metavar="LOGDIR", help="flight log directory (manifest.json, vehicle-*.tlog)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="replay at X times real speed (default 1; 0.5 is half speed)")
    p.add_argument("--headless", action="store_true",
                   help="no live dashboard: print the final snapshot and the flight's totals")


def run(args) -> int:
    """``microswarm replay``: 0 done, 2 usage error (no LOGDIR, newer format, bad --speed), 1 nothing readable."""
    if not (args.speed > 0 and np.isfinite(args.speed)):
        print("microswarm replay: --speed: must be a positive number", file=sys.stderr)
        return 2
    try:
        log = read_log(args.logdir)
    except (LogFormatError, ConfigError) as exc:
        print(f"microswarm replay: {exc}", file=sys.stderr)
        return 2
    problems = log.messages()
    for line in problems:
        print(f"microswarm replay: {line}", file=sys.stderr)
    replay = Replay(log)
    if args.headless:
        for k in range(len(replay)):
            status = replay.snapshot(k)
        from microswarm.bridge.operator.dashboard import render_text
        print(render_text(status))
    else:
        from microswarm.bridge.operator.dashboard import Dashboard
        try:
            with Dashboard() as dash:
                wall0 = time.monotonic()
                for k in range(len(replay)):
                    delay = wall0 + replay.times[k] / args.speed - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    dash.update(replay.snapshot(k))
        except KeyboardInterrupt:
            print("microswarm replay: interrupted", file=sys.stderr)
            return 1
    print(totals(replay))
    for line in problems:
        print(f"log problem: {line}")
    readable = any(v.records for v in log.vehicles.values())
    return 0 if readable else 1
