"""Dispatch: one request line in, its reply out, and the node command it becomes.

The command server's half that knows the flight (``bridge/operator/server.py`` wires it to
the transport, ``bridge/operator/transport.py``).  A request is parsed and checked against
the schema (``bridge/operator/schema.py``), the flight's vehicles, groups and room; a node
command then against the vehicles' phases (``bridge/phases.py``, the table the nodes use:
the reply lists the targeted vehicles it does not apply to), a trajectory's start, a
shutdown under way and the other vehicles' references (``bridge/operator/deconfliction.py``).
Everything of the flight is read through the :class:`~microswarm.bridge.operator.seam.Flight`
given at construction.

In real time a long line or a plan is prepared off the loop (``bridge/operator/jobs.py``)
against a snapshot of the flight and finished in a later poll (the start check, the shutdown
check, the command handed to the nodes, the reply and the audit entry).  In virtual time the
loop may wait, so every request is served at once and a flight stays deterministic.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from microswarm.bridge.commands import FollowTrajectory
from microswarm.bridge.operator.audit import Audit
from microswarm.bridge.operator.deconfliction import Deconfliction
from microswarm.bridge.operator.jobs import JOB_DEADLINE, Job, JobQueue
from microswarm.bridge.operator.schema import (START_TOLERANCE, CommandError, fmt_vec, parse_line, plan_command,
                                               targeted_vehicles, validate_request)
from microswarm.bridge.operator.seam import Flight
from microswarm.bridge.phases import Phase, Trigger, applies
from microswarm.config import SAFETY_DISTANCE

ARM_MEMORY = 1.0             # [s] an arm let through counts as arming this long while statuses still say disarmed
HEAVY_LINE = 64 << 10        # [bytes] a longer request line is parsed and checked off the loop (real time)
# Refused once a shutdown was requested: nothing may start a new flight phase.
REFUSED_WHILE_SHUTTING_DOWN = ("arm", "takeoff", "goto", "hold", "trajectory", "plan")


@dataclasses.dataclass(frozen=True)
class ServerSettings:
    """What the server checks requests against, fixed for a flight.

    room_min, room_max: the room's corners, world ENU [m]: a position outside is refused
    (None: only finiteness is checked).  separation: [m] the airframe's tip-to-tip span: a
    plan whose vehicles come closer (in x and in y at once) is refused, whatever its file
    says of its own check.  takeoff_time, land_time [s] and hover_height [m]: the flight's
    defaults for a command that leaves them out, for the deconfliction's prediction of the
    reference the node will fly (None: its own defaults)."""
    room_min: tuple[float, float, float] | None = None
    room_max: tuple[float, float, float] | None = None
    separation: float | None = None
    takeoff_time: float | None = None
    land_time: float | None = None
    hover_height: float | None = None

    @classmethod
    def of(cls, cfg, airframe) -> "ServerSettings":
        """The settings of a flight's configuration (microswarm.config.Config) and airframe."""
        fl = cfg["flight"]
        return cls(room_min=tuple(cfg["room"]["min"]), room_max=tuple(cfg["room"]["max"]),
                   separation=airframe.tip_to_tip, takeoff_time=fl["takeoff_time"], land_time=fl["land_time"],
                   hover_height=cfg["layout"]["hover_height"])

    @property
    def room(self) -> tuple:
        return (self.room_min, self.room_max)


def _command_of(req, vehicles: set, layout: dict, room: tuple, separation: float | None):
    """The node command of a validated request: a plan loaded and checked, else the
    request's own (None for one the server answers itself)."""
    if req.kind == "plan":
        return plan_command(req.args["path"], req.args["target"], vehicles=vehicles, groups_of=layout,
                            room_min=room[0], room_max=room[1], separation=separation)
    return req.command


def _prepare(obj, line: bytes, vehicles: set, layout: dict, room: tuple, separation: float | None):
    """On the job queue's thread: parse the line (unless ``obj`` is given), check it against
    the flight's vehicles, groups and room, and load and check a plan.  Returns (obj, request,
    node command or None, the exception that refused it or None)."""
    req = None
    try:
        if obj is None:
            obj = parse_line(line)
        req = validate_request(obj, room[0], room[1], vehicles=vehicles, groups=layout)
        return obj, req, _command_of(req, vehicles, layout, room, separation), None
    except Exception as e:       # answered in the loop, as an error raised there would be
        return obj, req, None, e


class Dispatcher:
    """Turns request lines into replies and node commands, for one flight.

    ``handle`` answers a line (or starts its preparation off the loop); the node commands of
    the lines handled since are taken with ``take_commands``.  Never raises: an error in a
    request is its reply (a CommandError is a refusal; anything else an internal error,
    counted, so that the control loop goes on)."""

    def __init__(self, flight: Flight, settings: ServerSettings = ServerSettings()):
        self.flight, self.settings = flight, settings
        self.deconfliction = Deconfliction(SAFETY_DISTANCE, settings.room_min, settings.room_max,
                                           defaults={k: v for k, v in (("takeoff_time", settings.takeoff_time),
                                                                       ("land_time", settings.land_time))
                                                     if v is not None},
                                           hover_height=settings.hover_height)   # eq. 15 against the others
        self.audit = Audit(flight)
        self.jobs = JobQueue()
        self.shutdown_requested = False
        self.requests = 0            # answered, ok or not
        self.refused = 0
        self.internal_errors = 0     # bugs caught so that the control loop goes on
        self.last_internal_error: str | None = None
        self._commands: list = []                          # node commands of this poll, in order
        self._arms: dict[int, float] = {}                  # sysid -> monotonic time its arm went to the nodes
        self._layout: dict[str, list[int]] | None = None

    @property
    def jobs_done(self) -> int:
        """Requests prepared off the loop and answered."""
        return self.jobs.done

    def take_commands(self) -> list:
        """The node commands of the requests handled since the last call, in the order they came."""
        out, self._commands = self._commands, []
        return out

    def close(self) -> None:
        self.jobs.close()

    def internal_error(self, e: Exception) -> None:
        """Count a bug caught outside a request (the poll's own), so that the control loop goes on."""
        self.internal_errors += 1
        self.last_internal_error = f"{type(e).__name__}: {e}"

    # --- one request ----------------------------------------------------------------------
    def handle(self, line: bytes, peer: str = "?", finish: Callable[[dict], None] | None = None,
               strict: bool = False) -> dict | Job:
        """One request line -> its reply; a node command goes to :meth:`take_commands`.
        Every request but the read-only ones (status, ping) goes into the flight's events with
        its peer and its result.  With ``finish`` and in real time, a long line or a plan is
        prepared off the loop: its Job is returned, and ``finish(reply)`` is called by a later
        :meth:`finish_jobs`.  ``strict``: a node command that applies to none of its vehicles
        is refused (a ground station's ACK must say what the flight did)."""
        self.requests += 1
        obj = None
        defer = finish is not None and not self.flight.virtual
        try:
            if defer and len(line) > HEAVY_LINE:
                return self._start_job(None, line, finish, peer)
            obj = parse_line(line)
            if defer and obj.get("cmd") == "plan":
                return self._start_job(obj, line, finish, peer)
            reply = self._execute(obj, strict)
        except Exception as e:
            reply = self._refusal(e)
        return self._answered(peer, obj, reply)

    def _refusal(self, e: Exception) -> dict:
        if isinstance(e, CommandError):
            self.refused += 1
            return {"ok": False, "error": str(e)}
        # a bug must not stop the flight: say so to the client and count it
        self.internal_error(e)
        return {"ok": False, "error": f"internal error in the daemon: {self.last_internal_error}"}

    def _answered(self, peer: str, obj, reply: dict) -> dict:
        """The reply with the request's id, and its audit entry."""
        rid = obj.get("id") if isinstance(obj, dict) else None
        if isinstance(rid, (str, int, float)):
            reply["id"] = rid
        self.audit.entry(peer, obj.get("cmd") if isinstance(obj, dict) else None, reply)
        return reply

    # --- requests prepared off the loop -------------------------------------------------
    def _start_job(self, obj, line: bytes, finish, peer: str) -> Job:
        """Prepare a request on the job queue's thread against a snapshot of the flight."""
        states = self.flight.states()
        return self.jobs.start(_prepare, obj, line, set(states), self._groups(), self.settings.room,
                               self.settings.separation, finish=finish, peer=peer, obj=obj)

    def abandon(self, job: Job, why: str) -> None:
        """Answer a pending request with a refusal now (its preparation's result is dropped)."""
        self.jobs.cancel(job)
        self.refused += 1
        job.finish(self._answered(job.peer, job.obj, {"ok": False, "error": why}))

    def finish_jobs(self) -> None:
        """Answer the requests whose preparation ended (or ran out of time), in this poll."""
        for job in self.jobs.overdue():
            self.abandon(job, f"refused: not read and checked within {JOB_DEADLINE:g} s")
        for job in self.jobs.take_ready():
            obj = job.obj
            try:
                obj, req, cmd, error = job.future.result()
                if error is not None:
                    raise error
                # a long line that is not a node command (status, ...) is served here as usual
                reply = self._node_command(req, cmd) if cmd is not None else self._execute(obj)
            except Exception as e:
                reply = self._refusal(e)
            job.finish(self._answered(job.peer, obj, reply))

    # --- what each request does ---------------------------------------------------------
    def _execute(self, obj: dict, strict: bool = False) -> dict:
        states = dict(self.flight.states())
        layout = self._groups()
        req = validate_request(obj, self.settings.room_min, self.settings.room_max, vehicles=set(states),
                               groups=layout)
        if req.kind == "ping":
            return {"ok": True, "cmd": "ping", "t": self.flight.time()}
        if req.kind == "status":
            st = self.flight.status().as_dict()
            events = st.get("events", [])
            st.setdefault("events_total", len(events))
            st["events"] = events[len(events) - req.args["events"]:] if req.args["events"] else []
            st["shutdown_requested"] = self.shutdown_requested
            return {"ok": True, "cmd": "status", "status": st}
        if req.kind == "shutdown":
            if not self.flight.request_shutdown():
                raise CommandError("shutdown: this flight has no scenario that ends on request; "
                                   "land the vehicles and stop the daemon")
            self.shutdown_requested = True
            return {"ok": True, "cmd": "shutdown", "ending": "landing every vehicle, then the flight ends"}
        if req.kind == "readmit":
            back = self.flight.readmit(req.args["groups"])
            if not back:
                raise CommandError(f"readmit: none of {', '.join(req.args['groups'])} was lost by a worker on "
                                   "another host in this flight")
            return {"ok": True, "cmd": "readmit", "groups": back}
        cmd = _command_of(req, set(states), layout, self.settings.room, self.settings.separation)
        return self._node_command(req, cmd, states, strict)

    def _node_command(self, req, cmd, states: dict | None = None, strict: bool = False) -> dict:
        """The checks that need the flight as it is now (``states``: the vehicles' phases read
        in this poll, if the caller has them), then the command to the nodes."""
        if self.shutdown_requested and req.kind in REFUSED_WHILE_SHUTTING_DOWN:
            raise CommandError(f"{req.kind}: refused, the flight is shutting down (land, disarm and estop "
                               "are still accepted)")
        states = self._with_arms(dict(self.flight.states()) if states is None else states)
        layout = self._groups()
        if isinstance(cmd, FollowTrajectory):
            self._check_start(cmd, states, layout)
        targeted = targeted_vehicles(cmd.target, sorted(states), set(states), layout)
        ignored = {str(s): states[s] for s in targeted if not applies(states[s], cmd.kind)}
        if cmd.kind == Trigger.ARM:
            now = time.monotonic()
            self._arms.update({s: now for s in targeted if str(s) not in ignored})
        if strict and targeted and len(ignored) == len(targeted):
            raise CommandError(f"{req.kind} does not apply to vehicle{'s' if len(ignored) > 1 else ''} "
                               f"{', '.join(f'{k} ({v})' for k, v in ignored.items())}")
        forced = self.deconfliction.check_command(req, cmd, self.flight, states, targeted)
        self._commands.append(cmd)
        reply = {"ok": True, "cmd": req.kind, "vehicles": targeted}
        if ignored:
            reply["ignored"] = ignored
        if forced:
            reply["forced"] = forced
        return reply

    def _with_arms(self, states: dict) -> dict:
        """The phases, with a vehicle whose arm this server let through in the last ARM_MEMORY
        seconds taken as arming while its status still says disarmed (a worker's status is up
        to 0.2 s old: a take-off sent right after the arm's ACK was refused as "disarmed")."""
        now = time.monotonic()
        for s, t in list(self._arms.items()):
            if now - t > ARM_MEMORY or states.get(s) not in (Phase.DISARMED, None):
                del self._arms[s]
            elif states.get(s) == Phase.DISARMED:
                states[s] = Phase.ARMING
        return states

    def _groups(self) -> dict[str, list[int]]:
        """{group: [sysid, ...]} of the flight, read once (the layout does not change)."""
        if self._layout is None:
            self._layout = self.flight.layout()
        return self._layout

    def _check_start(self, cmd: FollowTrajectory, states, layout) -> None:
        """Refuse a trajectory that starts far from a flying vehicle (a reference jump)."""
        if not cmd.relative:
            return
        pos = {v.sysid: v.pos for v in self.flight.status().vehicles}
        for s in targeted_vehicles(cmd.target, sorted(states), set(states), layout):
            if not applies(states[s], Trigger.TRAJECTORY) or pos.get(s) is None:
                continue
            tr = cmd.for_vehicle(s)
            if tr is None:
                continue
            start = np.asarray(tr.sample(tr.t_start).pos)
            gap = float(np.linalg.norm(start - np.asarray(pos[s])))
            if gap > START_TOLERANCE:
                raise CommandError(f"{cmd.kind}: vehicle {s} is {gap:.2f} m from the trajectory's start "
                                   f"{fmt_vec(start)} (at most {START_TOLERANCE} m); goto the start first")
