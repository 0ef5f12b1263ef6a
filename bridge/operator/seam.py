"""The seam between the operator's side and the flight: what the command server reads of a
flight and what it may ask of it, as a typed protocol (python-can's ``BusABC`` is the model).

The command server (``bridge/operator/server.py``) is given a :class:`Flight` when it is
built and uses nothing else of the flight; the supervisor provides one
(``bridge/daemon/supervisor.py``, ``OperatorSeam``).  Every call is made on the control
loop's thread, once or a few times per poll, and must not block.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

from microswarm.bridge.phases import Phase
from microswarm.bridge.status import Event, FlightStatus


@runtime_checkable
class Flight(Protocol):
    """A flight as the command server sees it."""

    @property
    def virtual(self) -> bool:
        """True in virtual time (tests, ``--fast``): the loop may wait, so every request is
        served in the poll that reads it and the flight stays deterministic."""
        ...

    def time(self) -> float:
        """Flight time now [s]."""
        ...

    def states(self) -> dict[int, Phase]:
        """{sysid: flight phase} of every vehicle of the flight, as the group nodes last said."""
        ...

    def layout(self) -> dict[str, list[int]]:
        """{group: [sysid, ...]} of the flight, in layout order; it does not change."""
        ...

    def status(self) -> FlightStatus:
        """A snapshot of the flight (vehicles, poses, references, events)."""
        ...

    def request_shutdown(self) -> bool:
        """Land every vehicle, then end the flight; False if this flight cannot end on request
        (no scenario that does)."""
        ...

    def readmit(self, groups: list[str]) -> list[str]:
        """Let a worker on another host join again for these lost groups; returns those readmitted."""
        ...

    def record(self, event: Event) -> None:
        """Add an event to the flight's events (the audit trail of who commanded what)."""
        ...
