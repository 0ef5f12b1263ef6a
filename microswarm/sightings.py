"""How long each vehicle has gone unseen by the motion capture, not counting the host's own
stalls: one rule for the mocap node (tracking lost, 100 ms) and the group nodes (host
failsafes).  Flight times [s]."""
from __future__ import annotations

import numpy as np


class Sightings:
    """When each of n vehicles was last seen (by mocap), and how long each has gone unseen
    since, less the time this process itself was stalled meanwhile.

    A tick that comes more than two periods after the one before means the host did not
    run this process (a loaded or paused machine): that excess is summed in ``stalled`` and
    not counted as the vehicles' loss, so a paused host raises no failsafe of its own.
    Call :meth:`tick` once per tick, :meth:`saw` for each fresh sample.  Times [s].
    """

    def __init__(self, n: int, period: float):
        self.period = period                     # [s] the caller's tick period
        self.last = np.full(n, -np.inf)          # t_sample of each vehicle's latest sample
        self.stalled = 0.0                       # [s] summed excess of late ticks
        self._stalled_at = np.zeros(n)           # `stalled` when each vehicle was last seen
        self._t_prev: float | None = None

    def tick(self, t: float) -> None:
        if self._t_prev is not None and t - self._t_prev > 2.0 * self.period:
            self.stalled += t - self._t_prev - self.period
        self._t_prev = t

    def saw(self, idx, t_sample) -> None:
        """Vehicles ``idx`` seen in samples taken at ``t_sample`` [s]."""
        self.last[idx] = t_sample
        self._stalled_at[idx] = self.stalled

    def unseen(self, t: float) -> np.ndarray:
        """(n,) [s] unseen at time t, less this process's own stalls meanwhile (never seen: inf)."""
        return (t - self.last) - (self.stalled - self._stalled_at)
