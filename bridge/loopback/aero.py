"""Rotor aerodynamics beyond eq. 1 for the loopback plant: ground effect (eq. 9), the
ceiling effect, and thrust against the air's speed through the rotor (eq. 7-8, with
Leishman's vortex-ring fit).

Beside :class:`~microswarm.bridge.loopback.plant.Plant.step`; docs/physics.md has the
models, their sources and constants.
"""
from __future__ import annotations

import math

import numpy as np

from microswarm.airframe import Airframe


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


def rotor_lift(af: Airframe, w: np.ndarray, w2: np.ndarray, pos: np.ndarray, R: np.ndarray,
               axial_air: np.ndarray | None, vh: np.ndarray, *, ground_effect: bool,
               ceiling_height: float | None, rotor_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lift of each rotor (n, 4) [N] and the v_h of its inflow solve (the next call's warm
    start; ``vh`` itself when there is no solve).

    ``w``, ``w2`` (n, 4) rotor speeds [rad/s] and their squares; ``pos`` (n, 3), ``R``
    (n, 3, 3) the vehicles' poses, ``rotor_xy`` (2, 4) the rotors in the body plane [m]; ``axial_air`` (n, 4) the air's speed through each rotor
    along b3 [m/s] (positive: climbing, air from above; None: eq. 1's k_F w^2), solved by
    eq. 7-8 from ``vh``; then times the ground and ceiling factors.
    """
    if axial_air is not None:
        # warm start from the last step: one or two Newton steps at 600 Hz
        s, _ = _inflow_root(w, axial_air, af, vh if vh.any() else None, 30, 1e-9)
        vh = s
        lift = (2.0 * af.air_density * math.pi * af.prop_radius ** 2) * s * s
    else:
        lift = w2 * af.k_f
    if ground_effect or ceiling_height is not None:
        h = pos[:, 2:3] + R[:, 2, :2] @ rotor_xy  # rotor heights (n, 4)
        if ground_effect:
            lift = lift * ground_effect_factor(h, af.prop_radius)
        if ceiling_height is not None:
            lift = lift * ceiling_effect_factor(ceiling_height - h, af.prop_radius,
                                                af.ceiling_effect_k1, af.ceiling_effect_k2)
    return lift, vh


def rotor_drag_force(coefficient: float, rotor_speed: np.ndarray, b3: np.ndarray,
                     air_velocity: np.ndarray) -> np.ndarray:
    """Rotor drag (n, 3) world [N]: -k sum_i(w_i) (v - (v . b3) b3), the linear model of Faessler,
    Franchi and Scaramuzza 2018 (blade flapping and induced drag, identified for the Crazyflie 2.0
    by Förster 2015), in the rotor plane only (the axial part is eq. 7-8's).

    ``coefficient`` k [kg/rad] (airframe ``rotor_drag_coefficient``), ``rotor_speed`` (n, 4)
    [rad/s], ``b3`` (n, 3) the rotor axis (world, unit), ``air_velocity`` (n, 3) the vehicle's
    velocity relative to the air [m/s].  Linear in the air speed at a given rotor speed, so at
    hover rotor speed it is Faessler's ``-m R D R^T v`` with D = diag(d, d, 0), d = 4 k w_h / m.
    """
    v_axial = np.einsum("nc,nc->n", air_velocity, b3)
    in_plane = air_velocity - v_axial[:, None] * b3
    return (-coefficient * rotor_speed.sum(axis=1))[:, None] * in_plane
