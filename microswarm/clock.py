"""One clock interface for every deadline, so the system runs in real or virtual time.

``RealClock`` reads ``time.monotonic``; ``VirtualClock`` only moves when the
simulation loop advances it (lockstep, deterministic, as fast as the machine allows).
``wall_epoch`` anchors both to the Unix epoch for log timestamps (DESIGN.md: in
virtual time a log's times are the start time plus the virtual time elapsed).
"""
from __future__ import annotations

import abc
import time


class Clock(abc.ABC):
    """Monotonic seconds since the clock's start, and the matching Unix time."""

    virtual = False  # True when only the simulation loop moves time (no thread may block on it)

    def __init__(self) -> None:
        self.wall_epoch = time.time()  # Unix time [s] at now() == 0, for log timestamps only

    @abc.abstractmethod
    def now(self) -> float:
        """Seconds since the clock's start."""

    @abc.abstractmethod
    def sleep_until(self, t: float) -> None:
        """Block until now() >= t (in virtual time: move the clock to t, never backwards)."""

    def unix_time(self, t: float | None = None) -> float:
        """Unix time [s] of clock time t (default: now)."""
        return self.wall_epoch + (self.now() if t is None else t)

    def unix_usec(self, ts) -> list[int]:
        """Unix times [us], as ints, of the clock times ts [s] (a sequence; one pass for a
        group's mocap samples)."""
        epoch = self.wall_epoch
        return [int(round((epoch + t) * 1e6)) for t in ts]


class RealClock(Clock):
    def __init__(self) -> None:
        super().__init__()
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep_until(self, t: float) -> None:
        delay = t - self.now()
        if delay > 0:
            time.sleep(delay)


class VirtualClock(Clock):
    virtual = True

    def __init__(self, start: float = 0.0) -> None:
        super().__init__()
        self._t = start

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> None:
        if dt < 0:
            raise ValueError("virtual time cannot go backwards")
        self._t += dt

    def sleep_until(self, t: float) -> None:
        if t > self._t:
            self._t = t
