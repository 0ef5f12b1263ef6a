"""The reference an operator's command gives one vehicle (``GroupNode.command``): pure.

Where the vehicle is meant to be now (``here``: its reference's position, its pose before it
has one) and the command give its next reference; a goto's goal must be in the flight box
(inside the room, at least MIN_FLIGHT_HEIGHT above its floor), else the command is refused
for that vehicle.  The phases the commands move are the supervision's
(``bridge/supervision/rules.py``).
"""
from __future__ import annotations

import numpy as np

from microswarm.bridge.commands import MIN_FLIGHT_HEIGHT, FollowTrajectory, GoTo, Hold, Land, TakeOff
from microswarm.bridge.control import reference as ref_mod


def in_flight_box(p, room_min, room_max) -> bool:
    """Inside the room, and at least MIN_FLIGHT_HEIGHT above its floor: the room is a box
    with a floor (a goto 5 m down flew a vehicle into the floor, where it stayed "flying")."""
    lo, hi = np.asarray(room_min, float), np.asarray(room_max, float)
    return bool(np.all(np.isfinite(p)) and np.all(p[:2] >= lo[:2]) and np.all(p[:2] <= hi[:2])
                and lo[2] + MIN_FLIGHT_HEIGHT <= p[2] <= hi[2])


def goal(cmd: GoTo, here) -> np.ndarray:
    """A goto's goal [m]: its position, or here plus its offset."""
    return here + np.asarray(cmd.offset, float) if cmd.offset is not None else np.asarray(cmd.position, float)


def steered(cmd, sysid: int, here, t: float, land_time: float):
    """The reference of a land, goto (its goal checked by the caller), hold or trajectory for
    vehicle ``sysid`` at flight time t; None: the command has nothing for it."""
    if isinstance(cmd, Land):
        return ref_mod.land(here, t, duration=land_time if cmd.duration is None else cmd.duration)
    if isinstance(cmd, GoTo):
        g = goal(cmd, here)
        return ref_mod.step(here, g, t) if cmd.duration <= 0 else ref_mod.smooth_move(here, g, t, cmd.duration)
    if isinstance(cmd, Hold):
        return ref_mod.hold(here, t0=t)
    if isinstance(cmd, FollowTrajectory):
        traj = cmd.for_vehicle(sysid)
        if traj is None:
            return None
        # one shift for the whole team, so time-separated paths (eq. 11) keep their offsets
        return traj.shifted(t - cmd.t_start) if cmd.relative else traj
    return None


def take_off(cmd: TakeOff, pos, t0: float, hover_height: float, takeoff_time: float):
    """A take-off from the floor under ``pos`` (its height, at most 0) to the command's height
    (else the hover height), starting at t0."""
    h = hover_height if cmd.height is None else cmd.height
    dur = takeoff_time if cmd.duration is None else cmd.duration
    return ref_mod.take_off(np.array([pos[0], pos[1], min(pos[2], 0.0)]), h, t0, duration=dur)
