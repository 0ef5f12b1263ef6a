"""MAVLink boundary: frame conversions and frames decoded by pymavlink's own parser."""
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from scipy.spatial.transform import Rotation

from microswarm.bridge.mavlink import boundary as mb
from microswarm.rotations import matrix_from_quat, quat_from_matrix
from microswarm.bridge.mavlink.telemetry import FW_STATES, VehicleTelemetry
from microswarm.clock import VirtualClock

T = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
F = np.diag([1.0, -1.0, -1.0])


def _parse(frames, src=mb.BASE_SYSTEM):
    mav = mavlink.MAVLink(None)
    msgs = [m for f in frames for m in (mav.parse_buffer(f) or [])]
    assert len(msgs) == len(frames) and all(m.get_srcSystem() == src for m in msgs)
    return msgs


def ZERO3_N(n):
    """Reference position, velocity and acceleration of n vehicles at rest at the origin."""
    return np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))


ZERO3 = ZERO3_N(1)


def _enu_quat(yaw, pitch, roll):
    """ENU/FLU attitude from ZYX angles (yaw about z up, then pitch about y left, roll about x)."""
    q = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat(scalar_first=True)
    return q


def test_conversions_are_proper_rotations_and_involutions():
    assert np.linalg.det(T) == pytest.approx(1.0) and np.linalg.det(F) == pytest.approx(1.0)
    rng = np.random.default_rng(0)
    v = rng.normal(size=(6, 3))
    np.testing.assert_allclose(mb.enu_to_ned(v), v @ T.T)
    np.testing.assert_allclose(mb.flu_to_frd(v), v @ F.T)
    np.testing.assert_allclose(mb.ned_to_enu(mb.enu_to_ned(v)), v)
    np.testing.assert_allclose(mb.frd_to_flu(mb.flu_to_frd(v)), v)
    # attitude: R_ned_frd = T R F, for random attitudes (flip some signs: q and -q are one attitude)
    q = Rotation.random(20, random_state=1).as_quat(scalar_first=True) * rng.choice([-1, 1], (20, 1))
    qn = mb.quat_enu_flu_to_ned_frd(q)
    Rn = matrix_from_quat(qn)
    np.testing.assert_allclose(Rn, T @ matrix_from_quat(q) @ F, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rn), 1.0)
    np.testing.assert_allclose(np.linalg.norm(qn, axis=1), 1.0)
    back = mb.quat_ned_frd_to_enu_flu(qn)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)


def test_set_attitude_target_yawed_and_pitched_decodes_to_ned():
    # GIVEN ENU yaw 90 deg (facing north) with nose 20 deg up and a roll of 10 deg to the right:
    # in NED that is yaw 0, pitch +20 deg (FRD: nose up is positive pitch), roll +10 deg
    # (right wing down).  Yaw alone (90 deg vs 0) catches a missing x/y swap; the pitch
    # catches a missing FLU->FRD flip (in FLU nose up is a *negative* rotation about y), while
    # roll keeps its sign (right wing down is positive about the forward axis in both), so a
    # flip applied to every angle fails too.
    q_enu = _enu_quat(math.pi / 2, -math.radians(20), math.radians(10))
    codec = mb.GroupCodec([7])
    # WHEN encoded (the group node's one call, here for one vehicle) and decoded by pymavlink
    sat, _ = codec.control([0], 12346, q_enu[None], np.array([[0.1, 0.2, 0.3]]), np.array([0.46]), *ZERO3)
    msg, = _parse(sat)
    # THEN
    assert msg.get_type() == "SET_ATTITUDE_TARGET"
    assert (msg.target_system, msg.target_component, msg.type_mask) == (7, 1, 0)
    assert msg.get_srcComponent() == mb.BASE_COMPONENT
    assert msg.time_boot_ms == 12346
    yaw, pitch, roll = Rotation.from_quat(msg.q, scalar_first=True).as_euler("ZYX")
    np.testing.assert_allclose([yaw, pitch, roll], [0.0, math.radians(20), math.radians(10)], atol=1e-6)
    np.testing.assert_allclose([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate],
                               [0.1, -0.2, -0.3], rtol=1e-6)
    assert msg.thrust == pytest.approx(0.46, rel=1e-6)


def test_each_vehicle_link_has_its_own_sequence():
    codec = mb.GroupCodec([1, 2, 3])
    level, rows = np.tile([1.0, 0, 0, 0], (3, 1)), np.arange(3)
    seqs = []
    for k in range(300):
        sat, _ = codec.control(rows, k * 10, level, np.zeros((3, 3)), np.full(3, 0.5), *ZERO3_N(3))
        codec.att_pos_mocap(rows, np.full(3, 10_000 * k, np.uint64), np.tile([0, 0, 1.0], (3, 1)), level, False)
        seqs.append([m.get_seq() for m in _parse(sat)])
    seqs = np.array(seqs)
    # logging does not advance the links' sequences; each link counts 0, 1, ... mod 256
    np.testing.assert_array_equal(seqs, np.tile((np.arange(300) % 256)[:, None], (1, 3)))


def test_position_target_and_mocap_frames_for_the_log():
    codec = mb.GroupCodec([4])
    # three distinct components per vector: a missing x/y swap or z flip cannot pass
    ref = [np.array([v]) for v in ([1.0, 2.0, 0.5], [0.1, -0.2, 0.3], [1.0, -0.5, 0.3])]
    _, log = codec.control([0], 1000, np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)), np.array([0.5]), *ref)
    pt, = _parse(log, src=mb.BASE_SYSTEM)
    assert pt.get_srcComponent() == mavlink.MAV_COMP_ID_LOG     # the log's own stream (DESIGN.md)
    assert pt.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert pt.type_mask == mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    np.testing.assert_allclose([pt.x, pt.y, pt.z], [2.0, 1.0, -0.5], rtol=1e-6)
    np.testing.assert_allclose([pt.vx, pt.vy, pt.vz], [-0.2, 0.1, -0.3], rtol=1e-6)
    np.testing.assert_allclose([pt.afx, pt.afy, pt.afz], [-0.5, 1.0, -0.3], rtol=1e-6)

    clock = VirtualClock(start=1.0)
    q_enu = _enu_quat(math.pi / 2, 0.0, 0.0)
    usec = np.array(clock.unix_usec([0.987654]), np.uint64)
    m, = _parse(codec.att_pos_mocap([0], usec, np.array([[1.0, 2.0, 0.5]]), q_enu[None], False))
    assert m.get_type() == "ATT_POS_MOCAP" and m.time_usec == round(clock.unix_time(0.987654) * 1e6)
    np.testing.assert_allclose([m.x, m.y, m.z], [2.0, 1.0, -0.5], rtol=1e-6)
    np.testing.assert_allclose(m.q, [1, 0, 0, 0], atol=1e-7)     # facing north = NED identity
    assert math.isnan(m.covariance[0])


def test_vehicle_telemetry_counts_loss_bad_frames_and_reads_state():
    # GIVEN a vehicle (system 3) sending ATTITUDE_QUATERNION and an armed, flying HEARTBEAT
    veh = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    frames = []
    for k in range(5):
        frames.append(veh.attitude_quaternion_encode(1000 + k, 1, 0, 0, 0, 0, 0, 0).pack(veh))
        veh.seq = (veh.seq + 1) % 256
    hb = veh.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                              mavlink.MAV_MODE_FLAG_SAFETY_ARMED, FW_STATES.index("flying"), mavlink.MAV_STATE_ACTIVE)
    frames.append(hb.pack(veh))
    other = mavlink.MAVLink(None, srcSystem=4, srcComponent=1)
    stray = other.attitude_quaternion_encode(0, 1, 0, 0, 0, 0, 0, 0).pack(other)
    corrupt = bytearray(frames[4])
    corrupt[12] ^= 0xFF                                       # payload byte: the CRC fails
    tel = VehicleTelemetry(3)
    # WHEN frame 2 is lost, frame 4 arrives corrupted, and a frame of system 4 comes in
    out = tel.feed(b"".join(frames[:2] + frames[3:4] + [bytes(corrupt), stray, frames[5]]), now=2.0)
    # THEN the good frames of system 3 come out; both gaps in its sequence count as lost
    assert [m.get_type() for m in out] == ["ATTITUDE_QUATERNION"] * 3 + ["HEARTBEAT"]
    assert tel.lost == 2 and tel.frames == 4 and tel.bad >= 2
    assert tel.armed and tel.fw_state == "flying" and tel.last_frame == 2.0
    # AND a jump back (a reboot) is not counted as 250 lost frames
    veh.seq = 0
    tel.feed(veh.attitude_quaternion_encode(0, 1, 0, 0, 0, 0, 0, 0).pack(veh), now=3.0)
    assert tel.lost == 2


def test_quat_conversion_matches_attitude_command_from_controller_matrix():
    # R_des -> quaternion -> NED agrees with T R_des F computed on the matrix directly
    R = Rotation.from_euler("ZYX", [1.1, 0.3, -0.2]).as_matrix()
    qn = mb.quat_enu_flu_to_ned_frd(quat_from_matrix(R))
    np.testing.assert_allclose(matrix_from_quat(qn), T @ R @ F, atol=1e-12)


def test_group_codec_frames_and_their_two_streams():
    clock = VirtualClock(start=2.5)
    codec = mb.GroupCodec([9])
    q_enu = _enu_quat(math.pi / 2, 0.0, 0.0)                 # facing north: NED identity
    arm = codec.arm(0, True)
    sat, ptl = codec.control([0], 2500, q_enu[None], np.array([[0.1, 0.2, 0.3]]), np.array([0.5]),
                             np.array([[1.0, 2, 3]]), np.array([[0.0, 0, 1]]), np.zeros((1, 3)))
    usec = np.array(clock.unix_usec([2.49]), np.uint64)
    frames = [arm, sat[0], ptl[0], codec.att_pos_mocap([0], usec, np.array([[1.0, 2, 3]]), q_enu[None],
                                                                      False)[0]]
    arm, sat, pt, mocap = _parse(frames)
    assert arm.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and arm.param1 == 1 and arm.target_system == 9
    np.testing.assert_allclose(sat.q, [1, 0, 0, 0], atol=1e-7)
    np.testing.assert_allclose([sat.body_roll_rate, sat.body_pitch_rate, sat.body_yaw_rate], [0.1, -0.2, -0.3], rtol=1e-6)
    assert sat.time_boot_ms == 2500
    np.testing.assert_allclose([pt.x, pt.y, pt.z, pt.vz], [2, 1, -3, -1])
    assert pt.type_mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    assert mocap.time_usec == round(clock.unix_time(2.49) * 1e6)
    # link frames and log frames count separately, each under its own component
    assert [m.get_seq() for m in (arm, sat, pt, mocap)] == [0, 1, 0, 1]
    assert [m.get_srcComponent() for m in (arm, sat, pt, mocap)] == [mb.BASE_COMPONENT] * 2 + [mavlink.MAV_COMP_ID_LOG] * 2
