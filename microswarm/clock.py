"""One clock interface for every deadline, so the system runs in real or virtual time.

``RealClock`` reads ``time.monotonic``; ``VirtualClock`` only moves when the
simulation loop advances it (lockstep, deterministic, as fast as the machine allows).
``wall_epoch`` anchors both to the Unix epoch for log timestamps (DESIGN.md: in
virtual time a log's times are the start time plus the virtual time elapsed).
"""
from __future__ import annotations

import abc
import time

import numpy as np


class Clock(abc.ABC):
    """Monotonic seconds since the clock's start, and the matching Unix time."""

    virtual = False  # True when only the simulation loop moves time (no thread may block on it)
    origin: float | None = None  # time.monotonic() at now() == 0 in real time; None in virtual time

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

    def unix_usec(self, ts) -> np.ndarray:
        """Unix times [us] (uint64) of the clock times ts [s] (a sequence; one pass for a
        group's mocap samples), rounded to nearest, ties to even, as Python's round."""
        return np.rint((self.wall_epoch + np.asarray(ts, float)) * 1e6).astype(np.uint64)


SLEEP_QUANTUM = 0.001   # [s] longest single sleep of RealClock.sleep_until (see there)


class RealClock(Clock):
    def __init__(self, origin: float | None = None) -> None:
        """``origin``: time.monotonic() at now() == 0 (default: now); clocks of several
        processes given one origin read one flight time."""
        super().__init__()
        self._t0 = time.monotonic() if origin is None else origin

    @property
    def origin(self) -> float:
        return self._t0

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep_until(self, t: float) -> None:
        """Sleep in pieces of at most SLEEP_QUANTUM: on a virtual machine whose idle vCPU is
        parked, one long timed sleep can end tens of milliseconds late (measured here: a 10 ms
        sleep, p99 68.7 ms, max 124 ms; in 1 ms pieces p99 10.7 ms).  Costs about a thousand
        wake-ups a second while sleeping; event-driven waits (the daemon's) do not need it."""
        while (delay := t - self.now()) > 0:
            time.sleep(min(delay, SLEEP_QUANTUM))

    def shift(self, dt: float) -> None:
        """Move the origin dt [s] later: now() drops by dt (a real-time loop that slipped)."""
        self._t0 += dt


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
