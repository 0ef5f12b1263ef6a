"""Plant effects beyond eq. 1-4 against their published formulas (docs/physics.md).

Ceiling effect (Sanchez-Cuevas et al. 2017's form, fitted to paper Fig. 8), rotor inflow
(eq. 7-8 with Leishman's vortex-ring fit), battery sag (Chen and Rincon-Mora 2006's Li-Po
curve), downwash (momentum-conserving turbulent round jets and their recirculation).
Fixtures are chosen so that a wrong implementation fails; each test says why.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from microswarm.airframe import GRAVITY, load_airframe
from microswarm.bridge.loopback.plant import (
    JET_SPREAD_RATE, JET_WIDTH_RATE, REFERENCE_ROOM_VOLUME, Plant, battery_terminal_voltage,
    ceiling_effect_factor, electrical_power, ground_effect_factor, induced_velocity_ratio,
    lipo_open_circuit_voltage, rotor_thrust, wake_velocity)

DT = 1.0 / 600.0
AF = load_airframe()
R = AF.prop_radius
AREA = math.pi * R * R
RHO = AF.air_density
K = AF.blade_constant
THETA = AF.blade_pitch_tip
WH = AF.hover_rotor_speed
VH = math.sqrt(AF.k_f * WH * WH / (2 * RHO * AREA))   # induced velocity of a hovering rotor, 3.87 m/s


def quiet(n=1, **kw) -> Plant:
    return Plant(AF, n, np.random.default_rng(0), disturbance=None, **kw)


def hover(p: Plant, positions) -> np.ndarray:
    """Place the plant's vehicles at rest, level, rotors at hover speed; the hover command."""
    p.set_pose(slice(None), np.asarray(positions, float))
    w = np.full((p.n, 4), WH)
    p.rotor_speed[:] = w
    return w


# --- ceiling effect ---------------------------------------------------------------------------
def test_ceiling_effect_factor_is_the_published_formula():
    """GIVEN constants unlike the airframe's (K1 = 10, K2 = 0.3; swapped or mis-scaled K1 and K2
    give other numbers) and distances of 0.5 R, R and 3 R
    WHEN the factor is evaluated
    THEN it is 1 / (1 - (1/K1) (R / (d + K2 R))^2), and K1 = 16, K2 = 0 is eq. 9 exactly."""
    d = np.array([0.5, 1.0, 3.0]) * R
    want = 1.0 / (1.0 - (1.0 / 10.0) * (R / (d + 0.3 * R)) ** 2)
    np.testing.assert_allclose(ceiling_effect_factor(d, R, 10.0, 0.3), want, rtol=1e-14)
    np.testing.assert_allclose(ceiling_effect_factor(d, R, 16.0, 0.0), ground_effect_factor(d, R), rtol=1e-14)
    assert ceiling_effect_factor(np.array([-0.01]), R, 10.0, 0.3)[0] == ceiling_effect_factor(np.array([0.0]), R, 10.0, 0.3)[0]


def test_ceiling_effect_is_much_smaller_than_ground_effect():
    """GIVEN the airframe's fit and the heights of paper Fig. 8 (3 to 25 cm)
    WHEN the extra thrust under a ceiling and above a floor at the same distance are compared
    THEN the ceiling's is present (> 0) but at most a fifth of the floor's at every distance
    ("much smaller", paper 4.3.2), falls with distance, is finite at contact and below 0.1 %
    at 0.5 m (the paper's working distance)."""
    d = np.linspace(0.03, 0.25, 23)
    ceil = ceiling_effect_factor(d, R, AF.ceiling_effect_k1, AF.ceiling_effect_k2) - 1.0
    ground = ground_effect_factor(d, R) - 1.0
    assert (ceil > 0).all() and (np.diff(ceil) < 0).all()
    assert (ceil < 0.2 * ground).all()
    assert np.isfinite(ceiling_effect_factor(np.array([0.0]), R, AF.ceiling_effect_k1, AF.ceiling_effect_k2)).all()
    assert ceiling_effect_factor(np.array([0.5]), R, AF.ceiling_effect_k1, AF.ceiling_effect_k2)[0] - 1 < 1e-3


@pytest.mark.parametrize("ceiling", [None, 1.0 + 0.75 * R])
def test_ceiling_raises_lift_only_under_a_ceiling(ceiling):
    """GIVEN a level vehicle at hover speed 1 m up, 0.75 R (3 cm) below a ceiling or with none
    WHEN it is stepped once
    THEN its specific force is g times the ceiling factor at 0.75 R (all four rotors at the same
    height; 1.3 % more lift), or exactly g without a ceiling."""
    p = quiet(ceiling_height=ceiling)
    w = hover(p, [(0, 0, 1.0)])
    p.step(w, DT)
    f = 1.0 if ceiling is None else ceiling_effect_factor(0.75 * R, R, AF.ceiling_effect_k1, AF.ceiling_effect_k2)
    assert p.specific_force_body()[0, 2] == pytest.approx(GRAVITY * f, rel=1e-12)
    if ceiling is not None:
        assert f > 1.01


# --- inflow, eq. 7-8 ---------------------------------------------------------------------------
def test_inflow_thrust_is_k_f_w2_at_zero_air_speed():
    """GIVEN rotor speeds from idle to full (theta_tip is derived from k_F; a wrong derivation
    or a wrong inflow at V = 0 misses k_F w^2 at every speed but one)
    WHEN eq. 7-8 are solved at V = 0
    THEN F = k_F w^2 and v = sqrt(F / (2 rho A)) to 1e-10."""
    w = np.array([150.0, 600.0, WH, 1500.0, AF.rotor_speed_max])
    f, v = rotor_thrust(w, 0.0, AF)
    np.testing.assert_allclose(f, AF.k_f * w * w, rtol=1e-10)
    np.testing.assert_allclose(v, np.sqrt(f / (2 * RHO * AREA)), rtol=1e-10)


def test_inflow_solve_warm_started_at_its_root_stays_there():
    """GIVEN the roots of eq. 7-8 for 400 rotor speeds and air speeds (climb, hover, the
    vortex-ring state, windmill brake), solved to machine precision
    WHEN each is solved again from that root as the warm start (the plant's case every step),
    with two iterations at most
    THEN every root comes back unchanged (a zero Newton step is convergence: once it was taken
    for a step out of the bracket and bisected, so the plant's solve needed 16 iterations a step
    instead of 3)."""
    from microswarm.bridge.loopback.plant import _inflow_root
    w, V = np.meshgrid(np.linspace(200.0, 1800.0, 20), np.linspace(-9.0, 6.0, 20))
    s1, _ = _inflow_root(w, V, AF, None, 200, 0.0)
    s2, _ = _inflow_root(w, V, AF, s1, 2, 1e-12)
    np.testing.assert_allclose(s2, s1, rtol=0, atol=1e-12)


@pytest.mark.parametrize("V", [0.3, 1.0, 3.0, -20.0, -30.0])
def test_inflow_solution_satisfies_eq7_and_eq8(V):
    """GIVEN climb speeds (V > 0) and fast descents beyond the vortex-ring state (V < -2 v_h,
    windmill brake) where momentum theory holds
    WHEN eq. 7-8 are solved at three rotor speeds
    THEN the (F, v) found satisfy both: F = 2 rho A v |V + v| and
    F = rho a b c w^2 R^3 / 4 (theta_tip - (V + v) / (w R)), each to 1e-9 N."""
    w = np.array([900.0, WH, 1700.0]) if V > 0 else np.array([700.0, 1000.0, WH])
    f, v = rotor_thrust(w, V, AF)
    assert (f > 0).all()
    x = V / np.sqrt(f / (2 * RHO * AREA))
    assert ((x > 0) | (x < -2)).all()  # outside the vortex-ring state
    np.testing.assert_allclose(f, 2 * RHO * AREA * v * np.abs(V + v), atol=1e-9)
    np.testing.assert_allclose(f, K * w * w * (THETA - (V + v) / (w * R)), atol=1e-9)


def test_inflow_in_the_vortex_ring_state_follows_leishmans_fit():
    """GIVEN descents inside the vortex-ring state (-2 v_h < V < 0), where eq. 7 has no solution
    WHEN eq. 7-8 are solved at hover speed
    THEN eq. 8 holds, and v / v_h (v_h = sqrt(F / 2 rho A)) is Leishman's polynomial
    1.15 - 1.125 x - 1.372 x^2 - 1.718 x^3 - 0.655 x^4 (x = V / v_h), less the linear correction
    plus the quadratic correction -0.15 + 0.625 x + 0.306 x^2 that meets momentum theory in
    value at both ends and in slope at x = 0 (written out here, not taken from the module)."""
    for V in (-0.5, -2.0, -4.0, -6.0):
        f, v = rotor_thrust(WH, V, AF)
        vh = math.sqrt(float(f) / (2 * RHO * AREA))
        x = V / vh
        assert -2 < x < 0
        p = 1.15 - 1.125 * x - 1.372 * x**2 - 1.718 * x**3 - 0.655 * x**4
        want = p - 0.15 + 0.625 * x + 0.306 * x**2
        assert float(v) / vh == pytest.approx(want, rel=1e-9)
        assert float(f) == pytest.approx(K * WH**2 * (THETA - (V + float(v)) / (WH * R)), abs=1e-9)


def test_inflow_thrust_falls_in_climb_rises_in_descent_continuously():
    """GIVEN air speeds from a 12 m/s descent to a 6 m/s climb, through both ends of the
    vortex-ring state (V = -2 v_h and 0)
    WHEN the thrust at hover speed is solved on a 1 cm/s grid
    THEN it is above k_F w^2 in every descent and below it in every climb, falls monotonically
    with V everywhere, and never jumps (steps below 0.1 g per 1 cm/s: continuous; the fit
    uncorrected would drop 1.6 g per rotor at V = 0)."""
    V = np.arange(-12.0, 6.0, 0.01)
    f, _ = rotor_thrust(WH, V, AF)
    f0 = AF.k_f * WH * WH
    assert (f[V < -1e-9] > f0).all() and (f[V > 1e-9] < f0).all()
    assert (np.diff(f) < 0).all()
    assert np.abs(np.diff(f)).max() < 0.1e-3 * GRAVITY


def test_inflow_slope_at_hover_is_the_linearised_eq7_8():
    """GIVEN a small climb speed (1 mm/s)
    WHEN eq. 7-8 are solved at hover speed
    THEN dF/dV is the linearisation of eq. 7-8 at V = 0 in closed form,
    -2 rho A v_h / (1 + 4 rho A v_h R / (K w)): -1.48 g per m/s per rotor for this airframe; a solver that
    dropped V from eq. 8 or from eq. 7 would give another slope."""
    c = 2 * RHO * AREA
    want = -c * VH / (1 + 2 * c * VH * R / (K * WH))
    f1, _ = rotor_thrust(WH, 1e-3, AF)
    assert (float(f1) - AF.k_f * WH * WH) / 1e-3 == pytest.approx(want, rel=1e-3)


def test_inflow_curve_is_continuous_at_its_branch_points():
    """GIVEN the universal inflow curve at both ends of the vortex-ring state
    WHEN evaluated just either side of x = 0 and x = -2
    THEN v / v_h is 1 at both (momentum theory) and continuous there."""
    g, _ = induced_velocity_ratio(np.array([-2.0 - 1e-9, -2.0 + 1e-9, -1e-9, 1e-9]))
    np.testing.assert_allclose(g, 1.0, atol=1e-4)


def test_plant_with_inflow_loses_thrust_climbing():
    """GIVEN two level vehicles at hover rotor speed, one climbing at 1.5 m/s, one at rest
    WHEN stepped once with inflow
    THEN the climber's specific force is 4 rotor_thrust(w_h, 1.5) / m (less than g), the one
    at rest g; without inflow both read g (eq. 1 ignores the air speed)."""
    climbs = []
    for inflow in (True, False):
        p = Plant(dataclasses.replace(AF, drag_coefficient=0.0), 2, np.random.default_rng(0), disturbance=None,
                  inflow=inflow)
        w = hover(p, [(0, 0, 1.0), (1, 0, 1.0)])
        p.vel[0] = (0, 0, 1.5)
        p.step(w, DT)
        a = p.specific_force_body()[:, 2]
        climb = 4 * float(rotor_thrust(WH, 1.5, AF)[0]) / AF.mass if inflow else GRAVITY
        assert a[0] == pytest.approx(climb, rel=1e-8)
        assert a[1] == pytest.approx(GRAVITY, rel=1e-8)
        climbs.append(climb)
    assert climbs[0] < 0.9 * GRAVITY


# --- battery -------------------------------------------------------------------------------------
def test_open_circuit_voltage_is_chen_and_rincon_moras_curve():
    """GIVEN Chen and Rincon-Mora's coefficients (-1.031, 35, 3.685, 0.2156, -0.1178, 0.3201)
    WHEN the open-circuit voltage of one cell is evaluated full, half and empty
    THEN it is 4.1029, 3.8031 and 2.654 V (hand-computed), falling monotonically."""
    v = lipo_open_circuit_voltage(np.array([1.0, 0.5, 0.0]), AF.battery_ocv)
    np.testing.assert_allclose(v, [4.1029, -1.031 * math.exp(-17.5) + 3.685 + 0.1078 - 0.02945 + 0.0400125, 2.654],
                               atol=1e-4)
    s = np.linspace(0, 1, 101)
    assert (np.diff(lipo_open_circuit_voltage(s, AF.battery_ocv)) > 0).all()


def test_terminal_voltage_satisfies_ohms_law():
    """GIVEN a pack at 60 % delivering 15 W
    WHEN its terminal voltage is computed
    THEN V = V_oc - R P / V (the pack's resistance 2 x 0.1 ohm)."""
    v = float(battery_terminal_voltage(0.6, 15.0, AF))
    voc = 2 * float(lipo_open_circuit_voltage(0.6, AF.battery_ocv))
    assert v == pytest.approx(voc - 2 * AF.battery_cell_resistance * 15.0 / v, rel=1e-12)


def test_battery_sags_over_a_hover_and_reaches_cutoff_near_11_min():
    """GIVEN a hovering vehicle whose rotor speed is held at hover by raising its command as
    the voltage falls (what the closed loop does), from a full pack, 10 Hz steps
    WHEN it hovers until the loaded voltage reaches 2 x battery_cutoff_voltage
    THEN the voltage falls at every step, the command needed rises above the hover speed, the
    cutoff comes between 10 and 12 min (paper 3.1: about 11 min), at about 15 W."""
    p = quiet(battery=True)
    hover(p, [(0, 0, 1.0)])
    dt, t, volts, cmd = 0.1, 0.0, [], None
    while p.battery_voltage[0] > AF.battery_cells * AF.battery_cutoff_voltage and t < 900:
        cmd = np.full((1, 4), WH * AF.motor_reference_voltage / p.battery_voltage[0])
        p.step(cmd, dt)
        p.set_pose(0, (0, 0, 1.0))
        volts.append(p.battery_voltage[0])
        t += dt
    assert (np.diff(volts[20:]) < 0).all()
    assert 10 * 60 < t < 12 * 60
    assert cmd[0, 0] > 1.1 * WH
    assert float(electrical_power(np.full(4, WH), AF)) == pytest.approx(15.0, abs=0.5)


def test_delivered_rotor_speed_scales_with_voltage():
    """GIVEN a vehicle on a half-charged pack, and one without the battery model
    WHEN both hold the same command for 0.5 s (60 motor time constants)
    THEN the battery's rotors turn at command x V / V_ref, less than commanded; without the
    battery, at the command."""
    cmd = np.full((1, 4), 1000.0)
    for battery in (True, False):
        p = quiet(battery=battery, battery_charge=0.5)
        for _ in range(300):
            p.step(cmd, DT)
        want = 1000.0 * (p.battery_voltage[0] / AF.motor_reference_voltage if battery else 1.0)
        np.testing.assert_allclose(p.rotor_speed[0], want, rtol=1e-6)
    assert want == 1000.0 and p.battery_soc[0] == 0.5


# --- downwash ---------------------------------------------------------------------------------------
T1 = AF.mass * GRAVITY


def centreline(z):
    """The jet's centreline speed written out: momentum flux rho U_c^2 pi b^2 / 2 = T,
    b = 2 R + beta z."""
    return math.sqrt(2 * T1 / (RHO * math.pi)) / (2 * R + JET_WIDTH_RATE * z)


def one_wake(points):
    return wake_velocity(np.asarray(points, float), np.zeros((1, 3)), np.array([[0.0, 0, 1]]), np.array([T1]),
                         RHO, R)


def test_wake_centreline_decays_as_a_round_jet_from_the_slipstream():
    """GIVEN a hovering vehicle's wake
    WHEN sampled on its axis at the rotor plane and 0.3, 1 and 3 m below
    THEN it points down, starts at the fully contracted slipstream's 2 v_h (momentum theory,
    v_h of the four rotors) and follows U_c = sqrt(2T / rho pi) / (2R + beta z), the round
    jet's 1/z decay from a virtual origin 2R/beta above: its decay constant
    B = U_c z / (U_J d) = 1 / (beta sqrt 2) is within 10 % of the measured 5.8 (Hussein et al.
    1994); above the vehicle, no wake: only the rotors' inflow, a sink of momentum theory's
    flux 4 A v_h."""
    u, rms, lateral = one_wake([(0, 0, -1e-9), (0, 0, -0.3), (0, 0, -1.0), (0, 0, -3.0), (0, 0, 0.3)])
    vh4 = math.sqrt(T1 / (2 * RHO * 4 * AREA))
    assert -u[0, 2] == pytest.approx(2 * vh4, rel=1e-6)
    for k, z in enumerate((0.3, 1.0, 3.0), start=1):
        assert -u[k, 2] == pytest.approx(centreline(z), rel=1e-12)
    assert np.abs(u[:, :2]).max() < 1e-12 and rms[4] == 0.0 and lateral[4] == 0.0
    assert u[4, 2] == pytest.approx(-4 * AREA * vh4 / (2 * math.pi * 0.3 ** 2), rel=1e-12)
    np.testing.assert_allclose(lateral[1:4] / rms[1:4], 0.2 / 0.25)
    z0 = 2 * R / JET_WIDTH_RATE
    assert (-u[3, 2] * (3.0 + z0)) == pytest.approx(-u[2, 2] * (1.0 + z0), rel=1e-12)
    assert 1 / (JET_WIDTH_RATE * math.sqrt(2)) == pytest.approx(5.8, rel=0.1)


@pytest.mark.parametrize("z", [0.2, 0.6, 1.5])
def test_wake_conserves_momentum_flux_and_spreads_at_the_jet_rate(z):
    """GIVEN a hovering vehicle's wake
    WHEN its velocity is integrated over a horizontal plane z below (a 1 mm polar grid)
    THEN the momentum flux rho int U^2 dA equals the thrust (to 0.5 %) at every depth, and the
    half-velocity radius grows at the round jet's rate S = 0.094 per metre."""
    r = np.arange(0.0005, 1.2, 0.001)
    u, _, _ = one_wake(np.stack([r, np.zeros_like(r), np.full_like(r, -z)], axis=1))
    flux = RHO * np.sum(u[:, 2] ** 2 * 2 * math.pi * r * 0.001)
    assert flux == pytest.approx(T1, rel=5e-3)
    half = r[np.argmin(np.abs(-u[:, 2] - 0.5 * centreline(z)))]
    half_dz = 0.001
    u2, _, _ = one_wake(np.stack([r, np.zeros_like(r), np.full_like(r, -z - half_dz)], axis=1))
    half2 = r[np.argmin(np.abs(-u2[:, 2] - 0.5 * centreline(z + half_dz)))]
    assert half == pytest.approx(math.sqrt(math.log(2)) * (2 * R + JET_WIDTH_RATE * z), abs=1e-3)
    assert JET_WIDTH_RATE * math.sqrt(math.log(2)) == pytest.approx(JET_SPREAD_RATE)
    assert half2 >= half


def divergence(points, h=1e-5):
    """div u of one hovering vehicle's mean flow at points (k, 3), by central differences."""
    out = np.zeros(len(points))
    for c in range(3):
        step = np.zeros(3)
        step[c] = h
        out += (one_wake(points + step)[0][:, c] - one_wake(points - step)[0][:, c]) / (2 * h)
    return out


def test_the_flow_of_a_wake_and_its_entrainment_conserves_mass():
    """GIVEN a hovering vehicle's mean flow
    WHEN its divergence is taken by central differences below the rotor plane (on the jet's
    axis, in its shear layer, beside it at 0.35 m) and above it
    THEN it vanishes (below 0.1 % of the jet's own axial gradient): the radial velocity is the
    one continuity demands of the spreading jet, with a wrong entrainment (say the far-field
    inflow everywhere) the shear layer is not mass-conserving; beside the jet the inflow per
    unit depth, 2 pi r V_r, is the growth of the jet's volume flux d(pi b^2 U_c)/dz at every
    radius outside it, an entrainment coefficient beta / 2 = 0.056 in the measured 0.05-0.06
    (Ricou and Spalding 1961; Fischer et al. 1979: 0.0535 +- 0.0025)."""
    pts = np.array([(0.0, 0, -0.4), (0.06, 0, -0.4), (0.03, 0.04, -0.8), (0.35, 0, -0.3), (0.5, 0.2, -1.2),
                    (0.35, 0, 0.2), (0.2, -0.3, 0.5)])
    scale = centreline(0.4) * JET_WIDTH_RATE / (2 * R + JET_WIDTH_RATE * 0.4)   # |dU_c/dz| at 0.4 m
    assert np.abs(divergence(pts)).max() < 1e-3 * scale
    for r, z in ((0.35, 0.3), (0.6, 1.0)):
        u, _, _ = one_wake([(r, 0, -z)])
        m = math.sqrt(2 * T1 / (RHO * math.pi))
        dq_dz = math.pi * JET_WIDTH_RATE * m          # d(pi b^2 U_c)/dz = pi beta M
        assert -2 * math.pi * r * u[0, 0] == pytest.approx(dq_dz, rel=3e-3)   # the jet's tail exp(-r^2/b^2)
        assert -2 * math.pi * r * u[0, 0] / (2 * math.pi * (2 * R + JET_WIDTH_RATE * z) * centreline(z)) == \
            pytest.approx(JET_WIDTH_RATE / 2, rel=3e-3)
    assert 0.05 <= JET_WIDTH_RATE / 2 <= 0.06


def test_the_rotors_draw_momentum_theorys_flux_from_above_and_beside():
    """GIVEN a hovering vehicle's mean flow
    WHEN integrated over a hemisphere of 0.5 m above its rotor plane (a polar grid)
    THEN the flux into it is the four rotors' 4 A v_h of momentum theory (to 0.5 %), drawn
    radially: a vehicle 0.35 m beside at the same height is pulled towards it at
    4 A v_h / (2 pi 0.35^2), with the jet's entrainment just below the plane within 2 % of that
    (the two fields meet at the rotor plane)."""
    vh4 = math.sqrt(T1 / (2 * RHO * 4 * AREA))
    th = np.linspace(0, math.pi / 2, 801)[1:] - math.pi / 1600     # polar angle from the up axis
    ph = np.linspace(0, 2 * math.pi, 65)[:-1]
    tt, pp = np.meshgrid(th, ph, indexing="ij")
    d = 0.5 * np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], axis=-1).reshape(-1, 3)
    u, _, _ = one_wake(d)
    inflow = -np.einsum("kc,kc->k", u, d / 0.5) * (0.5 ** 2 * np.sin(tt).ravel() * (math.pi / 1600) * (2 * math.pi / 64))
    assert inflow.sum() == pytest.approx(4 * AREA * vh4, rel=5e-3)
    u, _, _ = one_wake([(0.35, 0, 0.0), (0.35, 0, -1e-6)])
    assert u[0] == pytest.approx([-4 * AREA * vh4 / (2 * math.pi * 0.35 ** 2), 0, 0], rel=1e-9, abs=1e-15)
    assert u[1, 0] == pytest.approx(u[0, 0], rel=0.02)


def test_pairwise_wakes_equal_one_source_at_a_time():
    """GIVEN 6 vehicles at random places and tilts, unequal thrusts
    WHEN the wakes at every vehicle are computed at once (pairwise arrays)
    THEN they are the sums over sources of each single wake (velocities add, rms in
    quadrature), each vehicle's own left out: a broadcasting slip (source and receiver
    swapped) changes them."""
    rng = np.random.default_rng(3)
    pos = rng.uniform(-0.5, 0.5, (6, 3))
    axes = rng.normal(0, 0.3, (6, 3)) + (0, 0, 1)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    thrust = rng.uniform(0.3, 1.0, 6)
    u, rms, lateral = wake_velocity(pos, pos, axes, thrust, RHO, R, exclude_self=True)
    for i in range(6):
        others = [j for j in range(6) if j != i]
        parts = [wake_velocity(pos[i:i + 1], pos[j:j + 1], axes[j:j + 1], thrust[j:j + 1], RHO, R) for j in others]
        np.testing.assert_allclose(u[i], sum(p[0][0] for p in parts), rtol=1e-12, atol=1e-15)
        assert rms[i] == pytest.approx(math.sqrt(sum(p[1][0] ** 2 for p in parts)), rel=1e-12, abs=1e-15)
        assert lateral[i] == pytest.approx(math.sqrt(sum(p[2][0] ** 2 for p in parts)), rel=1e-12, abs=1e-15)
    assert np.abs(u).max() > 0.1


def test_vehicle_under_another_is_pushed_down_and_shaken():
    """GIVEN two hovering vehicles 0.4 m apart, one above the other, and a third 0.35 m beside
    the upper one at its height (the paper's tightest grid, Fig. 12a), each held in place
    WHEN stepped for 2 s at hover speed with downwash (no room disturbance)
    THEN the lower one's thrust falls by over a fifth of its weight on average and fluctuates
    (the wake's turbulence along it: std over 0.5 % of the weight), and its horizontal force
    fluctuates on both axes as drag against the turbulence across the wake (std c_d 0.2 U_c / m
    within 40 %); the upper and the side vehicle keep within 1 % of their weight's thrust (only
    the lower one's inflow, cm/s, reaches them) and are pulled towards each other by the air
    each one's rotors draw (drag c_d times the other's sink, to 2 %); the same seed gives the
    same run."""
    runs = []
    for seed in (5, 5):
        p = Plant(AF, 3, np.random.default_rng(seed), disturbance=None, downwash=True)
        places = [(0, 0, 1.5), (0, 0, 1.1), (0.35, 0, 1.5)]
        w = hover(p, places)
        thrust, force = [], []
        for _ in range(1200):
            p.step(w, DT)
            thrust.append(p.thrust_per_rotor.sum(axis=1).copy())
            force.append(p.specific_force_body().copy())
            p.set_pose(slice(None), np.array(places))
        runs.append(np.array(thrust))
    t, f = runs[0], np.array(force)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert t[:, 1].mean() < 0.8 * T1
    assert t[:, 1].std() > 0.005 * T1
    gust = AF.drag_coefficient * 0.2 * centreline(0.4) / AF.mass
    assert 0.6 * gust < f[:, 1, 0].std() < 1.4 * gust and 0.6 * gust < f[:, 1, 1].std() < 1.4 * gust
    assert np.all(np.abs(t[:, [0, 2]] / T1 - 1) < 0.01) and np.all(t[:, [0, 2]].mean(axis=0) < T1)
    vh4 = math.sqrt(T1 / (2 * RHO * 4 * AREA))
    pull = AF.drag_coefficient * 4 * AREA * vh4 / (2 * math.pi * 0.35 ** 2) / AF.mass   # [m/s^2]
    assert f[:, 0, 0].mean() == pytest.approx(pull, rel=0.02)      # the upper one towards +x
    assert f[:, 2, 0].mean() < -pull                                 # the side one towards -x (and the lower one's)


def test_without_downwash_no_wake_acts_and_no_draw_is_taken():
    """GIVEN the stacked pair of the previous test, downwash off, disturbance on
    WHEN stepped
    THEN both keep their weight's thrust, and the disturbance is the one a plant without the
    new arguments draws (the rng is not used by the off switches)."""
    a = Plant(AF, 2, np.random.default_rng(7))
    b = Plant(AF, 2, np.random.default_rng(7), downwash=False, inflow=False, battery=False, ceiling_height=None)
    for p in (a, b):
        w = hover(p, [(0, 0, 1.5), (0, 0, 1.1)])
        for _ in range(60):
            p.step(w, DT)
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_allclose(b.thrust_per_rotor.sum(axis=1), T1, rtol=1e-12)


def grid(n, spacing, z=1.3):
    cols = math.ceil(math.sqrt(n))
    return [((k % cols) * spacing, (k // cols) * spacing, z) for k in range(n)]


@pytest.mark.parametrize("spacing", [0.35, 0.7])
def test_recirculation_raises_the_room_air_for_a_grid_at_any_spacing(spacing):
    """GIVEN 20 vehicles hovering side by side at 1.3 m (paper Fig. 12a) in the reference room,
    and one vehicle alone
    WHEN stepped with downwash
    THEN the room's disturbance is scaled by (20 P_1 / P_1)^(1/3) = 2.71 for the grid at either
    spacing (the paper: spacing made no difference) and 1 for the single vehicle; a room 8x as
    large halves it; the grid's vehicles get no wake from their neighbours (no vertical air),
    only the air the grid's rotors draw in: horizontal, under 0.6 m/s, the outer ones' towards
    the grid's centre."""
    for n, room, want in ((20, REFERENCE_ROOM_VOLUME, 20 ** (1 / 3)), (1, REFERENCE_ROOM_VOLUME, 1.0),
                          (20, 8 * REFERENCE_ROOM_VOLUME, 20 ** (1 / 3) / 2)):
        p = Plant(AF, n, np.random.default_rng(1), downwash=True, room_volume=room)
        w = hover(p, grid(n, spacing))
        for _ in range(8):  # the wakes are evaluated every 10 ms, from the last step's thrust
            p.step(w, DT)
        assert p.recirculation == pytest.approx(want, rel=1e-9)
        assert np.abs(p.air_velocity[:, 2]).max() < 1e-3
        assert np.linalg.norm(p.air_velocity, axis=1).max() < 0.6
        inward = p.pos[:, :2].mean(axis=0) - p.pos[:, :2]
        corners = np.linalg.norm(inward, axis=1) > 1.5 * spacing      # the outer ring
        assert n == 1 or np.all(np.einsum("kc,kc->k", p.air_velocity[corners, :2], inward[corners]) > 0)


def test_grid_hover_force_fluctuates_more_than_a_single_vehicle():
    """GIVEN a vehicle in a 20-vehicle grid at 0.35 m and a single vehicle, both with the
    room's disturbance and downwash, held in place for 20 s
    WHEN their lateral force besides thrust is recorded
    THEN the grid vehicle's std is over twice the single vehicle's (the recirculation: the
    paper's grid hovered worse than a vehicle in still air, Fig. 12a against Fig. 6)."""
    stds = []
    for n in (20, 1):
        p = Plant(AF, n, np.random.default_rng(2), downwash=True)
        places = np.array(grid(n, 0.35))
        w = hover(p, places)
        fx = []
        for k in range(12000):
            p.step(w, DT)
            p.set_pose(slice(None), places)
            if k % 6 == 0:
                fx.append(p.specific_force_body()[n // 2, 0])
        stds.append(np.std(fx))
    assert stds[0] > 2.0 * stds[1]


# --- plumbing --------------------------------------------------------------------------------------
def test_sim_keys_reach_the_plant(tmp_path):
    """GIVEN a config with every new [sim] switch on and a 4 x 5 x 3 m room
    WHEN its loopback fleet is built
    THEN the plant has them: the ceiling at the room's top, its volume, the pack's charge."""
    from microswarm.bridge.loopback.build import loopback_fleet
    from microswarm.config import load_config
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text("[room]\nmin = [-2.0, -2.5, 0.0]\nmax = [2.0, 2.5, 3.0]\n[layout]\nvehicles = 2\n"
                        "[sim]\nceiling_effect = true\ninflow = true\ndownwash = true\nbattery = true\n"
                        "battery_charge = 0.8\n")
    plant = loopback_fleet(load_config(cfg_file), AF, np.random.default_rng(0)).plant
    assert plant.ceiling_height == 3.0 and plant.inflow and plant.downwash and plant.battery
    assert plant.room_volume == pytest.approx(60.0)
    np.testing.assert_allclose(plant.battery_soc, 0.8)
    off = loopback_fleet(load_config(None, n_sim=2), AF, np.random.default_rng(0)).plant
    assert off.ceiling_height is None and not (off.inflow or off.downwash or off.battery)
