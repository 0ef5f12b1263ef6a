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
    """GIVEN the axis maps T (ENU <-> NED) and F (FLU <-> FRD), random vectors, and 20 random
    attitudes with some quaternion signs flipped (q and -q are one attitude)
    WHEN vectors and attitudes are converted and converted back
    THEN T and F are proper rotations (det 1), the vector maps are v T^T and v F^T and their
    own inverses, the attitude map is R_ned_frd = T R F with unit quaternions, and the round
    trip returns each attitude up to sign."""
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
    """GIVEN ENU yaw 90 deg (facing north), nose 20 deg up and 10 deg right wing down: in NED yaw
    0, pitch +20 deg, roll +10 deg.  The yaw catches a missing x/y swap, the pitch a missing
    FLU -> FRD flip (nose up is a negative rotation about FLU y), and roll keeps its sign in
    both, so a flip applied to every angle fails too; rates (0.1, 0.2, 0.3) rad/s FLU
    WHEN the group codec encodes the command for vehicle 7 and pymavlink decodes it
    THEN it is a SET_ATTITUDE_TARGET to (7, 1) with type mask 0 from the base component and
    time_boot_ms 12346, whose attitude is the NED angles, whose body rates are (0.1, -0.2,
    -0.3) FRD and whose thrust is 0.46."""
    q_enu = _enu_quat(math.pi / 2, -math.radians(20), math.radians(10))
    codec = mb.GroupCodec([7])
    # the group node's one call, here for one vehicle
    sat, _ = codec.control([0], 12346, q_enu[None], np.array([[0.1, 0.2, 0.3]]), np.array([0.46]), *ZERO3)
    msg, = _parse(sat)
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
    """GIVEN a group codec for vehicles 1, 2, 3
    WHEN it encodes 300 control ticks, each followed by the ATT_POS_MOCAP frames of the log
    THEN each vehicle's setpoints are numbered 0, 1, ... mod 256 on their own, and logging
    does not advance the links' sequences."""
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
    """GIVEN a reference whose position, velocity and acceleration have three distinct components
    each (a missing x/y swap or z flip cannot pass), and a mocap pose facing north
    WHEN the codec makes the log's POSITION_TARGET_LOCAL_NED and ATT_POS_MOCAP frames and
    pymavlink decodes them
    THEN the target comes from the log's own component, in MAV_FRAME_LOCAL_NED with yaw and
    yaw rate ignored, and each vector is the NED one; the mocap frame's time is the clock's Unix
    time in microseconds, its position NED, its attitude the NED identity, and its covariance
    marked unknown (NaN)."""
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
    """GIVEN a vehicle (system 3) sending five ATTITUDE_QUATERNION frames and an armed, flying
    HEARTBEAT, of which frame 2 is lost and frame 4 corrupted (its CRC fails), with a frame of
    system 4 in between
    WHEN the bytes are fed to system 3's telemetry, then a frame with sequence 0 (a reboot)
    THEN only the good frames of system 3 come out (three attitudes and the heartbeat), both
    gaps in its sequence count as lost (2), the bad frames are counted, the state is armed and
    flying at the feed time, and the jump back does not count 250 lost frames."""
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
    out = tel.feed(b"".join(frames[:2] + frames[3:4] + [bytes(corrupt), stray, frames[5]]), now=2.0)
    assert [m.get_type() for m in out] == ["ATTITUDE_QUATERNION"] * 3 + ["HEARTBEAT"]
    assert tel.lost == 2 and tel.frames == 4 and tel.bad >= 2
    assert tel.armed and tel.fw_state == "flying" and tel.last_frame == 2.0
    # a jump back (a reboot)
    veh.seq = 0
    tel.feed(veh.attitude_quaternion_encode(0, 1, 0, 0, 0, 0, 0, 0).pack(veh), now=3.0)
    assert tel.lost == 2


def test_only_acknowledgements_addressed_to_the_base_station_are_taken_and_few_are_kept():
    """GIVEN vehicle 3's acknowledgements of arm commands: one to a ground station (255/0,
    what the vehicle sends a QGroundControl that shares its link), one to system 254, one to
    the base station (255/190); then 100 more to the base station that nobody reads
    WHEN they are fed to its telemetry
    THEN only the base station's is taken as the answer to our arm (the result of a
    ground station's arm is not ours to believe), the other two are counted as foreign, and
    of the 100 unread ones only the newest ACKS_KEPT are kept (the list emptied never)."""
    from microswarm.bridge.mavlink.telemetry import ACKS_KEPT
    veh = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    frames = [veh.command_ack_encode(arm, result, 0, 0, target_system=ts, target_component=tc).pack(veh)
              for result, ts, tc in ((mavlink.MAV_RESULT_DENIED, 255, 0), (mavlink.MAV_RESULT_DENIED, 254, 190),
                                     (mavlink.MAV_RESULT_ACCEPTED, 255, 190))]
    tel = VehicleTelemetry(3)
    tel.feed(b"".join(frames), now=1.0)
    assert tel.take_arm_ack() == mavlink.MAV_RESULT_ACCEPTED and tel.take_arm_ack() is None
    assert tel.foreign_acks == 2
    flood = [veh.command_ack_encode(arm, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 255, 190).pack(veh) for _ in range(100)]
    tel.feed(b"".join(flood), now=2.0)
    assert len(tel.acks) == ACKS_KEPT


def test_quat_conversion_matches_attitude_command_from_controller_matrix():
    """GIVEN a controller attitude matrix R_des with yaw, pitch and roll all non-zero
    WHEN it goes through a quaternion to NED/FRD
    THEN the result is T R_des F computed on the matrix directly."""
    R = Rotation.from_euler("ZYX", [1.1, 0.3, -0.2]).as_matrix()
    qn = mb.quat_enu_flu_to_ned_frd(quat_from_matrix(R))
    np.testing.assert_allclose(matrix_from_quat(qn), T @ R @ F, atol=1e-12)


def test_group_codec_frames_and_their_two_streams():
    """GIVEN a group codec for vehicle 9 facing north, and a VirtualClock
    WHEN it makes an arm command, a setpoint, the log's position target and a mocap frame
    THEN the arm command arms system 9, the setpoint is the NED identity with FRD rates and its
    time, the target is NED (position and vz), the mocap time is the clock's Unix time, and
    the link's frames (arm, setpoint) and the log's (target, mocap) count their sequences
    separately, each under its own component."""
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


def test_a_spoofed_heartbeat_out_of_the_vehicles_sequence_changes_nothing():
    """GIVEN vehicle 3 flying, its stream at sequence numbers 0..29 (heartbeat flying at 29)
    WHEN one HEARTBEAT saying terminated arrives from system 3 component 1 with sequence 200
    (a spoofer on its address, no signing: it cannot know the vehicle's counter), then two
    more in a row (201, 202), each between the vehicle's own frames; then the vehicle's own
    heartbeat, in sequence, saying failsafe; then the vehicle reboots (its stream restarts at
    0) and says disarmed after 20 frames
    THEN the spoofs change nothing (still flying, armed; each counted as unconfirmed), the
    vehicle's own failsafe is believed once its stream has gone on saying it for CONFIRM_WINDOW
    (it would stop the setpoints), the rebooted stream is taken after
    STREAM_SWITCH frames and its disarmed believed; a 30-frame loss burst in between is
    counted as lost, not as a reboot."""
    from microswarm.bridge.mavlink.telemetry import CONFIRM_FRAMES, CONFIRM_WINDOW, STREAM_SWITCH
    veh = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)

    def att():
        f = veh.attitude_quaternion_encode(0, 1, 0, 0, 0, 0, 0, 0).pack(veh)
        veh.seq = (veh.seq + 1) % 256
        return f

    def hb(state, armed=True):
        f = veh.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                                 mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0, FW_STATES.index(state),
                                 mavlink.MAV_STATE_ACTIVE).pack(veh)
        veh.seq = (veh.seq + 1) % 256
        return f
    spoofer = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    tel = VehicleTelemetry(3)
    tel.feed(b"".join([att() for _ in range(29)] + [hb("flying")]), now=1.0)
    assert tel.fw_state == "flying" and tel.armed
    for k in range(3):
        spoofer.seq = 200 + k
        spoof = spoofer.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0,
                                         FW_STATES.index("terminated"), mavlink.MAV_STATE_FLIGHT_TERMINATION).pack(spoofer)
        tel.feed(spoof + att(), now=2.0 + k)
    assert tel.fw_state == "flying" and tel.armed and tel.unconfirmed == 3
    tel.feed(hb("failsafe"), now=6.0)
    assert tel.fw_state == "flying"                # it would stop the setpoints: confirmed first
    tel.feed(b"".join(att() for _ in range(CONFIRM_FRAMES)), now=6.05 + CONFIRM_WINDOW)
    assert tel.fw_state == "failsafe"
    lost_before = tel.lost
    veh.seq = (veh.seq + 30) % 256                 # 30 frames lost on the air
    tel.feed(b"".join(att() for _ in range(STREAM_SWITCH)), now=7.0)
    assert tel.lost == lost_before + 30
    veh.seq = 0                                    # a reboot
    tel.feed(b"".join([att() for _ in range(STREAM_SWITCH)] + [hb("disarmed", armed=False)]), now=8.0)
    tel.feed(b"".join(att() for _ in range(CONFIRM_FRAMES)), now=8.05 + CONFIRM_WINDOW)
    assert tel.fw_state == "disarmed" and not tel.armed
