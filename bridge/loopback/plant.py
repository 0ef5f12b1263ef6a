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
  keeps 0.5 m from horizontal surfaces for its experiments);
- and, each behind its own switch (off by default; docs/physics.md has the models,
  sources and constants): the ceiling effect (Fig. 8), thrust against the rotor's
  inflow at climb and descent speeds (eq. 7-8, Fig. 7), the downwash of each vehicle
  on the others, and the battery's voltage sag over a flight.

Not modelled: blade flapping and rotor drag (paper 4.3.1), the rotors' own
gyroscopic moment, walls, the interaction of one vehicle's rotors with each other.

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


def ceiling_effect_factor(distance: np.ndarray, prop_radius: float, k1: float, k2: float) -> np.ndarray:
    """Ceiling effect: T / T_inf = 1 / (1 - (1/K1) (R / (d + K2 R))^2), d the distance from the
    rotor plane up to the ceiling [m].

    The form is that of Sanchez-Cuevas, Heredia and Ollero 2017 (ICUAS, "Multirotor UAS for
    bridge inspection by contact using the ceiling effect"), with K2 here in units of R; eq. 9
    is its K1 = 16, K2 = 0 case.  The airframe's K1, K2 (``ceiling_effect_k1``, ``_k2``) are
    fitted to the paper's finding (4.3.2, Fig. 8) that the ceiling effect is much smaller than
    the ground effect.  Finite at contact for K1 K2^2 > 1 (airframe check); d < 0 (above the
    ceiling) is taken as d = 0.
    """
    d = np.maximum(distance, 0.0)
    return 1.0 / (1.0 - (prop_radius / (d + k2 * prop_radius)) ** 2 / k1)


# Vortex-ring state: Leishman's curve fit to measured induced velocities, v/v_h = k0 + k1 x +
# k2 x^2 + k3 x^3 + k4 x^4, x = V/v_h in -2 < x < 0 (Leishman, Principles of Helicopter
# Aerodynamics, 2nd ed. 2006, sect. 2.14).  It misses momentum theory by 0.15 at x = 0 and by
# 0.18 at x = -2 (the fit holds the induced-power factor 1.15), and its slope at x = 0 is -1.125
# against momentum theory's -0.5.  A quadratic correction a + b x + c x^2 takes it onto
# momentum theory in value at both ends and in slope at x = 0: the inflow is continuous, eq. 7-8
# give exactly k_F w^2 at V = 0, and the thrust is smooth through hover (it rises in every
# descent).  The corrected curve peaks at v = 1.83 v_h near x = -1.51.
_VRS_FIT = (1.15, -1.125, -1.372, -1.718, -0.655)


def _vrs_poly(x):
    k0, k1, k2, k3, k4 = _VRS_FIT
    return k0 + x * (k1 + x * (k2 + x * (k3 + x * k4))), k1 + x * (2 * k2 + x * (3 * k3 + x * 4 * k4))


_VRS_A = 1.0 - _vrs_poly(0.0)[0]                                   # value at x = 0: 1
_VRS_B = -0.5 - _vrs_poly(0.0)[1]                                  # slope at x = 0: -1/2
_VRS_C = (1.0 - _vrs_poly(-2.0)[0] - _VRS_A + 2.0 * _VRS_B) / 4.0   # value at x = -2: 1


def induced_velocity_ratio(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The universal inflow curve v / v_h against x = V / v_h (V climb speed, positive up),
    and its derivative d(v/v_h)/dx.

    Momentum theory (eq. 7) in climb (x >= 0): v/v_h = -x/2 + sqrt(x^2/4 + 1); in the
    windmill-brake state (x <= -2): -x/2 - sqrt(x^2/4 - 1); between them (vortex-ring state,
    where eq. 7 has no solution of this branch) Leishman's fit, corrected to meet both ends
    (see ``_VRS_FIT``).  Continuous, and smooth at x = 0; its maximum is 1.83 near x = -1.51.
    """
    x = np.asarray(x, dtype=float)
    climb = x >= 0.0
    mill = x <= -2.0
    vrs = ~(climb | mill)
    g = np.empty_like(x)
    dg = np.empty_like(x)
    if climb.any():
        xc = x[climb]
        root = np.sqrt(0.25 * xc * xc + 1.0)
        g[climb] = -0.5 * xc + root
        dg[climb] = -0.5 + 0.25 * xc / root
    if mill.any():
        xm = x[mill]
        root = np.sqrt(np.maximum(0.25 * xm * xm - 1.0, 0.0))
        g[mill] = -0.5 * xm - root
        dg[mill] = -0.5 - 0.25 * xm / np.maximum(root, 1e-12)
    if vrs.any():
        xv = x[vrs]
        p, dp = _vrs_poly(xv)
        g[vrs] = p + _VRS_A + xv * (_VRS_B + xv * _VRS_C)
        dg[vrs] = dp + _VRS_B + 2.0 * _VRS_C * xv
    return g, dg


def _inflow_root(omega, climb_speed, af: Airframe, s, max_iter: int, tol: float):
    """Solve eq. 7-8 for s = v_h = sqrt(F / (2 rho A)) [m/s], arrays of one shape.

    h(s) = 2 rho A s^2 + (K w / R) (V + v(s)) - K w^2 theta_tip = 0, with v = s g(V / s) the
    inflow curve of :func:`induced_velocity_ratio`: eq. 8 with eq. 7 written as F = 2 rho A s^2.
    h(0) = K w (V - w R theta_tip) / R: no thrust for V >= w R theta_tip (the rotor cannot
    climb faster than its blades' pitch), F = 0 there.  Newton's method from ``s`` inside a
    bracket [lo, hi] that holds the root (h(lo) < 0 < h(hi)), bisecting when a Newton step
    leaves it; returns (s, v).
    """
    w = omega
    V = climb_speed
    c = 2.0 * af.air_density * math.pi * af.prop_radius ** 2
    kw_r = af.blade_constant * w / af.prop_radius
    drive = af.blade_constant * w * w * af.blade_pitch_tip
    lo = np.zeros_like(w + V)
    hi = np.sqrt((drive + kw_r * np.abs(V)) / c) + 1e-9
    s = np.clip(s, 1e-9, hi) if s is not None else np.clip(np.sqrt(af.k_f * w * w / c), 1e-9, hi)
    for _ in range(max_iter):
        x = V / s
        g, dg = induced_velocity_ratio(x)
        h = c * s * s + kw_r * (V + s * g) - drive
        dh = 2.0 * c * s + kw_r * (g - x * dg)
        pos = h > 0.0
        hi = np.where(pos, s, hi)
        lo = np.where(pos, lo, s)
        with np.errstate(divide="ignore", invalid="ignore"):
            s_new = s - h / dh
        # a step that leaves the bracket bisects; a zero step is the root itself (where
        # h = 0 exactly the bracket closes on s, and bisecting would throw the root away)
        bad = ~((s_new > lo) & (s_new < hi)) & (s_new != s)
        s_new = np.where(bad, 0.5 * (lo + hi), s_new)
        step = np.abs(s_new - s)
        s = s_new
        if step.max(initial=0.0) <= tol:
            break
    none = kw_r * V >= drive   # h(0) >= 0: no thrust (and w = 0)
    s = np.where(none, 0.0, s)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(none, 0.0, s * induced_velocity_ratio(np.where(none, 0.0, V / np.maximum(s, 1e-12)))[0])
    return s, v


def rotor_thrust(omega, climb_speed, airframe: Airframe, *, tol: float = 1e-12,
                 max_iter: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Thrust F [N] and induced velocity v [m/s] of one rotor at speed ``omega`` [rad/s] moving
    at ``climb_speed`` V [m/s] along its axis relative to the air (positive: climbing, air
    coming from above), arrays broadcast together: eq. 7 and eq. 8 solved for F and v.

    Eq. 7 is momentum theory F = 2 rho A v |V + v|, extended through the vortex-ring state
    (-2 v_h < V < 0, where it fails) by Leishman's empirical inflow curve
    (:func:`induced_velocity_ratio`); eq. 8 is blade-element theory
    F = rho a b c w^2 R^3 / 4 (theta_tip - (V + v) / (w R)) with the airframe's
    ``air_density``, ``blade_lift_slope``, ``blade_count``, ``blade_chord`` and
    theta_tip = ``Airframe.blade_pitch_tip``, derived so that F = k_F w^2 at V = 0 for every
    w.  F falls in climb and rises in descent; F >= 0 (no reverse thrust).  Does not block
    (vectorised Newton iterations, at most ``max_iter``, to ``tol`` in v_h).  Use it to plot
    thrust against air speed at several rotor speeds (paper Fig. 7a).
    """
    w, V = np.broadcast_arrays(np.asarray(omega, dtype=float), np.asarray(climb_speed, dtype=float))
    w = np.maximum(w, 0.0)
    s, v = _inflow_root(w, V, airframe, None, max_iter, tol)
    return 2.0 * airframe.air_density * math.pi * airframe.prop_radius ** 2 * s * s, v


def lipo_open_circuit_voltage(soc: np.ndarray, coeffs) -> np.ndarray:
    """Open-circuit voltage of one Li-Po cell [V] at state of charge ``soc`` (0..1):
    c0 exp(-c1 s) + c2 + c3 s + c4 s^2 + c5 s^3, the fit of Chen and Rincon-Mora 2006
    (airframe ``battery_ocv``)."""
    c0, c1, c2, c3, c4, c5 = coeffs
    s = np.asarray(soc, dtype=float)
    return c0 * np.exp(-c1 * s) + c2 + s * (c3 + s * (c4 + s * c5))


def battery_terminal_voltage(soc, power, airframe: Airframe) -> np.ndarray:
    """Pack voltage [V] delivering electrical ``power`` [W] at state of charge ``soc``:
    V = V_oc - R I with I = P / V, the larger root V = (V_oc + sqrt(V_oc^2 - 4 R P)) / 2;
    beyond the pack's maximum power (V_oc^2 / 4R) it is held at V_oc / 2."""
    voc = airframe.battery_cells * lipo_open_circuit_voltage(soc, airframe.battery_ocv)
    r = airframe.battery_cells * airframe.battery_cell_resistance
    return 0.5 * (voc + np.sqrt(np.maximum(voc * voc - 4.0 * r * np.asarray(power, dtype=float), 0.0)))


def electrical_power(rotor_speed, airframe: Airframe) -> np.ndarray:
    """Electrical power [W] drawn by a vehicle with rotor speeds (..., 4) [rad/s]: the rotors'
    mechanical power sum k_M w^3 (the reaction moment of eq. 1 times w) over the drive
    efficiency, plus the avionics."""
    w = np.asarray(rotor_speed, dtype=float)
    return airframe.k_m * (w * w * w).sum(axis=-1) / airframe.drive_efficiency + airframe.avionics_power


# Downwash: each vehicle's wake is one turbulent round jet along -b3 (see docs/physics.md).
JET_SPREAD_RATE = 0.094    # S, half-velocity radius / distance of a round jet (Hussein et al. 1994; Pope 2000, Table 5.2)
JET_WIDTH_RATE = JET_SPREAD_RATE / math.sqrt(math.log(2.0))  # beta: e-folding radius b = b0 + beta z
JET_TURBULENCE = 0.25      # axial rms / centreline velocity on the jet's axis (Hussein et al. 1994: 0.25-0.28)
JET_LATERAL_TURBULENCE = 0.20  # radial and azimuthal rms / centreline velocity on the axis (Hussein et al. 1994: 0.19-0.21)
JET_TURBULENCE_WIDTH = 1.6  # the rms profile is this much wider than the mean (Hussein et al. 1994)
WAKE_CORRELATION_TIME = 0.03  # [s] b / U_c 0.5 m below a hovering vehicle: the jet's large-eddy time
WAKE_ROTOR_CORRELATION = 0.5  # correlation of the fluctuation between one vehicle's rotors (eddies ~ rotor spacing)
REFERENCE_ROOM_VOLUME = 6.0 * 6.0 * 2.5  # [m^3] the room the still-air Disturbance was calibrated for (config default)


def wake_velocity(points: np.ndarray, source_pos: np.ndarray, source_axis: np.ndarray,
                  thrust: np.ndarray, air_density: float, prop_radius: float,
                  exclude_self: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean air velocity (world [m/s], (k, 3)), axial and lateral turbulence rms ([m/s],
    (k,) each) at ``points`` (k, 3) in the flow of the vehicles at ``source_pos`` (n, 3)
    whose thrust ``thrust`` (n,) [N] acts along ``source_axis`` (n, 3) (their b3, unit).

    Below the rotor plane (axial distance z > 0) each vehicle's wake is a round turbulent
    jet along -b3: at radius r, U = U_c(z) exp(-(r / b)^2) with b = b0 + beta z; its momentum
    flux rho U_c^2 pi b^2 / 2 equals the thrust at every z (momentum conserved:
    U_c = M / b, M = sqrt(2 T / (rho pi))).  b0 = 2 R makes the jet at the rotor plane the
    fully contracted slipstream of axial momentum theory: peak speed 2 v_h (v_h of the four
    rotors, T = 8 rho A v_h^2) at the same momentum flux.  beta from the spread rate S of
    round jets (half-velocity radius S z).  The jet entrains the air around it: continuity
    of this axisymmetric profile gives the radial velocity
    V_r = -(M beta / 2 r) (1 - (1 + 2 r^2 / b^2) exp(-r^2 / b^2)), an inflow -M beta / 2 r
    beside the jet at every depth (entrainment coefficient beta / 2 = 0.056).  Above and
    level with the rotor plane (z <= 0) the rotors draw their momentum-theory volume flux
    Q = 4 A v_h = pi R M from the half-space above: a point sink, -Q / (2 pi d^2) towards the
    vehicle at distance d (at least 2 R).  The turbulence rms is JET_TURBULENCE U_c along the
    jet and JET_LATERAL_TURBULENCE U_c across it, with a profile JET_TURBULENCE_WIDTH wider;
    flows add as velocities (mean) and in quadrature (rms).  ``exclude_self``: points are the
    sources (k = n), a vehicle's own flow is left out.  Cost O(k n).
    """
    d = points[:, None, :] - source_pos[None, :, :]          # (k, n, 3) source -> point
    z = -np.einsum("knc,nc->kn", d, source_axis)              # distance below the rotor plane along the jet
    dist2 = np.einsum("knc,knc->kn", d, d)
    r2 = np.maximum(dist2 - z * z, 0.0)
    b = 2.0 * prop_radius + JET_WIDTH_RATE * np.maximum(z, 0.0)
    m_jet = np.sqrt(2.0 * np.maximum(thrust, 0.0) / (air_density * math.pi))[None, :]   # M = U_c b [m^2/s]
    uc = m_jet / b
    down = z > 0.0
    if exclude_self:
        np.fill_diagonal(down, False)
    q = r2 / (b * b)
    e = np.exp(-q)
    speed = np.where(down, uc * e, 0.0)                       # (k, n) along -b3
    # the radial velocity of the entraining jet V_r along the outward unit vector (d + z b3) / r,
    # kept as V_r / r (the radial vector d + z b3 has length r)
    # (1 - (1 + 2q) e^-q written with expm1: no cancellation near the axis, where it is -q)
    v_r_over_r = np.where(down, -(0.5 * JET_WIDTH_RATE) * m_jet * (-np.expm1(-q) - 2.0 * q * e)
                          / np.maximum(r2, 1e-24), 0.0)
    # the rotors' inflow: a sink of flux pi R M drawing on the half-space above
    up = z <= 0.0
    if exclude_self:
        np.fill_diagonal(up, False)
    dd = np.maximum(np.sqrt(dist2), 2.0 * prop_radius)
    sink = np.where(up, -(math.pi * prop_radius) * m_jet / (2.0 * math.pi * dd ** 3), 0.0)   # times d
    # sum over sources of -speed a + (v_r / r) (d + z a) + sink d, with d = p - s: the pairs'
    # weights on d and on a, so that no (k, n, 3) array is formed
    on_d = v_r_over_r + sink
    on_a = v_r_over_r * z - speed
    vel = on_d.sum(axis=1)[:, None] * points - on_d @ source_pos + on_a @ source_axis
    turb = np.where(down, uc * np.exp(-q / JET_TURBULENCE_WIDTH ** 2), 0.0)
    rms = np.sqrt((turb * turb).sum(axis=1))
    return vel, JET_TURBULENCE * rms, JET_LATERAL_TURBULENCE * rms


def induced_power(thrust, airframe: Airframe) -> np.ndarray:
    """Ideal induced power [W] of vehicles of total thrust ``thrust`` [N] on four rotors:
    T v_h = T^1.5 / sqrt(2 rho 4A) (momentum theory), the power a wake puts into the room."""
    t = np.maximum(np.asarray(thrust, dtype=float), 0.0)
    return t ** 1.5 / math.sqrt(8.0 * airframe.air_density * math.pi * airframe.prop_radius ** 2)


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
      ``battery_current`` (n,) are its state; ``battery_charge`` the initial state of charge).
    """

    def __init__(self, airframe: Airframe, n: int, rng: np.random.Generator,
                 ground_effect: bool = False,
                 disturbance: Disturbance | None = DEFAULT_DISTURBANCE, *,
                 ceiling_height: float | None = None, inflow: bool = False,
                 downwash: bool = False, room_volume: float = REFERENCE_ROOM_VOLUME,
                 battery: bool = False, battery_charge: float = 1.0):
        self.airframe, self.n, self.rng = airframe, int(n), rng
        self.ground_effect, self.disturbance = ground_effect, disturbance
        self.ceiling_height, self.inflow, self.downwash = ceiling_height, bool(inflow), bool(downwash)
        self.battery, self.room_volume = bool(battery), float(room_volume)
        if not room_volume > 0.0:
            raise ValueError("room_volume must be positive")
        if not 0.0 <= battery_charge <= 1.0:
            raise ValueError("battery_charge must be in [0, 1]")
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
        # thrust of each rotor [N] of the last step (eq. 1, or eq. 7-8 with inflow)
        self.thrust_per_rotor = np.zeros((n, 4))
        self._vh = np.zeros((n, 4))            # v_h of the last inflow solve, its warm start
        # downwash: the air's mean velocity at each vehicle (world), its axial turbulence
        self.air_velocity = np.zeros((n, 3))
        self.wake_rms = np.zeros(n)
        self.wake_lateral_rms = np.zeros(n)
        self._wake_gust = np.zeros((n, 3))    # horizontal air-velocity fluctuation across the wakes [m/s]
        self.recirculation = 1.0               # factor on the disturbance's std (>= 1)
        self._wake_turb = np.zeros((n, 4))     # axial air-velocity fluctuation at each rotor [m/s]
        self._wake_age = math.inf              # [s] since the wakes were last evaluated
        self._p_ref = float(induced_power(airframe.mass * GRAVITY, airframe)) / REFERENCE_ROOM_VOLUME
        # battery
        self.battery_soc = np.full(n, float(battery_charge))
        self.battery_voltage = battery_terminal_voltage(self.battery_soc, airframe.avionics_power, airframe)
        self.battery_current = airframe.avionics_power / self.battery_voltage
        self._lift_modified = ground_effect or ceiling_height is not None or self.inflow or self.downwash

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
            self._advance_wakes(dt)
        if self._lift_modified:
            lift = self._rotor_lift(w, w2)              # (n, 4) [N]
            u[:, :3] = (lift * (1.0 / af.k_f)) @ self._a_t[:, :3]
        else:
            lift = w2 * af.k_f
        self.thrust_per_rotor = lift
        if self.battery:
            self._discharge(w, dt)
        # air disturbance: OU advanced exactly over the time since its last update
        dist = self._dist
        if self.disturbance is not None:
            self._dist_age += dt
            if self._dist_age >= DISTURBANCE_PERIOD - 1e-9:
                d_ou = math.exp(-self._dist_age / self.disturbance.correlation_time)
                dist *= d_ou
                sig = self._dsig if self.recirculation == 1.0 else self._dsig * self.recirculation
                dist += (sig * math.sqrt(1.0 - d_ou * d_ou)) * self.rng.standard_normal((self.n, 6))
                self._dist_age = 0.0
        # forces besides gravity, world [N]: eq. 3 thrust u1 b3, drag, disturbance
        f = u[:, 0:1] * self.R[:, :, 2]
        if self.downwash:  # drag against the air's velocity, not the vehicle's
            f -= af.drag_coefficient * (self.vel - self.air_velocity - self._wake_gust)
        else:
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

    # --- the effects beyond eq. 1-4 -----------------------------------------------------
    def _rotor_lift(self, w: np.ndarray, w2: np.ndarray) -> np.ndarray:
        """Lift of each rotor (n, 4) [N]: k_F w^2 (eq. 1) or eq. 7-8, times the ground and
        ceiling factors."""
        af = self.airframe
        if self.inflow or self.downwash:
            v_axis = np.zeros((self.n, 4))
            if self.inflow:   # the vehicle's own velocity along b3
                v_axis += np.einsum("nc,nc->n", self.vel, self.R[:, :, 2])[:, None]
            if self.downwash:  # the air's: mean wake and its fluctuation, along -b3
                v_axis -= np.einsum("nc,nc->n", self.air_velocity, self.R[:, :, 2])[:, None]
                v_axis += self._wake_turb
            # warm start from the last step: one or two Newton steps at 600 Hz
            s, _ = _inflow_root(w, v_axis, af, self._vh if self._vh.any() else None, 30, 1e-9)
            self._vh = s
            lift = (2.0 * af.air_density * math.pi * af.prop_radius ** 2) * s * s
        else:
            lift = w2 * af.k_f
        if self.ground_effect or self.ceiling_height is not None:
            h = self.pos[:, 2:3] + self.R[:, 2, :2] @ self._rotor_xy  # rotor heights (n, 4)
            if self.ground_effect:
                lift = lift * ground_effect_factor(h, af.prop_radius)
            if self.ceiling_height is not None:
                lift = lift * ceiling_effect_factor(self.ceiling_height - h, af.prop_radius,
                                                    af.ceiling_effect_k1, af.ceiling_effect_k2)
        return lift

    def _advance_wakes(self, dt: float) -> None:
        """Every DISTURBANCE_PERIOD: the wakes' mean air velocity and turbulence at each
        vehicle (O(n^2), :func:`wake_velocity`), the fluctuation at each rotor (an OU process
        of std ``wake_rms`` and WAKE_CORRELATION_TIME, WAKE_ROTOR_CORRELATION between one
        vehicle's rotors), and the room's recirculation factor on the air disturbance."""
        self._wake_age += dt
        if self._wake_age < DISTURBANCE_PERIOD - 1e-9:
            return
        af, n = self.airframe, self.n
        age = min(self._wake_age, 10.0 * WAKE_CORRELATION_TIME)
        self._wake_age = 0.0
        thrust = self.thrust_per_rotor.sum(axis=1)
        b3 = np.ascontiguousarray(self.R[:, :, 2])
        self.air_velocity, self.wake_rms, self.wake_lateral_rms = wake_velocity(
            self.pos, self.pos, b3, thrust, af.air_density, af.prop_radius, exclude_self=True)
        a = math.exp(-age / WAKE_CORRELATION_TIME)
        z = self.rng.standard_normal((n, 7))
        c = WAKE_ROTOR_CORRELATION
        innov = math.sqrt(c) * z[:, :1] + math.sqrt(1.0 - c) * z[:, 1:5]
        self._wake_turb *= a
        self._wake_turb += (math.sqrt(1.0 - a * a) * self.wake_rms)[:, None] * innov
        self._wake_gust *= a       # across the (near-vertical) wakes: the world's horizontal axes
        self._wake_gust[:, :2] += (math.sqrt(1.0 - a * a) * self.wake_lateral_rms)[:, None] * z[:, 5:]
        # recirculation: the wakes' power stirs the room; u' ~ (eps L)^(1/3), eps ~ P / (rho V), L held fixed
        p = float(induced_power(thrust, af).sum()) / self.room_volume
        self.recirculation = max(1.0, (p / self._p_ref) ** (1.0 / 3.0))

    def _discharge(self, w: np.ndarray, dt: float) -> None:
        """The pack's state over the step: the power of the rotors' speeds w (n, 4) drawn at
        the terminal voltage of the new state of charge."""
        af = self.airframe
        power = electrical_power(w, af)
        self.battery_current = power / self.battery_voltage
        self.battery_soc -= self.battery_current * (dt / (3600.0 * af.battery_capacity))
        np.maximum(self.battery_soc, 0.0, out=self.battery_soc)
        self.battery_voltage = battery_terminal_voltage(self.battery_soc, power, af)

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
