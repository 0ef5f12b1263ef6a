"""Test-wide settings: the ``realtime`` marker.

Tests marked ``realtime`` fly on the wall clock (processes, sockets, a simulator in
real time).  They assert behaviour with margins that hold on a loaded two-core machine
(a busy loop on one core), never speed: speed is measured in tools/bench/.  Select them
with ``-m realtime``, leave them out with ``-m "not realtime"``.
"""


def pytest_configure(config):
    config.addinivalue_line("markers", "realtime: flies on the wall clock; margins hold on a loaded machine "
                                       "(select with -m realtime, skip with -m 'not realtime')")
