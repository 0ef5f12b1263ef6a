"""Rotor drag (Faessler, Franchi and Scaramuzza 2018's linear model, the coefficient scaled from
Förster 2015's Crazyflie 2.0 identification) in the plant, and the controller's drag-aware
feed-forward, against closed forms written here.  docs/physics.md "Rotor drag"."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from microswarm.airframe import GRAVITY, load_airframe
from microswarm.bridge.control import PositionController, PositionGains
from microswarm.bridge.loopback.plant import Plant, rotor_drag_force
from microswarm.config import load_config
from microswarm.errors import ConfigError
from microswarm.trajectory import FlatState

AF = load_airframe()
WH = AF.hover_rotor_speed
K = AF.rotor_drag_coefficient
DT = 1.0 / 600.0


def test_rotor_drag_is_in_the_rotor_plane_and_linear_in_air_speed_and_rotor_speed():
    """GIVEN a vehicle tilted 30 deg about an axis that is neither b1 nor b2, moving at
    (1.0, -2.0, 0.5) m/s through still air with unequal rotor speeds (a model on the world's
    horizontal plane, on the full velocity, or on one rotor's speed would differ)
    WHEN rotor_drag_force is evaluated, and again at twice the air speed and twice the rotors
    THEN it is -k sum(w) (v - (v . b3) b3): perpendicular to b3, and doubling either doubles
    it; a velocity along b3 gives none."""
    R = Rotation.from_rotvec(math.radians(30) * np.array([0.6, 0.8, 0.0])).as_matrix()
    b3 = R[:, 2][None]
    w = np.array([[1100.0, 1200.0, 1300.0, 1250.0]])
    v = np.array([[1.0, -2.0, 0.5]])
    f = rotor_drag_force(K, w, b3, v)
    want = -K * w.sum() * (v[0] - (v[0] @ b3[0]) * b3[0])
    np.testing.assert_allclose(f[0], want, rtol=1e-12)
    assert abs(f[0] @ b3[0]) < 1e-15
    np.testing.assert_allclose(rotor_drag_force(K, 2 * w, b3, v), 2 * f, rtol=1e-12)
    np.testing.assert_allclose(rotor_drag_force(K, w, b3, 2 * v), 2 * f, rtol=1e-12)
    np.testing.assert_allclose(rotor_drag_force(K, w, b3, 3.0 * b3), 0.0, atol=1e-15)


def test_airframe_coefficient_is_foersters_scaled_by_rotor_radius_cubed():
    """GIVEN the micro75 airframe (R = 4 cm) and Förster 2015's Crazyflie 2.0 in-plane
    coefficient 9.1785e-7 kg/rad for its 45 mm propellers
    WHEN the airframe's rotor_drag_coefficient is read
    THEN it is that value times (R / 0.0225 m)^3, to its 3 written digits, and at hover
    the mass-normalised drag 4 k w_h / m is 0.3-0.4 1/s (the order Faessler et al. identified
    for their 0.7 kg vehicle)."""
    assert K == pytest.approx(9.1785e-7 * (AF.prop_radius / 0.0225) ** 3, rel=2e-3)
    assert 0.3 < 4 * K * WH / AF.mass < 0.4


@pytest.mark.parametrize("rotor_drag", [False, True])
def test_plant_decelerates_by_linear_and_rotor_drag(rotor_drag):
    """GIVEN one level vehicle at hover rotor speed moving at 2 m/s in x and 1 m/s in z,
    still air (no disturbance), with and without rotor drag
    WHEN one 600 Hz step is taken
    THEN its horizontal deceleration is (c_d + 4 k w_h) v_x / m with rotor drag and c_d v_x / m
    without, and rotor drag takes nothing from the vertical (along b3) motion."""
    p = Plant(AF, 1, np.random.default_rng(0), disturbance=None, rotor_drag=rotor_drag)
    p.set_pose(0, (0.0, 0.0, 1.0))
    p.rotor_speed[:] = WH
    p.vel[0] = (2.0, 0.0, 1.0)
    p.step(np.full((1, 4), WH), DT)
    ax = (p.vel[0, 0] - 2.0) / DT
    c = AF.drag_coefficient + (4 * K * WH if rotor_drag else 0.0)
    assert ax == pytest.approx(-c * 2.0 / AF.mass, rel=1e-9)
    az = (p.vel[0, 2] - 1.0) / DT
    assert az == pytest.approx(-AF.drag_coefficient * 1.0 / AF.mass, rel=1e-6)


def _ref(vel):
    z = np.zeros((1, 3))
    return FlatState(np.array([[0.0, 0.0, 1.0]]), np.array([vel], float), z, z, z, np.zeros(1), np.zeros(1))


def test_drag_feedforward_tilts_against_the_drag_at_the_reference_velocity():
    """GIVEN a level vehicle exactly on a reference moving at 2 m/s in x (no error, no
    acceleration), the paper's controller and the drag-aware one
    WHEN each is updated once
    THEN the paper's commands level flight (nothing against the drag: the lag it leaves), the
    drag-aware one tilts forward so that the horizontal force is (c_d + 4 k w_h) 2 m/s and
    its vertical part the weight (Faessler et al. 2018's m R D R^T v_T)."""
    pos, vel, R = np.array([[0.0, 0.0, 1.0]]), np.array([[2.0, 0.0, 0.0]]), np.eye(3)[None]
    paper = PositionController(AF, 1).update(pos, vel, R, _ref((2.0, 0.0, 0.0)), 0.01)
    np.testing.assert_allclose(paper.R_des[0], np.eye(3), atol=1e-12)
    gains = PositionGains.default(AF)
    aware = PositionController(AF, 1, PositionGains(gains.kp, gains.kv, gains.ki, gains.i_limit, gains.max_tilt,
                                                    drag_feedforward=True))
    cmd = aware.update(pos, vel, R, _ref((2.0, 0.0, 0.0)), 0.01)
    b3 = cmd.R_des[0][:, 2]
    drag = (AF.drag_coefficient + 4 * K * WH) * 2.0
    assert b3[0] / b3[2] == pytest.approx(drag / (AF.mass * GRAVITY), rel=1e-12)
    assert b3[1] == pytest.approx(0.0, abs=1e-15)
    # u1 = F_des . b3_measured, b3 level: the weight
    assert cmd.thrust[0] * AF.max_thrust == pytest.approx(AF.mass * GRAVITY, rel=1e-12)


@pytest.mark.parametrize("text, key", [
    ("[sim]\nrotor_drag = \"yes\"\n", "sim.rotor_drag"),
    ("[sim]\nwake_trail = true\n", "sim.wake_trail"),
    ("[control]\ndrag_feedforward = 1\n", "control.drag_feedforward"),
])
def test_bad_drag_and_trail_switches_name_file_and_key(tmp_path, text, key):
    """GIVEN a config with a non-boolean rotor_drag, a wake trail without downwash (a trail of
    wakes that are not modelled), or a numeric drag_feedforward
    WHEN it is loaded
    THEN ConfigError names the file and the key."""
    p = tmp_path / "flight.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(p)
    assert err.value.file == str(p) and err.value.key == key
