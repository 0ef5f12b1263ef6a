"""Trailing wakes (sim.wake_trail): each vehicle's round jet laid along its path as puffs released
at its past positions, against the closed forms of the jet they are built from
(docs/physics.md "Trailing wakes").  Fixtures are chosen so that a wrong implementation fails;
each test says why."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from microswarm.airframe import GRAVITY, load_airframe
from microswarm.bridge.loopback.plant import (JET_WIDTH_RATE, TRAIL_NODE_AGES, Plant, puff_travel,
                                              trail_velocity, wake_velocity)

AF = load_airframe()
R = AF.prop_radius
RHO = AF.air_density
T = AF.mass * GRAVITY
M = math.sqrt(2 * T / (RHO * math.pi))          # kinematic momentum of a hovering vehicle's jet [m^2/s]
AGES = np.array(TRAIL_NODE_AGES)


def straight_flight(p_now, velocity, thrust=T):
    """The history of one level vehicle flying at constant ``velocity`` through ``p_now``."""
    pos = np.asarray(p_now, float)[None, None, :] - AGES[:, None, None] * np.asarray(velocity, float)
    axis = np.zeros_like(pos)
    axis[..., 2] = 1.0
    return pos, axis, np.full((len(AGES), 1), float(thrust))


def test_puff_travel_solves_the_jet_centreline_ode():
    """GIVEN a puff on the centreline of a hovering vehicle's jet
    WHEN puff_travel gives its distance and radius at ages 0.01 s to 1 s
    THEN they are the solution of ds/dt = M / (b0 + beta s) integrated numerically (an
    independent reference: a puff moving at the exit speed 2 v_h, or a linear b(t), fails), its
    speed M / b decays as t^(-1/2) at large age, and its momentum flux rho pi (U_c b)^2 / 2 is
    the thrust at every age."""
    ages = np.array([0.01, 0.05, 0.2, 0.6, 1.0])
    sol = solve_ivp(lambda t, s: M / (2 * R + JET_WIDTH_RATE * s), (0, 1.0), [0.0], t_eval=ages,
                    rtol=1e-10, atol=1e-12)
    s, b = puff_travel(M, ages, R)
    np.testing.assert_allclose(s, sol.y[0], rtol=1e-7)
    np.testing.assert_allclose(b, 2 * R + JET_WIDTH_RATE * s, rtol=1e-12)
    u = M / b
    np.testing.assert_allclose(RHO * math.pi * (u * b) ** 2 / 2, T, rtol=1e-12)
    s_big, b_big = puff_travel(M, np.array([100.0, 400.0]), R)
    assert (M / b_big[1]) / (M / b_big[0]) == pytest.approx(0.5, rel=0.01)


def test_a_hovering_vehicles_trail_is_its_jet():
    """GIVEN a vehicle hovering at 2 m for the whole history (its puffs on its axis)
    WHEN trail_velocity is evaluated in the jet, beside it, above the rotor plane (the sink)
    and 1.9 m down
    THEN it equals wake_velocity's steady jet: mean velocity and both turbulences."""
    pos, axis, thr = straight_flight((0.0, 0.0, 2.0), (0.0, 0.0, 0.0))
    pts = np.array([[0.05, 0.02, 1.7], [0.3, 0.0, 1.0], [0.1, 0.1, 2.3], [0.4, 0.0, 2.0],
                    [0.0, 0.0, 0.9], [0.2, -0.1, 0.1]])
    want = wake_velocity(pts, pos[0], axis[0], thr[0], RHO, R)
    got = trail_velocity(pts, pos, axis, thr, AGES, RHO, R)
    for w, g in zip(want, got):
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-12)


def test_a_moving_vehicles_puffs_sink_and_decay_with_age_where_it_was():
    """GIVEN a level vehicle that flew at 1.5 m/s in x at 1.5 m for the last second
    WHEN the air is sampled at each puff's centre: the vehicle's position t ago, s(t) below it
    THEN the air there moves straight down at M / b(t) (the puff's centreline speed: it falls
    with age as the jet spreads), not at the present jet's speed at that depth; and 0.3 m
    directly under the vehicle's present position, where no puff has reached yet sideways of
    the trail, the air is slower than the steady jet's there."""
    v = np.array([1.5, 0.0, 0.0])
    pos, axis, thr = straight_flight((0.5, 0.0, 1.5), v)
    for age in (0.05, 0.2, 0.6):
        s, b = puff_travel(M, age, R)
        centre = np.array([0.5, 0.0, 1.5]) - age * v - [0.0, 0.0, float(s)]
        vel, _, _ = trail_velocity(centre[None], pos, axis, thr, AGES, RHO, R)
        np.testing.assert_allclose(vel[0], [0.0, 0.0, -M / float(b)], rtol=1e-9, atol=1e-9)
    below = np.array([[0.5, 0.0, 1.2]])
    trail = trail_velocity(below, pos, axis, thr, AGES, RHO, R)[0][0, 2]
    jet = wake_velocity(below, pos[0], axis[0], thr[0], RHO, R)[0][0, 2]
    assert abs(trail) < abs(jet)


@pytest.mark.parametrize("age", [0.05, 0.2, 0.6])
def test_momentum_flux_is_conserved_along_a_moving_trail(age):
    """GIVEN a level vehicle that flew slowly (0.2 m/s in x) at 2 m, so that its trail is nearly
    straight at each puff
    WHEN the axial momentum flux rho w^2 is integrated over the horizontal plane through the
    puff of each age (a 2 mm grid over 5 b)
    THEN it is the thrust to 1.5 % at every age (a wake losing or gaining momentum along the
    trail fails; the steady jet's flux is T exactly)."""
    v = np.array([0.2, 0.0, 0.0])
    pos, axis, thr = straight_flight((0.0, 0.0, 2.0), v)
    s, b = puff_travel(M, age, R)
    c = np.array([0.0, 0.0, 2.0]) - age * v - [0.0, 0.0, float(s)]
    h = 0.002
    g = np.arange(-2.5 * float(b), 2.5 * float(b) + h, h)
    x, y = np.meshgrid(g, g)
    pts = np.column_stack([c[0] + x.ravel(), c[1] + y.ravel(), np.full(x.size, c[2])])
    w = trail_velocity(pts, pos, axis, thr, AGES, RHO, R)[0][:, 2]
    assert RHO * (w * w).sum() * h * h == pytest.approx(T, rel=0.015)


def test_a_follower_in_the_leaders_path_feels_its_trail_and_not_without_it():
    """GIVEN a leader flown at 1.5 m/s in x at 1.5 m for 0.6 s (placed every step, hover rotor
    speed) and a probe vehicle held where the leader's puff released 0.2 s before the end is
    then (0.3 m behind, s(0.2 s) below)
    WHEN the plant steps with wake_trail on, and again with the jet at the present position
    THEN with the trail the probe's air moves down at the puff's speed (within 10 %: the
    puffs are released every 10 ms and the thrust is the plant's), and without it the probe,
    beside the present jet, feels under a fifth of that."""
    s, b = puff_travel(M, 0.2, R)
    probe = np.array([0.9 - 0.3, 0.0, 1.5 - float(s)])
    down = {}
    for trail in (True, False):
        p = Plant(AF, 2, np.random.default_rng(0), disturbance=None, downwash=True, wake_trail=trail)
        p.rotor_speed[:] = AF.hover_rotor_speed
        steps = 360
        for k in range(steps + 1):
            p.set_pose(0, (0.9 - 1.5 * (steps - k) / 600.0, 0.0, 1.5))
            p.vel[0] = (1.5, 0.0, 0.0)
            p.set_pose(1, probe)
            p.step(np.full((2, 4), AF.hover_rotor_speed), 1.0 / 600.0)
        down[trail] = -p.air_velocity[1, 2]
    assert down[True] == pytest.approx(M / float(b), rel=0.1)
    assert down[False] < 0.2 * down[True]


def test_trail_and_rotor_drag_switches_reach_the_plant(tmp_path):
    """GIVEN a config with sim.downwash, sim.wake_trail and sim.rotor_drag on, and the default one
    WHEN their loopback fleets are built
    THEN the first plant trails its wakes and has rotor drag, the default has neither."""
    from microswarm.bridge.loopback.build import loopback_fleet
    from microswarm.config import load_config
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text("[layout]\nvehicles = 2\n[sim]\ndownwash = true\nwake_trail = true\nrotor_drag = true\n")
    plant = loopback_fleet(load_config(cfg_file), AF, np.random.default_rng(0)).plant
    assert plant.wakes.trail and plant.rotor_drag
    off = loopback_fleet(load_config(None, n_sim=2), AF, np.random.default_rng(0)).plant
    assert not (off.wakes.trail or off.rotor_drag)
