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

The node is wiring; one tick (100 Hz), each step over every vehicle at once:

1. poses: the bus read (each new mocap sample is logged as ATT_POS_MOCAP and, a few times
   a second, queued for the vehicle, after the setpoints are out);
2. commands (take-off, land, go-to, hold, trajectory, arm, disarm, emergency stop): the
   references set here, the phases and flags by ``bridge/supervision/rules.py``;
3. supervision in three stages (``bridge/supervision/``): the conditions measured from the
   poses, telemetry and references (``conditions.measure``), the phases, timers and flags
   stepped on them (``rules.step``: arm and disarm, the host failsafes of docs/commands.md:
   unseen by mocap 100 ms level and descend, 1 s disarm; link lost; out of the room or
   battery low: land; stuck on the floor: idle and disarm), and the ``Actions`` applied
   here (frames to the vehicles, references, events);
4. control: the position controller once for every vehicle whose setpoints go out, the host
   failsafe attitude (``bridge/control/failsafe.py``) where the actions say level; each
   SET_ATTITUDE_TARGET is offered to its module, which sends it in the vehicle's slot of
   the hop cycle; the reference goes to the log as POSITION_TARGET_LOCAL_NED;
5. telemetry from the radio modules is parsed (one call for all vehicles: state, loss) and
   logged; it serves the next tick's conditions, off the pose-to-setpoint path.

Every event is logged as a STATUSTEXT (system 255) in the vehicle's tlog.
"""
from __future__ import annotations

import collections
import dataclasses
import math
import socket
import time

import numpy as np

from microswarm.bridge.commands import MIN_FLIGHT_HEIGHT, Arm, Command, Disarm, EStop, GoTo, TakeOff
from microswarm.bridge.control import commanded, reference as ref_mod
from microswarm.bridge.control.reference import reference_to_status
from microswarm.bridge.control.position import PositionController, PositionGains
from microswarm.bridge.control.compiled import PoseIntake, matrix_from_quat
from microswarm.sightings import Sightings
from microswarm.signing import SIGNING_SLACK, timestamp_now
from microswarm.bridge.mavlink.boundary import GroupCodec, time_boot_ms
from microswarm.bridge.phases import FLYING, Phase
from microswarm.bridge.events import EventKind as K, repeats_suffix
from microswarm.bridge.status import Event, StatusColumns
from microswarm.bridge.daemon.radio import HopCycles, Reception
from microswarm.bridge.links.batch_io import records, stamped
from microswarm.bridge.mavlink.telemetry import RESULT_ACCEPTED, GroupTelemetry
from microswarm.repeats import RepeatFilter
from microswarm.bridge.mavlink import ardupilot
from microswarm.bridge.supervision import conditions, limits, rules
from microswarm.bridge.supervision.actions import Actions
from microswarm.bridge.supervision.compiled import QuietCheck
from microswarm.bridge.supervision.limits import MOCAP_FAILSAFE

_ARM_AGAIN = [rules.CODE[Phase.DISARMED], rules.CODE[Phase.FAILED]]   # phases an arm is sent from
_NO_MOCAP = _ARM_AGAIN       # phases a vehicle's own estimator is not sent mocap in (unless it always needs it)
_SENT_MOCAP = ~np.isin(np.arange(len(rules.PHASES)), _NO_MOCAP)   # by phase code: mocap goes to the vehicle
REPEAT_WINDOW = 10.0         # [s] the same event of one vehicle within this is counted, not repeated
FENCE_MARGIN = 0.3           # [m] the vehicle's own geofence, beyond the host's landing margin (acts if the host cannot)


def _rows(mask) -> list[int]:
    """The rows of a mask, as ints (none: at once, the common case)."""
    return np.flatnonzero(mask).tolist() if conditions.count(mask) else []


class LatencyRing:
    """The latest ``size`` latencies [s] in a numpy ring (order kept only as a set: they are
    read as percentiles); ``extend`` takes an array, without a Python loop."""

    def __init__(self, size: int):
        self._buf, self._next, self._n = np.zeros(size), 0, 0

    def extend(self, values: np.ndarray) -> None:
        values = np.asarray(values, float)[-len(self._buf):]
        k, size = len(values), len(self._buf)
        end = self._next + k
        if end <= size:
            self._buf[self._next:end] = values
        else:
            self._buf[self._next:] = values[:size - self._next]
            self._buf[:end - size] = values[size - self._next:]
        self._next, self._n = end % size, min(size, self._n + k)

    def values(self) -> np.ndarray:
        return self._buf[:self._n]

    def __len__(self) -> int:
        return self._n


def latency_percentiles(samples) -> dict:
    """p50, p99 and max [ms] of latencies [s] (a LatencyRing or any sequence of floats)."""
    values = samples.values() if isinstance(samples, LatencyRing) else np.fromiter(samples, float)
    if not len(values):
        return {}
    p50, p99, top = np.percentile(values, [50, 99, 100]) * 1e3
    return {"p50": float(p50), "p99": float(p99), "max": float(top), "n": len(values)}


@dataclasses.dataclass(frozen=True)
class _StatusLayout:
    """A node's vehicles in group order and the status columns that never change."""

    order: list                  # VehicleSession, by group
    idx: np.ndarray              # their rows
    sizes: list                  # vehicles per group
    starts: np.ndarray           # each group's first position in order
    stat_rows: np.ndarray        # their rows of the hop cycles' channel table
    sysid: np.ndarray
    radio_module: list
    channel: np.ndarray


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
    """The node's side of one vehicle: its radio channel, telemetry, reference and log (its
    frames are packed by the node's GroupCodec, row ``index``; its phase and flags are row
    ``index`` of the node's supervision state)."""

    def __init__(self, spec, index: int, module, tm, node: "GroupNode"):
        self.spec, self.sysid, self.index = spec, spec.sysid, index
        self.channel, self.module = spec.channel, module
        self.tm = tm                     # its VehicleTelemetry (the node's GroupTelemetry keeps them)
        self.group = spec.group          # its group's name (the node's name if the spec has none)
        self.ref_status: dict | None = None   # its reference as plain data, for the status (set with it)
        self.log_file: int | None = None   # this vehicle's tlog in the node's log (FlightLog.files; set by the node)
        self.ap = None                   # its ArduPilotSession (bridge/mavlink/ardupilot.py) if an ArduPilot vehicle
        self._node = node

    @property
    def state(self) -> Phase:
        return rules.PHASES[self._node.sup.phase[self.index]]

    @property
    def link_lost(self) -> bool:
        return bool(self._node.sup.link_lost[self.index])

    @property
    def mocap_used(self) -> int:
        """Its mocap samples the node has used."""
        return int(self._node.mocap_used[self.index])


class _Autopilots:
    """The ArduPilot sessions by row, as the rules ask them (rules.Autopilots)."""

    def __init__(self, vehicles):
        self.vehicles = vehicles

    def before_arm(self, row: int, t: float) -> bool | None:
        return self.vehicles[row].ap.before_arm(t)

    def landed(self, row: int, t: float) -> bool:
        return self.vehicles[row].ap.landed(t)


class GroupNode:
    """The wiring of one node's vehicles: bus -> conditions -> rules -> actions -> control ->
    encode -> radio -> telemetry (module docstring)."""

    def __init__(self, name: str, specs, settings: NodeSettings, airframe, clock, bus, bus_index,
                 modules: dict, log=None, gains: PositionGains | None = None):
        self.name, self.settings, self.airframe, self.clock = name, settings, airframe, clock
        self.bus, self.bus_index = bus, np.asarray(bus_index, dtype=np.intp)
        b = self.bus_index            # a run of slots is read as one slice (the usual layout)
        run = len(b) > 0 and bool((np.diff(b) == 1).all())
        self._bus_rows = slice(int(b[0]), int(b[-1]) + 1) if run else b
        self._all_rows = np.arange(len(b))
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
        self.vehicles = [VehicleSession(s, i, modules[s.radio_module], self.telemetry.vehicles[i], self)
                         for i, s in enumerate(specs)]
        self.last_mocap_sent = np.full(len(specs), -np.inf)   # flight time of each vehicle's last ATT_POS_MOCAP
        self.mocap_used = np.zeros(len(specs), np.int64)      # mocap samples used, per vehicle
        self.by_sysid = {v.sysid: v for v in self.vehicles}
        self.groups: dict[str, list[VehicleSession]] = {}      # hosted groups, in layout order
        for v in self.vehicles:
            v.group = v.spec.group or name
            self.groups.setdefault(v.group, []).append(v)
        n = len(self.vehicles)
        # ArduPilot vehicles: their session, gains for their attitude loop, mocap to their EKF
        self._is_ap = np.array([v.spec.autopilot == "ardupilot" for v in self.vehicles], bool)
        self._ap_rows = np.flatnonzero(self._is_ap)
        for i in self._ap_rows.tolist():
            self.vehicles[i].ap = self._ardupilot_session(self.vehicles[i])
        self._autopilots = _Autopilots(self.vehicles)
        # the supervision's state (bridge/supervision/rules.py; only its functions write it): an
        # ArduPilot vehicle gets no GF_* geofence (ArduCopter has FENCE_*: its session says what guards it)
        self.sup = rules.State.initial(n, fence_sent=self._is_ap)
        self._kept_takeoff: dict[int, TakeOff] = {}   # row -> a take-off given while arming
        self._walls = conditions.walls(settings.room_min, settings.room_max)
        # the quiet check compiled, over the compiled telemetry's columns (else measure and the rules)
        self._quiet = QuietCheck(self._walls) if self.telemetry.compiled else None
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
        # the tick's poses in one C call when the node's vehicles are a run of a pose bus's slots
        # (the usual layout); else, and for a slot being written, the numpy path (_take_poses)
        shared = getattr(bus, "shared", None)
        self._intake = None if shared is None or not isinstance(self._bus_rows, slice) else PoseIntake(
            *shared, self._bus_rows.start, n, self.seen, self.pos, self.vel, self.R, self.pose_pub)
        # per vehicle: setpoints put on the air, the flight time of the last, the largest gap [s]
        self._setpoints = np.zeros(n, np.int64)
        self._last_setpoint = np.full(n, np.nan)
        self._max_setpoint_gap = np.zeros(n)
        self.latency = LatencyRing(20000)  # pose on the bus -> setpoint handed to the link [s]
        self.references = ref_mod.ReferenceBatch([ref_mod.hold(p) for p in self.pos])
        self._ref_end = np.zeros(n)                   # flight time each vehicle's reference ends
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
        # every module's hop cycle in one pass (radio.HopCycles: first, its channel figures in one
        # table), and their telemetry in one read per link (radio.Reception), handed out by row
        rows = {(name, ch): v.index for name, on in self._by_module.items() for ch, v in on.items()}
        self._hops = HopCycles(modules.values(), rows)
        self._reception = Reception(modules.values(), rows)
        self._records = None                 # this tick's batched setpoints, logged once sent (_sent)
        self._fresh = None                   # this tick's new mocap samples, for _mocap_frames
        lo, hi = np.asarray(settings.room_min, float), np.asarray(settings.room_max, float)
        self._fence = [("GF_X_MIN", lo[0] - FENCE_MARGIN), ("GF_X_MAX", hi[0] + FENCE_MARGIN),
                       ("GF_Y_MIN", lo[1] - FENCE_MARGIN), ("GF_Y_MAX", hi[1] + FENCE_MARGIN),
                       ("GF_Z_MAX", hi[2] + FENCE_MARGIN), ("GF_ENABLE", 1.0)]
        self._ms_now: int | None = None      # time_boot_ms and log stamp of the tick running, else None
        self._stamp: bytes | None = None
        if log is not None:
            for v in self.vehicles:
                f = log.files([v.sysid])
                v.log_file = None if f is None else int(f[0])
        # by row, a tick's records of many vehicles in one FlightLog.append (None: not every vehicle has a tlog)
        files = [v.log_file for v in self.vehicles]
        self._log_files = np.array(files, np.intp) if log is not None and None not in files else None
        self._layout = None                  # the status's fixed columns (_status_layout)
        self._received_late = False          # the last tick left its telemetry to this one (tick)

    def _ardupilot_session(self, v: VehicleSession):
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
        t, sup = self.t, self.sup
        rows = np.array([v.index for v in self.targets(cmd.target)], np.intp)
        # an arm given and not yet sent (this tick) is arming already: a take-off right after it is kept
        phase = sup.phase[rows]
        phase = np.where((sup.want[rows] == rules.YES) & np.isin(phase, _ARM_AGAIN), rules.CODE[Phase.ARMING], phase)
        applies = rules.NEXT[cmd.kind][phase] != conditions.NONE
        rows, phase = rows[applies], phase[applies]
        if isinstance(cmd, (Arm, Disarm)):
            self.sup = rules.arm(sup, rows, isinstance(cmd, Arm))
        elif isinstance(cmd, TakeOff):
            kept = phase == rules.CODE[Phase.ARMING]
            self._kept_takeoff.update((i, cmd) for i in rows[kept].tolist())
            self.sup = rules.keep_takeoff(sup, rows[kept])
            self._take_off(rows[~kept], {}, cmd, t)
        elif isinstance(cmd, EStop):
            self.sup = rules.estop(sup, rows, t)
            for i in rows.tolist():
                self._event(self.vehicles[i], K.ESTOP_SENT)
        else:
            self._steer(cmd, rows, t)

    def _steer(self, cmd: Command, rows, t: float) -> None:
        """A land, goto, hold or trajectory: each row's new reference, then the table's phase."""
        moved = []
        try:
            for i in rows.tolist():
                v, here = self.vehicles[i], self._here(i)
                if isinstance(cmd, GoTo) and not commanded.in_flight_box(g := commanded.goal(cmd, here),
                                                                         self.settings.room_min, self.settings.room_max):
                    self._event(v, K.GOTO_REFUSED, x=g[0], y=g[1], z=g[2], min_height=MIN_FLIGHT_HEIGHT)
                    continue
                traj = commanded.steered(cmd, v.sysid, here, t, self.settings.land_time)
                if traj is not None:
                    self._set_reference(i, traj)
                    moved.append(i)
        finally:                         # (a command that raised still moves the rows it set)
            self.sup = rules.reference_set(self.sup, np.array(moved, np.intp), cmd.kind)

    def _take_off(self, rows, kept: dict, cmd: TakeOff | None, t: float) -> None:
        """Take-off references for ``rows`` (each its ``kept`` command, else ``cmd``); the state's
        part is rules.took_off (or step's, for a kept take-off)."""
        if not len(rows):
            return
        st = self.settings
        for i in rows.tolist():
            ap = self.vehicles[i].ap
            t0 = t if ap is None else ap.takeoff_time(t)     # ArduPilot: once its motors spin
            self._set_reference(i, commanded.take_off(kept.get(i, cmd), self.pos[i], t0, st.hover_height,
                                                      st.takeoff_time))
        if cmd is not None:
            self.sup = rules.took_off(self.sup, rows, self.pos[:, 2])
        self.controller.reset(rows)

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

    def _set_reference(self, i: int, traj) -> None:
        self.references.set(i, traj)
        self._ref_end[i] = traj.t_end
        self.vehicles[i].ref_status = reference_to_status(traj, self.t)

    def take_over(self, t: float, last: dict) -> None:
        """Adopt vehicles that another node flew until now (a dead worker's), from the last
        poses on the bus: each holds where it is; one whose last known phase was in flight
        (``last``: {sysid: phase}) is taken as armed and airborne, the others as disarmed.
        The caller then sends the commands it wants (a rescue lands them all)."""
        self.t = t
        self._poses(t)
        self.references = ref_mod.ReferenceBatch([ref_mod.hold(p, t0=t) for p in self.pos])
        self.ref_now = self.references.sample(t)
        flying = np.array([last.get(v.sysid) in FLYING for v in self.vehicles], bool)
        self.sup = rules.taken_over(self.sup, flying)
        for v in self.vehicles:
            v.ref_status = reference_to_status(ref_mod.hold(self.pos[v.index], t0=t), t)
            v.tm.assume(armed=bool(flying[v.index]))

    # --- one tick -------------------------------------------------------------------------
    def tick(self, t: float, commands=(), pose_waiting=None) -> None:
        """One 100 Hz tick at flight time t [s]; never blocks.  ``pose_waiting()`` (real time):
        the next tick's poses have arrived already; then the telemetry that arrived is left in
        the links for the next tick (which takes it after its setpoints), so that a late tick
        does not make the next poses wait too; never twice in a row (telemetry is at most one
        tick older than it would be)."""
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
            self._control(t, self._supervise(t))
            self._transmit(t)
            self._mocap_frames(t)
            if self._received_late or pose_waiting is None or not pose_waiting():
                self._received_late = False
                self._receive(t)
            else:
                self._received_late = True
        finally:
            self._ms_now = self._stamp = None
        self._tick_ms.append(1e3 * (time.perf_counter() - w0))

    def _transmit(self, t: float) -> None:
        """The hop cycles (radio.HopCycles): their datagrams go out together, one call per link
        (UdpLink.flush), then what went is logged and counted (:meth:`_sent`)."""
        hops = self._hops
        hops.cork()
        sent = None
        try:
            sent = hops.run(t)
        finally:
            try:
                hops.flush()
            finally:
                hops.account()
                self._sent(sent)

    def _receive(self, t: float) -> None:
        """Every chunk the modules received (one read per link: radio.Reception), parsed in one
        call per kind of link (datagram links apart from byte streams), each good frame logged
        as received."""
        vehicles, log = self.vehicles, self._log
        tapped = [] if self._tap is not None else None
        for datagrams, *batch in self._reception.receive(t):   # arrays over one buffer, or (row, bytes)
            if len(batch) == 4:          # the frames as arrays over one buffer: logged in one call
                rows, raw, start, length = self.telemetry.feed_records(*batch, t, datagrams)
                if not len(rows):
                    continue
                got = None
                if self._stamp is not None and self._log_files is not None:
                    buf, end = stamped(self._stamp, raw, start, length)
                    self.log.append(self._log_files[rows], buf, end)
                elif self.log is not None:
                    got = [(r, raw[a:a + n]) for r, a, n in zip(rows.tolist(), start.tolist(), length.tolist())]
                if tapped is not None:
                    tapped += [raw[a:a + n] for a, n in zip(start.tolist(), length.tolist())]
            else:
                got = self.telemetry.feed(batch[0], t, datagrams)
                if tapped is not None:
                    tapped += [frame for _, frame in got]
            for row, frame in got or ():
                log(vehicles[row], frame)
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
        self._fresh = None
        intake = self._intake
        if intake is None:
            p = self.bus.read(self._bus_rows)
            fresh = p.valid & (p.t_sample > self.seen)
            if fresh.any():
                # every vehicle at once (the usual tick): slices, no gathers
                idx, rows = (self._all_rows, slice(None)) if fresh.all() else (np.flatnonzero(fresh),) * 2
                self._fresh = (idx, self._take_poses(t, p, rows, rows), p.raw[rows], p.quat[rows])
            return
        count = intake(t)              # as the numpy path above, each row's fields written in C
        if intake.torn.any():          # slots the mocap node was writing: read again, as above
            count += self._take_torn(t, intake)
        if count:
            sample, n = intake.sample, len(self.vehicles)
            idx = self._all_rows if count == n else np.flatnonzero(intake.fresh)
            if count < n:
                sample = sample[idx]
            self._fresh = (idx, sample[:, 0], sample[:, 1:4], sample[:, 4:8])

    def _take_torn(self, t: float, intake: PoseIntake) -> int:
        """The rows whose slot the intake found being written, through the bus's own read (it
        waits for the writer), into the node's arrays and the intake's; their fresh count."""
        torn = np.flatnonzero(intake.torn)
        p = self.bus.read(self.bus_index[torn])
        fresh = p.valid & (p.t_sample > self.seen[torn])
        if not fresh.any():
            return 0
        rows = torn[fresh]
        t_sample = self._take_poses(t, p, fresh, rows)
        intake.sample[rows, 0], intake.sample[rows, 1:4], intake.sample[rows, 4:8] = t_sample, p.raw[fresh], p.quat[fresh]
        intake.fresh[rows] = 1
        return len(rows)

    def _take_poses(self, t: float, p, src, rows) -> np.ndarray:
        """The fresh poses ``p[src]`` as the state of the node's ``rows`` (slices or indices);
        returns their sample times."""
        t_sample = p.t_sample[src]
        self.pos[rows] = p.pos[src] + (t - t_sample)[:, None] * p.vel[src]      # predicted to now (latency)
        self.vel[rows] = p.vel[src]
        self.R[rows] = matrix_from_quat(p.quat[src])
        self.sightings.saw(rows, t_sample)
        self.pose_pub[rows] = p.t_pub[src]
        return t_sample

    def _mocap_frames(self, t: float) -> None:
        """This tick's new mocap samples as ATT_POS_MOCAP: each logged, and a few a second
        queued for the vehicle too (its estimator's yaw and tilt correction; it goes out in
        the vehicle's next slot, one tick later)."""
        if self._fresh is None:
            return
        idx, t_sample, raw, quat = self._fresh
        self._fresh = None
        vehicles = self.vehicles
        forward = (t - self.last_mocap_sent[idx] >= self._mocap_every[idx] - 1e-9) & (
            self._mocap_always[idx] | _SENT_MOCAP[self.sup.phase[idx]])
        self.last_mocap_sent[idx[forward]] = t
        self.mocap_used[idx] += 1
        data, off, length = self.codec.att_pos_mocap(idx, self.clock.unix_usec(t_sample), raw, quat, forward,
                                                     arrays=True)
        rows = idx                               # the frames logged now: those not sent
        if forward.any():                        # logged once, when the module sends it
            for j, o, n in zip(np.flatnonzero(forward).tolist(), off[forward].tolist(), length[forward].tolist()):
                v = vehicles[idx[j]]
                v.module.queue(v.channel, data[o:o + n])
            rows, off, length = idx[~forward], off[~forward], length[~forward]
        if self._stamp is not None and self._log_files is not None:     # in one call, one append
            buf, end = stamped(self._stamp, data, off, length)
            self.log.append(self._log_files[rows], buf, end)
        else:
            for i, o, n in zip(rows.tolist(), off.tolist(), length.tolist()):
                self._log(vehicles[i], data[o:o + n])

    # --- supervision: conditions -> rules -> actions (bridge/supervision/) -----------------
    def _supervise(self, t: float) -> Actions:
        for i in self._ap_rows.tolist():             # ArduPilot: its connection steps first
            v = self.vehicles[i]
            v.ap.tick(t, v.state in FLYING)
        st, sup = self.settings, self.sup
        unseen = self.unseen(t)
        # a steady hover's quiet tick in one C call, with no conditions measured (rules.quiet_step)
        if self._quiet is not None and rules.QUIET_PATH and rules.steady(sup) and \
                self._quiet(t, sup, unseen, self.telemetry, self.pos, st.battery_land_percent):
            self.sup, act = rules.quiet_step(sup, t)
            self._act(act, t)
            return act
        estop = sup.estop_until == sup.estop_until          # not NaN: a flight termination being sent
        arming = sup.want != conditions.NONE
        c = conditions.measure(
            t, unseen=unseen, seen=self.seen, pos=self.pos, R=self.R,
            ref_pos=self.ref_now.pos if self.ref_now is not None else self.pos, ref_end=self._ref_end,
            telemetry=self.telemetry.vehicles, waiting_arm=arming & ~estop if conditions.count(estop) else arming,
            waiting_termination=estop, room=self._walls, battery_limit=st.battery_land_percent, ardupilot=self._is_ap, accepted=RESULT_ACCEPTED,
            columns=self.telemetry if self.telemetry.compiled else None)
        # the compiled check, when there is one, has judged the tick not quiet: not asked again
        self.sup, act = rules.step(sup, c, self._autopilots, arm_timeout=st.arm_timeout, arm_retries=st.arm_retries,
                                   disarm_delay=st.disarm_delay, quiet=self._quiet is None)
        self._act(act, t)
        return act

    def _act(self, act: Actions, t: float) -> None:
        """The step's actions: frames to the vehicles, then references, then events."""
        if not act.busy:
            self._emit(act.events)
            return
        vs, codec = self.vehicles, self.codec
        for i in _rows(act.terminate):
            vs[i].module.queue(vs[i].channel, codec.terminate(i))
        for i in _rows(act.fence):   # the room, as the vehicle's own geofence, before it flies
            for name, value in self._fence:
                vs[i].module.queue(vs[i].channel, codec.param_set(i, name, value))
            # and every parameter back, into its tlog: the log says which gains flew
            vs[i].module.queue(vs[i].channel, codec.param_request_list(i))
        for i in _rows(act.arm):
            want = bool(act.arm_value[i])
            vs[i].tm.pending_arm = want
            vs[i].module.queue(vs[i].channel, codec.arm(i, want))
        for i in _rows(act.heartbeat):
            vs[i].module.queue(vs[i].channel, codec.heartbeat(i))
        if rows := _rows(act.take_off):
            self._take_off(np.array(rows, np.intp), {i: self._kept_takeoff.pop(i) for i in rows}, None, t)
        for i in _rows(act.hold_floor):      # where it is, on its floor: idle
            floor = np.array([self.pos[i][0], self.pos[i][1], min(self.pos[i][2], 0.0)])
            self._set_reference(i, ref_mod.hold(floor, t0=t))
        for i in _rows(act.land_inside):
            inside = np.clip(self._here(i), np.asarray(self.settings.room_min) + limits.ROOM_MARGIN,
                             np.asarray(self.settings.room_max) - limits.ROOM_MARGIN)
            self._set_reference(i, ref_mod.land(inside, t, duration=self.settings.land_time))
        for i in _rows(act.land_here):
            self._set_reference(i, ref_mod.land(self._here(i), t, duration=self.settings.land_time))
        self._emit(act.events)

    def _emit(self, events) -> None:
        """The rules' events (row, kind, fields), with what only the node knows: the name of a
        MAV_RESULT and the refusal an ArduPilot vehicle gave in its STATUSTEXT."""
        for i, kind, fields in events:
            v = self.vehicles[i]
            if kind in (K.ARM_REFUSED, K.REFUSED_AFTER_RETRIES):
                fields = dict(fields, result=ardupilot.result_name(fields["result"]))
                if kind is K.ARM_REFUSED:
                    fields["why"] = v.ap.why() if v.ap is not None else ""
            self._event(v, kind, **fields)

    def unseen(self, t: float) -> np.ndarray:
        """(n,) [s] how long each vehicle has been unseen by mocap at flight time t, less the
        time this node itself was stalled meanwhile (never seen: inf)."""
        return self.sightings.unseen(t)

    def _control(self, t: float, act: Actions) -> None:
        ref = self.ref_now = self.references.sample_kept(t)     # holds until the next tick's is taken
        if not act.setpoints.any():
            return
        active = act.setpoints
        # the controller, each vehicle's finiteness and the host failsafe attitude in one C call
        # (PositionController.control): a NaN never leaves the host, a vehicle whose setpoint is
        # not finite gets the failsafe's (level, descending) instead, and an event
        quat, rates, thrust, finite = self.controller.control(self.pos, self.vel, self.R, ref, self.dt, act.level,
                                                              act.descend, self.airframe.hover_thrust_normalised)
        if not finite.all() or self.sup.wild.any():
            self.sup, events = rules.wild_setpoints(self.sup, active, finite)
            self._emit(events)
        if len(self._ap_rows):             # ArduPilot: its hover thrust, its own tilt compensation
            ap = self._ap_rows
            thrust[ap] = ardupilot.autopilot_thrust(thrust[ap], quat[ap], self.airframe.hover_thrust_normalised,
                                                    [self.vehicles[i].ap.hover for i in ap.tolist()])
        # every active vehicle's two frames in one call, NED/FRD at the MAVLink boundary (the
        # group's arrays as they are, rows picked in C)
        rows = self._all_rows if active.all() else np.flatnonzero(active)
        # the setpoints only: their log frames are packed once the datagrams have gone (_sent)
        data, off, length = self.codec.control_rows(rows, self._ms_now, quat, rates, thrust, ref.table, log=False)
        # the setpoints to the hop cycles as they are (one buffer); a row the batch does not send
        # (command frames waiting, a link without batches) is offered to its module and its log
        # frame logged now, the batch's once sent (_sent: the same records, in the same order)
        batched = self._hops.submit(rows, t, data, off[:, 0], length[:, 0])
        if not batched.all():
            data, off, length = self.codec.control_log()
            vehicles = self.vehicles
            for j in np.flatnonzero(~batched).tolist():
                self._log(vehicles[rows[j]], data[off[j, 1]:off[j, 1] + length[j, 1]])
            self._records = (rows[batched], data, off[batched], length[batched])
        else:
            self._records = (rows, None, None, None)

    # --- logging and status ---------------------------------------------------------------
    def _sent(self, sent: tuple | None) -> None:
        """What the hop cycles put on the air this tick (``HopCycles.run``: the batch's rows and
        slots, and what modules sent themselves), gone from the links now: each frame logged, and
        per setpoint its vehicle's count, largest gap and pose-to-link latency (from the pose's
        arrival on the bus to its datagram handed to the kernel, or to now, past the flush, for
        the modules' own sends).  None: the cycle failed; the batch's log
        frames are logged (its setpoints may not have gone)."""
        now = time.monotonic()
        records = self._whole_records()
        if sent is None:
            if records is not None:
                rows_b, data, off, length = records
                for i, o, n in zip(rows_b.tolist(), off[:, 1].tolist(), length[:, 1].tolist()):
                    self._log(self.vehicles[i], data[o:o + n])
            return
        rows_b, slots_b, commands, sent = sent
        if records is not None and len(records[0]):
            self._log_batch(*records, commands)
        rows, slots = [rows_b], [slots_b]
        log_frames = self._log_frames
        for module, transmissions in sent:
            on_module = self._by_module.get(module)
            if on_module is None:
                continue
            for channel, frames, t_slot, with_setpoint in transmissions:
                v = on_module.get(channel)
                if v is None:
                    continue
                log_frames(v, frames)
                if with_setpoint:
                    rows.append([v.index])
                    slots.append([t_slot])
        rows = np.concatenate(rows).astype(np.intp) if len(rows) > 1 else rows_b
        if not len(rows):
            return
        slots = np.concatenate(slots) if len(slots) > 1 else slots_b
        # a batch's setpoint reached the link when the kernel took its datagram; the modules' own
        # sends (other links) when the tick's flush ended
        handed = np.full(len(rows), now)
        if len(rows_b):
            at = self._hops.sent_times(rows_b)
            handed[:len(rows_b)] = np.where(np.isnan(at), now, at)
        self.latency.extend(handed - self.pose_pub[rows])
        last = self._last_setpoint[rows]
        gap = np.where(np.isfinite(last), slots - last, 0.0)
        self._max_setpoint_gap[rows] = np.maximum(self._max_setpoint_gap[rows], gap)
        self._last_setpoint[rows] = slots
        self._setpoints[rows] += 1

    def _whole_records(self):
        """The tick's batch records (rows, data, off, length), taken: the setpoints' log frames
        packed now if they were left for after the send (_control); None if none."""
        records, self._records = self._records, None
        if records is not None and records[1] is None:
            whole = self.codec.control_log()
            if whole is None:               # a control_rows call in between took them: a bug
                raise RuntimeError("the tick's setpoints lost their log frames (control_rows called "
                                   "between GroupNode._control and _sent)")
            records = (records[0], *whole)
        return records

    def _log_batch(self, rows: np.ndarray, data: bytes, off: np.ndarray, length: np.ndarray, commands: dict) -> None:
        """The batch's records, in each row's log: the tick's stamp + its log frame (column 1 of
        off, length), the stamp + each command frame that went before the setpoint
        (``commands``: position in rows -> frames, a few rows), then the stamp + its setpoint
        (column 0), as _log of each would write them; built in one call, appended in one."""
        stamp = self._stamp
        if stamp is None or self._log_files is None:     # no tick stamp, or a vehicle without a tlog
            if self.log is not None:
                for j, (i, (o0, o1), (n0, n1)) in enumerate(zip(rows.tolist(), off.tolist(), length.tolist())):
                    self._log_frames(self.vehicles[i], [data[o1:o1 + n1], *commands.get(j, ()), data[o0:o0 + n0]])
            return
        buf, end = records(stamp, data, off, length, commands)
        self.log.append(self._log_files[rows], buf, end)

    def _log(self, v: VehicleSession, frame: bytes) -> None:
        """Append a frame to v's log (:meth:`_log_frames`)."""
        self._log_frames(v, (frame,))

    def _log_frames(self, v: VehicleSession, frames) -> None:
        """Append frames to v's log: in a tick into its buffer with the tick's stamp, else
        stamped now (the wall clock in real time, start + virtual time with --fast)."""
        f, stamp = v.log_file, self._stamp
        if f is not None and stamp is not None:
            put = self.log.put
            for frame in frames:
                put(f, stamp + frame)
        elif self.log is not None:
            for frame in frames:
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

    def status(self, columns: bool = False):
        """A snapshot of each hosted group, for the dashboard (a few Hz, off the control path):
        ``[GroupStatus]``, or with ``columns`` the same as one :class:`StatusColumns` (numpy
        columns by vehicle, what a worker sends).  Between two ticks of a worker at 250
        vehicles: the columns come from the node's arrays; Python per vehicle only for what
        only the vehicle's objects hold (its telemetry's state text, loss, battery)."""
        t = self.t
        ref = self.ref_now
        err = (self.pos - ref.pos) if ref is not None else np.full_like(self.pos, np.nan)
        phase = self.sup.phase
        flying = rules.IN_FLYING[phase]
        cpu, wall = time.process_time() - self._cpu0[0], time.monotonic() - self._cpu0[1]
        tick_ms = float(np.median(self._tick_ms)) if self._tick_ms else 0.0
        cpu_percent = 100.0 * cpu / wall if wall > 0 else 0.0
        latency = latency_percentiles(self.latency)
        unseen = self.unseen(t)
        seen = np.isfinite(self.seen)
        err_m = np.where(seen & flying, np.linalg.norm(err, axis=1), np.nan)
        tracking_lost = seen & (unseen > MOCAP_FAILSAFE)
        st = self._status_layout()
        order, idx, sizes, starts = st.order, st.idx, st.sizes, st.starts
        # eq. 10 over the flying vehicles of every group at once (formation_errors, by group):
        # e_f the mean error of the group, e_l the largest |e_pq - e_f|
        fl = flying[idx]
        e = np.where(fl[:, None], err[idx], 0.0)
        n_fly = np.add.reduceat(fl.astype(np.int64), starts)
        e_f = np.add.reduceat(e, starts, axis=0) / np.maximum(n_fly, 1)[:, None]
        local = np.where(fl, np.linalg.norm(e - np.repeat(e_f, sizes, axis=0), axis=1), -np.inf)
        e_l = np.maximum.reduceat(local, starts)
        e_f_norm = np.linalg.norm(e_f, axis=1).tolist()
        groups = [(group, a, a + size, {
            "formation_error_m": e_f_norm[k] if n else None, "local_error_m": float(e_l[k]) if n else None,
            "tick_ms": tick_ms, "cpu_percent": cpu_percent, "t": t, "latency_ms": latency, "node": self.name})
            for k, (group, a, size, n) in enumerate(zip(self.groups, starts.tolist(), sizes, n_fly.tolist()))]
        radio, stat_rows = self._hops.table, st.stat_rows
        pos = self.pos[idx].copy()
        pos[~seen[idx]] = np.nan
        tms = [v.tm for v in order]
        cols = StatusColumns(
            groups, st.sysid, st.radio_module, st.channel, [rules.PHASES[c] for c in phase[idx].tolist()],
            [tm.state_text for tm in tms], pos, err_m[idx],
            radio.sent_times.rate(stat_rows, t), radio.rx_times.rate(stat_rows, t),
            np.array([tm.loss_ratio for tm in tms]), 1e3 * radio.last_age[stat_rows],
            np.array([tm.battery_remaining for tm in tms], np.int64), self.sup.link_lost[idx].astype(bool),
            tracking_lost[idx], {k: v.ref_status for k, v in enumerate(order)})
        return cols if columns else cols.group_status()

    def _status_layout(self) -> "_StatusLayout":
        """What every status shares (the vehicles in group order and their fixed columns), made once."""
        if self._layout is None:
            order = [v for members in self.groups.values() for v in members]       # by group
            idx = np.array([v.index for v in order], np.intp)
            sizes = [len(members) for members in self.groups.values()]
            self._layout = _StatusLayout(
                order, idx, sizes, np.cumsum([0] + sizes[:-1]), self._hops.stat_row[idx],
                np.array([v.sysid for v in order], np.int64), [v.spec.radio_module for v in order],
                np.array([v.channel for v in order], np.int64))
        return self._layout

    def summary(self) -> dict:
        superseded = self._hops.table.superseded[self._hops.stat_row].tolist()
        return {str(v.sysid): {
            "group": v.group, "state": v.state, "setpoints": int(self._setpoints[v.index]),
            "max_setpoint_gap_s": round(float(self._max_setpoint_gap[v.index]), 4), "telemetry_frames": v.tm.frames,
            "telemetry_lost": v.tm.lost, "mocap_used": v.mocap_used,
            "setpoints_superseded": superseded[v.index]} for v in self.vehicles}
