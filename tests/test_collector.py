"""The garbage collector at the daemon's safe points (microswarm/scheduling.py), against CPython's own."""
from __future__ import annotations

import gc

from microswarm.scheduling import CollectorAtSafePoints


class _Cycle:
    def __init__(self):
        self.me = self


def test_cycles_are_collected_only_at_the_safe_point_and_as_the_thresholds_say():
    """GIVEN the collector started (automatic collection off, what exists frozen)
    WHEN 10 times the first threshold's worth of reference cycles are made between two safe points
    THEN none is collected while they are made (no automatic collection: the control path is not
    paused), all of them are at the next safe point, a safe point with nothing allocated since
    collects nothing, and stop puts automatic collection back."""
    was = gc.isenabled()
    gc.enable()
    gc.collect()
    collector = CollectorAtSafePoints()
    try:
        assert not gc.isenabled()
        t0 = gc.get_threshold()[0]
        counts = []
        gc.callbacks.append(lambda phase, info: counts.append(info["generation"]) if phase == "stop" else None)
        try:
            for _ in range(10 * t0):
                _Cycle()
            assert counts == []                      # nothing ran inside the "tick"
            assert gc.get_count()[0] > t0
            generation = collector.collect()
            assert generation is not None and counts == [generation]
            assert gc.collect() == 0                 # the safe point's collection took every cycle
            counts.clear()
            assert collector.collect() is None and counts == []
        finally:
            gc.callbacks.pop()
    finally:
        collector.stop()
        gc.unfreeze()
    assert gc.isenabled()
    if not was:
        gc.disable()


def test_the_generation_collected_follows_cpythons_counts():
    """GIVEN the collector started and its thresholds (t0, t1, t2)
    WHEN safe points come each after more than t0 allocations
    THEN each collects generation 0 until more than t1 of them have run, then one of generation
    1, as CPython's automatic collection would (its counts: gc.get_count; a collector that took
    generation 0 always, or 1 at t1, fails)."""
    collector = CollectorAtSafePoints()
    try:
        t0, t1, _ = gc.get_threshold()
        got, keep = [], []
        for _ in range(t1 + 3):
            keep.append([[] for _ in range(t0 + 1)])     # containers kept: each counts as an allocation
            got.append(collector.collect())
        del keep
        assert got[:t1 + 1] == [0] * (t1 + 1) and got[t1 + 1] == 1, got   # once over t1, as CPython
    finally:
        collector.stop()
        gc.unfreeze()
