"""Base-station control path: the position controller of paper 4.1 (eq. 5)."""
from microswarm.bridge.control.position import AttitudeCommand, PositionController, PositionGains

__all__ = ["AttitudeCommand", "PositionController", "PositionGains"]
