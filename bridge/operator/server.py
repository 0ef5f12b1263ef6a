"""The command server: JSON lines over a Unix domain socket, off the 100 Hz path.

The paper's IPC path (section 6.1): an operator, a script or ``microswarm ctl``
connects to the daemon's socket and writes one JSON object per line; the daemon
answers every line with one JSON object on one line, ``{"ok": true, ...}`` or
``{"ok": false, "error": "..."}``, in the order the requests came.  The protocol,
every request and every error are documented in ``docs/commands.md``; the schema is
``bridge/operator/schema.py``.

:class:`CommandServer` is polled once per control tick by the supervisor.  It is two halves
and the seam between the flight and them:

- the transport, ``bridge/operator/transport.py`` (:class:`CommandSocket`): the socket,
  its clients, the round-robin, the bounds of one poll and the early emergency stop; bound
  first, so that a socket in use is a ConfigError before any node starts;
- the dispatch, ``bridge/operator/dispatch.py`` (:class:`Dispatcher`): a request line to
  its reply and its node command, with the audit trail (``audit.py``) and the requests
  prepared off the loop (``jobs.py``);
- the flight, ``bridge/operator/seam.py`` (:class:`Flight`), given at construction: all the
  server reads of the flight or asks of it.
"""
from __future__ import annotations

from microswarm.bridge.operator.dispatch import Dispatcher, ServerSettings
from microswarm.bridge.operator.seam import Flight
from microswarm.bridge.operator.transport import POLL_TIME, CommandSocket

__all__ = ["CommandServer", "CommandSocket", "Flight", "ServerSettings"]


class CommandServer:
    """The operator's requests to one flight, served once per tick.

    flight: the :class:`Flight` the requests act on.  socket: a bound :class:`CommandSocket`
    (its owner closes it).  settings: the room, the plan separation and the flight's
    defaults the requests are checked against.  ``poll()`` accepts connections, reads what
    has arrived, answers every complete request line and returns the validated node commands
    in the order they came.  It never blocks and never raises."""

    def __init__(self, flight: Flight, socket: CommandSocket, settings: ServerSettings = ServerSettings()):
        if not isinstance(flight, Flight):
            raise TypeError(f"{type(flight).__name__} is not a bridge.operator.seam.Flight")
        self.flight, self.socket = flight, socket
        self.dispatch = Dispatcher(flight, settings)

    def poll(self) -> list:
        """Serve what has arrived; returns the node commands to apply this tick.  Never
        blocks, never raises (an unexpected error is counted in ``dispatch.internal_errors``)."""
        try:
            self.dispatch.finish_jobs()
            # virtual time is deterministic: every line that has arrived is served, no time budget
            self.socket.poll(self.dispatch, float("inf") if self.flight.virtual else POLL_TIME)
        except Exception as e:   # the 100 Hz loop must go on whatever a client sends or a bug does
            self.dispatch.internal_error(e)
        return self.dispatch.take_commands()

    def close(self) -> None:
        """Stop preparing requests off the loop (the socket is its owner's to close)."""
        self.dispatch.close()
