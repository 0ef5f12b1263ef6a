"""Flight supervision of a group node's vehicles in three stages, vectorised over the vehicles.

crazyflie's ``supervisor.c`` is the model (STYLE.md): first every condition, then a pure
step of the phase table, then the actions of the new state.

1. :mod:`.conditions`: one frozen record of per-vehicle arrays, measured once a tick from
   the poses, the telemetry, the references and the settings (:func:`~.conditions.measure`);
2. :mod:`.rules`: :func:`~.rules.step` takes the vehicles' :class:`~.rules.State` (phase,
   timers, flags) and the conditions and returns the new state and the actions, over the one
   transition table (``bridge/phases.py``), in an explicit priority (emergency stop first);
3. :mod:`.actions`: the :class:`~.actions.Actions` the group node applies (frames to send,
   references to set, the setpoints that are overridden, events to emit).

The host failsafe attitude the overridden setpoints get is ``bridge/control/failsafe.py``;
the thresholds are :mod:`.limits`; the wiring is ``bridge/daemon/group_node.py``.
"""
