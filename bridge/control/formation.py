"""Formation and local errors of a group (paper eq. 10), one function for the live status
(``bridge/daemon/group_node.py``) and the offline report (``bridge/logs/report.py``)."""
from __future__ import annotations

import numpy as np


def formation_errors(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 10 for position errors ``e`` (..., q, 3) [m] of the q vehicles of a group
    (e_pq = r_q - r_T,q, world ENU): the formation error e_f = mean_q e_pq (..., 3) and the
    local errors e_lq = e_pq - e_f (..., q, 3)."""
    e = np.asarray(e, float)
    e_f = e.mean(axis=-2)
    return e_f, e - e_f[..., None, :]
