"""The worker's latency record: a numpy ring of the latest samples, read as percentiles."""
import collections

import numpy as np
from hypothesis import given, settings, strategies as st

from microswarm.bridge.daemon.group_node import LatencyRing, latency_percentiles


@settings(max_examples=60, deadline=None)
@given(size=st.integers(1, 40), batches=st.lists(st.lists(st.floats(0, 1), max_size=90), max_size=12))
def test_ring_holds_the_latest_samples_like_a_bounded_deque(size, batches):
    """GIVEN a ring of some size and a bounded deque of the same size (the reference)
    WHEN both are given the same batches of samples, some longer than the ring
    THEN after every batch the ring holds exactly the deque's samples (as a multiset), and
    their percentiles agree."""
    ring, ref = LatencyRing(size), collections.deque(maxlen=size)
    for batch in batches:
        ring.extend(np.array(batch, float))
        ref.extend(batch)
        assert sorted(ring.values().tolist()) == sorted(ref)
        assert len(ring) == len(ref)
        assert latency_percentiles(ring) == latency_percentiles(ref)


def test_no_samples_no_percentiles():
    """GIVEN an empty ring  WHEN read  THEN no percentiles (a worker that sent no setpoint)."""
    assert latency_percentiles(LatencyRing(8)) == {}
