"""The mocap frame: what every motion-capture source hands over (``ready(t)``), the type
the pose bus carries and the group nodes read.  World ENU, body FLU -> world ENU."""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class MocapBatch:
    """One mocap frame of every vehicle: row i is vehicle index i (0-based).

    ``t_sample`` [s] when it was taken, ``t_arrival`` [s] when it becomes available;
    ``pos (n,3)`` world ENU [m], ``quat (n,4)`` [w, x, y, z] body-to-world; ``valid
    (n,)`` False where the vehicle dropped out of this frame (its rows are NaN).
    """

    t_sample: float
    t_arrival: float
    pos: np.ndarray
    quat: np.ndarray
    valid: np.ndarray

    @property
    def vehicle(self) -> np.ndarray:
        """(k,) indices of the vehicles present in this frame."""
        return np.flatnonzero(self.valid)
