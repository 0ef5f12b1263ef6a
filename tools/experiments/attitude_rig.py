"""Attitude-level flights of one loopback vehicle, shared by fig05, fig08 and scaling.

:class:`AttitudeRig` is one vehicle of an airframe: the numpy plant, its sensors and the
real C firmware built from that airframe (``firmware.build``: make, only what is out of
date; micro75 flies ``make setup``'s default build), flown in virtual time at 600 Hz.  The
base station's side is the group node's MAVLink codec (``GroupCodec``: ENU/FLU in,
NED/FRD on the wire): SET_ATTITUDE_TARGET bytes at 100 Hz and ATT_POS_MOCAP (the plant's
attitude with 3 mrad of noise) at 10 Hz, as the bridge streams them, fed to the vehicle's
parser.  The rig records the plant's truth every tick; what the experiments judge is that
truth, not the firmware's estimate.

The bridge's position loop (eq. 5) is replaced by a vertical hold on the plant's true
height and climb rate (:meth:`AttitudeRig.hold_thrust`, a PD, wn 6 rad/s and zeta 1, or a
PID with a triple pole at 4 rad/s), as in tests/test_attitude_response.py: it keeps the vehicle at
its height so that a manoeuvre can be flown, and leaves roll, pitch and the horizontal
motion to the firmware alone.

The manoeuvres (:func:`fly_step`, :func:`fly_flip`, :func:`fly_rate_flip`,
:func:`fly_climb`) and what eq. 1-2 and eq. 6 predict for them (:func:`eq2_limits`,
:func:`flip_prediction`, :func:`design`, :func:`settling_time`) live here too.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from microswarm.airframe import DEFAULT_AIRFRAME, GRAVITY, Airframe, load_airframe

FW_RATE = 600                                  # firmware tick [Hz] (onboard.toml)
SP_EVERY, MOCAP_EVERY = 6, 60                  # setpoints at 100 Hz, ATT_POS_MOCAP at 10 Hz
SMOOTH = 6                                     # ticks (10 ms) the mean accelerations are taken over
STEP = math.radians(20.0)                      # the attitude step of Fig. 5a
FLIP_CAP = 0.9                                 # full-effort flip rate command, a fraction of the gyro's range
BRAKE_LAG = 2.0                                # motor time constants before braking takes hold (fly_flip)
HOLD_WN = 6.0                                  # [rad/s] the vertical hold's natural frequency (zeta 1)
HOLD_POLE = 4.0                                # [rad/s] the PID hold's triple pole (same derivative gain, 3 p)
ROOM_AIR = "room"                              # disturbance= : the default air, scaled to the airframe

_built: set[str] = set()                       # airframes whose firmware this process has built


# ---- what the manoeuvres should give ---------------------------------------------------------

def eq2_limits(af: Airframe) -> tuple[float, float]:
    """(a_max [m/s^2], alpha_max [rad/s^2]) from the airframe's constants: climbing level with
    every rotor at w_max (eq. 1: 4 k_F w_max^2 / m - g), and the largest moment about b2 of
    eq. 2 over rotor speeds in [w_min, w_max], over I_yy (k_F L (w_max^2 - w_min^2) / I_yy for
    the plus frame), which is what the firmware's mixer can give: it keeps roll and pitch
    before thrust."""
    row = af.allocation_matrix[2]
    lo, hi = af.rotor_speed_min**2, af.rotor_speed_max**2
    moment = np.where(row > 0, row * hi, row * lo).sum()
    return af.max_thrust / af.mass - GRAVITY, float(moment / af.inertia[1])


def flip_prediction(alpha: float, cap: float) -> tuple[float, float]:
    """(peak rate [rad/s], duration [s]) of a bang-bang 360 deg flip at +-alpha [rad/s^2] with
    the rate capped at ``cap`` [rad/s]: half the turn spinning up, half braking, a cruise at
    the cap between."""
    peak = math.sqrt(2.0 * math.pi * alpha)
    if peak <= cap:
        return peak, 2.0 * peak / alpha
    return cap, 2.0 * cap / alpha + (2.0 * math.pi - cap**2 / alpha) / cap


def design(af: Airframe, axis: int = 0) -> tuple[float, float]:
    """(wn [rad/s], zeta) of eq. 6's gains about body ``axis`` on the rigid body
    (I e'' = -K_R e - K_w e')."""
    i, kr, kw = af.inertia[axis], af.attitude_kr[axis], af.attitude_kw[axis]
    return math.sqrt(kr / i), kw / (2.0 * math.sqrt(kr * i))


def second_order_step(t: np.ndarray, wn: float, zeta: float) -> np.ndarray:
    """Unit step response of y'' + 2 zeta wn y' + wn^2 y = wn^2 from rest, 0 < zeta < 1."""
    wd = wn * math.sqrt(1.0 - zeta**2)
    return 1.0 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1.0 - zeta**2) * np.sin(wd * t))


def settling_time(wn: float, zeta: float, band: float = 0.05) -> float:
    """Settling time [s] into +-band of that unit step (0 < zeta < 1)."""
    t = np.linspace(0.0, 20.0 / wn, 20001)
    outside = np.flatnonzero(np.abs(second_order_step(t, wn, zeta) - 1.0) > band)
    return float(t[outside[-1] + 1])


def step_metrics(t: np.ndarray, y: np.ndarray, t_step: float, size: float, window: float) -> dict:
    """Rise time 10-90 % [s], 5 % settling time [s] (into the band and staying there until
    t_step + window; inf if it never does), overshoot [fraction] of a step of ``size`` from
    y = 0 at t_step."""
    sel = (t >= t_step - 1e-9) & (t <= t_step + window)
    t, s = t[sel] - t_step, y[sel] / size
    rise = t[np.argmax(s >= 0.9)] - t[np.argmax(s >= 0.1)] if (s >= 0.9).any() else math.inf
    outside = np.flatnonzero(np.abs(s - 1.0) > 0.05)
    if not len(outside):
        settle = 0.0
    else:
        settle = t[outside[-1] + 1] if outside[-1] + 1 < len(t) else math.inf
    return {"rise": float(rise), "settle": float(settle), "overshoot": float(max(0.0, s.max() - 1.0))}


# ---- the rig -------------------------------------------------------------------------------

def room_air(af: Airframe):
    """The plant's default air disturbance (sized for micro75) scaled to give ``af`` the same
    linear and angular accelerations, so that every size flies in the same relative air."""
    from microswarm.bridge.loopback.plant import DEFAULT_DISTURBANCE as d
    ref = load_airframe(DEFAULT_AIRFRAME)
    return dataclasses.replace(d, force_sigma=tuple(f * af.mass / ref.mass for f in d.force_sigma),
                               torque_sigma=tuple(q * i / i0 for q, i, i0 in zip(d.torque_sigma, af.inertia, ref.inertia)))


def ensure_firmware(af: Airframe) -> None:
    """Build the firmware of ``af`` if it is not built or out of date (once per process);
    micro75's default build is ``make setup``'s and is left alone."""
    from microswarm.bridge.loopback import firmware
    if af.name not in _built:
        firmware.build(af)
        _built.add(af.name)


class AttitudeRig:
    """One loopback vehicle of ``af`` starting level at rest at (0, 0, z0) [m], with the base
    station's MAVLink codec, flown in virtual time by setpoint functions called at 100 Hz.

    ``disturbance``: ROOM_AIR (the default air scaled to ``af``, :func:`room_air`), None (still
    air) or a plant ``Disturbance``.  ``ground_effect`` (eq. 9) and ``ceiling_height`` [m]
    (world z of a ceiling, None: none) are the plant's; inflow, downwash and battery sag stay
    off.  ``hold_integral``: the vertical hold is a PID (triple pole at HOLD_POLE) instead of the
    PD, which sits off z_ref when the lift differs from eq. 1's (3 cm at 3 cm above the floor).  Builds the
    airframe's firmware if needed.  Calls block for the virtual time they fly
    (about 1 s of wall time per 2 s flown on one core)."""

    def __init__(self, af: Airframe, z0: float, seed: int, *, disturbance=ROOM_AIR,
                 ground_effect: bool = False, ceiling_height: float | None = None, hold_integral: bool = False):
        from microswarm.bridge.loopback import firmware
        from microswarm.bridge.loopback.fleet import LoopbackFleet
        from microswarm.bridge.mavlink.boundary import GroupCodec
        ensure_firmware(af)
        self.af, self.z_ref = af, z0
        p = HOLD_POLE
        self._gains = (3 * p * p, 3 * p, p**3) if hold_integral else (HOLD_WN**2, 2.0 * HOLD_WN, 0.0)
        self._z_int = 0.0                      # integral of the height error [m s]
        air = room_air(af) if isinstance(disturbance, str) and disturbance == ROOM_AIR else disturbance
        self.fleet = LoopbackFleet(af, [1], [[0.0, 0.0, z0]], np.random.default_rng(seed),
                                   disturbance=air if air is not None else False,
                                   ground_effect=ground_effect, ceiling_height=ceiling_height)
        # LoopbackFleet loads the default build; this airframe flies its own (same vehicle id)
        self.fleet.firmware = firmware.FirmwareFleet([1], af)
        self.codec = GroupCodec([1])
        self.rng = np.random.default_rng(seed + 1000)
        self.rows: list[np.ndarray] = []      # per tick: t, omega (3), vel (3), pos (3), R (9), rotor speed (4)

    @property
    def plant(self):
        return self.fleet.plant

    def _send(self, frame: bytes) -> None:
        self.fleet.firmware.rx(0, frame)

    def hold_thrust(self, tilt: float = 0.0) -> float:
        """Normalised thrust [0, 1] holding z_ref [m] from the plant's true height and climb
        rate (PD, wn HOLD_WN, zeta 1; or the PID: (s + HOLD_POLE)^3), with hover thrust fed
        forward, over cos(tilt) [rad] so that a tilted vehicle keeps its height.  Call once per
        setpoint."""
        p = self.plant
        kp, kd, ki = self._gains
        err = self.z_ref - p.pos[0, 2]
        self._z_int += err * SP_EVERY / FW_RATE
        acc = kp * err - kd * p.vel[0, 2] + ki * self._z_int
        hover = self.af.hover_thrust_normalised
        return float(np.clip(hover * (1.0 + acc / GRAVITY) / max(math.cos(tilt), 0.5), 0.0, 1.0))

    def attitude(self, q, thrust: float) -> None:
        """SET_ATTITUDE_TARGET: attitude q [w, x, y, z] (body FLU to world ENU), zero feed-forward
        rates, normalised thrust."""
        zeros = np.zeros((1, 3))
        frames, _ = self.codec.control([0], self._ms(), np.asarray(q, float)[None], zeros,
                                       np.array([thrust]), zeros, zeros, zeros)
        self._send(frames[0])

    def rates(self, w_flu, thrust: float) -> None:
        """SET_ATTITUDE_TARGET in rate-only mode (type_mask ATTITUDE_IGNORE), rates FLU [rad/s]."""
        from pymavlink.dialects.v20 import common as mavlink
        from microswarm.bridge.mavlink.boundary import flu_to_frd
        link = self.codec.batch.mav_link
        msg = link.set_attitude_target_encode(self._ms(), 1, 1, mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
                                              [1.0, 0.0, 0.0, 0.0], *flu_to_frd(np.asarray(w_flu, float)).tolist(),
                                              float(thrust))
        self._send(self.codec.batch.pack_link(0, msg))

    def _ms(self) -> int:
        return int(round(self.fleet.time * 1e3))

    def _mocap(self) -> None:
        """ATT_POS_MOCAP of the truth with 3 mrad of attitude noise, as the bridge sends it."""
        from microswarm.rotations import exp_so3, rot_to_quat
        p = self.plant
        r = p.R[:1] @ exp_so3(0.003 * self.rng.standard_normal((1, 3)))
        usec = np.array([int(1.7e15 + self.fleet.time * 1e6)], np.uint64)
        self._send(self.codec.att_pos_mocap([0], usec, p.pos[:1], rot_to_quat(r), True)[0])

    def fly(self, until: float, setpoint) -> None:
        """Tick to ``until`` [s]; ``setpoint(rig, t)`` every 10 ms sends one frame."""
        while self.fleet.time < until - 1e-9:
            if self.fleet.ticks % SP_EVERY == 0:
                setpoint(self, self.fleet.time)
            if self.fleet.ticks % MOCAP_EVERY == 0:
                self._mocap()
            self.fleet.advance_to(self.fleet.time + 1.0 / FW_RATE)
            self.fleet.firmware.tx(0)          # the vehicle's telemetry, not read here
            p = self.plant
            self.rows.append(np.concatenate([[self.fleet.time], p.omega[0], p.vel[0], p.pos[0], p.R[0].ravel(),
                                             p.rotor_speed[0]]))

    def arm_and_hover(self, until: float) -> None:
        """Arm over MAVLink and hold level at z_ref until ``until`` [s]."""
        self._send(self.codec.arm(0, True))
        self.fly(until, level)

    def state(self) -> str:
        return self.fleet.firmware.status(0)["state_name"]

    def truth(self) -> dict:
        """The recorded truth: t (k,) [s], omega (k, 3) body [rad/s], vel, pos (k, 3) world,
        R (k, 3, 3), rotor_speed (k, 4) [rad/s]."""
        a = np.array(self.rows)
        return {"t": a[:, 0], "omega": a[:, 1:4], "vel": a[:, 4:7], "pos": a[:, 7:10],
                "R": a[:, 10:19].reshape(-1, 3, 3), "rotor_speed": a[:, 19:23]}


def level(rig: AttitudeRig, t: float) -> None:
    """The setpoint of a level hover at the rig's height."""
    rig.attitude([1.0, 0.0, 0.0, 0.0], rig.hold_thrust())


def mean_rate_of_change(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """d x / d t, each a mean over SMOOTH ticks (an array SMOOTH - 1 shorter)."""
    d = np.diff(x) / np.diff(t)
    return np.convolve(d, np.ones(SMOOTH) / SMOOTH, mode="valid")


def roll_pitch(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, 3, 3) body-to-world R -> (roll, pitch) [rad], ZYX Euler angles."""
    return (np.arctan2(r[:, 2, 1], r[:, 2, 2]),
            np.arctan2(-r[:, 2, 0], np.hypot(r[:, 2, 1], r[:, 2, 2])))


# ---- the manoeuvres ----------------------------------------------------------------------------

def fly_step(af: Airframe, seed: int, t_cmd: float, axis: int = 0, angle: float = STEP,
             window: float = 0.8) -> dict:
    """An attitude step of ``angle`` [rad] about body ``axis`` (0 roll, 1 pitch) from hover at
    1 m at t_cmd [s], held ``window`` s.  The true angle's change from its value when the step
    is sent (the hover's offset is the estimator's bias, about 0.5 deg) is judged:
    step_metrics over the window, the other axis's largest excursion [rad]; trace: t - t_cmd,
    the angle and the body rate about ``axis``."""
    rig = AttitudeRig(af, 1.0, seed)
    q = np.zeros(4)
    q[0], q[1 + axis] = math.cos(0.5 * angle), math.sin(0.5 * angle)

    def sp(r, t):
        if t < t_cmd - 1e-9:
            level(r, t)
        else:
            r.attitude(q, r.hold_thrust(abs(angle)))

    rig.arm_and_hover(0.0)
    rig.fly(t_cmd + window, sp)
    tr = rig.truth()
    angles = roll_pitch(tr["R"])
    k0 = int(np.argmin(np.abs(tr["t"] - t_cmd)))
    y = angles[axis] - angles[axis][k0]
    other = angles[1 - axis] - angles[1 - axis][k0]
    m = step_metrics(tr["t"], y, t_cmd, angle, window)
    sel = tr["t"] >= t_cmd - 0.1
    return {**m, "cross_axis": float(np.abs(other[k0:]).max()), "hover_tilt": float(np.abs(angles[axis][:k0]).max()),
            "state": rig.state(),
            "trace": {"t": (tr["t"][sel] - t_cmd).round(4).tolist(), "angle": y[sel].round(5).tolist(),
                      "rate": tr["omega"][sel, axis].round(4).tolist()}}


def _flip_result(rig: AttitudeRig, t0: float) -> dict:
    """What a flip about y did: peak pitch rate [rad/s], duration (rate above 5 % of the peak)
    [s], rotation (integral of the true rate) [rad], peak angular acceleration and braking
    (SMOOTH-tick means) [rad/s^2], largest roll/yaw rate during it, tilt 0.5 s after, lowest
    height, the firmware's state; trace: t - t0, pitch rate, the turned angle."""
    tr = rig.truth()
    t, wy = tr["t"], tr["omega"][:, 1]
    peak = float(wy.max())
    on = np.flatnonzero(wy > 0.05 * peak)
    alpha = mean_rate_of_change(t, wy)
    tilt = np.arccos(np.clip(tr["R"][:, 2, 2], -1.0, 1.0))
    after = t >= t[on[-1]] + 0.5
    turned = np.cumsum(wy) / FW_RATE
    turned -= turned[on[0]]
    sel = t >= t0 - 0.1
    return {"peak": peak, "duration": float(t[on[-1]] - t[on[0]]),
            "rotation": float(wy[on[0]:on[-1] + 1].sum() / FW_RATE),
            "one_flip": bool(np.all(np.diff(on) == 1)),
            "alpha": float(alpha.max()), "alpha_brake": float(-alpha.min()),
            "off_axis_rate": float(np.abs(tr["omega"][on[0]:on[-1] + 1][:, [0, 2]]).max()),
            "tilt_after": float(tilt[after].max()) if after.any() else math.nan,
            "lowest_z": float(tr["pos"][:, 2].min()), "state": rig.state(),
            "trace": {"t": (t[sel] - t0).round(4).tolist(), "rate": wy[sel].round(3).tolist(),
                      "angle": turned[sel].round(4).tolist()}}


def fly_flip(af: Airframe, seed: int, t0: float) -> dict:
    """A full-effort 360 deg flip about y from hover at 2.5 m starting at t0 [s]: a body-rate
    command at FLIP_CAP of the pitch gyro's range (a saturated gyro corrupts the estimate),
    braked with a zero-rate command once the rest of the turn equals the angle it took to spin
    up (bang-bang), then level setpoints and the height hold; :func:`_flip_result`."""
    rig = AttitudeRig(af, 2.5, seed)
    cap = FLIP_CAP * af.gyro_range[1]
    half = 0.5 * af.hover_thrust_normalised
    # the spin-up so far: the highest rate reached at each setpoint, and the angle turned
    spin = {"phase": "hover", "k0": 0, "w": [0.0], "angle": [0.0]}

    def sp(r, t):
        phase = spin["phase"]
        if phase == "hover" and t >= t0 - 1e-9:
            phase, spin["k0"] = "spin", len(r.rows)
        w = r.plant.omega[0, 1]
        if phase == "spin":
            angle = sum(row[2] for row in r.rows[spin["k0"]:]) / FW_RATE
            spin["w"].append(max(w, spin["w"][-1]))
            spin["angle"].append(angle)
            # braking from w takes the angle spinning up to w took, after a delay: half a setpoint
            # period on average, and about 2 motor time constants before the rotors have swapped
            # over (the spin-up started from the middle of the rotor range, braking from its ends)
            delay = 0.5 * SP_EVERY / FW_RATE + BRAKE_LAG * af.motor_time_constant
            to_brake = spin["angle"][int(np.searchsorted(spin["w"], w))] + w * delay
            if 2.0 * math.pi - angle <= to_brake:
                phase = "brake"
        elif phase == "brake" and w < 0.1 * spin["w"][-1]:
            phase = "level"
        spin["phase"] = phase
        if phase == "spin":
            r.rates([0.0, cap, 0.0], half)
        elif phase == "brake":
            r.rates([0.0, 0.0, 0.0], half)
        else:
            level(r, t)

    rig.arm_and_hover(0.0)
    rig.fly(t0 + 2.0, sp)
    return _flip_result(rig, t0)


def fly_rate_flip(af: Airframe, seed: int, t0: float, peak: float) -> dict:
    """A 360 deg flip about y as the paper's Fig. 5b shows it, from hover at 2 m at t0 [s]: a
    triangular pitch-rate profile in rate-only mode, 0 -> ``peak`` [rad/s] -> 0 over
    4 pi / peak seconds (its area is 2 pi), sampled at the middle of each 10 ms setpoint
    period, thrust at half of hover; then level setpoints and the height hold
    (tests/test_attitude_response.py's flip); :func:`_flip_result`."""
    rig = AttitudeRig(af, 2.0, seed)
    period = 4.0 * math.pi / peak
    half = 0.5 * af.hover_thrust_normalised

    def sp(r, t):
        if t0 - 1e-9 <= t < t0 + period - 1e-9:
            x = (t - t0 + 0.5 * SP_EVERY / FW_RATE) / period
            r.rates([0.0, peak * max(0.0, 1.0 - abs(2.0 * x - 1.0)), 0.0], half)
        else:
            level(r, t)

    rig.arm_and_hover(0.0)
    rig.fly(t0 + period + 1.2, sp)
    return {**_flip_result(rig, t0), "period": period}


def fly_climb(af: Airframe, seed: int, t0: float, burst: float = 0.25) -> dict:
    """Full thrust, level, for ``burst`` seconds from hover at 1 m at t0 [s]; the peak vertical
    acceleration [m/s^2] (SMOOTH-tick mean of the true d v_z / dt)."""
    rig = AttitudeRig(af, 1.0, seed)

    def sp(r, t):
        if t0 - 1e-9 <= t < t0 + burst - 1e-9:
            r.attitude([1.0, 0.0, 0.0, 0.0], 1.0)
        else:
            level(r, t)

    rig.arm_and_hover(0.0)
    rig.fly(t0 + burst + 0.2, sp)
    tr = rig.truth()
    az = mean_rate_of_change(tr["t"], tr["vel"][:, 2])
    return {"a": float(az.max()), "state": rig.state()}
