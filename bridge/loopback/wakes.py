"""The vehicles' wakes for the loopback plant: each a turbulent round jet along -b3 (the
mean flow below, the air it entrains beside, the air its rotors draw from above), its
turbulence, and the recirculation of the wakes' power in the room.

Beside :class:`~microswarm.bridge.loopback.plant.Plant.step`; docs/physics.md has the
model, its sources and constants.
"""
from __future__ import annotations

import math

import numpy as np

from microswarm.airframe import GRAVITY, Airframe
from .air import DISTURBANCE_PERIOD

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



class Wakes:
    """The wakes' action on n vehicles, re-evaluated every DISTURBANCE_PERIOD (:meth:`advance`).

    State: ``air_velocity`` (n, 3) the air's mean velocity at each vehicle (world [m/s]),
    ``wake_rms``, ``wake_lateral_rms`` (n,) its turbulence along and across the wakes [m/s],
    ``gust`` (n, 3) the horizontal fluctuation across them [m/s], ``turb`` (n, 4) the axial
    fluctuation at each rotor [m/s], ``recirculation`` the factor (>= 1) on the room
    disturbance's std in a room of ``room_volume`` [m^3].  ``trail``: the wakes trail behind
    the vehicles along their paths (:func:`trail_velocity`), else each is a jet at its
    vehicle's present position (:func:`wake_velocity`).
    """

    def __init__(self, airframe: Airframe, n: int, rng: np.random.Generator, room_volume: float,
                 trail: bool = False):
        if not room_volume > 0.0:
            raise ValueError("room_volume must be positive")
        # trail: the wakes laid along the vehicles' paths (:func:`trail_velocity`), from a history
        # of their poses and thrusts every DISTURBANCE_PERIOD (row 0 the newest)
        self.trail = bool(trail)
        self._node_rows = np.array([round(a / DISTURBANCE_PERIOD) for a in TRAIL_NODE_AGES])
        self._node_ages = self._node_rows * DISTURBANCE_PERIOD
        self._history: np.ndarray | None = None       # (rows, n, 7): pos, b3, thrust
        self.airframe, self.n, self.rng, self.room_volume = airframe, n, rng, float(room_volume)
        self.air_velocity = np.zeros((n, 3))
        self.wake_rms = np.zeros(n)
        self.wake_lateral_rms = np.zeros(n)
        self.gust = np.zeros((n, 3))    # horizontal air-velocity fluctuation across the wakes [m/s]
        self.recirculation = 1.0         # factor on the disturbance's std (>= 1)
        self.turb = np.zeros((n, 4))     # axial air-velocity fluctuation at each rotor [m/s]
        self._age = math.inf             # [s] since the wakes were last evaluated
        self._p_ref = float(induced_power(airframe.mass * GRAVITY, airframe)) / REFERENCE_ROOM_VOLUME

    def advance(self, dt: float, pos: np.ndarray, R: np.ndarray, thrust_per_rotor: np.ndarray) -> None:
        """Every DISTURBANCE_PERIOD: the wakes' mean air velocity and turbulence at each
        vehicle (O(n^2), :func:`wake_velocity`) from the vehicles' poses ``pos`` (n, 3),
        ``R`` (n, 3, 3) and the last step's ``thrust_per_rotor`` (n, 4) [N], the fluctuation
        at each rotor (an OU process of std ``wake_rms`` and WAKE_CORRELATION_TIME,
        WAKE_ROTOR_CORRELATION between one vehicle's rotors), and the room's recirculation
        factor on the air disturbance."""
        self._age += dt
        if self._age < DISTURBANCE_PERIOD - 1e-9:
            return
        af, n = self.airframe, self.n
        age = min(self._age, 10.0 * WAKE_CORRELATION_TIME)
        self._age = 0.0
        thrust = thrust_per_rotor.sum(axis=1)
        b3 = np.ascontiguousarray(R[:, :, 2])
        if self.trail:
            now = np.concatenate([pos, b3, thrust[:, None]], axis=1)
            if self._history is None:        # the past before the first evaluation: as now
                self._history = np.repeat(now[None], self._node_rows[-1] + 1, axis=0)
            self._history = np.roll(self._history, 1, axis=0)
            self._history[0] = now
            h = self._history[self._node_rows]
            self.air_velocity, self.wake_rms, self.wake_lateral_rms = trail_velocity(
                pos, h[..., :3], h[..., 3:6], h[..., 6], self._node_ages, af.air_density, af.prop_radius,
                exclude_self=True)
        else:
            self.air_velocity, self.wake_rms, self.wake_lateral_rms = wake_velocity(
                pos, pos, b3, thrust, af.air_density, af.prop_radius, exclude_self=True)
        a = math.exp(-age / WAKE_CORRELATION_TIME)
        z = self.rng.standard_normal((n, 7))
        c = WAKE_ROTOR_CORRELATION
        innov = math.sqrt(c) * z[:, :1] + math.sqrt(1.0 - c) * z[:, 1:5]
        self.turb *= a
        self.turb += (math.sqrt(1.0 - a * a) * self.wake_rms)[:, None] * innov
        self.gust *= a       # across the (near-vertical) wakes: the world's horizontal axes
        self.gust[:, :2] += (math.sqrt(1.0 - a * a) * self.wake_lateral_rms)[:, None] * z[:, 5:]
        # recirculation: the wakes' power stirs the room; u' ~ (eps L)^(1/3), eps ~ P / (rho V), L held fixed
        p = float(induced_power(thrust, af).sum()) / self.room_volume
        self.recirculation = max(1.0, (p / self._p_ref) ** (1.0 / 3.0))



# Trailing wakes: each vehicle's wake as a polyline through puffs released at its past positions.
TRAIL_NODE_AGES = (0.0, 0.02, 0.05, 0.1, 0.2, 0.35, 0.6, 1.0)   # [s] the puffs kept: a polyline of 7 segments


def puff_travel(m_jet, age, prop_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Distance s [m] that a puff of a vehicle's round jet has travelled from the rotor plane
    after ``age`` [s], and the jet's e-folding radius b [m] there, for a jet of kinematic
    momentum ``m_jet`` M = U_c b = sqrt(2 T / (rho pi)) [m^2/s] from b0 = 2 R.

    A puff rides on the centreline, ds/dt = U_c(s) = M / (b0 + beta s), so
    b0 s + beta s^2 / 2 = M t: b(t) = sqrt(b0^2 + 2 beta M t) and s = (b - b0) / beta.  Its
    centreline speed M / b decays as t^(-1/2) with age while its momentum flux
    rho U_c^2 pi b^2 / 2 = rho pi M^2 / 2 = T stays: the closed forms the tests check.
    """
    b0 = 2.0 * prop_radius
    b = np.sqrt(b0 * b0 + 2.0 * JET_WIDTH_RATE * np.maximum(m_jet, 0.0) * np.asarray(age, dtype=float))
    return (b - b0) / JET_WIDTH_RATE, b


def trail_velocity(points: np.ndarray, released_pos: np.ndarray, released_axis: np.ndarray,
                   released_thrust: np.ndarray, ages, air_density: float, prop_radius: float,
                   exclude_self: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean air velocity (world [m/s], (k, 3)), axial and lateral turbulence rms ([m/s], (k,)
    each) at ``points`` (k, 3) in the trailing wakes of n vehicles: :func:`wake_velocity`'s
    round jet, laid along each vehicle's path.

    ``released_pos`` (S+1, n, 3), ``released_axis`` (S+1, n, 3) (b3, unit) and
    ``released_thrust`` (S+1, n) [N] are the vehicles' positions, axes and thrusts ``ages``
    (S+1,) [s] ago, ages[0] = 0 (now).  The puff released at age t has travelled
    :func:`puff_travel`'s s(t) along its -b3: it is at c = p - s a with radius b(t), speed
    M / b(t) along -a, its thrust's momentum flux.  The wake of a vehicle is the polyline
    through its puffs; a point takes the jet of its closest point on that polyline (s, b, the
    axis and M interpolated along the segment) at its distance r from it, so a hovering
    vehicle's trail is :func:`wake_velocity`'s jet exactly (its puffs lie on its axis) and a
    moving one's lies along its past path, sinking and spreading with age (the segment taken
    is the one at the point's depth below the vehicle's present rotor plane).  Above and level
    with a vehicle's present rotor plane its rotors' sink draws as in :func:`wake_velocity`;
    past the oldest puff (ages[-1]) the jet falls off with the distance from it.  Entrainment
    is the jet's radial inflow towards the polyline.  Cost O(k n) for the sink and O(P S) for
    the P pairs below a rotor plane.
    """
    ages = np.asarray(ages, dtype=float)
    m_jet = np.sqrt(2.0 * np.maximum(released_thrust, 0.0) / (air_density * math.pi))       # (S+1, n)
    s, b = puff_travel(m_jet, ages[:, None], prop_radius)                                   # (S+1, n)
    centre = released_pos - s[..., None] * released_axis                                    # (S+1, n, 3)
    seg = centre[1:] - centre[:-1]                                                          # (S, n, 3)
    n_seg, n = seg.shape[:2]
    d_now = points[:, None, :] - released_pos[0][None]                                     # (k, n, 3)
    z_now = -np.einsum("knc,nc->kn", d_now, released_axis[0])
    # above and level with the present rotor plane: the rotors' sink, every pair
    up = z_now <= 0.0
    if exclude_self:
        np.fill_diagonal(up, False)
    m_now = m_jet[0][None, :]
    dist = np.maximum(np.sqrt(np.einsum("knc,knc->kn", d_now, d_now)), 2.0 * prop_radius)
    sink = np.where(up, -(math.pi * prop_radius) * m_now / (2.0 * math.pi * dist ** 3), 0.0)
    vel = np.einsum("kn,knc->kc", sink, d_now)
    # below it, the pairs (point, vehicle) in a trail only: a swarm at one height has few
    down = ~up
    if exclude_self:
        np.fill_diagonal(down, False)
    kd, nd = np.nonzero(down)                                                               # (P,) each
    k = len(points)
    if kd.size == 0:
        return vel, np.zeros(k), np.zeros(k)
    # the segment at the point's depth below the vehicle's present rotor plane (the trail is
    # within 30 deg of the vertical at these speeds, so it holds the closest point; depths taken
    # non-decreasing along the trail), then the closest point on it
    depth = np.maximum.accumulate(-np.einsum("snc,nc->sn", centre[1:-1] - released_pos[0][None],
                                             released_axis[0]), axis=0)                     # (S-1, n)
    j = np.minimum((z_now[kd, nd][:, None] > depth.T[nd]).sum(axis=1), n_seg - 1)           # (P,)
    # one gather of each segment's start and step: centre, b, M, axis (S n, 8)
    table = np.concatenate([centre[:-1], b[:-1, :, None], m_jet[:-1, :, None], released_axis[:-1]], axis=2)
    step = np.concatenate([seg, (b[1:] - b[:-1])[..., None], (m_jet[1:] - m_jet[:-1])[..., None],
                           released_axis[1:] - released_axis[:-1]], axis=2)
    flat = j * n + nd
    lo = table.reshape(-1, 8)[flat]                                                         # (P, 8)
    dx = step.reshape(-1, 8)[flat]
    g_j = dx[:, :3]
    w = points[kd] - lo[:, :3]
    u = np.clip(np.einsum("pc,pc->p", w, g_j) / np.maximum(np.einsum("pc,pc->p", g_j, g_j), 1e-24), 0.0, 1.0)
    at = lo[:, 3:] + u[:, None] * dx[:, 3:]                                                 # b, M, axis there
    off = w - u[:, None] * g_j                                                              # point - closest point
    r2 = np.einsum("pc,pc->p", off, off)
    bb, mm, axis = at[:, 0], at[:, 1], at[:, 2:]
    axis /= np.maximum(np.sqrt(np.einsum("pc,pc->p", axis, axis)), 1e-12)[:, None]
    q = r2 / (bb * bb)
    e = np.exp(-q)
    speed = (mm / bb) * e
    v_r_over_r = -(0.5 * JET_WIDTH_RATE) * mm * (-np.expm1(-q) - 2.0 * q * e) / np.maximum(r2, 1e-24)
    flow = v_r_over_r[:, None] * off - speed[:, None] * axis                                # (P, 3)
    for c in range(3):
        vel[:, c] += np.bincount(kd, weights=flow[:, c], minlength=k)
    turb = (mm / bb) * np.exp(-q / JET_TURBULENCE_WIDTH ** 2)
    rms = np.sqrt(np.bincount(kd, weights=turb * turb, minlength=k))
    return vel, JET_TURBULENCE * rms, JET_LATERAL_TURBULENCE * rms
