"""Room air for the loopback plant: the stochastic air disturbance (an Ornstein-Uhlenbeck
force and torque per vehicle) and the closed-loop hover error it gives.

Beside :class:`~microswarm.bridge.loopback.plant.Plant.step`; docs/physics.md has the model.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

DISTURBANCE_PERIOD = 0.01    # [s] the air disturbance is advanced (exactly) at 100 Hz, held between

@dataclasses.dataclass(frozen=True)
class Disturbance:
    """Room air currents: an Ornstein-Uhlenbeck force (world ENU) and torque (body FLU).

    Each component is a stationary OU process with standard deviation ``sigma`` and
    correlation time ``correlation_time``.  It is advanced exactly at 100 Hz
    (DISTURBANCE_PERIOD, i.e. every 6th step at 600 Hz) over the time T elapsed,
    ``x <- a x + sigma sqrt(1 - a^2) N(0, 1)`` with ``a = exp(-T / correlation_time)``,
    and held in between: its statistics do not depend on dt, the hold (10 ms) is far
    below the correlation time, and it spares 5 of 6 normal draws (the largest cost of
    a step for n = 100).

    How the defaults were chosen: they stand for the air of the paper's lab, so that
    a hovering vehicle under the default position controller shows errors of the
    order of the paper's hardware (Fig. 6a, sect. 4.2: hover std about 0.75 cm in
    x, y and 0.2 cm in z).  With the closed-loop position error modelled as a
    second-order system ``m (e'' + 2 zeta wn e' + wn^2 e) = F`` (eq. 5 with
    Kp = m wn^2, Kv = 2 m zeta wn) and the default gains of
    ``bridge/control/position.py`` (zeta = 0.95, wn = 7 rad/s in x, y and 9 rad/s
    in z), :func:`hover_std` gives 0.65 cm and 0.17 cm for the sigmas below with a
    0.5 s correlation time (slow, room-scale drafts; the x, y force std is 3.8 % of
    the weight): a little under the paper's figures, which also hold sensor and
    downwash effects that are modelled separately or not at all.  A 1-vehicle
    loopback hover measures 0.6-0.7 cm and 0.15-0.2 cm (tests/test_closed_loop.py).
    The torque, under the airframe's eq. 6 gains (the same formula with I for m,
    wn = sqrt(K_R / I), zeta = K_w / (2 sqrt(K_R I))), gives an attitude std of
    0.1 deg about every axis; its share of the x, y error is small beside the force.
    Re-run :func:`hover_std` when the default gains change.
    """

    force_sigma: tuple[float, float, float] = (0.028, 0.028, 0.012)  # [N] world x, y, z
    torque_sigma: tuple[float, float, float] = (1.75e-4, 1.75e-4, 5.6e-5)  # [N m] body b1, b2, b3
    correlation_time: float = 0.5  # [s]


DEFAULT_DISTURBANCE = Disturbance()


def hover_std(sigma: float, correlation_time: float, mass: float, wn: float,
              zeta: float = 0.9) -> float:
    """Std [m] of e in ``mass (e'' + 2 zeta wn e' + wn^2 e) = F``, F an OU force.

    ``sigma`` [N] and ``correlation_time`` [s] are those of :class:`Disturbance`;
    wn [rad/s] and zeta are the closed-loop position dynamics.  Solved exactly as the
    stationary covariance of the 3-state linear system (continuous Lyapunov equation).
    """
    from scipy.linalg import solve_continuous_lyapunov

    tc = correlation_time
    a = np.array([[0.0, 1.0, 0.0],
                  [-wn**2, -2.0 * zeta * wn, 1.0 / mass],
                  [0.0, 0.0, -1.0 / tc]])
    q = np.zeros((3, 3))
    q[2, 2] = 2.0 * sigma**2 / tc  # OU: dF = -F/tc dt + sigma sqrt(2/tc) dW
    p = solve_continuous_lyapunov(a, -q)
    return float(np.sqrt(p[0, 0]))


class RoomAir:
    """The disturbance state of n vehicles, (n, 6): force world ENU [N], torque body FLU [N m].

    Starts in the stationary distribution (one draw of ``rng`` at construction) and is
    advanced exactly over the time since its last update once DISTURBANCE_PERIOD has passed
    (:meth:`advance`), held in between.  ``disturbance=None``: zero, and no draw.
    """

    def __init__(self, disturbance: Disturbance | None, n: int, rng: np.random.Generator):
        self.disturbance, self.n, self.rng = disturbance, n, rng
        self._age = 0.0  # [s] since the disturbance was last advanced
        if disturbance is not None:  # start in the stationary distribution
            self._sigma = np.concatenate([disturbance.force_sigma, disturbance.torque_sigma])
            self.state = self._sigma * rng.standard_normal((n, 6))
        else:
            self.state = np.zeros((n, 6))

    def advance(self, dt: float, scale: float = 1.0) -> np.ndarray:
        """The disturbance (n, 6) over a step of dt [s]; ``scale`` (>= 1) multiplies its std
        (the room's recirculation).  Does not block."""
        if self.disturbance is not None:
            self._age += dt
            if self._age >= DISTURBANCE_PERIOD - 1e-9:
                d_ou = math.exp(-self._age / self.disturbance.correlation_time)
                dist = self.state
                dist *= d_ou
                sig = self._sigma if scale == 1.0 else self._sigma * scale
                dist += (sig * math.sqrt(1.0 - d_ou * d_ou)) * self.rng.standard_normal((self.n, 6))
                self._age = 0.0
        return self.state
