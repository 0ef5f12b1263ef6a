"""The audit trail of who commanded what: every request but the read-only ones goes into the
flight's events with its peer and its result (the manifest's summary keeps them)."""
from __future__ import annotations

from microswarm.bridge.operator.seam import Flight
from microswarm.bridge.status import Event

AUDIT_REPEAT = 10.0          # [s] the same request and result of one peer within this is counted, not logged again
AUDIT_KEYS = 1024            # (peer, text) pairs remembered for the repeat window; the oldest goes first
READ_ONLY = ("status", "ping")


class Audit:
    """Writes one event per request into ``flight``'s events; a flood of the same request from
    one peer is one event a window, with its count (a peer sending thousands a second grew
    the daemon by 400 MB in 20 s)."""

    def __init__(self, flight: Flight):
        self._flight = flight
        self._seen: dict[tuple[str, str], tuple[float, int]] = {}   # (peer, text) -> (t first told, repeats since)

    def entry(self, peer: str, kind, reply: dict) -> None:
        """The request ``kind`` (the request's "cmd", any JSON value) of ``peer`` answered ``reply``."""
        if kind in READ_ONLY:
            return
        what = kind if isinstance(kind, str) and len(kind) <= 32 else "request"
        result = "ok" if reply.get("ok") else f"refused: {str(reply.get('error'))[:160]}"
        t = self._flight.time()
        text = f"{what}: {result}"
        key = (peer, text)
        last = self._seen.get(key)
        if last is not None and t - last[0] < AUDIT_REPEAT:
            self._seen[key] = (last[0], last[1] + 1)
            return
        if last is not None and last[1]:
            text = f"{text} (and {last[1]} more since t = {last[0]:.1f} s)"
        self._seen[key] = (t, 0)
        if len(self._seen) > AUDIT_KEYS:
            self._seen.pop(next(iter(self._seen)))
        self._flight.record(Event(t, f"operator ({peer})", text))
