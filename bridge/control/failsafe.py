"""The host failsafe attitude: what a vehicle flies without position feedback.

A vehicle the mocap does not see, or whose controller output is not finite, or that is armed
on the floor gets, instead of its position controller's command: level at its last heading,
no body rates, and FAILSAFE_THRUST x hover thrust if it is airborne (a slow descent, about
0.3 m/s^2), no thrust if it is on the floor (idle: it cannot descend).  Pure: arrays in,
arrays out (``bridge/supervision`` decides which rows; ``bridge/daemon/group_node.py`` sends).
The group node's tick runs it compiled with the controller (``PositionController.control``,
ms_control_update in ``bridge/control/compiled/position.h``); this function is its reference
(tests/test_control_frames.py).
"""
from __future__ import annotations

import numpy as np

FAILSAFE_THRUST = 0.97       # x hover thrust: a slow descent (about 0.3 m/s^2) without position feedback


def failsafe_attitude(quat, rates, thrust, R, override, descend, hover_thrust: float):
    """(quat (n, 4) wxyz, rates (n, 3), thrust (n,)) with the rows of ``override`` replaced by
    the failsafe attitude: level at the heading of R (n, 3, 3), zero rates, and thrust
    FAILSAFE_THRUST x ``hover_thrust`` where ``descend`` (airborne), else 0.  The inputs are
    not changed; without an overridden row they are returned as they are."""
    if not override.any():
        return quat, rates, thrust
    quat, rates, thrust = quat.copy(), rates.copy(), thrust.copy()
    yaw = np.arctan2(R[override, 1, 0], R[override, 0, 0])
    zero = 0 * yaw
    quat[override] = np.stack([np.cos(yaw / 2), zero, zero, np.sin(yaw / 2)], axis=1)
    rates[override] = 0.0
    thrust[override] = np.where(descend[override], FAILSAFE_THRUST * hover_thrust, 0.0)
    return quat, rates, thrust
