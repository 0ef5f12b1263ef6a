"""Attitude-level flights of the real C firmware in the numpy plant (paper 4.2, Fig. 5).

Each test flies one loopback vehicle in virtual time: the IMU model samples the plant at
600 Hz, the C firmware (``firmware_c``, through ``FirmwareFleet``) steps on it, the plant
integrates its rotor commands.  Setpoints are real MAVLink v2 bytes made by pymavlink
(``GroupCodec``, ENU/FLU in, NED/FRD on the wire) and fed to the vehicle's parser with
``FirmwareFleet.rx`` at 100 Hz, as the bridge streams them; replies are decoded by
pymavlink.  Default IMU noise and biases, default air disturbance, fixed seeds.

What is judged is the truth: angles from the plant's R, rates from the plant's omega, so
a frame flip at either MAVLink boundary, a wrong sign in eq. 6 or a swapped mixer row
shows up as a vehicle that turns the wrong way.

The bridge's position loop is replaced by a vertical-only hold computed from the plant's
truth (``Rig.thrust``): it keeps the vehicle at its height so that a test can run for a
second or two, and leaves roll, pitch and the horizontal motion to the firmware alone.
As the bridge does, the rig also sends the vehicle an ATT_POS_MOCAP at 10 Hz (the
plant's attitude with the mocap model's noise): the estimator corrects yaw and tilt
with it, and trusts its accelerometer less while it is fresh (in flight the
accelerometer reads thrust/m along b3, not gravity).
"""
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from microswarm.airframe import GRAVITY, load_airframe
from microswarm.bridge.mavlink.boundary import GroupCodec, flu_to_frd
from microswarm.bridge.mavlink.telemetry import VehicleTelemetry
from microswarm.clock import VirtualClock

fw = pytest.importorskip("microswarm.bridge.loopback.firmware")
from microswarm.bridge.loopback.fleet import LoopbackFleet  # noqa: E402

pytestmark = pytest.mark.flight      # every test flies the C firmware in the plant

AF = load_airframe()
HOVER = AF.hover_thrust_normalised          # u1 / max_thrust at hover, about 0.46
FW_RATE = 600                               # firmware tick [Hz] (FW_RATE_HZ)
SP_EVERY = 6                                # one setpoint per 6 ticks: 100 Hz, as the bridge
MOCAP_EVERY = 60                            # ATT_POS_MOCAP at 10 Hz (flight.mocap_to_vehicle_hz)
STEP = math.radians(20.0)                   # Fig. 5a-sized attitude step
FLIP_PEAK = math.radians(1850.0)            # Fig. 5b peak pitch rate [rad/s]
GYRO_RANGE_PITCH = AF.gyro_range[1]         # 2000 deg/s (paper 3.2)


def q_axis(axis, angle):
    """[w, x, y, z] of a rotation by angle [rad] about body x (0) or y (1)."""
    q = np.zeros(4)
    q[0], q[1 + axis] = math.cos(0.5 * angle), math.sin(0.5 * angle)
    return q


def roll_pitch(r):
    """(k, 3, 3) body-to-world R -> (roll, pitch) [rad], ZYX Euler angles."""
    roll = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    pitch = np.arctan2(-r[:, 2, 0], np.hypot(r[:, 2, 1], r[:, 2, 2]))
    return roll, pitch


def tilt(r):
    """(k, 3, 3) R -> angle [rad] between b3 and world up."""
    return np.arccos(np.clip(r[:, 2, 2], -1.0, 1.0))


class Rig:
    """One loopback vehicle, the base station's codec and telemetry (bridge/mavlink/telemetry.py), and a truth recorder."""

    def __init__(self, z0, seed):
        self.clock = VirtualClock()
        try:
            self.fleet = LoopbackFleet(AF, [1], [[0.0, 0.0, z0]], np.random.default_rng(seed))
        except fw.FirmwareNotBuilt as exc:
            pytest.fail(str(exc))
        self.codec = GroupCodec([1])      # the group node's boundary, for one vehicle
        self.telemetry = VehicleTelemetry(1)
        self.received = []
        self.z_ref = z0
        self.rng = np.random.default_rng(seed + 1000)
        self.t, self.R, self.omega, self.pos = [], [], [], []

    # --- the bridge's side ---------------------------------------------------------
    def send(self, frame: bytes) -> None:
        self.fleet.firmware.rx(0, frame)

    def replies(self, kind):
        return [m for m in self.received if m.get_type() == kind]

    def thrust(self, tilt_cmd=0.0):
        """Normalised thrust of a vertical hold at z_ref (stand-in for eq. 5's z row),
        divided by cos(commanded tilt) so a tilted vehicle keeps its height."""
        p = self.fleet.plant
        acc = 36.0 * (self.z_ref - p.pos[0, 2]) - 12.0 * p.vel[0, 2]   # wn 6 rad/s, zeta 1
        return float(np.clip(HOVER * (1.0 + acc / GRAVITY) / max(math.cos(tilt_cmd), 0.5), 0.0, 1.0))

    def attitude(self, q, thrust):
        sat, _ = self.codec.control([0], int(round(self.clock.now() * 1e3)), np.asarray(q, float)[None],
                                    np.zeros((1, 3)), np.array([thrust]), *(np.zeros((1, 3)),) * 3)
        self.send(sat[0])

    def rates(self, w_flu, thrust):
        """SET_ATTITUDE_TARGET with the attitude ignored (rate-only mode), rates FLU [rad/s]."""
        # GroupCodec always sends type_mask 0; the same link stream and the same
        # FLU -> FRD map of the boundary, only the mask differs
        link = self.codec.batch.mav_link
        w = flu_to_frd(w_flu).tolist()
        msg = link.set_attitude_target_encode(int(round(self.clock.now() * 1e3)), 1, 1,
                                              mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
                                              [1.0, 0.0, 0.0, 0.0], *w, float(thrust))
        self.send(self.codec.batch.pack_link(0, msg))

    def mocap(self):
        """ATT_POS_MOCAP from the plant's truth with Vicon-class noise (3 mrad), as the bridge sends it."""
        from microswarm.rotations import exp_so3, rot_to_quat
        p = self.fleet.plant
        r = p.R[:1] @ exp_so3(0.003 * self.rng.standard_normal((1, 3)))
        usec = np.array(self.clock.unix_usec([self.fleet.time]), np.uint64)
        self.send(self.codec.att_pos_mocap([0], usec, p.pos[:1], rot_to_quat(r)[:1], True)[0])

    def set_param(self, name, value):
        link = self.codec.batch.mav_link
        self.send(self.codec.batch.pack_link(0, link.param_set_encode(1, 1, name.encode(), value,
                                                                       mavlink.MAV_PARAM_TYPE_REAL32)))

    # --- time ------------------------------------------------------------------------
    def fly(self, until, setpoint):
        """Tick to time ``until`` [s]; every 10 ms call setpoint(t) (which sends a frame)."""
        while self.fleet.time < until - 1e-9:
            if self.fleet.ticks % SP_EVERY == 0:
                setpoint(self.fleet.time)
            if self.fleet.ticks % MOCAP_EVERY == 0:
                self.mocap()
            self.fleet.advance_to(self.fleet.time + self.fleet.dt)
            self.clock.sleep_until(self.fleet.time)
            self.received += self.telemetry.feed(self.fleet.firmware.tx(0), self.clock.now())
            p = self.fleet.plant
            self.t.append(self.fleet.time)
            self.R.append(p.R[0].copy())
            self.omega.append(p.omega[0].copy())
            self.pos.append(p.pos[0].copy())

    def arm(self):
        """Arm with COMMAND_LONG; returns the COMMAND_ACK decoded by pymavlink."""
        self.send(self.codec.arm(0, True))
        self.fly(self.fleet.time + 1.0 / FW_RATE, lambda t: None)
        acks = self.replies("COMMAND_ACK")
        assert acks, "no COMMAND_ACK to the arm command"
        return acks[-1]

    def truth(self):
        return (np.array(self.t), np.array(self.R), np.array(self.omega), np.array(self.pos))


def step_metrics(t, y, t_step, size, window=0.4):
    """Rise time 10-90 %, settling time into +-5 % of the step (and staying there until
    t_step + window), overshoot fraction, of a step of ``size`` from y = 0 at t_step."""
    sel = (t >= t_step) & (t <= t_step + window)
    t, s = t[sel] - t_step, y[sel] / size
    rise = t[np.argmax(s >= 0.9)] - t[np.argmax(s >= 0.1)]
    outside = np.flatnonzero(np.abs(s - 1.0) > 0.05)
    settle = t[outside[-1] + 1] if len(outside) and outside[-1] + 1 < len(t) else (
        math.inf if len(outside) else 0.0)
    return rise, settle, max(0.0, s.max() - 1.0)


def hover_then(rig, t_cmd, axis, angle):
    """Attitude setpoints at 100 Hz: level until t_cmd, then ``angle`` about ``axis``."""
    def sp(t):
        a = angle if t >= t_cmd - 1e-9 else 0.0
        rig.attitude(q_axis(axis, a), rig.thrust(abs(a)))
    return sp


@pytest.mark.parametrize("axis,sign,seed", [(0, 1, 1), (0, -1, 2), (1, 1, 3), (1, -1, 4)],
                         ids=["roll+", "roll-", "pitch+", "pitch-"])
def test_attitude_step_settles_like_fig5a(axis, sign, seed):
    """GIVEN a vehicle armed over MAVLink and hovering at 1 m under level attitude setpoints,
    default parameters, mocap attitude at 10 Hz as the bridge sends it; steps positive and
    negative about x and about y (a sign error at either boundary, or a swapped roll/pitch
    mixer row, turns the vehicle the wrong way or about the wrong axis), one seed each
    WHEN a 20 deg attitude step is commanded at 1.5 s
    THEN the arm is acknowledged, the vehicle stays flying, and the true angle change (from
    the plant's R, relative to the angle when the step is sent) settles within 5 % in under
    0.2 s, overshoots less than 10 % (about critically damped), rises in 10..150 ms (it moved,
    and not by a jump), the other axis moves less than 2 deg, and the hover before was level
    (within 3 deg)."""
    rig = Rig(1.0, seed)
    ack = rig.arm()
    assert ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and ack.result == mavlink.MAV_RESULT_ACCEPTED
    t_cmd = 1.5
    rig.fly(2.0, hover_then(rig, t_cmd, axis, sign * STEP))
    assert rig.fleet.firmware.status(0)["state_name"] == "flying"

    t, r, _, _ = rig.truth()
    angles = roll_pitch(r)
    before = np.argmin(np.abs(t - t_cmd))          # the true angle when the step is sent:
    # the estimate's absolute tilt error (accelerometer and gyro biases, about 0.5 deg)
    # offsets the whole hover; a step is a change
    y = angles[axis] - angles[axis][before]
    other = angles[1 - axis] - angles[1 - axis][before]
    rise, settle, over = step_metrics(t, y, t_cmd, sign * STEP)
    print(f"{'roll' if axis == 0 else 'pitch'} {sign * 20:+d} deg: rise {1e3 * rise:.0f} ms, "
          f"settling (5 %) {1e3 * settle:.0f} ms, overshoot {100 * over:.1f} %, "
          f"cross-axis {math.degrees(np.abs(other[before:]).max()):.2f} deg")
    assert settle < 0.2
    assert over < 0.10
    assert 0.01 < rise < 0.15                     # it moved, and not by a jump of the setpoint
    assert np.abs(other[before:]).max() < math.radians(2.0)
    assert np.abs(angles[axis][:before]).max() < math.radians(3.0)   # the hover was level


def test_default_estimator_holds_a_20deg_roll():
    """GIVEN default parameters and mocap at 10 Hz, a vehicle hovering at 1 m
    WHEN a 20 deg roll is commanded at 1.5 s and held for 0.7 s
    THEN the true roll stays within 5 % of 20 deg from 0.2 s to 0.7 s after the step (Fig. 5a's
    flat top).  This failed (the true roll drifted at 11 deg/s) while the estimator took the
    accelerometer's thrust direction for gravity in flight; the mocap tilt correction and
    the lower accel weight while mocap is fresh fixed it."""
    rig = Rig(1.0, 1)
    rig.arm()
    rig.fly(2.2, hover_then(rig, 1.5, 0, STEP))
    t, r, _, _ = rig.truth()
    roll = roll_pitch(r)[0]
    held = (t >= 1.7) & (t <= 2.2)
    print(f"true roll 0.2 .. 0.7 s after the step: {np.degrees(roll[held].min()):.1f} .. "
          f"{np.degrees(roll[held].max()):.1f} deg")
    assert np.abs(roll[held] - STEP).max() < 0.05 * STEP


def flip_rate(t_rel, period, peak):
    """Triangular pitch-rate profile [rad/s]: 0 -> peak -> 0 over ``period`` [s]."""
    return peak * max(0.0, 1.0 - abs(2.0 * t_rel / period - 1.0))


def test_flip_about_y_like_fig5b():
    """GIVEN a vehicle hovering at 2 m (the flip costs about 1 m of height)
    WHEN a 360 deg flip about y is commanded as a body-rate profile in rate-only mode (type_mask
    ATTITUDE_IGNORE): the pitch rate ramps up to 1850 deg/s and back down, a triangle whose
    area is 2 pi, 4 pi / 1850 deg/s = 0.39 s long, with the thrust cut to half of hover; then
    level attitude setpoints and the height hold again.  Sampling the triangle at the middle of
    each 10 ms setpoint period keeps the commanded area at 2 pi; the firmware's rate loop
    (eq. 6, e_R = 0) has no integrator, so the rotation comes out short only by what it does
    not catch up
    THEN the true pitch rate rises once and falls once (one flip), the true rotation is 360 +-
    15 deg in 0.3 to 0.5 s, peaking within 10 % of 1850 deg/s on +y (a profile sent with the
    wrong rate sign, FLU/FRD, would flip backwards) without reaching the gyro's range (a
    saturated gyro would corrupt the estimate); roll and yaw rates stay under 50 deg/s during
    the flip, and within 0.5 s after it the vehicle is level (tilt < 5 deg), above 0.3 m and
    still flying."""
    rig = Rig(2.0, 5)
    ack = rig.arm()
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    t0 = 1.0
    period = 4.0 * math.pi / FLIP_PEAK
    level = np.array([1.0, 0.0, 0.0, 0.0])

    def sp(t):
        if t0 <= t < t0 + period - 1e-9:
            w = flip_rate(t - t0 + 0.5 * SP_EVERY / FW_RATE, period, FLIP_PEAK)
            rig.rates(np.array([0.0, w, 0.0]), 0.5 * HOVER)
        else:
            rig.attitude(level, rig.thrust())

    rig.fly(t0 + period + 1.5, sp)
    t, r, omega, pos = rig.truth()
    wy = omega[:, 1]
    on = np.flatnonzero(wy > 0.05 * FLIP_PEAK)
    assert len(on), "the vehicle did not pitch up"
    i0, i1 = on[0], on[-1]
    assert np.all(np.diff(on) == 1), "the pitch rate fell and rose again: not one flip"
    rotation = wy[i0:i1 + 1].sum() / FW_RATE          # integral of the true pitch rate
    duration = t[i1] - t[i0]
    peak = wy.max()
    after = t >= t[i1] + 0.5
    print(f"flip: {math.degrees(rotation):.1f} deg in {duration:.3f} s, peak "
          f"{math.degrees(peak):.0f} deg/s, |w| max {np.degrees(np.abs(omega).max(axis=0)).round(0)} deg/s, "
          f"tilt 0.5 s after {math.degrees(tilt(r[after]).max()):.1f} deg, lowest z {pos[:, 2].min():.2f} m")
    assert abs(rotation - 2.0 * math.pi) < math.radians(15.0)
    assert 0.3 <= duration <= 0.5
    assert abs(peak - FLIP_PEAK) < 0.10 * FLIP_PEAK
    assert np.abs(omega[:, :2]).max() < GYRO_RANGE_PITCH
    assert np.abs(omega[:, 2]).max() < AF.gyro_range[2]
    # the flip turns about y only: roll and yaw rates stay small
    assert np.abs(omega[i0:i1, 0]).max() < math.radians(50.0) and np.abs(omega[i0:i1, 2]).max() < math.radians(50.0)
    assert tilt(r[after]).max() < math.radians(5.0)
    assert pos[:, 2].min() > 0.3
    assert rig.fleet.firmware.status(0)["state_name"] == "flying"
