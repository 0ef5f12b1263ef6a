"""The firmware's MAVLink adapter and failsafe state machine, driven through the
sim fleet with frames made and decoded by pymavlink (the base station is 255/190).

Sensors are at rest (gyro 0, accel (0, 0, 9.81)); one fleet.step is one 600 Hz tick.
"""
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from scipy.spatial.transform import Rotation

from microswarm.airframe import GRAVITY, load_airframe

fw = pytest.importorskip("microswarm.bridge.loopback.firmware")

AF = load_airframe()
RATE = 600
T = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]])   # ENU <-> NED
F = np.diag([1, -1, -1])                            # FLU <-> FRD
TYPE_ATTITUDE_IGNORE = 128
LYING_HEADER = bytes([0xFD, 255, 0, 0, 0, 255, 190, 76, 0, 0])   # magic, len 255, flags, seq, sys, comp, msgid


class Station:
    """The base station's side: a pymavlink codec (255/190) and a fleet at rest."""

    def __init__(self, sysids=(1,)):
        try:
            self.fleet = fw.FirmwareFleet(list(sysids))
        except fw.FirmwareNotBuilt as exc:
            pytest.fail(str(exc))
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        n = len(sysids)
        self.gyro = np.zeros((n, 3))
        self.accel = np.tile([0.0, 0.0, GRAVITY], (n, 1))
        self.out = [bytearray() for _ in sysids]   # the radio drains every tick

    def send(self, msg, i=0):
        return self.fleet.rx(i, msg.pack(self.mav))

    def step(self, k=1):
        for _ in range(k):
            rotors = self.fleet.step(self.gyro, self.accel)
            for i, buf in enumerate(self.out):
                buf += self.fleet.tx(i)
        return rotors

    def received(self, i=0):
        data = bytes(self.out[i]) + self.fleet.tx(i)
        self.out[i].clear()
        return [m for m in self.rx.parse_buffer(data) or []
                if not isinstance(m, mavlink.MAVLink_bad_data)]

    def state(self, i=0):
        return self.fleet.status(i)["state_name"]

    def arm(self, target=1, arm=True):
        return self.send(self.mav.command_long_encode(target, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                      0, 1.0 if arm else 0.0, 0, 0, 0, 0, 0, 0))

    def setpoint(self, q_ned=(1, 0, 0, 0), rates=(0, 0, 0), thrust=0.5, mask=0, target=1, i=0):
        return self.send(self.mav.set_attitude_target_encode(0, target, 1, mask, list(q_ned), *rates,
                                                             thrust), i)

    def fly(self):
        """Arm, step, send a setpoint, step: the vehicle is flying."""
        self.arm()
        self.step()
        self.setpoint(thrust=0.5)
        self.step()


def q_ned_of_enu(q_enu):
    """NED/FRD quaternion of an ENU/FLU one, from the matrices of docs/conventions.md."""
    r = Rotation.from_quat([*q_enu[1:], q_enu[0]]).as_matrix()
    x, y, z, w = Rotation.from_matrix(T @ r @ F).as_quat()
    return np.array([w, x, y, z])


# ---------------- frames in, frames out ----------------

def test_heartbeat_and_attitude_telemetry_decode_with_pymavlink():
    """GIVEN one disarmed vehicle (system 1) at rest, level in ENU with body x east
    WHEN it runs 1 s (600 ticks) and its telemetry is decoded by pymavlink
    THEN it sent one HEARTBEAT (quadrotor, standby, not armed, custom mode 0), 45..55
    ATTITUDE_QUATERNION (50 Hz default) and two SYS_STATUS (2 Hz), all from 1/1; the attitude
    is NED yaw +90 deg (the ENU level pose through T and F, up to sign), and the sequence
    numbers count 0, 1, ... mod 256."""
    st = Station()
    st.step(RATE)                                           # 1 s at rest
    msgs = st.received()
    kinds = [m.get_type() for m in msgs]
    assert kinds.count("HEARTBEAT") == 1
    assert 45 <= kinds.count("ATTITUDE_QUATERNION") <= 55   # 50 Hz default
    assert kinds.count("SYS_STATUS") == 2                   # 2 Hz default
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.system_status == mavlink.MAV_STATE_STANDBY
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 0
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 for m in msgs)
    # level in ENU with body x east = yaw +90 deg in NED
    att = [m for m in msgs if m.get_type() == "ATTITUDE_QUATERNION"][-1]
    q = np.array([att.q1, att.q2, att.q3, att.q4])
    ref = q_ned_of_enu([1, 0, 0, 0])
    assert min(abs(q - ref).max(), abs(q + ref).max()) < 1e-5
    seqs = [m.get_seq() for m in msgs]
    assert seqs == [s % 256 for s in range(len(seqs))]


def test_each_vehicle_has_its_own_sequence_numbers():
    """GIVEN two vehicles, systems 3 and 7
    WHEN they run 1 s
    THEN each one's frames carry only its own system id and its own sequence from 0."""
    st = Station(sysids=(3, 7))
    st.step(RATE)
    for i, sysid in enumerate((3, 7)):
        msgs = st.received(i)
        assert {m.get_srcSystem() for m in msgs} == {sysid}
        assert [m.get_seq() for m in msgs][:20] == list(range(20))


def test_arm_command_is_acked_to_the_sender_and_shows_in_heartbeat():
    """GIVEN a disarmed vehicle
    WHEN the base station (255/190) sends COMMAND_LONG arm and the vehicle runs 1 s
    THEN the frame is accepted, a COMMAND_ACK (arm/disarm, accepted) is addressed to 255/190,
    and the heartbeat shows the armed flag."""
    st = Station()
    assert st.arm() == 1
    st.step(RATE)
    msgs = st.received()
    ack = next(m for m in msgs if m.get_type() == "COMMAND_ACK")
    assert ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_setpoint_attitude_is_converted_from_ned_once():
    """GIVEN an armed vehicle level at rest and a setpoint of 0.2 rad roll about FLU b1 in ENU
    terms, sent in NED/FRD (converted twice or not at all, the sign or axis would be wrong)
    WHEN the setpoint's tick runs
    THEN the vehicle is flying with one setpoint accepted, the moment is eq. 6 of the ENU
    target (e_R about +b1 is -sin 0.2: a positive roll moment kR sin 0.2, within 5 %), the
    other moments are zero, and the thrust is 0.5 of max thrust."""
    st = Station()
    st.arm()
    st.step()
    q_des_enu = Rotation.from_rotvec([0.2, 0, 0])
    x, y, z, w = q_des_enu.as_quat()
    st.setpoint(q_ned=q_ned_of_enu([w, x, y, z]), thrust=0.5)
    st.step()
    s = st.fleet.status(0)
    assert s["state_name"] == "flying" and s["setpoints_accepted"] == 1
    # eq. 6: e_R about +b1 is -sin(0.2) -> positive roll moment
    kr = AF.attitude_kr[0]
    assert s["moment_cmd"][0] == pytest.approx(kr * math.sin(0.2), rel=0.05)
    assert abs(s["moment_cmd"][1]) < 1e-4 and abs(s["moment_cmd"][2]) < 1e-4
    assert s["thrust_cmd"] == pytest.approx(0.5 * AF.max_thrust, rel=1e-5)


def test_rate_only_setpoint_flies_body_rates_in_flu():
    """GIVEN an armed vehicle at rest
    WHEN a rate-only setpoint (attitude ignored) of FRD pitch rate +10 rad/s arrives
    THEN it is accepted and the pitch moment is -kw * 10 (FLU -10 rad/s about b2: the FRD ->
    FLU flip is made once)."""
    st = Station()
    st.arm()
    st.step()
    # FRD pitch rate +10 rad/s is FLU -10 about b2
    st.setpoint(q_ned=(0, 0, 0, 0), rates=(0, 10.0, 0), thrust=0.6, mask=TYPE_ATTITUDE_IGNORE)
    st.step()
    s = st.fleet.status(0)
    assert s["setpoints_accepted"] == 1
    assert s["moment_cmd"][1] == pytest.approx(-AF.attitude_kw[1] * 10.0, rel=1e-3)


@pytest.mark.parametrize("field", ["q", "rate", "thrust", "thrust_range", "norm"])
def test_invalid_setpoint_is_rejected_and_never_reaches_a_motor(field):
    """GIVEN a flying vehicle after one good setpoint, and a bad setpoint each: a NaN quaternion,
    an infinite rate, a NaN thrust, thrust 1.5 (above 1), a quaternion of norm 1.01
    WHEN the bad setpoint's tick runs
    THEN it is counted as rejected (the good one stays the only one accepted) and the rotor
    commands stay finite, unchanged (within 0.1 %) and within the rotor speed limit."""
    st = Station()
    st.arm()
    st.step()
    st.setpoint(thrust=0.5)
    before = st.step()
    kw = {"q": dict(q_ned=(math.nan, 0, 0, 0)), "rate": dict(rates=(0, math.inf, 0)),
          "thrust": dict(thrust=math.nan), "thrust_range": dict(thrust=1.5),
          "norm": dict(q_ned=(1.01, 0, 0, 0))}[field]
    st.setpoint(**kw)
    rotors = st.step()
    s = st.fleet.status(0)
    assert s["setpoints_rejected"] == 1 and s["setpoints_accepted"] == 1
    assert np.all(np.isfinite(rotors)) and np.allclose(rotors, before, rtol=1e-3)
    assert np.all(rotors <= AF.rotor_speed_max)


def test_params_list_read_and_set():
    """GIVEN a vehicle at rest
    WHEN the base station requests the parameter list, sets a writable gain (ATT_KR_X) and a
    read-only airframe value (AF_MASS), and reads TEL_ATT_HZ
    THEN the list holds param_count values that equal the airframe file (ATT_KR_X, AF_MASS,
    FS_THRUST = 0.9 of hover thrust); the echoes show the gain set to 0.05, the mass unchanged
    and the attitude telemetry rate at 50 Hz."""
    st = Station()
    st.send(st.mav.param_request_list_encode(1, 1))
    st.step(100)
    values = {m.param_id: m for m in st.received() if m.get_type() == "PARAM_VALUE"}
    assert len(values) == next(iter(values.values())).param_count
    assert values["ATT_KR_X"].param_value == pytest.approx(AF.attitude_kr[0])
    assert values["AF_MASS"].param_value == pytest.approx(AF.mass)
    assert values["FS_THRUST"].param_value == pytest.approx(0.9 * AF.hover_thrust_normalised, rel=1e-5)
    # writable: set and echoed
    st.send(st.mav.param_set_encode(1, 1, b"ATT_KR_X", 0.05, mavlink.MAV_PARAM_TYPE_REAL32))
    # read-only airframe value: the echo keeps the old value
    st.send(st.mav.param_set_encode(1, 1, b"AF_MASS", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    st.send(st.mav.param_request_read_encode(1, 1, b"TEL_ATT_HZ", -1))
    st.step()
    echo = {m.param_id: m.param_value for m in st.received() if m.get_type() == "PARAM_VALUE"}
    assert echo["ATT_KR_X"] == pytest.approx(0.05)
    assert echo["AF_MASS"] == pytest.approx(AF.mass)
    assert echo["TEL_ATT_HZ"] == pytest.approx(50.0)


def test_telemetry_rate_is_a_parameter():
    """GIVEN a vehicle at rest whose TEL_ATT_HZ is set to 100
    WHEN it runs 1 s
    THEN it sends 95..101 ATTITUDE_QUATERNION (not the 50 of the default)."""
    st = Station()
    st.send(st.mav.param_set_encode(1, 1, b"TEL_ATT_HZ", 100.0, mavlink.MAV_PARAM_TYPE_REAL32))
    st.step(RATE)
    kinds = [m.get_type() for m in st.received()]
    assert 95 <= kinds.count("ATTITUDE_QUATERNION") <= 101


def test_malformed_frames_are_counted_and_dropped():
    """GIVEN a frame with a bad CRC, a truncated frame followed by good ones, a good frame the
    vehicle does not handle (SYSTEM_TIME), a setpoint for system 9, the base station's
    heartbeat and garbage bytes
    WHEN they are fed to vehicle 1's parser one by one
    THEN the bad CRC completes no frame and is counted; the parser resynchronises after the
    truncated frame (good frames counted, the damage counted as bad CRC or dropped); the
    unhandled frame and the foreign setpoint are dropped (two) and not counted as frames; the
    heartbeat is accepted as a frame; garbage completes nothing."""
    st = Station()
    good = st.mav.system_time_encode(0, 0).pack(st.mav)     # valid, but not a message the vehicle handles
    cmd = st.mav.param_request_read_encode(1, 1, b"EST_KP", -1)
    frame = cmd.pack(st.mav)
    bad_crc = bytearray(cmd.pack(st.mav))
    bad_crc[-1] ^= 0xFF
    assert st.fleet.rx(0, bytes(bad_crc)) == 0
    s = st.fleet.status(0)
    assert s["rx_bad_crc"] == 1 and s["rx_frames"] == 0
    # truncated frame, then good frames: the parser resynchronises
    st.fleet.rx(0, frame[:10])
    for _ in range(4):
        st.fleet.rx(0, cmd.pack(st.mav))
    s = st.fleet.status(0)
    assert s["rx_frames"] >= 2 and s["rx_bad_crc"] + s["rx_dropped"] >= 2
    # a good frame the vehicle does not handle (SYSTEM_TIME), and one for another system
    before = st.fleet.status(0)
    st.fleet.rx(0, good)
    st.setpoint(target=9)
    s = st.fleet.status(0)
    assert s["rx_ignored"] == before["rx_ignored"] + 2 and s["rx_frames"] == before["rx_frames"]
    assert s["rx_dropped"] == before["rx_dropped"]         # well formed: not counted as a drop
    # the base station's HEARTBEAT is normal traffic: accepted, not dropped
    st.fleet.rx(0, st.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(st.mav))
    assert st.fleet.status(0)["rx_frames"] == s["rx_frames"] + 1
    # garbage bytes alone complete no frame
    assert st.fleet.rx(0, bytes(range(0, 250, 3))) == 0


def test_a_datagram_with_a_lying_header_cannot_swallow_the_next_commands():
    """GIVEN vehicle 1 and a packet holding only a MAVLink 2 header that announces 255
    payload bytes (what a hostile or broken sender puts in one UDP datagram)
    WHEN it arrives, followed by six valid COMMAND_LONG packets (arm requests), each its own
    packet as the radio and UDP deliver them
    THEN all six are acknowledged and the broken one is counted as dropped: a packet is a
    unit, so the parser starts each afresh.  (A parser that carried the header across packet
    boundaries took the next 255 bytes, about four of these frames, as its payload and
    acknowledged none of them; an emergency stop sent then would have been lost.)"""
    st = Station()
    before = st.fleet.status(0)["rx_dropped"]
    assert st.fleet.rx(0, LYING_HEADER) == 0
    acked = 0
    for k in range(6):
        st.arm(arm=k % 2 == 0)
        st.step()
        acked += sum(1 for m in st.received() if m.get_type() == "COMMAND_ACK"
                     and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    assert acked == 6
    assert st.fleet.status(0)["rx_dropped"] == before + 1


def test_a_frame_cut_by_the_end_of_its_packet_is_dropped_not_completed_by_the_next():
    """GIVEN a valid COMMAND_LONG split in two packets (a frame never spans two on the radio)
    WHEN the halves arrive as two packets
    THEN no frame is completed and both halves are dropped (counted), and the next whole frame
    is acknowledged: a stream parser would have joined the halves into a command nobody
    sent as one."""
    st = Station()
    frame = st.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(st.mav)
    before = st.fleet.status(0)
    assert st.fleet.rx(0, frame[:20]) == 0 and st.fleet.rx(0, frame[20:]) == 0
    s = st.fleet.status(0)
    assert s["rx_frames"] == before["rx_frames"] and s["rx_dropped"] >= before["rx_dropped"] + 1
    assert st.arm() == 1


def arm_acks(st):
    return sum(1 for m in st.received() if m.get_type() == "COMMAND_ACK"
               and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM)


def arm_frames(st, k):
    return [st.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                       float(j % 2 == 0), 0, 0, 0, 0, 0, 0).pack(st.mav)
            for j in range(k)]


@pytest.mark.parametrize("read_size", [1, 7, 64, 10_000])
def test_a_byte_stream_recovers_at_the_next_start_byte_after_a_lying_length(read_size):
    """GIVEN vehicle 1's byte stream (the wire, parsed like a radio on a UART) carrying the
    header that announces 255 payload bytes, then six valid arm/disarm COMMAND_LONGs
    (41 bytes each: the header takes the first 245 bytes after it, about six frames)
    WHEN the stream arrives in reads of 1, 7, 64 or all bytes
    THEN all six are acknowledged: the frame the header began fails its CRC, and its bytes
    after the start byte are parsed again, where the first command's start byte is.  (A
    parser that only goes on after a bad frame acknowledged none of the six.)"""
    st = Station()
    stream = LYING_HEADER + b"".join(arm_frames(st, 6))
    for k in range(0, len(stream), read_size):
        st.fleet.rx_wired(0, stream[k:k + read_size])
    st.step()
    assert arm_acks(st) == 6
    assert st.fleet.status(0)["rx_bad_crc"] + st.fleet.status(0)["rx_dropped"] >= 1


def test_a_truncated_frame_in_a_stream_loses_only_itself():
    """GIVEN a stream of the first 10 bytes of a command (its sender reset mid-frame), then
    three whole commands
    WHEN it arrives in one read
    THEN the three are acknowledged: the truncated frame took the start of the first one as
    its payload and failed its CRC, and the re-scan found the first one's start byte."""
    st = Station()
    cut, *whole = arm_frames(st, 4)
    st.fleet.rx_wired(0, cut[:10] + b"".join(whole))
    st.step()
    assert arm_acks(st) == 3


def test_a_packet_with_a_lying_header_keeps_the_frames_behind_it():
    """GIVEN one radio packet (a UDP datagram) holding the header that announces 255 bytes,
    then three valid commands
    WHEN it arrives
    THEN the three are acknowledged and the broken frame is counted as dropped: the frame
    cut by the packet's end is parsed again from the byte after its start byte."""
    st = Station()
    before = st.fleet.status(0)["rx_dropped"]
    assert st.fleet.rx(0, LYING_HEADER + b"".join(arm_frames(st, 3))) == 3
    st.step()
    assert arm_acks(st) == 3
    assert st.fleet.status(0)["rx_dropped"] >= before + 1


def test_nested_lying_headers_cost_bounded_work_and_the_stream_recovers():
    """GIVEN 20 kB of back-to-back lying headers, every 10th byte a start byte announcing 255
    bytes (the worst case for a re-scanning parser: each re-scan finds another)
    WHEN they arrive in one read, then one valid command per read (one per tick), 40 reads
    THEN the read's re-scans are budgeted (at most its length plus one frame of bytes parsed
    again: under 100 re-scans of about 266 bytes, where an unbounded parser re-scans from
    each of the 2000 start bytes, 266 bytes each, about 27 parser steps per byte received:
    too many for the Cortex-M3 at 5.8 kB/s); the commands swallowed by the last headers are
    lost, but within 10 reads (410 bytes, under two frames' length) every command is
    acknowledged, each in its own tick."""
    st = Station()
    st.fleet.rx_wired(0, LYING_HEADER * 2000)
    resyncs = st.fleet.status(0)["rx_resync"]
    acks = []
    for frame in arm_frames(st, 40):
        st.fleet.rx_wired(0, frame)
        st.step()
        acks.append(arm_acks(st))
    assert 1 <= resyncs < 100
    assert acks[10:] == [1] * 30


def test_mocap_yaw_corrects_estimate_about_z():
    """GIVEN a vehicle at rest (gyro 0: it cannot sense yaw) and mocap saying ENU yaw 0.5 rad
    WHEN 100 ATT_POS_MOCAP frames arrive, one every 6 ticks (100 Hz)
    THEN the estimate's yaw is 0.5 rad within 0.01 and its pitch and roll stay under 1 mrad."""
    st = Station()
    st.step(10)
    q_enu = Rotation.from_euler("z", 0.5)
    x, y, z, w = q_enu.as_quat()
    qn = q_ned_of_enu([w, x, y, z])
    for _ in range(100):
        st.send(st.mav.att_pos_mocap_encode(0, list(qn), 0, 0, 0))
        st.step(6)
    q = st.fleet.status(0)["q_est"]
    yaw = Rotation.from_quat([*q[1:], q[0]]).as_euler("ZYX")
    assert yaw[0] == pytest.approx(0.5, abs=0.01) and abs(yaw[1]) < 1e-3 and abs(yaw[2]) < 1e-3


# ---------------- failsafe timings ----------------

def run_until_change(st, limit):
    """Ticks until the state changes (the tick that changed it is counted)."""
    s0 = st.state()
    for k in range(1, limit + 1):
        st.step()
        if st.state() != s0:
            return k, st.state()
    return None, s0


def test_disarmed_rotors_zero_and_armed_idle_then_disarm_after_one_second():
    """GIVEN a disarmed vehicle
    WHEN it is armed and gets no setpoint
    THEN the rotors are zero while disarmed, at idle (rotor_speed_min) on the arming tick, and
    it disarms exactly 600 ticks (1.0 s) after the arming tick, rotors zero again."""
    st = Station()
    assert np.all(st.step() == 0)
    st.arm()
    rotors = st.step()                          # arming tick
    assert st.state() == "armed" and np.allclose(rotors, AF.rotor_speed_min)
    k, s = run_until_change(st, 2 * RATE)
    assert s == "disarmed" and k == RATE        # 600 ticks = 1.0 s after the arming tick
    assert np.all(st.step() == 0)


def test_flying_to_failsafe_at_0p2_s_and_back_on_setpoint():
    """GIVEN a vehicle flying on one setpoint
    WHEN no further setpoint arrives, and then one does
    THEN it enters failsafe exactly 120 ticks (0.2 s) after the setpoint's tick with thrust
    0.9 m g, and the next setpoint brings it back to flying."""
    st = Station()
    st.arm()
    st.step()
    st.setpoint(thrust=0.5)
    st.step()                                   # the setpoint's tick
    assert st.state() == "flying"
    k, s = run_until_change(st, RATE)
    assert s == "failsafe" and k == int(0.2 * RATE)
    status = st.fleet.status(0)
    assert status["thrust_cmd"] == pytest.approx(0.9 * AF.mass * GRAVITY, rel=1e-4)
    st.setpoint(thrust=0.5)
    st.step()
    assert st.state() == "flying"


def test_failsafe_to_disarmed_at_1_s_motors_off():
    """GIVEN a vehicle flying on one setpoint
    WHEN no further setpoint arrives
    THEN it goes through failsafe to disarmed exactly 600 ticks (1.0 s) after the last
    setpoint, rotors zero."""
    st = Station()
    st.fly()
    k, s = run_until_change(st, RATE)
    k2, s2 = run_until_change(st, 2 * RATE)
    assert s2 == "disarmed" and k + k2 == RATE  # 1.0 s after the last setpoint
    assert np.all(st.step() == 0)


def test_flight_termination_latches_until_reset():
    """GIVEN a flying vehicle
    WHEN it gets DO_FLIGHTTERMINATION, then an arm command and a setpoint, then 1 s, then a reset
    THEN the rotors stop at once and stay zero while terminated, the arm is DENIED, the
    heartbeat says FLIGHT_TERMINATION with custom mode 4; only the reset ends it (disarmed),
    after which it arms again."""
    st = Station()
    st.fly()
    st.send(st.mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 0, 0, 0, 0, 0, 0))
    assert np.all(st.step() == 0) and st.state() == "terminated"
    st.arm()
    st.setpoint(thrust=0.5)
    assert np.all(st.step(10) == 0) and st.state() == "terminated"
    acks = [m for m in st.received() if m.get_type() == "COMMAND_ACK"]
    assert acks[-1].result == mavlink.MAV_RESULT_DENIED
    st.step(RATE)
    hb = [m for m in st.received() if m.get_type() == "HEARTBEAT"]
    assert hb[-1].system_status == mavlink.MAV_STATE_FLIGHT_TERMINATION and hb[-1].custom_mode == 4
    st.fleet.reset(0)
    assert st.state() == "disarmed"
    st.arm()
    st.step()
    assert st.state() == "armed"


def test_tx_overflow_is_counted_and_stream_stays_parseable():
    """GIVEN a vehicle whose radio is not drained for 3 s
    WHEN it keeps sending telemetry
    THEN the transmit overflow is counted, and what is in the buffer decodes to whole
    telemetry frames of the expected kinds and nothing else: not one byte of bad data (a
    frame cut by the overflow would leave some)."""
    st = Station()
    for _ in range(3 * RATE):                  # nobody drains for 3 s
        st.fleet.step(st.gyro, st.accel)
    s = st.fleet.status(0)
    assert s["tx_overflow"] > 0
    data = st.fleet.tx(0)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    msgs = parser.parse_buffer(data) or []
    assert msgs and not [m for m in msgs if isinstance(m, mavlink.MAVLink_bad_data)]
    assert sum(len(m.get_msgbuf()) for m in msgs) == len(data)
    assert all(m.get_type() in ("HEARTBEAT", "EXTENDED_SYS_STATE", "ATTITUDE_QUATERNION", "SYS_STATUS") for m in msgs)


def test_missing_library_raises_a_clear_error(monkeypatch, tmp_path):
    """GIVEN the firmware library's path pointing where nothing is built
    WHEN a fleet is made
    THEN FirmwareNotBuilt is raised, telling to run "make setup"."""
    monkeypatch.setattr(fw._library, "path", tmp_path / "libmsfw.so")    # not built: nothing there
    monkeypatch.setattr(fw._library, "_lib", None)
    with pytest.raises(fw.FirmwareNotBuilt, match="make setup"):
        fw.FirmwareFleet([1])


def _signed(key: bytes, timestamp: int, **kw) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, **kw)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 0
    mav.signing.timestamp = timestamp
    return mav


def test_a_signed_vehicle_refuses_unsigned_and_replayed_commands_and_signs_its_replies():
    """GIVEN vehicle 1 with a MAVLink 2 signing key, a base station signing with the same key
    (pymavlink's signing), a spoofer on the link without the key, and a recording of the
    base station's signed flight termination
    WHEN the spoofer sends an unsigned arm, the station a signed arm, the station its signed
    termination, then the vehicle is rebooted and the recorded termination is replayed
    THEN the unsigned arm is refused (no acknowledgement, one bad signature counted), the
    signed one is acknowledged with a frame signed by the vehicle (pymavlink verifies it with
    the key), the termination terminates, and its replay after the reboot is refused and
    counted (the vehicle kept its timestamps): an attacker who can reach the link can
    neither command the vehicle nor repeat what it heard."""
    from microswarm.signing import timestamp_now
    key = bytes(range(32))
    ts = timestamp_now()
    st = Station()
    st.fleet.set_signing_key(key, ts)
    st.rx.signing.secret_key = key                        # the station's receiver verifies
    spoofer = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    arm = spoofer.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert st.fleet.rx(0, arm.pack(spoofer)) == 0
    st.step(3)
    assert not [m for m in st.received() if m.get_type() == "COMMAND_ACK"]
    assert st.fleet.status(0)["rx_bad_signature"] == 1 and st.state() == "disarmed"
    station = _signed(key, ts + 10, srcSystem=255, srcComponent=190)
    assert st.fleet.rx(0, station.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                      0, 1, 0, 0, 0, 0, 0, 0).pack(station)) == 1
    st.step(3)
    acks = [m for m in st.received() if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert acks[0].get_signed() and st.state() == "armed"
    term = station.command_long_encode(1, 1, mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 0, 0, 0, 0, 0, 0).pack(station)
    assert st.fleet.rx(0, term) == 1
    st.step(3)
    assert st.state() == "terminated"
    st.fleet.reset(0)                                     # a reboot: counters start over, keys do not
    st.step(3)
    assert st.state() == "disarmed" and st.fleet.status(0)["rx_bad_signature"] == 0
    assert st.fleet.rx(0, term) == 0                      # the recording, replayed
    st.step(3)
    assert st.state() == "disarmed" and st.fleet.status(0)["rx_bad_signature"] == 1


def test_outside_its_geofence_a_vehicle_ignores_setpoints_whatever_the_link_says():
    """GIVEN a flying vehicle whose geofence is set over PARAM_SET to the box x, y in [-1, 1] m,
    z up to 2 m (GF_*, enabled), and setpoints streamed at 100 Hz throughout
    WHEN the mocap position it is sent (ATT_POS_MOCAP, NED) is inside, then 0.5 m beyond the
    +x wall (x_ENU = y_NED = 1.5), then inside again
    THEN inside it flies the setpoints; outside it ignores them: failsafe (level, descending)
    after FS_SP_TIMEOUT (0.2 s), its status says outside; back inside, the next setpoint
    makes it fly again.  The same positions with the fence disabled (the default) change
    nothing: the fence is the only cause."""
    def run(enabled: bool):
        st = Station()
        for name, value in (("GF_X_MIN", -1.0), ("GF_X_MAX", 1.0), ("GF_Y_MIN", -1.0), ("GF_Y_MAX", 1.0),
                            ("GF_Z_MAX", 2.0), ("GF_ENABLE", 1.0 if enabled else 0.0)):
            st.send(st.mav.param_set_encode(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32))
        st.fly()
        states = []
        for y_ned in (0.0, 1.5, 0.0):                     # NED y is ENU x
            for k in range(60):                           # 0.6 s at 100 Hz, a mocap sample each time
                st.send(st.mav.att_pos_mocap_encode(0, [1, 0, 0, 0], 0.0, y_ned, -1.0))
                st.setpoint(thrust=0.5)
                st.step(6)
            states.append((st.state(), st.fleet.status(0)["outside_fence"]))
        return states
    assert run(True) == [("flying", 0), ("failsafe", 1), ("flying", 0)]
    assert run(False) == [("flying", 0), ("flying", 0), ("flying", 0)]


def test_a_signing_key_is_installed_over_the_wire_only():
    """GIVEN a vehicle without a key, and a SETUP_SIGNING frame (MAVLink's key installation:
    key and initial timestamp) for it
    WHEN the frame arrives over the radio, then over the wire (the bench UART), then an
    all-zero key over the wire
    THEN over the radio it is ignored (an unsigned arm is still accepted after it); over the
    wire the key is installed (an unsigned arm is refused and counted, a signed one
    acknowledged); the all-zero key, over the wire too and unsigned, turns signing off (an
    unsigned arm is accepted again): whoever can reach the radio cannot install or remove a
    key, whoever holds the vehicle can."""
    from microswarm.signing import timestamp_now
    key, ts = bytes(range(1, 33)), timestamp_now()
    st = Station()
    setup = st.mav.setup_signing_encode(1, 1, list(key), ts).pack(st.mav)
    assert st.fleet.rx(0, setup) == 0                      # over the radio: dropped
    assert st.arm() == 1 and st.fleet.status(0)["rx_bad_signature"] == 0
    st.step()
    st.arm(arm=False)
    st.step()
    assert st.fleet.rx_wired(0, st.mav.setup_signing_encode(1, 1, list(key), ts).pack(st.mav)) == 1
    assert st.arm() == 0 and st.fleet.status(0)["rx_bad_signature"] == 1
    station = _signed(key, ts + 10, srcSystem=255, srcComponent=190)
    assert st.fleet.rx(0, station.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                      0, 1, 0, 0, 0, 0, 0, 0).pack(station)) == 1
    st.step()
    assert st.state() == "armed"
    assert st.fleet.rx_wired(0, st.mav.setup_signing_encode(1, 1, [0] * 32, 0).pack(st.mav)) == 1
    assert st.arm(arm=False) == 1                          # unsigned, accepted: signing is off


def _answers(st, msg, ticks=2):
    st.send(msg)
    st.step(ticks)
    return st.received()


def _ack(msgs, command):
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]
    assert len(acks) == 1, msgs
    return acks[0].result


def test_the_vehicle_tells_tools_what_it_speaks_and_acknowledges_every_command():
    """GIVEN vehicle 1 at rest and a ground station's requests made by pymavlink
    WHEN it asks for the autopilot's capabilities (the command and REQUEST_MESSAGE 148), its
    landed state (REQUEST_MESSAGE 245), arms with COMMAND_INT, and sends a command the
    vehicle does not have (NAV_TAKEOFF) as COMMAND_LONG and as COMMAND_INT
    THEN every command gets exactly one COMMAND_ACK: accepted, accepted, accepted, accepted
    (armed), unsupported, unsupported; AUTOPILOT_VERSION says MAVLink 2, float parameters,
    COMMAND_INT, attitude targets and flight termination, and not missions, FTP or position
    targets (so tools do not try them), version 0.1.0; EXTENDED_SYS_STATE says on the ground."""
    st = Station()
    cmd = st.mav.command_long_encode
    msgs = _answers(st, cmd(1, 1, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0))
    assert _ack(msgs, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES) == mavlink.MAV_RESULT_ACCEPTED
    (v,) = [m for m in msgs if m.get_type() == "AUTOPILOT_VERSION"]
    caps = v.capabilities
    for bit in ("MAVLINK2", "PARAM_FLOAT", "COMMAND_INT", "SET_ATTITUDE_TARGET", "FLIGHT_TERMINATION"):
        assert caps & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
    for bit in ("MISSION_INT", "MISSION_FLOAT", "FTP", "SET_POSITION_TARGET_LOCAL_NED", "MISSION_FENCE"):
        assert not caps & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
    assert v.flight_sw_version >> 8 == (0 << 16) | (1 << 8) | 0
    msgs = _answers(st, cmd(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
    assert _ack(msgs, mavlink.MAV_CMD_REQUEST_MESSAGE) == mavlink.MAV_RESULT_ACCEPTED
    assert [m.get_type() for m in msgs].count("AUTOPILOT_VERSION") == 1
    msgs = _answers(st, cmd(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 245, 0, 0, 0, 0, 0, 0))
    assert [m.landed_state for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"] == [mavlink.MAV_LANDED_STATE_ON_GROUND]
    arm_int = st.mav.command_int_encode(1, 1, 0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0)
    assert _ack(_answers(st, arm_int), mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == mavlink.MAV_RESULT_ACCEPTED
    assert st.state() == "armed"
    takeoff = mavlink.MAV_CMD_NAV_TAKEOFF
    assert _ack(_answers(st, cmd(1, 1, takeoff, 0, 0, 0, 0, 0, 0, 0, 1.0)), takeoff) == mavlink.MAV_RESULT_UNSUPPORTED
    takeoff_int = st.mav.command_int_encode(1, 1, 0, takeoff, 0, 0, 0, 0, 0, 0, 0, 0, 1.0)
    assert _ack(_answers(st, takeoff_int), takeoff) == mavlink.MAV_RESULT_UNSUPPORTED


def test_mission_and_ftp_requests_are_refused_at_once_not_left_to_time_out():
    """GIVEN vehicle 1 and requests of the mission protocol (download, upload, clear) and of
    MAVLink FTP (open @PARAM/param.pck, what MAVProxy and MAVSDK try first)
    WHEN each arrives
    THEN within the next tick a MISSION_ACK with MAV_MISSION_UNSUPPORTED answers each mission
    request (its mission type echoed) and an FTP NAK answers the FTP one (sequence + 1, the
    refused opcode, error UnknownCommand): a client fails fast instead of waiting seconds."""
    st = Station()
    for req in (st.mav.mission_request_list_encode(1, 1, 0), st.mav.mission_count_encode(1, 1, 3, 2),
                st.mav.mission_clear_all_encode(1, 1, 1)):
        acks = [m for m in _answers(st, req, ticks=1) if m.get_type() == "MISSION_ACK"]
        assert len(acks) == 1 and acks[0].type == mavlink.MAV_MISSION_UNSUPPORTED
        assert acks[0].mission_type == req.mission_type and acks[0].target_system == 255
    payload = bytearray(251)
    payload[0:2] = (41).to_bytes(2, "little")
    payload[3], payload[4] = 4, 16                      # OpenFileRO, path length
    payload[12:28] = b"@PARAM/param.pck"
    msgs = _answers(st, st.mav.file_transfer_protocol_encode(0, 1, 1, list(payload)), ticks=1)
    (nak,) = [m for m in msgs if m.get_type() == "FILE_TRANSFER_PROTOCOL"]
    p = bytes(nak.payload)
    assert int.from_bytes(p[0:2], "little") == 42 and p[3] == 129 and p[5] == 4 and p[12] == 7


def test_a_refused_parameter_set_says_why_and_repeats_the_value_in_force():
    """GIVEN vehicle 1's parameters
    WHEN a ground station sets and reads a name that does not exist, sets EST_KP out of its
    range, and sets the read-only AF_MASS
    THEN it gets PARAM_ERROR DOES_NOT_EXIST for the first two (and no PARAM_VALUE: there is no
    such value; MAVSDK waited 3 s for the read), VALUE_OUT_OF_RANGE and READ_ONLY for the others, each followed by the PARAM_VALUE
    still in force: a refusal, not a timeout."""
    st = Station()
    real32 = mavlink.MAV_PARAM_TYPE_REAL32
    for ask in (st.mav.param_set_encode(1, 1, b"NO_SUCH", 1.0, real32), st.mav.param_request_read_encode(1, 1, b"NO_SUCH", -1)):
        msgs = _answers(st, ask, ticks=1)
        assert [m.error for m in msgs if m.get_type() == "PARAM_ERROR"] == [mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST]
        assert not [m for m in msgs if m.get_type() == "PARAM_VALUE"]
    for name, value, error in ((b"EST_KP", 1e9, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE),
                               (b"AF_MASS", 1.0, mavlink.MAV_PARAM_ERROR_READ_ONLY)):
        before = [m for m in _answers(st, st.mav.param_request_read_encode(1, 1, name, -1), 1)
                  if m.get_type() == "PARAM_VALUE"][0].param_value
        msgs = _answers(st, st.mav.param_set_encode(1, 1, name, value, real32), ticks=1)
        kinds = [m.get_type() for m in msgs if m.get_type() in ("PARAM_ERROR", "PARAM_VALUE")]
        assert kinds == ["PARAM_ERROR", "PARAM_VALUE"], (name, kinds)
        assert [m.error for m in msgs if m.get_type() == "PARAM_ERROR"] == [error]
        assert [m.param_value for m in msgs if m.get_type() == "PARAM_VALUE"] == [before]


def test_message_intervals_are_settable_for_the_streams_that_have_a_rate():
    """GIVEN vehicle 1 sending ATTITUDE_QUATERNION at its default 50 Hz
    WHEN a ground station sets its interval to 100 ms (SET_MESSAGE_INTERVAL), reads it back
    (GET_MESSAGE_INTERVAL), tries the heartbeat's and an unknown message's, then disables
    SYS_STATUS (-1)
    THEN the first is accepted and 1 s brings 9..11 ATTITUDE_QUATERNION; the read-back says
    100000 us; the heartbeat's is denied (fixed at 1 Hz) and the unknown one unsupported; with
    SYS_STATUS disabled, 2 s bring none."""
    st = Station()
    cmd = st.mav.command_long_encode
    interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    assert _ack(_answers(st, cmd(1, 1, interval, 0, att, 100000, 0, 0, 0, 0, 0)), interval) == mavlink.MAV_RESULT_ACCEPTED
    st.step(RATE)
    assert 9 <= [m.get_type() for m in st.received()].count("ATTITUDE_QUATERNION") <= 11
    msgs = _answers(st, cmd(1, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, att, 0, 0, 0, 0, 0, 0))
    assert [m.interval_us for m in msgs if m.get_type() == "MESSAGE_INTERVAL"] == [100000]
    assert _ack(_answers(st, cmd(1, 1, interval, 0, 0, 100000, 0, 0, 0, 0, 0)), interval) == mavlink.MAV_RESULT_DENIED
    assert _ack(_answers(st, cmd(1, 1, interval, 0, 9999, 100000, 0, 0, 0, 0, 0)), interval) == mavlink.MAV_RESULT_UNSUPPORTED
    sys_status = mavlink.MAVLINK_MSG_ID_SYS_STATUS
    assert _ack(_answers(st, cmd(1, 1, interval, 0, sys_status, -1, 0, 0, 0, 0, 0)), interval) == mavlink.MAV_RESULT_ACCEPTED
    st.step(2 * RATE)
    assert "SYS_STATUS" not in [m.get_type() for m in st.received()]


def test_heartbeats_carry_landed_state_health_and_a_mode_no_tool_misnames():
    """GIVEN vehicle 1 at rest, then armed, then terminated
    WHEN its telemetry runs
    THEN each HEARTBEAT comes with an EXTENDED_SYS_STATE (on the ground); SYS_STATUS reports
    the pre-arm check present and healthy while it can arm and unhealthy once terminated (what
    MAVSDK's is_armable reads); the HEARTBEAT's base mode has no custom-mode flag, so
    pymavlink names no ArduCopter mode (it showed AUTO for failsafe and GUIDED for terminated),
    while custom_mode still carries the state (0 disarmed, 1 armed, 4 terminated)."""
    from pymavlink import mavutil
    st = Station()
    st.step(RATE)
    msgs = st.received()
    kinds = [m.get_type() for m in msgs]
    assert kinds.count("EXTENDED_SYS_STATE") == kinds.count("HEARTBEAT") >= 1
    prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    sys = [m for m in msgs if m.get_type() == "SYS_STATUS"][-1]
    assert sys.onboard_control_sensors_present & prearm and sys.onboard_control_sensors_health & prearm
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"][-1]
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.custom_mode == 0
    assert mavutil.mode_string_v10(hb).startswith("Mode(")
    st.arm()
    st.step(3)
    assert [m.custom_mode for m in st.received() if m.get_type() == "HEARTBEAT"][-1] == 1
    st.send(st.mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 0, 0, 0, 0, 0, 0))
    st.step(RATE)
    msgs = st.received()
    assert [m.custom_mode for m in msgs if m.get_type() == "HEARTBEAT"][-1] == 4
    sys = [m for m in msgs if m.get_type() == "SYS_STATUS"][-1]
    assert sys.onboard_control_sensors_present & prearm and not sys.onboard_control_sensors_health & prearm


def soc_of(volts, amps):
    """The numpy reference: the state of charge whose open-circuit voltage is the terminal
    voltage plus the internal resistance's drop (the plant's model, inverted by brentq)."""
    from scipy.optimize import brentq
    from microswarm.bridge.loopback.plant import lipo_open_circuit_voltage
    v_oc = volts / AF.battery_cells + AF.battery_cell_resistance * amps
    f = lambda s: float(lipo_open_circuit_voltage(s, AF.battery_ocv)) - v_oc   # noqa: E731
    return 0.0 if f(0.0) >= 0 else 1.0 if f(1.0) <= 0 else brentq(f, 0.0, 1.0, xtol=1e-12)


def test_sys_status_reports_the_packs_voltage_current_and_charge():
    """GIVEN three vehicles whose packs (the plant's 2S Li-Po model) hold 90 %, 50 % and 7 % and
    deliver the hover's 15 W, so that their terminal voltage sags under the current, and a
    fourth whose battery is not measured
    WHEN their ADC readings reach the firmware and 1 s of telemetry runs
    THEN SYS_STATUS (decoded by pymavlink) carries each voltage [mV] and current [cA] as read,
    and the charge to within 1 % of the numpy reference (the open-circuit curve inverted at the
    terminal voltage plus R I: the sag is not taken for discharge, 50 % under load reads 50, not
    the 37 of the loaded voltage alone); the unmeasured one reports unknown (UINT16_MAX, -1, -1)."""
    from microswarm.bridge.loopback.plant import battery_terminal_voltage
    socs = np.array([0.9, 0.5, 0.07])
    volts = battery_terminal_voltage(socs, 15.0, AF)
    amps = 15.0 / volts
    st = Station(sysids=(1, 2, 3, 4))
    st.fleet.set_battery(np.r_[volts, np.nan], np.r_[amps, np.nan])
    st.step(RATE)
    for i in range(4):
        sys = [m for m in st.received(i) if m.get_type() == "SYS_STATUS"][-1]
        if i == 3:
            assert (sys.voltage_battery, sys.current_battery, sys.battery_remaining) == (65535, -1, -1)
            continue
        assert sys.voltage_battery == round(volts[i] * 1000)
        assert sys.current_battery == round(amps[i] * 100)
        assert abs(sys.battery_remaining - 100 * soc_of(np.float32(volts[i]), np.float32(amps[i]))) <= 1.0
        assert abs(sys.battery_remaining - 100 * socs[i]) <= 1.0
    loaded_only = 100 * soc_of(volts[1], 0.0)
    assert loaded_only < 45                    # what ignoring the sag would have reported


def _fence_bits(sys_status) -> tuple[bool, bool, bool]:
    bit = mavlink.MAV_SYS_STATUS_GEOFENCE
    return (bool(sys_status.onboard_control_sensors_present & bit), bool(sys_status.onboard_control_sensors_enabled & bit),
            bool(sys_status.onboard_control_sensors_health & bit))


def test_sys_status_declares_the_geofence_present_enabled_and_healthy_unless_breached():
    """GIVEN vehicle 1 at rest with its fence off (the default), then GF_ENABLE 1 with the box
    x, y in [-1, 1] m (PARAM_SET)
    WHEN its SYS_STATUS is decoded by pymavlink while the mocap position it is sent
    (ATT_POS_MOCAP, NED) is inside, then 0.5 m beyond the +x wall, then inside again
    THEN MAV_SYS_STATUS_GEOFENCE is present throughout; enabled only once GF_ENABLE is 1; and
    healthy except while the vehicle is outside, off or on (MAVProxy announces "fence breach"
    whenever the health bit is clear: it did on every connect before the bit was declared);
    the breach and its end each bring a SYS_STATUS within a tick, not at the next 2 Hz one."""
    st = Station()
    st.step(RATE)
    assert _fence_bits([m for m in st.received() if m.get_type() == "SYS_STATUS"][-1]) == (True, False, True)
    for name, value in (("GF_X_MIN", -1.0), ("GF_X_MAX", 1.0), ("GF_Y_MIN", -1.0), ("GF_Y_MAX", 1.0),
                        ("GF_ENABLE", 1.0)):
        st.send(st.mav.param_set_encode(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32))
    seen = []
    for y_ned in (0.0, 1.5, 0.0):                           # NED y is ENU x
        st.step(RATE // 2 - 1)                              # the 2 Hz phase is not due in the next tick
        st.received()
        st.send(st.mav.att_pos_mocap_encode(0, [1, 0, 0, 0], 0.0, y_ned, -1.0))
        st.step(1)
        seen.append([_fence_bits(m) for m in st.received() if m.get_type() == "SYS_STATUS"])
    assert seen[0] == [] and seen[2] != []                  # only a change is sent at once
    assert seen[1] == [(True, True, False)] and seen[2][-1] == (True, True, True)


def test_standard_mode_requests_are_refused_at_once():
    """GIVEN vehicle 1 and the requests a ground station of the MAVLink standard-modes protocol
    makes (QGroundControl asks for AVAILABLE_MODES 435 one index at a time, others for all with
    param2 0, then CURRENT_MODE 436, AVAILABLE_MODES_MONITOR 437, DO_SET_STANDARD_MODE)
    WHEN each arrives
    THEN each gets one COMMAND_ACK, MAV_RESULT_UNSUPPORTED, within a tick: pymavlink's common dialect (the firmware's, generated from it) has the enum and the command
    but not the three messages, so the vehicle says at once that it has none, and the client's
    request ends instead of retrying to a timeout."""
    st = Station()
    cmd = st.mav.command_long_encode
    for msg_id, index in ((435, 1), (435, 0), (436, 0), (437, 0)):
        msgs = _answers(st, cmd(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, index, 0, 0, 0, 0, 0), ticks=1)
        assert _ack(msgs, mavlink.MAV_CMD_REQUEST_MESSAGE) == mavlink.MAV_RESULT_UNSUPPORTED, msg_id
    set_mode = mavlink.MAV_CMD_DO_SET_STANDARD_MODE
    msgs = _answers(st, cmd(1, 1, set_mode, 0, mavlink.MAV_STANDARD_MODE_LAND, 0, 0, 0, 0, 0, 0), ticks=1)
    assert _ack(msgs, set_mode) == mavlink.MAV_RESULT_UNSUPPORTED
