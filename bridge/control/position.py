"""Position controller of paper 4.1 (eq. 5) for a group of n vehicles, one C call a tick
(bridge/control/compiled) of the numpy reference written here (:func:`reference_update`).

Frames: world ENU (a3 up), body FLU, R body-to-world (docs/conventions.md).

Per vehicle, with e_p = r - r_T, e_v = r' - r_T' (paper eq. 5 in the full form of
Mellinger & Kumar 2011, "Minimum snap trajectory generation and control for quadrotors"):

    F_des  = -K_p e_p - K_v e_v - K_i int(e_p) + m g a3 + m r_T''
    u1     = F_des . b3                       (b3 of the measured attitude; eq. 5)
    b3_des = F_des / |F_des|,  x_c = [cos psi_T, sin psi_T, 0]
    b2_des = b3_des x x_c / |b3_des x x_c|,  b1_des = b2_des x b3_des,  R_des = [b1 b2 b3]

Desired body rates (FLU, in the desired body frame) from the reference jerk by
differential flatness (Mellinger & Kumar eq. 7-8), with u1_des = |F_des|:

    h_w = m / u1_des (j_T - (b3_des . j_T) b3_des)
    p   = -h_w . b2_des,   q = h_w . b1_des
    r   = (p (b3_des . x_c) + psi_T' (b2_des . y_c)) / (b1_des . x_c),   y_c = [-sin psi, cos psi, 0]

Departures from the paper / Mellinger & Kumar:
- r: M&K write r = psi_T' (a3 . b3_des), which is exact only at level attitude.  The form
  above is exact for this R_des construction (differentiate b2_des . x_c = 0), equals
  psi_T' at level and agrees with M&K to first order in tilt.
- The rates are the feed-forward of the reference (jerk of r_T, no feedback terms in the
  derivative of F_des), as in M&K.
- Added: integral term with anti-windup (clamp |K_i int e_p| <= i_limit per axis; frozen
  on a vehicle whose tilt or thrust limit is active), tilt limit on F_des (the horizontal
  part is shortened, the vertical kept; with F_des pointing down the command is level
  with zero thrust), thrust clamp u1 in [0, max_thrust].
- Optional (``PositionGains.drag_feedforward``, off: the paper's controller): the drag of the
  airframe at the reference velocity fed forward, F_des += c_d v_T + c_r (v_T - (v_T . b3) b3),
  the linear drag and the rotor drag of Faessler, Franchi and Scaramuzza 2018 (their
  ``m R D R^T v_T``, D = diag(d, d, 0) for the rotor part, at hover rotor speed:
  c_r = 4 k_r w_hover); it removes the lag a drag-blind feed-forward leaves.  Their drag terms
  in the body-rate feed-forward are not added.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from microswarm.airframe import GRAVITY, Airframe
from microswarm.bridge.control.compiled import PositionKernel
from microswarm.bridge.control.failsafe import FAILSAFE_THRUST, failsafe_attitude
from microswarm.trajectory import FlatState
from microswarm.rotations import quat_from_matrix

_A3 = np.array([0.0, 0.0, 1.0])


@dataclasses.dataclass(frozen=True, eq=False)
class PositionGains:
    """Gains of eq. 5 (diagonal, world axes x, y, z) and limits.

    kp [N/m], kv [N s/m], ki [N/(m s)], i_limit [N] (bound on each axis of the integral
    force), max_tilt [rad] (angle of b3_des from a3); drag_feedforward adds the airframe's
    drag at the reference velocity to the feed-forward (module docstring).
    """

    kp: np.ndarray
    kv: np.ndarray
    ki: np.ndarray
    i_limit: float
    max_tilt: float
    drag_feedforward: bool = False   # feed the airframe's drag at v_T forward (module docstring)

    def __post_init__(self):
        for name in ("kp", "kv", "ki"):
            v = np.array(np.broadcast_to(np.asarray(getattr(self, name), float), (3,)))
            if not np.all(np.isfinite(v) & (v >= 0)):
                raise ValueError(f"{name} must be finite and non-negative")
            v.flags.writeable = False
            object.__setattr__(self, name, v)
        if not (self.i_limit >= 0 and 0 < self.max_tilt < 0.5 * np.pi):
            raise ValueError("need i_limit >= 0 and 0 < max_tilt < pi/2")

    @classmethod
    def from_natural_frequency(cls, mass: float, wn, zeta, wi=0.0, i_limit: float = 0.0,
                               max_tilt: float = 0.7) -> "PositionGains":
        """Gains placing each axis' closed loop (m e'' + kv e' + kp e = 0) at natural
        frequency wn [rad/s] and damping zeta; ki = kp wi puts the integral's zero at wi [rad/s]."""
        wn, zeta, wi = (np.broadcast_to(np.asarray(v, float), (3,)) for v in (wn, zeta, wi))
        kp = mass * wn**2
        return cls(kp=kp, kv=2.0 * zeta * wn * mass, ki=kp * wi, i_limit=i_limit, max_tilt=max_tilt)

    @classmethod
    def for_attitude_lag(cls, mass: float, tau: float, tau_z: float, max_tilt: float = 0.35,
                         i_fraction: float = 0.1) -> "PositionGains":
        """Gains for a vehicle whose attitude (thrust) follows its setpoint as a first-order lag
        of time constant ``tau`` (``tau_z``) [s], an autopilot's attitude loop (ArduCopter,
        bridge/mavlink/ardupilot.py).  Each axis is m e'' = u, u a lag of the PID force:
        tau s^4 + s^3 + (kv/m) s^2 + (kp/m) s + ki/m = 0; all four poles at -w, w = 1/(4 tau),
        the fastest placement without overshoot from the lag, give kv = 6 w^2 tau m,
        kp = 4 w^3 tau m, ki = w^4 tau m.  The integral force is clamped to ``i_fraction`` of
        the weight, the tilt to ``max_tilt`` [rad]."""
        tau = np.array([tau, tau, tau_z], float)
        w = 1.0 / (4.0 * tau)
        return cls(kp=4 * w**3 * tau * mass, kv=6 * w**2 * tau * mass, ki=w**4 * tau * mass,
                   i_limit=i_fraction * mass * GRAVITY, max_tilt=max_tilt)

    @classmethod
    def default(cls, airframe: Airframe) -> "PositionGains":
        """Defaults scaled by mass.  xy: wn 7 rad/s, z: wn 9 rad/s, zeta 0.95: the outer loop
        settles in about 4.6/(zeta wn) = 0.5-0.7 s, 3-5 times slower than the attitude loop
        (about 0.15 s, attitude_kr note of the airframe), so the attitude lag costs little
        phase.  Integral zero at wn/10 (slow, removes the hover thrust error of a sagging
        battery or a mis-estimated k_F), clamped to 10 % of the weight; tilt limit 0.7 rad
        (40 deg), well inside the acos(m g / max_thrust) at which height can still be held."""
        return cls.from_natural_frequency(airframe.mass, wn=[7.0, 7.0, 9.0], zeta=0.95,
                                          wi=[0.7, 0.7, 0.9], i_limit=0.1 * airframe.mass * GRAVITY,
                                          max_tilt=0.7)


@dataclasses.dataclass
class AttitudeCommand:
    """Setpoints of n vehicles for the onboard attitude controller (eq. 6).

    quat (n, 4) [w, x, y, z] desired attitude, body FLU to world ENU; thrust (n,) normalised
    u1 / max_thrust in [0, 1]; body_rates (n, 3) desired angular velocity in the desired body
    frame FLU [rad/s]; R_des (n, 3, 3) body-to-world; saturated (n,) bool, tilt or thrust limit
    active.
    """

    quat: np.ndarray
    thrust: np.ndarray
    body_rates: np.ndarray
    R_des: np.ndarray
    saturated: np.ndarray


def _dot(a, b):
    return np.einsum("...i,...i->...", a, b)


def _cross(a, b):
    """a x b for (n, 3) arrays (np.cross is several times slower on small arrays)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                     a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


class PositionController:
    """Eq. 5 and the flatness feed-forward for n vehicles of one group.

    Holds only the integral of e_p (n, 3) [m s].  Not thread-safe; one instance per group node.
    """

    def __init__(self, airframe: Airframe, n: int, gains: PositionGains | None = None,
                 vehicle_gains: dict | None = None, compiled: bool = True):
        """``vehicle_gains``: {row: PositionGains} of the vehicles flown with gains of their own
        (an autopilot's: PositionGains.for_attitude_lag); the others fly ``gains``.  ``compiled``:
        update in one C call (raises ControlNotBuilt here if the library is missing), else in
        numpy (:func:`reference_update`)."""
        self.airframe = airframe
        self.n = n
        self.gains = gains if gains is not None else PositionGains.default(airframe)
        self.mass = airframe.mass
        self.max_thrust = airframe.max_thrust
        self.integral = np.zeros((n, 3))      # int(e_p) dt [m s]
        rows = [self.gains] * n
        for i, g in (vehicle_gains or {}).items():
            rows[i] = g
        # (n, 3) gains and (n,) limits: one numpy pass whatever each vehicle flies with
        self._kp, self._kv, self._ki = (np.array([getattr(g, k) for g in rows]).reshape(n, 3)
                                        for k in ("kp", "kv", "ki"))
        i_limit = np.array([g.i_limit for g in rows], float).reshape(n, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            self._i_max = np.where(self._ki > 0, i_limit / np.where(self._ki > 0, self._ki, 1.0), 0.0)
        self._i_on = self._i_max > 0
        self._tan_max_tilt = np.tan(np.array([g.max_tilt for g in rows], float))
        # drag feed-forward: linear drag [N s/m] and rotor drag at hover rotor speed [N s/m]
        self._drag_linear = airframe.drag_coefficient
        self._drag_rotor = 4.0 * airframe.rotor_drag_coefficient * airframe.hover_rotor_speed
        self._kernel = PositionKernel(n, self._kp, self._kv, self._ki, self._i_max, self._i_on,
                                      self._tan_max_tilt, self.mass, GRAVITY, self.max_thrust,
                                      self.gains.drag_feedforward, self._drag_linear,
                                      self._drag_rotor) if compiled else None

    def reset(self, idx=None) -> None:
        """Clear the integral of vehicles idx (default all), e.g. on take-off."""
        self.integral[slice(None) if idx is None else idx] = 0.0

    def update(self, pos: np.ndarray, vel: np.ndarray, R: np.ndarray, ref: FlatState,
               dt: float) -> AttitudeCommand:
        """One control tick; does not block.

        pos, vel (n, 3) world ENU [m], [m/s]; R (n, 3, 3) measured attitude body-to-world (from
        mocap); ref the group's reference at this tick, ``ReferenceBatch.sample(t)``, arrays
        (n, 3) / (n,); dt [s] since the previous tick, for the integral.  The equations are
        :func:`reference_update`'s, in one C call (bridge/control/compiled; ``compiled=False``:
        the numpy reference itself); the returned arrays are fresh.
        """
        if self._kernel is None:
            return reference_update(self, pos, vel, R, ref, dt)
        quat, thrust, rates, R_des, saturated = self._kernel.update(
            pos, vel, R, ref.pos, ref.vel, ref.acc, ref.jerk, ref.yaw, ref.yaw_rate, dt, self.integral)
        return AttitudeCommand(quat=quat, thrust=thrust, body_rates=rates, R_des=R_des, saturated=saturated)

    def control(self, pos: np.ndarray, vel: np.ndarray, R: np.ndarray, ref: FlatState, dt: float,
                level: np.ndarray, descend: np.ndarray, hover_thrust: float):
        """The group node's tick: :meth:`update`, then which rows are finite (the sum of a row's
        quat, rates and thrust is) and the host failsafe attitude (failsafe.failsafe_attitude)
        on the rows of ``level`` (n,) bool and on every row that is not finite, descending at
        FAILSAFE_THRUST x ``hover_thrust`` where ``descend``.  Returns (quat (n, 4) ENU/FLU,
        body_rates (n, 3), thrust (n,), finite (n,) bool): one C call (ms_control_update, the
        reference's table as it is; its arrays are rewritten by the next call), or numpy
        (``compiled=False``: the reference of it, fresh arrays)."""
        if self._kernel is None or ref.table is None:
            cmd = self.update(pos, vel, R, ref, dt)
            quat, rates, thrust = cmd.quat, cmd.body_rates, cmd.thrust
            finite = np.isfinite(quat.sum(axis=1) + rates.sum(axis=1) + thrust)
            quat, rates, thrust = failsafe_attitude(quat, rates, thrust, R, level | ~finite, descend, hover_thrust)
            return quat, rates, thrust, finite
        quat, thrust, rates, finite = self._kernel.control(pos, vel, R, ref.table, dt, self.integral, level, descend,
                                                           FAILSAFE_THRUST * hover_thrust)
        return quat, rates, thrust, finite


def reference_update(ctl: PositionController, pos: np.ndarray, vel: np.ndarray, R: np.ndarray,
                     ref: FlatState, dt: float) -> AttitudeCommand:
    """:meth:`PositionController.update` in numpy, the reference the compiled controller is
    tested against (tests/test_position_controller_c.py): the module docstring's equations,
    step by step.  Advances ``ctl.integral`` (a new array)."""
    m = ctl.mass
    e_p = pos - ref.pos
    e_v = vel - ref.vel
    # eq. 5 (full form): F_des = -Kp e_p - Kv e_v - Ki int e_p + m g a3 + m a_T
    F = -ctl._kp * e_p - ctl._kv * e_v - ctl._ki * ctl.integral + m * ref.acc
    F[:, 2] += m * GRAVITY
    if ctl.gains.drag_feedforward:   # Faessler et al. 2018: the drag at v_T, in-plane part on the measured b3
        b3_m = R[:, :, 2]
        v_t = ref.vel
        F += ctl._drag_linear * v_t + ctl._drag_rotor * (v_t - _dot(v_t, b3_m)[:, None] * b3_m)

    # tilt limit: keep the vertical part (>= 0), shorten the horizontal one
    Fz = np.maximum(F[:, 2], 0.0)
    h = np.linalg.norm(F[:, :2], axis=1)
    h_max = Fz * ctl._tan_max_tilt
    tilt_limited = h > h_max
    scale = np.where(tilt_limited, h_max / np.where(h > 0, h, 1.0), 1.0)
    F = np.column_stack([F[:, :2] * scale[:, None], Fz])
    F_norm = np.linalg.norm(F, axis=1)
    ok = F_norm > 1e-9 * m * GRAVITY
    F_safe = np.where(ok, F_norm, 1.0)
    b3 = np.where(ok[:, None], F / F_safe[:, None], _A3)

    # eq. 5: u1 = F_des . b3 (measured b3), clamped to what the rotors give
    u1_raw = _dot(F, R[:, :, 2])
    u1 = np.clip(u1_raw, 0.0, ctl.max_thrust)
    saturated = tilt_limited | (u1 != u1_raw)

    # R_des from b3_des and psi_T (Mellinger & Kumar 2011, sec. IV)
    c, s = np.cos(ref.yaw), np.sin(ref.yaw)
    zero = np.zeros_like(c)
    x_c = np.stack([c, s, zero], axis=1)
    y_c = np.stack([-s, c, zero], axis=1)
    b2 = _cross(b3, x_c)
    b2 /= np.linalg.norm(b2, axis=1, keepdims=True)
    b1 = _cross(b2, b3)
    R_des = np.stack([b1, b2, b3], axis=2)

    # flatness feed-forward of the body rates (M&K eq. 7-8; exact r, module docstring)
    j = ref.jerk
    h_w = (m / F_safe)[:, None] * (j - _dot(b3, j)[:, None] * b3)
    h_w[~ok] = 0.0
    p = -_dot(h_w, b2)
    q = _dot(h_w, b1)
    r = (p * _dot(b3, x_c) + ref.yaw_rate * _dot(b2, y_c)) / _dot(b1, x_c)

    # integral with anti-windup: frozen while saturated, clamped to i_limit
    grow = (~saturated)[:, None] & ctl._i_on
    ctl.integral = np.clip(ctl.integral + np.where(grow, e_p * dt, 0.0), -ctl._i_max, ctl._i_max)

    return AttitudeCommand(quat=quat_from_matrix(R_des), thrust=u1 / ctl.max_thrust,
                           body_rates=np.stack([p, q, r], axis=1), R_des=R_des,
                           saturated=saturated)
