"""microswarm/sightings.py: unseen time, less the host's own stalls (the rule the mocap node's
tracking loss and the group nodes' host failsafes share)."""
import math

import numpy as np

from microswarm.sightings import Sightings


def test_unseen_time_excludes_the_hosts_stalls_but_not_real_loss():
    """GIVEN two vehicles at a 10 ms tick, vehicle 0 seen at every tick, vehicle 1 seen once at
    t = 0.10 s, and a host that does not run between t = 0.20 s and t = 0.50 s (one tick
    30 periods late; its excess over one period, 0.29 s, is the stall)
    WHEN both are asked how long they have gone unseen at t = 0.60 s
    THEN vehicle 1 has been unseen 0.50 s of clock time less the 0.29 s stall, 0.21 s (a
    wrong rule that ignores the stall says 0.50 s and would raise a failsafe for a pause of
    the host; one that forgives every gap says 0); vehicle 0, seen at the tick before, 0 s;
    a vehicle never seen is unseen for ever."""
    s = Sightings(3, period=0.01)
    times = [round(0.01 * k, 2) for k in range(21)] + [0.50 + 0.01 * k for k in range(11)]
    for t in times:
        s.tick(t)
        s.saw(np.array([0]), t)
        if abs(t - 0.10) < 1e-9:
            s.saw(np.array([1]), t)
    unseen = s.unseen(0.60)
    assert math.isclose(s.stalled, 0.29, abs_tol=1e-9)
    assert math.isclose(unseen[1], 0.60 - 0.10 - 0.29, abs_tol=1e-9)
    assert math.isclose(unseen[0], 0.0, abs_tol=1e-9)
    assert unseen[2] == math.inf


def test_a_tick_two_periods_late_is_not_a_stall():
    """GIVEN a 10 ms tick that once comes exactly two periods after the one before (a busy
    host, still running)
    WHEN the stall is summed
    THEN nothing is forgiven: only a tick more than two periods late counts, so ordinary
    jitter can never hide a vehicle's loss."""
    s = Sightings(1, period=0.01)
    for t in (0.0, 0.01, 0.03, 0.04):
        s.tick(t)
    assert s.stalled == 0.0


def test_a_sample_taken_before_a_stall_and_read_after_it_is_not_aged_by_the_stall():
    """GIVEN a 10 ms tick, a host that does not run from 0.20 s to 0.50 s, and a vehicle whose
    latest sample was taken at 0.19 s but read only after the stall (it sat in a socket or
    the simulator stood still with the host)
    WHEN its unseen time is asked at 0.60 s
    THEN it is 0.41 s of clock time less the 0.29 s of the stall that fell after the sample:
    0.12 s.  (Crediting only stalls after the sample was *read* made it 0.41 s, and a real
    2 s pause of the whole daemon disarmed a vehicle as unseen for 1 s.)"""
    s = Sightings(1, period=0.01)
    for t in [round(0.01 * k, 2) for k in range(21)] + [0.50, 0.51, 0.52]:
        s.tick(t)
    s.saw(np.array([0]), 0.19)
    for t in (0.53, 0.54, 0.55, 0.56, 0.57, 0.58, 0.59, 0.60):
        s.tick(t)
    assert math.isclose(s.unseen(0.60)[0], 0.60 - 0.19 - 0.29, abs_tol=1e-9)


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=200, deadline=None)
@given(gaps=st.lists(st.floats(0.001, 0.2), min_size=1, max_size=60),
       seen=st.lists(st.tuples(st.integers(0, 59), st.integers(0, 4), st.floats(0.0, 0.3)), max_size=40))
def test_unseen_time_equals_the_rule_stall_by_stall(gaps, seen):
    """GIVEN 5 vehicles, a tick sequence with gaps of 1 to 200 ms at a 10 ms period (so up to
    60 stalls, more than the 16 remembered), and vehicles seen at random ticks in samples taken
    up to 0.3 s before the tick
    WHEN unseen(t) is asked after every tick
    THEN it equals the rule written here stall by stall over the remembered stalls: t less
    the latest sample, less each stall's part between that sample and t (never seen: inf)."""
    s, t, stalls = Sightings(5, period=0.01), 0.0, []
    for k, gap in enumerate(gaps):
        t_new = t + gap if k else 0.0
        if k and t_new - t > 2 * 0.01:                # the tick's own test of a stall
            stalls.append((t + 0.01, t_new))
        t = t_new
        s.tick(t)
        for tick, vehicle, age in seen:
            if tick == k:
                s.saw([vehicle], t - age)
        ref = t - s.last
        for a, b in stalls[-Sightings.KEEP:]:
            ref = ref - np.clip(min(b, t) - np.maximum(a, s.last), 0.0, None)
        got = s.unseen(t)
        assert np.array_equal(np.isinf(got), np.isinf(ref))
        np.testing.assert_allclose(got[np.isfinite(ref)], ref[np.isfinite(ref)], atol=1e-9)
