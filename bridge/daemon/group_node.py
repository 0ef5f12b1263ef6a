"""A group node: the position control of one or more groups of vehicles and their radio modules.

The paper's control node (section 6.1, Fig. 10): it reads its vehicles' poses from
the pose bus, runs their position controllers (eq. 5, one numpy pass over every
vehicle it hosts), and drives its groups' radio modules.  A group stays the unit of
command targeting, of radio and of status; a node may host several groups so that
one worker process ticks them in one batched pass (``bridge/daemon/workers.py``).
Nodes run in one process (virtual time, deterministic: one node per group) or in a
pool of worker processes (real time: one node per worker).  Nothing here depends on
how the node is hosted: it sees a clock, a pose bus, its radio modules and a stream
of commands.

One tick (100 Hz):

1. poses are read from the bus (each new mocap sample is logged as ATT_POS_MOCAP and,
   a few times a second, queued for the vehicle, after the setpoints are out);
2. commands (take-off, land, go-to, hold, trajectory, arm, disarm, emergency stop)
   are applied; each vehicle's flight state advances, read from its telemetry;
3. host failsafes: unseen by mocap for 100 ms: level, slowly descending attitude,
   and back to its task when poses return ("mocap back after N ms"); for 1 s:
   disarmed; a vehicle that has not yet left the floor is never put in failsafe
   (it idles on the floor, and is disarmed after 1 s); telemetry silent for 0.5 s:
   link lost; out of the room: land; taking off or flying with its reference up but on the
   floor for STUCK_ON_FLOOR s (tipped over: its thrust points sideways): idle and disarmed;
4. the controller runs once for every vehicle; each vehicle's SET_ATTITUDE_TARGET
   is offered to its module, which sends it in the vehicle's slot of the hop cycle;
   the reference goes to the log as POSITION_TARGET_LOCAL_NED;
5. telemetry from the radio modules is parsed (one call for all vehicles: state,
   loss) and logged; it serves the next tick, so it is off the pose-to-setpoint path.

Every failsafe event is logged as a STATUSTEXT (system 255) in the vehicle's tlog.
"""
from __future__ import annotations

import collections
import dataclasses
import math
import socket
import time

import numpy as np

from microswarm.bridge.commands import (MIN_FLIGHT_HEIGHT, Arm, Command, Disarm, EStop, FollowTrajectory, GoTo, Hold,
                                        Land, TakeOff)
from microswarm.bridge.control import reference as ref_mod
from microswarm.bridge.control.reference import reference_to_status
from microswarm.bridge.control.formation import formation_errors
from microswarm.bridge.control.position import PositionController, PositionGains
from microswarm.rotations import matrix_from_quat
from microswarm.sightings import Sightings
from microswarm.signing import SIGNING_SLACK, timestamp_now
from microswarm.bridge.mavlink.boundary import GroupCodec, time_boot_ms
from microswarm.bridge.phases import ARMED_OR_FLYING, FLYING, SETPOINTS, Phase, Trigger, transition
from microswarm.bridge.events import EventKind as K, repeats_suffix
from microswarm.bridge.status import Event, GroupStatus, VehicleStatus
from microswarm.bridge.mavlink.telemetry import RESULT_ACCEPTED, GroupTelemetry
from microswarm.onboard import FwState
from microswarm.repeats import RepeatFilter
from microswarm.bridge.mavlink import ardupilot

ON_GROUND_Z = 0.03           # [m] below this after a landing the vehicle is disarmed
MOCAP_FAILSAFE = 0.1         # [s] unseen by mocap: level, slowly descending attitude
MOCAP_DISARM = 1.0           # [s] unseen by mocap: disarm
LINK_LOST = 0.5              # [s] telemetry silent: link lost
FAILSAFE_THRUST = 0.97       # x hover thrust: a slow descent (about 0.3 m/s^2) without position feedback
ESTOP_REPEAT = 1.0           # [s] flight termination repeated until acknowledged, at most this long
ROOM_MARGIN = 0.05           # [m] beyond the room's bounds by this much: land
ARM_POSE_AGE = 0.1           # [s] a vehicle is armed only with a pose at most this old (the 100 ms of its failsafe)
REPEAT_WINDOW = 10.0         # [s] the same event of one vehicle within this is counted, not repeated
FENCE_MARGIN = 0.3           # [m] the vehicle's own geofence, beyond the host's landing margin (acts if the host cannot)
GCS_HEARTBEAT = 1.0          # [s] between the base station's HEARTBEATs to each vehicle
AIRBORNE_HEIGHT = 0.05       # [m] above its start height a taking-off vehicle counts as airborne
STUCK_ON_FLOOR = 2.0         # [s] its reference STUCK_REF_HEIGHT up, the vehicle within ON_GROUND_Z of its floor: stuck
STUCK_REF_HEIGHT = 0.1       # [m] above its floor height the reference of a vehicle meant to be off the floor


def latency_percentiles(samples) -> dict:
    """p50, p99 and max [ms] of latencies [s]."""
    if not samples:
        return {}
    p50, p99, top = np.percentile(np.fromiter(samples, float), [50, 99, 100]) * 1e3
    return {"p50": float(p50), "p99": float(p99), "max": float(top), "n": len(samples)}


@dataclasses.dataclass
class NodeSettings:
    """What a group node needs from the configuration (picklable, for node processes)."""

    rate_hz: float
    hover_height: float
    takeoff_time: float
    land_time: float
    arm_timeout: float
    arm_retries: int
    mocap_to_vehicle_hz: float
    room_min: tuple
    room_max: tuple
    battery_land_percent: int = 0      # land a flying vehicle reporting this charge or less [%]; 0: never
    disarm_delay: float = 10.0         # [s] an armed vehicle not taken off by then is disarmed
    signing_key: bytes | None = None   # MAVLink 2 signing of every frame to and from the vehicles
    gcs_tap: tuple | None = None       # (host, port) the ground-station router takes the vehicles' frames at


class VehicleSession:
    """The node's side of one vehicle: telemetry, reference and flight state (its frames are
    packed by the node's GroupCodec, row ``index``)."""

    def __init__(self, spec, index: int, module, tm):
        self.spec, self.sysid, self.index = spec, spec.sysid, index
        self.channel, self.module = spec.channel, module
        self.tm = tm                     # its VehicleTelemetry (the node's GroupTelemetry keeps them)
        self.group = spec.group          # its group's name (the node's name if the spec has none)
        self.state = Phase.DISARMED
        self.cmd_tries = 0
        self.cmd_sent_at: float | None = None
        self.want_armed: bool | None = None
        self.pose_wait_since: float | None = None   # arming waits for the first mocap pose
        self.estop_until: float | None = None
        self.ref_end = 0.0               # flight time at which the current reference ends
        self.ref_status: dict | None = None   # its reference as plain data, for the status (set with it)
        self.mocap_used = 0
        self.last_t_sample = -math.inf
        self.link_lost = False
        self.out_of_room = False
        self.battery_low = False         # landed for its battery once: not again
        self.last_gcs_heartbeat = -math.inf
        self.airborne = False            # has left the floor since it was armed (host failsafe applies)
        self.floor_z = 0.0               # [m] its height when told to take off
        self.floor_since: float | None = None   # flight time since which it is meant to be up but is on the floor
        self.failsafe_from: Phase | None = None   # the state a host mocap failsafe interrupted
        self.blind_since: float | None = None   # flight time the host mocap failsafe began
        self.log_buf: bytearray | None = None   # this vehicle's tlog buffer (set by the node)
        self.wild_setpoint = False       # its last controller output was not finite (failsafe setpoint sent)
        self.fence_sent = False          # the room's geofence parameters were sent to it
        self.armed_at: float | None = None   # flight time its arm was acknowledged (idling on the floor since)
        self.takeoff_after_arm: TakeOff | None = None   # a take-off given while arming: flown once armed
        self.refused: int | None = None  # MAV_RESULT of the last refusal of the arm or disarm being sent
        self.ap = None                   # its ArduPilotSession (bridge/mavlink/ardupilot.py) if an ArduPilot vehicle


class GroupNode:
    """Position control and radio for the vehicles of one group."""

    def __init__(self, name: str, specs, settings: NodeSettings, airframe, clock, bus, bus_index,
                 modules: dict, log=None, gains: PositionGains | None = None):
        self.name, self.settings, self.airframe, self.clock = name, settings, airframe, clock
        self.bus, self.bus_index = bus, np.asarray(bus_index, dtype=np.intp)
        self.modules, self.log = modules, log
        self._repeats = RepeatFilter(REPEAT_WINDOW)   # (sysid, text): told once a window, counted between
        self._tap = None                 # every frame received, one datagram a tick, to the ground stations
        if settings.gcs_tap is not None:
            self._tap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._tap.setblocking(False)
        self.dt = 1.0 / settings.rate_hz
        key, ts = settings.signing_key, timestamp_now(clock.unix_time())
        self.codec = GroupCodec([s.sysid for s in specs], key, ts)          # every frame the node sends
        self.telemetry = GroupTelemetry([s.sysid for s in specs], key=key, timestamp=ts - SIGNING_SLACK,
                                        autopilots=[s.autopilot for s in specs])
        self.vehicles = [VehicleSession(s, i, modules[s.radio_module], self.telemetry.vehicles[i])
                         for i, s in enumerate(specs)]
        self._datagrams = {name: m.link.datagrams for name, m in modules.items()}
        self.last_mocap_sent = np.full(len(specs), -np.inf)   # flight time of each vehicle's last ATT_POS_MOCAP
        self.by_sysid = {v.sysid: v for v in self.vehicles}
        self.groups: dict[str, list[VehicleSession]] = {}      # hosted groups, in layout order
        for v in self.vehicles:
            v.group = v.spec.group or name
            self.groups.setdefault(v.group, []).append(v)
        n = len(self.vehicles)
        # ArduPilot vehicles: their session, gains for their attitude loop, mocap to their EKF
        self._ap_rows = np.array([v.index for v in self.vehicles if v.spec.autopilot == "ardupilot"], np.intp)
        for i in self._ap_rows.tolist():
            self.vehicles[i].ap = self._ardupilot_session(self.vehicles[i])
        ap_gains = PositionGains.for_attitude_lag(airframe.mass, ardupilot.ATTITUDE_TC, ardupilot.VERTICAL_TC)
        self.controller = PositionController(airframe, n, gains, {i: ap_gains for i in self._ap_rows.tolist()})
        hz = settings.mocap_to_vehicle_hz
        self._mocap_every = np.full(n, 1.0 / hz if hz > 0 else math.inf)
        self._mocap_every[self._ap_rows] = 1.0 / ardupilot.MOCAP_HZ
        self._mocap_always = np.zeros(n, bool)           # its EKF needs poses before arming too
        self._mocap_always[self._ap_rows] = True
        self.pos = np.array([s.start for s in specs], float)
        self.vel = np.zeros((n, 3))
        self.R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        self.sightings = Sightings(n, self.dt)        # latest pose of each vehicle, less this node's stalls
        self.seen = self.sightings.last               # t_sample of the latest valid pose (the same array)
        self.pose_pub = np.full(n, np.nan)            # time.monotonic() the pose bus got that pose
        # per vehicle: setpoints put on the air, the flight time of the last, the largest gap [s]
        self._setpoints = np.zeros(n, np.int64)
        self._last_setpoint = np.full(n, np.nan)
        self._max_setpoint_gap = np.zeros(n)
        self.latency = collections.deque(maxlen=20000)  # pose on the bus -> setpoint handed to the link [s]
        self.references = ref_mod.ReferenceBatch([ref_mod.hold(p) for p in self.pos])
        for v, p in zip(self.vehicles, self.pos):
            v.ref_status = reference_to_status(ref_mod.hold(p), 0.0)
        self.ref_now = None
        self.t = 0.0
        self.events: list[Event] = []
        self._tick_ms = collections.deque(maxlen=200)
        self._cpu0 = (time.process_time(), time.monotonic())
        self._by_module: dict[str, dict[int, VehicleSession]] = {}   # module -> channel -> vehicle
        for v in self.vehicles:
            self._by_module.setdefault(v.spec.radio_module, {})[v.channel] = v
        self._fresh = None                   # this tick's new mocap samples, for _mocap_frames
        self._wild = False                   # some vehicle's last setpoint was not finite
        lo, hi = np.asarray(settings.room_min, float), np.asarray(settings.room_max, float)
        self._fence = [("GF_X_MIN", lo[0] - FENCE_MARGIN), ("GF_X_MAX", hi[0] + FENCE_MARGIN),
                       ("GF_Y_MIN", lo[1] - FENCE_MARGIN), ("GF_Y_MAX", hi[1] + FENCE_MARGIN),
                       ("GF_Z_MAX", hi[2] + FENCE_MARGIN), ("GF_ENABLE", 1.0)]
        self._ms_now: int | None = None      # time_boot_ms and log stamp of the tick running, else None
        self._stamp: bytes | None = None
        if log is not None:
            for v in self.vehicles:
                v.log_buf = log.buffer(v.sysid)

    def _ardupilot_session(self, v: VehicleSession):
        v.fence_sent = True            # ArduCopter has FENCE_*, not GF_*: the session says what guards it
        return ardupilot.ArduPilotSession(
            v.tm, send=lambda msg: v.module.queue(v.channel, self.codec.batch.pack_link(v.index, msg)),
            event=lambda text: self._event(v, K.AUTOPILOT_STEP, text=text),
            hover_default=self.airframe.hover_thrust_normalised)

    # --- commands -------------------------------------------------------------------------
    def targets(self, target) -> list[VehicleSession]:
        """Vehicles of this node named by a command target: "all", {"group": g}, {"vehicles": [..]}."""
        if target in (None, "all"):
            return list(self.vehicles)
        if "group" in target:
            return list(self.groups.get(target["group"], ()))
        return [self.by_sysid[s] for s in target.get("vehicles", []) if s in self.by_sysid]

    def command(self, cmd: Command) -> None:
        """Apply one command now to the vehicles it targets that are in a phase it applies in
        (``bridge/phases.py``); the others ignore it (the command server told the operator)."""
        t = self.t
        for v in self.targets(cmd.target):
            # an arm given and not yet sent (this tick) is arming already: a take-off right after it is kept
            phase = Phase.ARMING if v.want_armed and v.state in (Phase.DISARMED, Phase.FAILED) else v.state
            if transition(phase, cmd.kind) is None:
                continue
            i = v.index
            here = self._here(i)
            if isinstance(cmd, (Arm, Disarm)):
                v.want_armed, v.cmd_tries, v.cmd_sent_at, v.refused = isinstance(cmd, Arm), 0, None, None
                v.takeoff_after_arm = None
            elif isinstance(cmd, TakeOff):
                if phase == Phase.ARMING:
                    v.takeoff_after_arm = cmd
                else:
                    self._take_off(v, cmd, t)
            elif isinstance(cmd, Land):
                dur = self.settings.land_time if cmd.duration is None else cmd.duration
                self._set_reference(v, ref_mod.land(here, t, duration=dur), cmd.kind)
            elif isinstance(cmd, GoTo):
                goal = here + np.asarray(cmd.offset, float) if cmd.offset is not None else np.asarray(cmd.position, float)
                if not self._in_flight_box(goal):
                    self._event(v, K.GOTO_REFUSED, x=goal[0], y=goal[1], z=goal[2], min_height=MIN_FLIGHT_HEIGHT)
                    continue
                traj = (ref_mod.step(here, goal, t) if cmd.duration <= 0
                        else ref_mod.smooth_move(here, goal, t, cmd.duration))
                self._set_reference(v, traj, cmd.kind)
            elif isinstance(cmd, Hold):
                self._set_reference(v, ref_mod.hold(here, t0=t), cmd.kind)
            elif isinstance(cmd, FollowTrajectory):
                traj = cmd.for_vehicle(v.sysid)
                if traj is None:
                    continue
                # one shift for the whole team, so time-separated paths (eq. 11) keep their offsets
                self._set_reference(v, traj.shifted(t - cmd.t_start) if cmd.relative else traj, cmd.kind)
            elif isinstance(cmd, EStop):
                v.estop_until = t + ESTOP_REPEAT
                self._event(v, K.ESTOP_SENT)

    def _take_off(self, v: VehicleSession, cmd: TakeOff, t: float) -> None:
        i = v.index
        h = self.settings.hover_height if cmd.height is None else cmd.height
        dur = self.settings.takeoff_time if cmd.duration is None else cmd.duration
        floor = np.array([self.pos[i][0], self.pos[i][1], min(self.pos[i][2], 0.0)])
        t0 = t if v.ap is None else v.ap.takeoff_time(t)     # ArduPilot: once its motors spin
        self._set_reference(v, ref_mod.take_off(floor, h, t0, duration=dur), cmd.kind)
        v.airborne, v.failsafe_from, v.blind_since, v.floor_since = False, None, None, None
        v.floor_z = float(self.pos[i][2])
        v.armed_at, v.takeoff_after_arm = None, None
        self.controller.reset(np.array([i]))

    def _in_flight_box(self, p) -> bool:
        """Inside the room, and at least MIN_FLIGHT_HEIGHT above its floor: the room is a box
        with a floor (a goto 5 m down flew a vehicle into the floor, where it stayed "flying")."""
        lo, hi = np.asarray(self.settings.room_min, float), np.asarray(self.settings.room_max, float)
        return bool(np.all(np.isfinite(p)) and np.all(p[:2] >= lo[:2]) and np.all(p[:2] <= hi[:2])
                    and lo[2] + MIN_FLIGHT_HEIGHT <= p[2] <= hi[2])

    def _apply(self, cmd: Command) -> None:
        """A command inside the tick: one that raises is refused (an event on each targeted
        vehicle) and the node flies on; the schema's bounds should make this never happen."""
        try:
            self.command(cmd)
        except Exception as exc:   # noqa: BLE001 - no command may stop the control of the others
            for v in self.targets(cmd.target):
                self._event(v, K.COMMAND_REFUSED, command=cmd.kind, error=f"{type(exc).__name__}: {exc}")

    def _here(self, i: int) -> np.ndarray:
        """Where vehicle i is meant to be now: its reference's position (its pose before it has one)."""
        return self.ref_now.pos[i] if self.ref_now is not None else self.pos[i]

    def _set_reference(self, v: VehicleSession, traj, trigger: Trigger) -> None:
        self.references.set(v.index, traj)
        v.ref_end = traj.t_end
        v.ref_status = reference_to_status(traj, self.t)
        v.state = transition(v.state, trigger) or v.state

    def take_over(self, t: float, last: dict) -> None:
        """Adopt vehicles that another node flew until now (a dead worker's), from the last
        poses on the bus: each holds where it is; one whose last known phase was in flight
        (``last``: {sysid: phase}) is taken as armed and airborne, the others as disarmed.
        The caller then sends the commands it wants (a rescue lands them all)."""
        self.t = t
        self._poses(t)
        self.references = ref_mod.ReferenceBatch([ref_mod.hold(p, t0=t) for p in self.pos])
        self.ref_now = self.references.sample(t)
        for v in self.vehicles:
            v.ref_status = reference_to_status(ref_mod.hold(self.pos[v.index], t0=t), t)
            flying = last.get(v.sysid) in FLYING
            v.state = Phase.FLYING if flying else Phase.DISARMED
            v.airborne = flying
            v.tm.assume(armed=flying)

    # --- one tick -------------------------------------------------------------------------
    def tick(self, t: float, commands=()) -> None:
        """One 100 Hz tick at flight time t [s]; never blocks."""
        w0 = time.perf_counter()
        self.sightings.tick(t)
        self.t = t
        # the flight clock now, once a tick: time_boot_ms of the setpoints and the stamp of
        # every log record of this tick (the wall clock in real time, start + virtual time with --fast)
        clock = self.clock
        self._ms_now = time_boot_ms(clock.now())
        if self.settings.signing_key is not None:       # signed frames carry the clock's time, at least
            self.codec.advance_signing(timestamp_now(clock.unix_time()))
        self._stamp = self.log.stamp(clock.unix_time()) if self.log is not None else None
        try:
            # the pose-to-setpoint path first (poses, commands, states, control, send), then
            # the telemetry that arrived (it serves the next tick's states: 10 ms old at most)
            self._poses(t)
            for c in commands:
                self._apply(c)
            self._sequence(t)
            self._control(t)
            # the hop cycles' datagrams go out together, one call per link (UdpLink.flush)
            for m in self.modules.values():
                m.link.cork()
            sent = []
            try:
                for m in self.modules.values():
                    sent.append((m.name, m.run_frame(t)))
            finally:
                for m in self.modules.values():
                    m.link.flush()
            self._sent(sent)
            self._mocap_frames(t)
            self._receive(t)
        finally:
            self._ms_now = self._stamp = None
        self._tick_ms.append(1e3 * (time.perf_counter() - w0))

    def _receive(self, t: float) -> None:
        """Every chunk the modules received (one read per link: radio.Reception), parsed in one
        call per kind of link (datagram links apart from byte streams), each good frame logged
        as received."""
        reception = self.__dict__.get("_reception")
        if reception is None:            # built on first use: the modules and their vehicles are fixed
            from microswarm.bridge.daemon.radio import Reception
            reception = self._reception = Reception(
                self.modules.values(), {(name, ch): v.index for name, on in self._by_module.items()
                                        for ch, v in on.items()})
        vehicles = self.vehicles
        tapped = [] if self._tap is not None else None
        stamp = self._stamp
        for datagrams, rows, off, length, data in reception.receive(t):
            got = self.telemetry.feed_arrays(rows, off, length, data, t, datagrams)
            if stamp is not None:        # in a tick: each frame a record of its vehicle's buffer
                for row, frame in got:
                    buf = vehicles[row].log_buf
                    if buf is not None:
                        buf += stamp
                        buf += frame
            else:
                for row, frame in got:
                    self._log(vehicles[row], frame)
            if tapped is not None:
                tapped += [frame for _, frame in got]
        if tapped:
            self._send_tap(tapped)

    def _send_tap(self, frames: list) -> None:
        """The tick's received frames to the ground-station router, whole frames in datagrams
        of at most 60 kB; never blocks, never raises."""
        chunk, size = [], 0
        for f in frames + [None]:
            if f is None or size + len(f) > 60000:
                try:
                    self._tap.sendto(b"".join(chunk), self.settings.gcs_tap)
                except OSError:                  # a full buffer or a router gone: the flight goes on
                    pass
                chunk, size = [], 0
            if f is not None:
                chunk.append(bytes(f))
                size += len(f)

    def _poses(self, t: float) -> None:
        """Read the bus: the vehicles' state for this tick's control (the samples are kept for
        :meth:`_mocap_frames`, after the setpoints have gone out)."""
        p = self.bus.read(self.bus_index)
        fresh = p.valid & (p.t_sample > self.seen)
        self._fresh = None
        if fresh.any():
            idx = np.flatnonzero(fresh)
            dt = (t - p.t_sample[idx])[:, None]
            self.pos[idx] = p.pos[idx] + dt * p.vel[idx]      # predicted to now (latency)
            self.vel[idx] = p.vel[idx]
            self.R[idx] = matrix_from_quat(p.quat[idx])
            self.sightings.saw(idx, p.t_sample[idx])
            self.pose_pub[idx] = p.t_pub[idx]
            self._fresh = (idx, p.t_sample[idx], p.raw[idx], p.quat[idx])

    def _mocap_frames(self, t: float) -> None:
        """This tick's new mocap samples as ATT_POS_MOCAP: each logged, and a few a second
        queued for the vehicle too (its estimator's yaw and tilt correction; it goes out in
        the vehicle's next slot, one tick later)."""
        if self._fresh is None:
            return
        idx, t_sample, raw, quat = self._fresh
        self._fresh = None
        vehicles = self.vehicles
        rows = idx.tolist()
        forward = (t - self.last_mocap_sent[idx] >= self._mocap_every[idx] - 1e-9) & (self._mocap_always[idx] | np.array(
            [vehicles[i].state not in (Phase.DISARMED, Phase.FAILED) for i in rows], bool))
        self.last_mocap_sent[idx[forward]] = t
        usec = np.array(self.clock.unix_usec(t_sample.tolist()), np.uint64)   # time_usec of each sample
        frames = self.codec.att_pos_mocap(idx, usec, raw, quat, forward)
        for i, fw, frame in zip(rows, forward.tolist(), frames):
            v = vehicles[i]
            v.mocap_used += 1
            if fw:                      # logged once, when the module sends it
                v.module.queue(v.channel, frame)
            else:
                self._log(v, frame)

    def _sequence(self, t: float) -> None:
        st = self.settings
        outside = self._outside_room(self.pos).tolist()
        unseen_all = self.unseen(t).tolist()   # not changed in this loop
        z = self.pos[:, 2].tolist()
        ref_z = (self.ref_now.pos[:, 2] if self.ref_now is not None else self.pos[:, 2]).tolist()
        for v in self.vehicles:
            tm, i = v.tm, v.index
            if v.ap is not None:
                v.ap.tick(t, v.state in FLYING)
            if v.estop_until is not None:
                self._estop(v, t)
                continue
            if v.want_armed is not None:
                self._arm(v, t)
            elif v.state == Phase.ARMED and v.armed_at is not None and t - v.armed_at >= st.disarm_delay:
                self._event(v, K.ARMED_IDLE_DISARMED, delay=st.disarm_delay)
                v.want_armed, v.cmd_tries, v.cmd_sent_at, v.armed_at = False, 0, None, None
            if tm.fw_state in (FwState.FAILSAFE, FwState.TERMINATED) and v.state not in (Phase.FAILSAFE,
                                                                                        Phase.TERMINATED):
                terminated = tm.fw_state == FwState.TERMINATED
                self._event(v, K.VEHICLE_TERMINATED if terminated else K.VEHICLE_FAILSAFE)
                v.state = transition(v.state, Trigger.VEHICLE_TERMINATED if terminated else Trigger.VEHICLE_FAILSAFE)
            if t - v.last_gcs_heartbeat >= GCS_HEARTBEAT:
                v.module.queue(v.channel, self.codec.heartbeat(i))
                v.last_gcs_heartbeat = t
            silent = tm.last_frame is None or t - tm.last_frame > LINK_LOST
            if silent and not v.link_lost and t > LINK_LOST + GCS_HEARTBEAT:
                v.link_lost = True
                self._event(v, K.LINK_LOST, after=LINK_LOST)
            elif not silent and v.link_lost:
                v.link_lost = False
                self._event(v, K.LINK_BACK)
            if v.state in FLYING:
                unseen = unseen_all[i]
                # Fix (found by tests/test_failsafes.py): fire once, not again on every tick
                # while the disarm is pending; re-firing logged one event per tick and reset
                # cmd_tries/cmd_sent_at, so the disarm was re-sent every tick and the arm
                # timeout and retry limit never applied.
                if unseen > MOCAP_DISARM and v.want_armed is not False:
                    self._event(v, K.MOCAP_DISARM, after=MOCAP_DISARM)
                    v.state = transition(v.state, Trigger.MOCAP_DISARM) if v.airborne else v.state
                    v.want_armed, v.cmd_tries, v.cmd_sent_at, v.failsafe_from = False, 0, None, None
                if not v.airborne and z[i] > v.floor_z + AIRBORNE_HEIGHT and unseen <= MOCAP_FAILSAFE:
                    v.airborne = True
                if v.floor_since is not None or (z[i] < v.floor_z + ON_GROUND_Z
                                                 and ref_z[i] >= v.floor_z + STUCK_REF_HEIGHT):
                    self._stuck_on_floor(v, t, unseen)      # (otherwise it would find nothing)
                if not v.out_of_room and outside[i]:
                    v.out_of_room = True
                    self._event(v, K.LEFT_ROOM)
                    here = self._here(i)
                    inside = np.clip(here, np.asarray(st.room_min) + ROOM_MARGIN, np.asarray(st.room_max) - ROOM_MARGIN)
                    self._set_reference(v, ref_mod.land(inside, t, duration=st.land_time), Trigger.LEFT_ROOM)
                charge = tm.battery_remaining
                if (not v.battery_low and 0 <= charge <= st.battery_land_percent and st.battery_land_percent > 0
                        and v.state in (Phase.TAKING_OFF, Phase.FLYING)):
                    v.battery_low = True
                    self._event(v, K.BATTERY_LOW, charge=charge, limit=st.battery_land_percent)
                    self._set_reference(v, ref_mod.land(self._here(i), t, duration=st.land_time), Trigger.BATTERY_LOW)
            if v.state == Phase.TAKING_OFF and t >= v.ref_end and tm.armed:
                v.state = transition(v.state, Trigger.CLIMBED)
            if (v.state == Phase.LANDING and t >= v.ref_end and z[i] < ON_GROUND_Z and v.want_armed is None
                    and tm.armed and (v.ap is None or v.ap.landed(t))):   # ArduPilot: its land detector first
                v.want_armed, v.cmd_tries, v.cmd_sent_at = False, 0, None
            if v.state in ARMED_OR_FLYING and not tm.armed and v.want_armed is None and tm.fw_state == FwState.DISARMED:
                if v.state != Phase.LANDING or self.pos[i][2] >= ON_GROUND_Z:   # not the end of a landing
                    self._event(v, K.VEHICLE_DISARMED_ITSELF, phase=v.state.value)
                v.state = transition(v.state, Trigger.VEHICLE_DISARMED)

    def _stuck_on_floor(self, v: VehicleSession, t: float, unseen: float) -> None:
        """A vehicle taking off or flying whose reference is up but that the mocap sees on its
        floor for STUCK_ON_FLOOR s: an event, idle setpoints (level, no thrust) and a disarm.
        Tipped over on the floor, a vehicle took its take-off's full thrust sideways, pressed
        itself onto the floor and stayed "flying" at thrust 1.0 with its mixer clipping (issue 23)."""
        i = v.index
        ref_z = float(self._here(i)[2])
        if not (v.state in (Phase.TAKING_OFF, Phase.FLYING) and unseen <= MOCAP_FAILSAFE
                and ref_z >= v.floor_z + STUCK_REF_HEIGHT and self.pos[i][2] < v.floor_z + ON_GROUND_Z):
            v.floor_since = None
            return
        if v.floor_since is None:
            v.floor_since = t
        if t - v.floor_since < STUCK_ON_FLOOR:
            return
        tilt = math.degrees(math.acos(min(1.0, max(-1.0, float(self.R[i, 2, 2])))))
        self._event(v, K.STUCK_ON_FLOOR, for_s=t - v.floor_since, cm=100 * ON_GROUND_Z, up=ref_z - v.floor_z,
                    tilt=tilt)
        floor = np.array([self.pos[i][0], self.pos[i][1], min(self.pos[i][2], 0.0)])
        self._set_reference(v, ref_mod.hold(floor, t0=t), Trigger.STUCK_ON_FLOOR)
        v.want_armed, v.cmd_tries, v.cmd_sent_at = False, 0, None
        v.floor_since, v.airborne, v.armed_at = None, False, None

    def _arm(self, v: VehicleSession, t: float) -> None:
        """Send arm/disarm until the vehicle acknowledges (timeout, retries)."""
        st, tm = self.settings, v.tm
        result = tm.take_arm_ack()
        if result == RESULT_ACCEPTED:
            v.state = transition(v.state, Trigger.ARM_ACCEPTED if v.want_armed else Trigger.DISARM_ACCEPTED)
            v.armed_at = t if v.want_armed else None
            v.want_armed, v.refused = None, None
            if v.takeoff_after_arm is not None and v.state == Phase.ARMED:
                self._take_off(v, v.takeoff_after_arm, t)
            v.takeoff_after_arm = None
            return
        if result is not None:
            v.refused = result
            self._event(v, K.ARM_REFUSED, what="arm" if v.want_armed else "disarm",
                        result=ardupilot.result_name(result), why=v.ap.why() if v.ap is not None else "")
        if v.want_armed and v.ap is not None:      # an ArduPilot vehicle is made ready first (its mode, pre-arm)
            ready = v.ap.before_arm(t)
            if not ready:
                v.state = transition(v.state, Trigger.ARM_SENT if ready is None else Trigger.ARM_FAILED) or v.state
                v.want_armed = v.want_armed if ready is None else None
                return
        if v.want_armed and not self.unseen(t)[v.index] <= ARM_POSE_AGE:
            # never arm a vehicle the mocap does not see now (never seen, or its last pose is
            # stale): it could not take off (its host failsafe would disarm it at once); wait
            # for a fresh pose as long as the retries last
            if v.pose_wait_since is None:
                v.pose_wait_since, v.state = t, transition(v.state, Trigger.ARM_SENT) or v.state
            if t - v.pose_wait_since > st.arm_timeout * st.arm_retries:
                if not np.isfinite(self.seen[v.index]):
                    self._event(v, K.NOT_ARMED_NO_POSE)
                else:
                    self._event(v, K.NOT_ARMED_STALE_POSE, age=self.unseen(t)[v.index])
                v.state, v.want_armed = transition(v.state, Trigger.ARM_FAILED), None
            return
        if v.cmd_sent_at is None or t - v.cmd_sent_at >= st.arm_timeout:
            if v.cmd_tries >= st.arm_retries:
                what = 'arm' if v.want_armed else 'disarm'
                if v.refused is None:
                    self._event(v, K.NO_ACKNOWLEDGEMENT, tries=v.cmd_tries, what=what)
                else:
                    self._event(v, K.REFUSED_AFTER_RETRIES, tries=v.cmd_tries, what=what,
                                result=ardupilot.result_name(v.refused))
                v.state = transition(v.state, Trigger.ARM_FAILED) if v.want_armed else v.state
                v.want_armed = None
                return
            if v.want_armed:
                v.state = transition(v.state, Trigger.ARM_SENT) or v.state
                if not v.fence_sent:         # the room, as the vehicle's own geofence, before it flies
                    for name, value in self._fence:
                        v.module.queue(v.channel, self.codec.param_set(v.index, name, value))
                    # and every parameter back, into its tlog: the log says which gains flew
                    v.module.queue(v.channel, self.codec.param_request_list(v.index))
                    v.fence_sent = True
            tm.pending_arm = v.want_armed
            v.module.queue(v.channel, self.codec.arm(v.index, v.want_armed))
            v.cmd_tries += 1
            v.cmd_sent_at = t

    def _estop(self, v: VehicleSession, t: float) -> None:
        if v.tm.take_termination_ack() == RESULT_ACCEPTED:
            v.estop_until = None
            v.state = transition(v.state, Trigger.TERMINATION_DONE)
            self._event(v, K.TERMINATION_ACKNOWLEDGED)
        elif t > v.estop_until:
            v.estop_until = None
            v.state = transition(v.state, Trigger.TERMINATION_DONE)
            self._event(v, K.TERMINATION_NOT_ACKNOWLEDGED, within=ESTOP_REPEAT)
        else:
            v.module.queue(v.channel, self.codec.terminate(v.index))

    def unseen(self, t: float) -> np.ndarray:
        """(n,) [s] how long each vehicle has been unseen by mocap at flight time t, less the
        time this node itself was stalled meanwhile (never seen: inf)."""
        return self.sightings.unseen(t)

    def _outside_room(self, p) -> np.ndarray:
        """(n,) True where a position (n, 3) is beyond the room's walls or ceiling."""
        lo, hi = np.asarray(self.settings.room_min), np.asarray(self.settings.room_max)
        return ((p[:, :2] < lo[:2] - ROOM_MARGIN) | (p[:, :2] > hi[:2] + ROOM_MARGIN)).any(axis=1) | (
            p[:, 2] > hi[2] + ROOM_MARGIN)

    def _control(self, t: float) -> None:
        ref = self.ref_now = self.references.sample(t)
        active = [v for v in self.vehicles if v.state in SETPOINTS and v.estop_until is None]
        if not active:
            return
        cmd = self.controller.update(self.pos, self.vel, self.R, ref, self.dt)
        quat, rates, thrust = cmd.quat, cmd.body_rates, cmd.thrust
        blind = self.unseen(t) > MOCAP_FAILSAFE
        # a NaN never leaves the host: a flying vehicle whose setpoint is not finite gets the
        # host failsafe's setpoint (level, descending) instead, and an event.  One sum per
        # vehicle tells (a NaN or an infinity anywhere makes it non-finite): the common case,
        # all finite, costs two numpy calls
        finite = np.isfinite(quat.sum(axis=1) + rates.sum(axis=1) + thrust)
        idle = np.array([v.state == Phase.ARMED for v in self.vehicles])   # on the floor: level, no thrust
        override = blind | idle
        if not finite.all() or self._wild:
            flying = np.zeros(len(self.vehicles), bool)
            flying[[v.index for v in active]] = True
            wild = flying & ~finite
            for v in active:
                if wild[v.index] and not v.wild_setpoint:
                    self._event(v, K.SETPOINT_NOT_FINITE)
                v.wild_setpoint = bool(wild[v.index])
            self._wild = bool(wild.any())
            override = blind | wild | idle
        if override.any():                  # host failsafe: level at the last heading, sink slowly
            quat, rates, thrust = quat.copy(), rates.copy(), thrust.copy()
            yaw = np.arctan2(self.R[override, 1, 0], self.R[override, 0, 0])
            quat[override] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=1)
            rates[override] = 0.0
            airborne = np.array([v.airborne and v.state != Phase.ARMED for v in self.vehicles])
            # on the floor: idle (level, no thrust) rather than a descent it cannot make
            thrust[override] = np.where(airborne[override], FAILSAFE_THRUST * self.airframe.hover_thrust_normalised, 0.0)
        if len(self._ap_rows):             # ArduPilot: its hover thrust, its own tilt compensation
            ap = self._ap_rows
            thrust = thrust.copy()
            thrust[ap] = ardupilot.autopilot_thrust(thrust[ap], quat[ap], self.airframe.hover_thrust_normalised,
                                                    [self.vehicles[i].ap.hover for i in ap.tolist()])
        # every active vehicle's two frames in one call (NED/FRD at the MAVLink boundary)
        if len(active) == len(self.vehicles):      # all of them, in row order (vehicles[i].index == i)
            rows = np.arange(len(active))
        else:
            rows = np.array([v.index for v in active])
            quat, rates, thrust, blind = quat[rows], rates[rows], thrust[rows], blind[rows]
        setpoints, frames = self.codec.control(rows, self._ms_now, quat, rates, thrust,
                                               ref.pos[rows], ref.vel[rows], ref.acc[rows],
                                               ref.yaw[rows], ref.yaw_rate[rows])
        blind = blind.tolist()
        for k, v in enumerate(active):
            if (blind[k] or v.blind_since is not None) and v.state in FLYING:
                self._mocap_failsafe(v, blind[k], t)
        for v, setpoint, frame in zip(active, setpoints, frames):
            v.module.submit_setpoint(v.channel, setpoint, t)
            self._log(v, frame)

    def _mocap_failsafe(self, v: VehicleSession, blind: bool, t: float) -> None:
        """Host failsafe state of a vehicle in flight that the mocap does not see (``blind``),
        or that it sees again: failsafe on entry (airborne vehicles only), back to the
        interrupted state when poses return, unless the 1 s disarm has begun."""
        if blind and v.blind_since is None:
            v.blind_since = t
            if not v.airborne:
                self._event(v, K.MOCAP_LOST_BEFORE_LIFT_OFF, ms=1e3 * MOCAP_FAILSAFE)
            elif v.state != Phase.FAILSAFE:
                v.failsafe_from, v.state = v.state, transition(v.state, Trigger.MOCAP_LOST)
                self._event(v, K.MOCAP_LOST, ms=1e3 * MOCAP_FAILSAFE)
        elif not blind and v.blind_since is not None:
            gone = t - v.blind_since + MOCAP_FAILSAFE
            v.blind_since = None
            if v.failsafe_from is not None and v.state == Phase.FAILSAFE and v.want_armed is not False:
                v.state, v.failsafe_from = v.failsafe_from, None
                self._event(v, K.MOCAP_BACK_RESUMED, ms=1e3 * gone, phase=v.state)
            elif v.want_armed is not False:
                self._event(v, K.MOCAP_BACK, ms=1e3 * gone)

    # --- logging and status ---------------------------------------------------------------
    def _sent(self, sent: list) -> None:
        """What the modules put on the air this tick (``RadioModule.run_frame``), gone from the
        links now: each frame logged, and per setpoint its vehicle's count, largest gap and
        pose-to-link latency (from the pose's arrival on the bus to now, past the flush)."""
        now = time.monotonic()
        rows, slots = [], []
        log = self._log
        for module, transmissions in sent:
            on_module = self._by_module.get(module)
            if on_module is None:
                continue
            for channel, frames, t_slot, with_setpoint in transmissions:
                v = on_module.get(channel)
                if v is None:
                    continue
                for frame in frames:
                    log(v, frame)
                if with_setpoint:
                    rows.append(v.index)
                    slots.append(t_slot)
        if not rows:
            return
        rows = np.array(rows, np.intp)
        slots = np.array(slots)
        self.latency.extend((now - self.pose_pub[rows]).tolist())
        last = self._last_setpoint[rows]
        gap = np.where(np.isfinite(last), slots - last, 0.0)
        self._max_setpoint_gap[rows] = np.maximum(self._max_setpoint_gap[rows], gap)
        self._last_setpoint[rows] = slots
        self._setpoints[rows] += 1

    def _log(self, v: VehicleSession, frame: bytes) -> None:
        """Append a frame to v's log: in a tick into its buffer with the tick's stamp, else
        stamped now (the wall clock in real time, start + virtual time with --fast)."""
        buf = v.log_buf
        if buf is not None and self._stamp is not None:
            buf += self._stamp
            buf += frame
        elif self.log is not None:
            self.log.record(v.sysid, self.clock.unix_time(), frame)

    def _event(self, v: VehicleSession, kind: K, **fields) -> None:
        """An event of vehicle v (the flight's events and, as STATUSTEXT, its tlog), its text
        ``kind``'s template filled with ``fields``.  The same text for the same vehicle again
        within REPEAT_WINDOW is counted, not repeated (one told a window, with the count)."""
        text = kind.text(**fields)
        told = self._repeats.admit(self.t, (v.sysid, text))
        if told is None:
            return
        text += repeats_suffix(told.repeats, told.since)
        self.events.append(Event(self.t, f"vehicle {v.sysid}", text, kind))
        for frame in self.codec.statustext(v.index, text):       # chunks of a long text: a record each
            self._log(v, frame)

    def status(self) -> list[GroupStatus]:
        """A snapshot of each hosted group, for the dashboard (a few Hz, off the control path)."""
        t = self.t
        ref = self.ref_now
        err = (self.pos - ref.pos) if ref is not None else np.full_like(self.pos, np.nan)
        flying = np.array([v.state in FLYING for v in self.vehicles])
        cpu, wall = time.process_time() - self._cpu0[0], time.monotonic() - self._cpu0[1]
        tick_ms = float(np.median(self._tick_ms)) if self._tick_ms else 0.0
        cpu_percent = 100.0 * cpu / wall if wall > 0 else 0.0
        latency = latency_percentiles(self.latency)
        unseen = self.unseen(t)
        # per vehicle, in one numpy pass each: what the rows below read as floats and flags
        seen = np.isfinite(self.seen)
        pos = self.pos.tolist()
        err_m = np.linalg.norm(err, axis=1).tolist()
        seen_l, tracking_lost = seen.tolist(), (seen & (unseen > MOCAP_FAILSAFE)).tolist()
        flying_l = flying.tolist()
        out = []
        for group, members in self.groups.items():
            rows = np.array([v.index for v in members])
            fly = rows[flying[rows]]
            e_f, e_l = None, None
            if len(fly):
                e_f, e_lq = formation_errors(err[fly])                 # eq. 10
                e_l = np.linalg.norm(e_lq, axis=1).max()
            vehicles = []
            for v in members:
                i = v.index
                stats = v.module.stats[v.channel]
                vehicles.append(VehicleStatus(
                    sysid=v.sysid, group=v.group, radio_module=v.spec.radio_module, channel=v.channel,
                    state=v.state, fw_state=v.tm.state_text,
                    pos=tuple(pos[i]) if seen_l[i] else None,
                    error_m=err_m[i] if seen_l[i] and flying_l[i] else None,
                    setpoint_hz=stats.rate(stats.sent_times, t), telemetry_hz=stats.rate(stats.rx_times, t),
                    loss=v.tm.loss_ratio,
                    setpoint_age_ms=1e3 * stats.last_age if math.isfinite(stats.last_age) else None,
                    battery=v.tm.battery_remaining, link_lost=v.link_lost,
                    tracking_lost=tracking_lost[i], reference=v.ref_status))
            out.append(GroupStatus(group, vehicles,
                                   float(np.linalg.norm(e_f)) if e_f is not None else None,
                                   float(e_l) if e_l is not None else None,
                                   tick_ms, cpu_percent, t, latency, node=self.name))
        return out

    def summary(self) -> dict:
        return {str(v.sysid): {
            "group": v.group, "state": v.state, "setpoints": int(self._setpoints[v.index]),
            "max_setpoint_gap_s": round(float(self._max_setpoint_gap[v.index]), 4), "telemetry_frames": v.tm.frames,
            "telemetry_lost": v.tm.lost, "mocap_used": v.mocap_used,
            "setpoints_superseded": v.module.stats[v.channel].superseded} for v in self.vehicles}
