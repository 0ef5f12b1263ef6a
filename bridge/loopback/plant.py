"""Loopback plant: rigid-body dynamics of n micro quadrotors, one numpy pass per step.

The model is that of Kushleyev et al. 2013, sect. 4, for every vehicle at once
(arrays shaped ``(n, ...)``, no Python loop over vehicles):

- rotor lift and reaction moment, eq. 1, summed into thrust and body moments by the
  allocation matrix of eq. 2 (``Airframe.allocation_matrix``, derived there only);
- translation, eq. 3, in world ENU; rotation, eq. 4, in body FLU with the
  gyroscopic term ``-w x I w``; attitude is the full rotation matrix R
  (body-to-world), integrated with the exponential map (Rodrigues).

This file holds the rigid body, the motors and the floor (:meth:`Plant.step`); the effects
beyond eq. 1-4 are modules beside it, each with its state and its published closed forms:
``air.py`` (the room's air disturbance), ``aero.py`` (ground and ceiling effect, thrust
against the rotor's inflow), ``wakes.py`` (the vehicles' downwash on each other) and
``battery.py`` (the packs' sag).  Their public names are re-exported here.

Departures from the paper, each a deliberate addition for simulation:

- first-order motor lag (paper sect. 4.1 neglects it: tau < 10 ms), solved exactly
  over a step with a held command (``exp(-dt/tau)``); rotor speeds in [0, w_max];
- linear translational drag ``-c_d v`` (airframe ``drag_coefficient``, still air);
- a stochastic air disturbance (:class:`Disturbance`), on by default;
- a floor at z = 0 (:meth:`Plant.step` documents the contact model);
- ground effect, eq. 9, per rotor, behind a flag (off by default, as the paper
  keeps 0.5 m from horizontal surfaces for its experiments);
- and, each behind its own switch (off by default; docs/physics.md has the models,
  sources and constants): the ceiling effect (Fig. 8), thrust against the rotor's
  inflow at climb and descent speeds (eq. 7-8, Fig. 7), the downwash of each vehicle
  on the others, the battery's voltage sag over a flight, and rotor drag (paper 4.3.1,
  the linear model of Faessler et al. 2018, :func:`rotor_drag_force`).

Not modelled: blade flapping's moments, the rotors' own
gyroscopic moment, walls, the interaction of one vehicle's rotors with each other.

Integration per step of length dt (any dt; 1/600 s in use): motor lag first, then
forces from the new rotor speeds held over the step; position by
``p += v dt + a dt^2 / 2`` (exact for constant acceleration), angular rate by
the explicit midpoint rule (RK2), attitude by ``R <- R exp([(w_old + w_new) dt / 2]x)`` (exact for a
rotation about a fixed axis under constant angular acceleration).
"""
from __future__ import annotations

import math

import numpy as np

from microswarm.airframe import GRAVITY, Airframe
from microswarm.rotations import exp_so3, rot_to_quat

# the effects beside the step, imported relatively so that tools/bench/plant_speed.py --against
# can load another checkout's plant with its own modules
from .aero import (_inflow_root, ceiling_effect_factor, ground_effect_factor,  # noqa: F401
                   induced_velocity_ratio, rotor_drag_force, rotor_lift, rotor_thrust)
from .air import DEFAULT_DISTURBANCE, DISTURBANCE_PERIOD, Disturbance, RoomAir, hover_std  # noqa: F401
from .battery import Pack, battery_terminal_voltage, electrical_power, lipo_open_circuit_voltage  # noqa: F401
from .wakes import (JET_LATERAL_TURBULENCE, JET_SPREAD_RATE, JET_TURBULENCE,  # noqa: F401
                    JET_TURBULENCE_WIDTH, JET_WIDTH_RATE, REFERENCE_ROOM_VOLUME, WAKE_CORRELATION_TIME,
                    TRAIL_NODE_AGES, WAKE_ROTOR_CORRELATION, Wakes, induced_power, puff_travel,
                    trail_velocity, wake_velocity)

GROUND_DAMPING_TIME = 0.02   # [s] time constant with which the floor stops sliding and turning
REORTHONORMALISE_EVERY = 64  # steps between Newton re-orthonormalisations of R
_CYCLIC = np.array([1, 2, 0, 2, 0, 1])  # w[_CYCLIC] = (w_y, w_z, w_x, w_z, w_x, w_y)


class Plant:
    """n quadrotors of one airframe, stepped together.

    Public state (float64; updated in place by each step, so references stay live;
    write them in place between steps, or place vehicles with :meth:`set_pose`):
    ``pos (n,3)`` [m] and ``vel (n,3)`` [m/s] world ENU,
    ``R (n,3,3)`` body-to-world, ``omega (n,3)`` body FLU [rad/s],
    ``rotor_speed (n,4)`` [rad/s] rotors 1..4 of eq. 2, ``t`` [s] time stepped so far.
    Every vehicle starts at rest on the floor at the origin, level, rotors stopped.

    ``rng`` drives the air disturbance and the wake turbulence only, so a plant is
    deterministic under a seed; ``disturbance=None`` turns the disturbance off.  Every
    further effect is off by default (docs/physics.md):

    - ``ground_effect``: eq. 9 per rotor;
    - ``ceiling_height`` [m] (world z of the room's top, None: no ceiling): the ceiling
      effect (:func:`ceiling_effect_factor`) per rotor;
    - ``inflow``: each rotor's thrust from eq. 7-8 (:func:`rotor_thrust`) at its climb speed
      relative to the air, instead of eq. 1's k_F w^2;
    - ``downwash``: the vehicles' flows (:func:`wake_velocity`: their wakes below, the air
      their wakes entrain beside, the air their rotors draw from above) act on the other
      vehicles through their rotors' inflow (eq. 7-8) and drag, with the wakes' turbulent
      fluctuation along and across them; and
      the wakes' power, recirculating in a room of ``room_volume`` [m^3], raises the room's
      air disturbance for every vehicle (see ``recirculation``);
    - ``battery``: each vehicle's 2S Li-Po discharges; the delivered rotor speed for a
      command scales with the pack voltage (``battery_soc``, ``battery_voltage``,
      ``battery_current`` (n,) are its state; ``battery_charge`` the initial state of charge);
    - ``rotor_drag``: a force in each rotor's plane against the vehicle's velocity relative to
      the air, proportional to the rotor speeds (:func:`rotor_drag_force`);
    - ``wake_trail`` (with ``downwash``): each wake trails along its vehicle's path, puffs
      released at its past positions sinking and spreading with age (:func:`trail_velocity`).

    The effects' state is in ``air`` (:class:`RoomAir`), ``wakes`` (:class:`Wakes`) and
    ``pack`` (:class:`Pack`); the properties below read it.
    """

    def __init__(self, airframe: Airframe, n: int, rng: np.random.Generator,
                 ground_effect: bool = False,
                 disturbance: Disturbance | None = DEFAULT_DISTURBANCE, *,
                 ceiling_height: float | None = None, inflow: bool = False,
                 downwash: bool = False, room_volume: float = REFERENCE_ROOM_VOLUME,
                 battery: bool = False, battery_charge: float = 1.0, rotor_drag: bool = False,
                 wake_trail: bool = False):
        self.airframe, self.n, self.rng = airframe, int(n), rng
        self.rotor_drag = bool(rotor_drag)
        self.ground_effect, self.disturbance = ground_effect, disturbance
        self.ceiling_height, self.inflow, self.downwash = ceiling_height, bool(inflow), bool(downwash)
        self.battery, self.room_volume = bool(battery), float(room_volume)
        self.pos = np.zeros((n, 3))
        self.vel = np.zeros((n, 3))
        self.R = np.tile(np.eye(3), (n, 1, 1))
        self.omega = np.zeros((n, 3))
        self.rotor_speed = np.zeros((n, 4))
        self.t = 0.0
        self._steps = 0
        # constants of eq. 2-4
        self._m = airframe.mass
        self._a_t = np.ascontiguousarray(airframe.allocation_matrix.T)  # (4 rotors, 4 inputs)
        self._inertia = np.array(airframe.inertia)  # principal axes along b_i (paper 4.1)
        self._inertia_inv = 1.0 / self._inertia
        ix, iy, iz = airframe.inertia
        self._gyro_k = np.array([iz - iy, ix - iz, iy - ix])  # (w x I w)_i = k_i w_{i+1} w_{i+2}
        self._rotor_xy = airframe.rotor_positions.T.copy()  # (2, 4)
        # the force the body feels besides gravity, world [N]; kept for specific_force_body
        self._f_body_world = np.zeros((n, 3))
        self._f_body_world[:, 2] = self._m * GRAVITY  # at rest on the floor
        self._decay_cache: dict[float, tuple] = {}
        self._rnew = np.empty((n, 3, 3))
        if wake_trail and not downwash:
            raise ValueError("wake_trail needs downwash")
        self.wakes = Wakes(airframe, n, rng, room_volume, trail=wake_trail)
        self.pack = Pack(airframe, n, battery_charge)
        self.air = RoomAir(disturbance, n, rng)
        # thrust of each rotor [N] of the last step (eq. 1, or eq. 7-8 with inflow)
        self.thrust_per_rotor = np.zeros((n, 4))
        self._vh = np.zeros((n, 4))            # v_h of the last inflow solve, its warm start
        self._lift_modified = ground_effect or ceiling_height is not None or self.inflow or self.downwash

    # --- the effects' state -------------------------------------------------------------
    @property
    def air_velocity(self) -> np.ndarray:
        """(n, 3) the wakes' mean air velocity at each vehicle, world [m/s] (zero without downwash)."""
        return self.wakes.air_velocity

    @property
    def wake_rms(self) -> np.ndarray:
        """(n,) the wakes' axial turbulence rms at each vehicle [m/s]."""
        return self.wakes.wake_rms

    @property
    def wake_lateral_rms(self) -> np.ndarray:
        """(n,) the wakes' turbulence rms across them at each vehicle [m/s]."""
        return self.wakes.wake_lateral_rms

    @property
    def recirculation(self) -> float:
        """The factor (>= 1) of the wakes' recirculation on the room disturbance's std."""
        return self.wakes.recirculation

    @property
    def battery_soc(self) -> np.ndarray:
        """(n,) the packs' state of charge (0..1)."""
        return self.pack.soc

    @property
    def battery_voltage(self) -> np.ndarray:
        """(n,) the packs' terminal voltage [V]."""
        return self.pack.voltage

    @property
    def battery_current(self) -> np.ndarray:
        """(n,) the packs' current [A]."""
        return self.pack.current


    # --- placement ----------------------------------------------------------------
    def set_pose(self, index, pos, R=None) -> None:
        """Place vehicles ``index`` (int, slice, index array or boolean mask) at rest.

        ``pos`` (3,) or (k, 3) world ENU [m], z >= 0; ``R`` (3, 3) or (k, 3, 3)
        body-to-world (default level).  Velocity and body rates are zeroed; the
        rotors keep their speed.
        """
        pos = np.asarray(pos, dtype=float)
        if np.any(pos[..., 2] < 0.0):
            raise ValueError("set_pose: z below the floor")
        self.pos[index] = pos
        self.R[index] = np.eye(3) if R is None else np.asarray(R, dtype=float)
        self.vel[index] = 0.0
        self.omega[index] = 0.0

    # --- step -----------------------------------------------------------------------
    def _decays(self, dt: float) -> tuple[float, float, np.ndarray]:
        """exp(-dt/tau) of the motor lag and of the floor, and I^-1 dt (cached per dt)."""
        d = self._decay_cache.get(dt)
        if d is None:
            d = (math.exp(-dt / self.airframe.motor_time_constant),
                 math.exp(-dt / GROUND_DAMPING_TIME), self._inertia_inv * dt)
            self._decay_cache[dt] = d
        return d

    def step(self, rotor_cmd: np.ndarray, dt: float) -> None:
        """Advance every vehicle by dt [s] with rotor speed commands (n, 4) [rad/s].

        Commands are clipped to [0, rotor_speed_max] and held over the step;
        non-finite commands raise ValueError (a firmware bug, not a motor input).

        Floor contact (z = 0 is the floor, ``pos`` the centre of mass): a vehicle on
        the floor whose forces besides gravity do not lift it (F_z <= m g: thrust
        below weight) is held by the floor: the normal force and static friction
        cancel every other force and moment, so a vehicle at rest stays exactly at
        rest, and its velocity and body rates decay with GROUND_DAMPING_TIME (a
        landing vehicle stops sliding and turning).  A vehicle that reaches the floor
        during a step is put on it and its velocity into the floor is removed (an
        inelastic touch-down, no bounce).  A tilted vehicle keeps its tilt on the
        floor (no landing-gear model).
        """
        cmd = np.asarray(rotor_cmd, dtype=float)
        if not math.isfinite(cmd.sum()):  # a NaN or inf anywhere makes the sum non-finite
            raise ValueError("rotor command not finite")
        af, m = self.airframe, self._m
        lag, d_ground, inertia_inv_dt = self._decays(dt)
        # first-order motor lag, exact for a held command: w <- c + (w - c) e^{-dt/tau}
        cmd = np.minimum(np.maximum(cmd, 0.0), af.rotor_speed_max)
        if self.battery:  # the motors' speed for a command scales with the pack voltage
            cmd = cmd * (self.battery_voltage / af.motor_reference_voltage)[:, None]
        w = self.rotor_speed
        w -= cmd
        w *= lag
        w += cmd
        # eq. 1-2: [u1, u2, u3, u4] = A w^2 (ground effect, eq. 9, scales the lift F_i)
        w2 = w * w
        u = w2 @ self._a_t
        if self.downwash:
            self.wakes.advance(dt, self.pos, self.R, self.thrust_per_rotor)
        if self._lift_modified:
            lift = self._rotor_lift(w, w2)              # (n, 4) [N]
            u[:, :3] = (lift * (1.0 / af.k_f)) @ self._a_t[:, :3]
        else:
            lift = w2 * af.k_f
        self.thrust_per_rotor = lift
        if self.battery:
            self.pack.discharge(w, dt)
        # air disturbance: OU advanced exactly over the time since its last update
        dist = self.air.advance(dt, self.wakes.recirculation)
        # forces besides gravity, world [N]: eq. 3 thrust u1 b3, drag, disturbance
        f = u[:, 0:1] * self.R[:, :, 2]
        if self.downwash:  # drag against the air's velocity, not the vehicle's
            v_air = self.vel - self.wakes.air_velocity - self.wakes.gust
            f -= af.drag_coefficient * v_air
        else:
            v_air = self.vel
            f -= af.drag_coefficient * self.vel
        if self.rotor_drag:  # in the rotor plane, against the air through it
            f += rotor_drag_force(af.rotor_drag_coefficient, w, self.R[:, :, 2], v_air)
        f += dist[:, :3]
        torque = u[:, 1:] + dist[:, 3:]
        # floor: held vehicles get a contact force cancelling everything but gravity
        on_floor = self.pos[:, 2].min() <= 0.0
        held = (self.pos[:, 2] <= 0.0) & (f[:, 2] <= m * GRAVITY) if on_floor else None
        if on_floor and held.any():
            f[held] = (0.0, 0.0, m * GRAVITY)
            torque[held] = 0.0
            self.vel[held] *= d_ground
            self.omega[held] *= d_ground
        self._f_body_world = f
        acc = f * (1.0 / m)
        acc[:, 2] -= GRAVITY
        # eq. 4: w' = I^-1 (u - w x I w); for diagonal I, (w x I w)_x = (I_z - I_y) w_y w_z, ...
        # Explicit midpoint (RK2): forward Euler would pump energy into a tumble (the
        # gyroscopic term rotates w; Euler's amplification sqrt(1 + (l dt)^2) per step
        # doubles |w| within 10^4 steps of a 20 rad/s tumble), RK2's 1 + (l dt)^4 / 8 does not.
        om = self.omega
        gk = self._gyro_k
        oc = om[:, _CYCLIC]
        w_mid = torque - gk * oc[:, :3] * oc[:, 3:]
        w_mid *= 0.5 * inertia_inv_dt
        w_mid += om
        oc = w_mid[:, _CYCLIC]
        domega = torque
        domega -= gk * oc[:, :3] * oc[:, 3:]
        domega *= inertia_inv_dt
        # attitude: R <- R exp([(w_old + w_new) dt / 2]x)
        phi = om + 0.5 * domega
        phi *= dt
        om += domega
        np.matmul(self.R, exp_so3(phi), out=self._rnew)
        self.R[...] = self._rnew  # in place: arrays handed out stay live
        self._steps += 1
        if self._steps % REORTHONORMALISE_EVERY == 0:
            # one Newton step towards the polar factor: R <- R (3 I - R^T R) / 2
            rtr = np.matmul(self.R.transpose(0, 2, 1), self.R)
            self.R[...] = 1.5 * self.R - 0.5 * np.matmul(self.R, rtr)
        # translation, exact for the held acceleration
        dp = acc * (0.5 * dt)
        dp += self.vel
        dp *= dt
        self.pos += dp
        acc *= dt
        self.vel += acc
        if self.pos[:, 2].min() < 0.0:  # touch-down: onto the floor, no velocity into it
            below = self.pos[:, 2] < 0.0
            self.pos[below, 2] = 0.0
            self.vel[below, 2] = np.maximum(self.vel[below, 2], 0.0)
        self.t += dt

    # --- the effects beyond eq. 1-4 -----------------------------------------------------
    def _rotor_lift(self, w: np.ndarray, w2: np.ndarray) -> np.ndarray:
        """Lift of each rotor (n, 4) [N]: k_F w^2 (eq. 1) or eq. 7-8 at the air's speed
        through the rotor (:func:`rotor_lift`), times the ground and ceiling factors."""
        axial = None
        if self.inflow or self.downwash:
            axial = np.zeros((self.n, 4))
            if self.inflow:   # the vehicle's own velocity along b3
                axial += np.einsum("nc,nc->n", self.vel, self.R[:, :, 2])[:, None]
            if self.downwash:  # the air's: mean wake and its fluctuation, along -b3
                axial -= np.einsum("nc,nc->n", self.wakes.air_velocity, self.R[:, :, 2])[:, None]
                axial += self.wakes.turb
        lift, self._vh = rotor_lift(self.airframe, w, w2, self.pos, self.R, axial, self._vh,
                                    ground_effect=self.ground_effect, ceiling_height=self.ceiling_height,
                                    rotor_xy=self._rotor_xy)
        return lift

    # --- outputs --------------------------------------------------------------------
    def specific_force_body(self) -> np.ndarray:
        """(n, 3) body FLU [m/s^2]: what an ideal accelerometer at the centre of mass reads.

        (thrust + drag + contact + disturbance force) / m of the last step, rotated into
        the body: (0, 0, g) for a level vehicle at rest on the floor or in hover.
        """
        return np.einsum("nji,nj->ni", self.R, self._f_body_world) * (1.0 / self._m)

    def quat(self) -> np.ndarray:
        """(n, 4) attitude quaternions [w, x, y, z], body-to-world, w >= 0."""
        return rot_to_quat(self.R)
