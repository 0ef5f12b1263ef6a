"""One repeat filter for event streams: the first of a key is told at once, the same key
again within ``window`` [s] of the last time it was told is counted, not told, and the
next one told after the window says how many it stands for.  Bounded: at most ``keys``
keys are remembered, the oldest forgotten first.  Used by the group nodes (per vehicle
and text), the operator's audit (per peer and request) and the mocap node (per kind).

Bottom layer: the standard library only.
"""
from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Told:
    """An event let through: ``repeats`` events of its key were counted, not told, since
    the last one told at ``since`` [s] (``None``: the first of its key)."""

    repeats: int
    since: float | None


class RepeatFilter:
    """``admit(t, key)`` -> a :class:`Told` if the event is to be told, ``None`` if it is counted."""

    def __init__(self, window: float, keys: int = 4096):
        self.window = window
        self.keys = keys
        self._last: dict = {}            # key -> [flight time it was last told, repeats since]

    def admit(self, t: float, key, count: int = 1) -> Told | None:
        """Event(s) of ``key`` at ``t`` [s]; ``count`` events at once count as that many."""
        last = self._last.get(key)
        if last is not None and t - last[0] < self.window:
            last[1] += count
            return None
        self._last[key] = [t, 0]
        if len(self._last) > self.keys:          # bounded: the oldest keys go
            self._last.pop(next(iter(self._last)))
        return Told(0, None) if last is None else Told(last[1], last[0])
