"""The flight clock's Unix times (microswarm/clock.py), against Python's own arithmetic."""
from __future__ import annotations

import numpy as np

from microswarm.clock import VirtualClock


def test_unix_usec_of_many_samples_is_python_round_of_each():
    """GIVEN a clock whose wall epoch has a fraction of a microsecond, and 20000 flight times:
    random ones over an hour and ones that fall on half microseconds (ties)
    WHEN their Unix times are taken in one call (a group's mocap samples each tick)
    THEN each equals int(round((epoch + t) * 1e6)), Python's round (ties to even), as uint64: a
    truncation or a round-half-up would differ on the ties."""
    clock = VirtualClock()
    clock.wall_epoch = 1766500000.0
    ts = np.concatenate([np.random.default_rng(3).uniform(0.0, 3600.0, 10000),
                         (np.arange(10000) + 0.5) * 1e-6])
    got = clock.unix_usec(ts)
    want = [int(round((clock.wall_epoch + t) * 1e6)) for t in ts.tolist()]
    assert got.dtype == np.uint64
    assert got.tolist() == want
    # the ties are exact (epoch + k + 1/2 us is a float64) and all went to the even neighbour:
    # rounding half up would make half of them odd
    assert all(w % 2 == 0 for w in want[10000:])
