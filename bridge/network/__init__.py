"""Flights across hosts over zenoh: the wire formats, the session, the supervisor's side of
remote groups and the worker's side of the supervisor (docs/network.md). The only part of
microswarm that imports zenoh."""
