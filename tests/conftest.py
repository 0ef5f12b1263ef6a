"""Test-wide settings: the three kinds of test, and the shared loopback-flight fixture.

Markers (``-m``):

- ``flight``: flies loopback vehicles (the numpy plant, the real C firmware, MAVLink bytes)
  in virtual time, in one process or through ``microswarm fly --fast``: deterministic,
  seconds each;
- ``realtime``: flies on the wall clock (processes, sockets, a simulator in real time).
  These assert behaviour with margins that hold on a loaded two-core machine (a busy loop
  on one core), never speed: speed is measured in tools/bench/;
- ``unit``: everything else (given to every test that is neither of the above).

``-m unit`` runs in well under a minute; ``-m "not realtime"`` is everything
deterministic.  Helpers shared by the test files: tests/flights.py (loopback flights and
their tlogs), tests/tlogs.py (tlogs read with pymavlink).
"""
import re

import pytest

from flights import build_flight

KINDS = {
    "flight": "flies loopback vehicles in virtual time (plant, C firmware, MAVLink bytes)",
    "realtime": "flies on the wall clock; margins hold on a loaded machine",
    "unit": "neither a loopback flight nor real time (set for every other test)",
}


def pytest_configure(config):
    for name, what in KINDS.items():
        config.addinivalue_line("markers", f"{name}: {what} (select with -m {name}, skip with -m 'not {name}')")


GIVEN_WHEN_THEN = re.compile(r"\bGIVEN\b.*\bWHEN\b.*\bTHEN\b", re.S)


def pytest_collection_modifyitems(config, items):
    """Every test is a unit test unless it says it flies; and every test's docstring says
    GIVEN, WHEN, THEN (docs/conventions.md): a test without one is not collected."""
    undocumented = sorted({f"{item.path.name}::{item.function.__name__}" for item in items
                           if not GIVEN_WHEN_THEN.search(getattr(item.function, "__doc__", None) or "")})
    if undocumented:
        raise pytest.UsageError("tests without a GIVEN / WHEN / THEN docstring: " + ", ".join(undocumented))
    for item in items:
        if not any(item.get_closest_marker(k) for k in ("flight", "realtime")):
            item.add_marker(pytest.mark.unit)


@pytest.fixture
def loopback_flight(tmp_path):
    """A factory of loopback flights logged under this test's temporary directory:
    ``loopback_flight(n=3, duration=4.0, actions=..., ...)`` takes the options of
    :func:`flights.build_flight` and returns the unflown :class:`flights.Flight`."""
    made = []

    def make(**options):
        made.append(build_flight(tmp_path / f"log{len(made) or ''}", **options))
        return made[-1]

    return make


@pytest.fixture(scope="session")
def core():
    """Single steps of the C estimator, attitude controller and mixer through the binding
    (``bridge/loopback/firmware.core()``); a missing build fails the test, it is not skipped."""
    from microswarm.bridge.loopback import firmware as fw
    try:
        return fw.core()
    except fw.FirmwareNotBuilt as exc:
        pytest.fail(str(exc))
