"""Loopback plant: rigid-body dynamics of n micro quadrotors, one numpy pass per step.

The model is that of Kushleyev et al. 2013, sect. 4, for every vehicle at once
(arrays shaped ``(n, ...)``, no Python loop over vehicles):

- rotor lift and reaction moment, eq. 1, summed into thrust and body moments by the
  allocation matrix of eq. 2 (``Airframe.allocation_matrix``, derived there only);
- translation, eq. 3, in world ENU; rotation, eq. 4, in body FLU with the
  gyroscopic term ``-w x I w``; attitude is the full rotation matrix R
  (body-to-world), integrated with the exponential map (Rodrigues).

Departures from the paper, each a deliberate addition for simulation:

- first-order motor lag (paper sect. 4.1 neglects it: tau < 10 ms), solved exactly
  over a step with a held command (``exp(-dt/tau)``); rotor speeds in [0, w_max];
- linear translational drag ``-c_d v`` (airframe ``drag_coefficient``, still air);
- a stochastic air disturbance (:class:`Disturbance`), on by default;
- a floor at z = 0 (:meth:`Plant.step` documents the contact model);
- ground effect, eq. 9, per rotor, behind a flag (off by default, as the paper
  keeps 0.5 m from horizontal surfaces for its experiments).

Not modelled: blade flapping and rotor drag (paper 4.3.1), the rotors' own
gyroscopic moment, ceiling effect, battery sag.

Integration per step of length dt (any dt; 1/600 s in use): motor lag first, then
forces from the new rotor speeds held over the step; position by
``p += v dt + a dt^2 / 2`` (exact for constant acceleration), angular rate by
the explicit midpoint rule (RK2), attitude by ``R <- R exp([(w_old + w_new) dt / 2]x)`` (exact for a
rotation about a fixed axis under constant angular acceleration).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from microswarm.airframe import GRAVITY, Airframe
from microswarm.rotations import exp_so3, rot_to_quat

GROUND_DAMPING_TIME = 0.02   # [s] time constant with which the floor stops sliding and turning
REORTHONORMALISE_EVERY = 64  # steps between Newton re-orthonormalisations of R
_CYCLIC = np.array([1, 2, 0, 2, 0, 1])  # w[_CYCLIC] = (w_y, w_z, w_x, w_z, w_x, w_y)
DISTURBANCE_PERIOD = 0.01    # [s] the air disturbance is advanced (exactly) at 100 Hz, held between


@dataclasses.dataclass(frozen=True)
class Disturbance:
    """Room air currents: an Ornstein-Uhlenbeck force (world ENU) and torque (body FLU).

    Each component is a stationary OU process with standard deviation ``sigma`` and
    correlation time ``correlation_time``.  It is advanced exactly at 100 Hz
    (DISTURBANCE_PERIOD, i.e. every 6th step at 600 Hz) over the time T elapsed,
    ``x <- a x + sigma sqrt(1 - a^2) N(0, 1)`` with ``a = exp(-T / correlation_time)``,
    and held in between: its statistics do not depend on dt, the hold (10 ms) is far
    below the correlation time, and it spares 5 of 6 normal draws (the largest cost of
    a step for n = 100).

    How the defaults were chosen: they stand for the air of the paper's lab, so that
    a hovering vehicle under the default position controller shows errors of the
    order of the paper's hardware (Fig. 6a, sect. 4.2: hover std about 0.75 cm in
    x, y and 0.2 cm in z).  With the closed-loop position error modelled as a
    second-order system ``m (e'' + 2 zeta wn e' + wn^2 e) = F`` (eq. 5 with
    Kp = m wn^2, Kv = 2 m zeta wn) and the default gains of
    ``bridge/control/position.py`` (zeta = 0.95, wn = 7 rad/s in x, y and 9 rad/s
    in z), :func:`hover_std` gives 0.65 cm and 0.17 cm for the sigmas below with a
    0.5 s correlation time (slow, room-scale drafts; the x, y force std is 3.8 % of
    the weight): a little under the paper's figures, which also hold sensor and
    downwash effects that are modelled separately or not at all.  A 1-vehicle
    loopback hover measures 0.6-0.7 cm and 0.15-0.2 cm (tests/test_closed_loop.py).
    The torque, under the airframe's eq. 6 gains (the same formula with I for m,
    wn = sqrt(K_R / I), zeta = K_w / (2 sqrt(K_R I))), gives an attitude std of
    0.1 deg about every axis; its share of the x, y error is small beside the force.
    Re-run :func:`hover_std` when the default gains change.
    """

    force_sigma: tuple[float, float, float] = (0.028, 0.028, 0.012)  # [N] world x, y, z
    torque_sigma: tuple[float, float, float] = (1.75e-4, 1.75e-4, 5.6e-5)  # [N m] body b1, b2, b3
    correlation_time: float = 0.5  # [s]


DEFAULT_DISTURBANCE = Disturbance()


def hover_std(sigma: float, correlation_time: float, mass: float, wn: float,
              zeta: float = 0.9) -> float:
    """Std [m] of e in ``mass (e'' + 2 zeta wn e' + wn^2 e) = F``, F an OU force.

    ``sigma`` [N] and ``correlation_time`` [s] are those of :class:`Disturbance`;
    wn [rad/s] and zeta are the closed-loop position dynamics.  Solved exactly as the
    stationary covariance of the 3-state linear system (continuous Lyapunov equation).
    """
    from scipy.linalg import solve_continuous_lyapunov

    tc = correlation_time
    a = np.array([[0.0, 1.0, 0.0],
                  [-wn**2, -2.0 * zeta * wn, 1.0 / mass],
                  [0.0, 0.0, -1.0 / tc]])
    q = np.zeros((3, 3))
    q[2, 2] = 2.0 * sigma**2 / tc  # OU: dF = -F/tc dt + sigma sqrt(2/tc) dW
    p = solve_continuous_lyapunov(a, -q)
    return float(np.sqrt(p[0, 0]))


def ground_effect_factor(height: np.ndarray, prop_radius: float) -> np.ndarray:
    """Eq. 9: F / F_inf = 1 / (1 - (R / 4z)^2), z the rotor's height above the floor [m].

    The formula diverges at z = R/4 and is outside the range it was fitted on close
    to the floor (paper Fig. 8 starts at 3 cm), so the height is held at z >= R/2,
    where the factor is 4/3: finite and continuous down to z = 0 and below.
    """
    z = np.maximum(height, 0.5 * prop_radius)
    return 1.0 / (1.0 - (prop_radius / (4.0 * z)) ** 2)


class Plant:
    """n quadrotors of one airframe, stepped together.

    Public state (float64; updated in place by each step, so references stay live;
    write them in place between steps, or place vehicles with :meth:`set_pose`):
    ``pos (n,3)`` [m] and ``vel (n,3)`` [m/s] world ENU,
    ``R (n,3,3)`` body-to-world, ``omega (n,3)`` body FLU [rad/s],
    ``rotor_speed (n,4)`` [rad/s] rotors 1..4 of eq. 2, ``t`` [s] time stepped so far.
    Every vehicle starts at rest on the floor at the origin, level, rotors stopped.

    ``rng`` drives the air disturbance only, so a plant is deterministic under a
    seed; ``disturbance=None`` turns it off.  ``ground_effect`` enables eq. 9.
    """

    def __init__(self, airframe: Airframe, n: int, rng: np.random.Generator,
                 ground_effect: bool = False,
                 disturbance: Disturbance | None = DEFAULT_DISTURBANCE):
        self.airframe, self.n, self.rng = airframe, int(n), rng
        self.ground_effect, self.disturbance = ground_effect, disturbance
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
        self._dist_age = 0.0  # [s] since the disturbance was last advanced
        self._rnew = np.empty((n, 3, 3))
        if disturbance is not None:  # start in the stationary distribution
            self._dsig = np.concatenate([disturbance.force_sigma, disturbance.torque_sigma])
            self._dist = self._dsig * rng.standard_normal((n, 6))
        else:
            self._dist = np.zeros((n, 6))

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
        w = self.rotor_speed
        w -= cmd
        w *= lag
        w += cmd
        # eq. 1-2: [u1, u2, u3, u4] = A w^2 (ground effect, eq. 9, scales the lift F_i)
        w2 = w * w
        u = w2 @ self._a_t
        if self.ground_effect:
            h = self.pos[:, 2:3] + self.R[:, 2, :2] @ self._rotor_xy  # rotor heights (n, 4)
            u[:, :3] = (w2 * ground_effect_factor(h, af.prop_radius)) @ self._a_t[:, :3]
        # air disturbance: OU advanced exactly over the time since its last update
        dist = self._dist
        if self.disturbance is not None:
            self._dist_age += dt
            if self._dist_age >= DISTURBANCE_PERIOD - 1e-9:
                d_ou = math.exp(-self._dist_age / self.disturbance.correlation_time)
                dist *= d_ou
                dist += (self._dsig * math.sqrt(1.0 - d_ou * d_ou)) * self.rng.standard_normal((self.n, 6))
                self._dist_age = 0.0
        # forces besides gravity, world [N]: eq. 3 thrust u1 b3, drag, disturbance
        f = u[:, 0:1] * self.R[:, :, 2]
        f -= af.drag_coefficient * self.vel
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
