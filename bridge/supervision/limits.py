"""The host failsafes' thresholds (issue 4; docs/commands.md "Failsafes"), one place.

Read as ``limits.NAME`` at each use (not bound at import), so that a test may change one
for a flight (tests/test_event_kinds.py raises MOCAP_DISARM).
"""
MOCAP_FAILSAFE = 0.1         # [s] unseen by mocap: level, slowly descending attitude
MOCAP_DISARM = 1.0           # [s] unseen by mocap: disarm
LINK_LOST = 0.5              # [s] telemetry silent: link lost
ESTOP_REPEAT = 1.0           # [s] flight termination repeated until acknowledged, at most this long
ROOM_MARGIN = 0.05           # [m] beyond the room's bounds by this much: land
ARM_POSE_AGE = 0.1           # [s] a vehicle is armed only with a pose at most this old (the 100 ms of its failsafe)
GCS_HEARTBEAT = 1.0          # [s] between the base station's HEARTBEATs to each vehicle
ON_GROUND_Z = 0.03           # [m] below this after a landing the vehicle is disarmed
AIRBORNE_HEIGHT = 0.05       # [m] above its start height a taking-off vehicle counts as airborne
STUCK_ON_FLOOR = 2.0         # [s] its reference STUCK_REF_HEIGHT up, the vehicle within ON_GROUND_Z of its floor: stuck
STUCK_REF_HEIGHT = 0.1       # [m] above its floor height the reference of a vehicle meant to be off the floor
