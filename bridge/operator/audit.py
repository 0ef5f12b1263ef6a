"""The audit trail of who commanded what: every request but the read-only ones goes into the
flight's events with its peer and its result (the manifest's summary keeps them)."""
from __future__ import annotations

from microswarm.bridge.events import EventKind, repeats_suffix
from microswarm.bridge.operator.seam import Flight
from microswarm.bridge.status import Event
from microswarm.repeats import RepeatFilter

AUDIT_REPEAT = 10.0          # [s] the same request and result of one peer within this is counted, not logged again
AUDIT_KEYS = 1024            # (peer, text) pairs remembered for the repeat window; the oldest goes first
READ_ONLY = ("status", "ping")


class Audit:
    """Writes one event per request into ``flight``'s events; a flood of the same request from
    one peer is one event a window, with its count (a peer sending thousands a second grew
    the daemon by 400 MB in 20 s)."""

    def __init__(self, flight: Flight):
        self._flight = flight
        self._repeats = RepeatFilter(AUDIT_REPEAT, keys=AUDIT_KEYS)   # (peer, text): once a window, counted

    def entry(self, peer: str, kind, reply: dict) -> None:
        """The request ``kind`` (the request's "cmd", any JSON value) of ``peer`` answered ``reply``."""
        if kind in READ_ONLY:
            return
        what = kind if isinstance(kind, str) and len(kind) <= 32 else "request"
        result = "ok" if reply.get("ok") else f"refused: {str(reply.get('error'))[:160]}"
        t = self._flight.time()
        text = EventKind.OPERATOR_REQUEST.text(request=what, result=result)
        told = self._repeats.admit(t, (peer, text))
        if told is None:
            return
        self._flight.record(Event(t, f"operator ({peer})", text + repeats_suffix(told.repeats, told.since),
                                  EventKind.OPERATOR_REQUEST))
