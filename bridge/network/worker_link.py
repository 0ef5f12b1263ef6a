"""The worker's side of a flight that spans hosts (docs/network.md): join the supervisor,
keep a clock in its time, take its pose samples onto this host's pose bus, its commands
and its stop, and send status, events and the final report back.

Clock: the worker asks the supervisor's flight time (``clock`` query) a few times and
keeps the answer of the shortest round trip, as NTP does: the supervisor's time is taken
to be the middle of that round trip, so the error is at most half of it (0.3 ms on this
machine's loopback). It asks again every ``CLOCK_PERIOD``. The nodes here run on a clock
fixed at the join; samples are moved into it by how far the estimate has drifted since.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from microswarm.bridge.network import wire
from microswarm.bridge.network.remote import SUPERVISOR, keys, link_changes

CLOCK_TRIES = 12
CLOCK_PERIOD = 2.0        # [s] between two clock measurements in flight
QUERY_TIMEOUT = 1.0       # [s]


class SupervisorLink:
    def __init__(self, session, prefix: str, name: str, n: int):
        import zenoh
        self._zenoh = zenoh
        self.session, self.k, self.name, self.n = session, keys(prefix), name, n
        self.malformed = 0
        self.samples = 0
        self.local_t0: float | None = None          # this host's monotonic time at supervisor flight time 0, at join
        self.shift = 0.0                            # how far the estimate has moved since [s]
        self.rtt = None
        self.offset_ms = None                       # this host's Unix clock minus the supervisor's [ms]
        self._estimate: float | None = None
        self._lock = threading.Lock()
        self._token = self._poses = self._commands = self._control = self._supervisor = self._links = None
        self._gone = False
        self.supervisor_zid: str | None = None      # the supervisor's zenoh session, from the join answer
        self._link_count: dict[str, int] = {}
        self._status = session.declare_publisher(f"{self.k['status']}/{name}",
                                                 reliability=zenoh.Reliability.RELIABLE)

    # --- clock --------------------------------------------------------------------------------
    def measure_clock(self, tries: int = CLOCK_TRIES) -> bool:
        """One estimate of this host's monotonic time at the supervisor's flight time 0 (the
        shortest of ``tries`` round trips). False if the supervisor did not answer."""
        best = None
        for _ in range(tries):
            t0 = time.monotonic()
            replies = [r for r in self.session.get(self.k["clock"], timeout=QUERY_TIMEOUT) if r.ok is not None]
            t1 = time.monotonic()
            if not replies:
                continue
            try:
                sup_t = float(wire.decode_json(replies[0].ok.payload.to_bytes())["t"])
            except (wire.WireError, KeyError, TypeError, ValueError):
                self.malformed += 1
                continue
            if best is None or t1 - t0 < best[0]:
                best = (t1 - t0, 0.5 * (t0 + t1) - sup_t, time.time() - 0.5 * (t1 - t0), sup_t)
        if best is None:
            return False
        rtt, estimate, unix_mid, sup_t = best
        with self._lock:
            self._estimate = estimate
            if self.local_t0 is None:
                self.local_t0 = estimate
            self.shift = estimate - self.local_t0
        self.rtt = rtt
        self._unix_mid, self._sup_t = unix_mid, sup_t
        return True

    def clock_report(self, wall_epoch: float | None = None) -> dict:
        out = {"rtt_ms": round(1e3 * (self.rtt or 0.0), 3), "drift_ms": round(1e3 * self.shift, 3)}
        if wall_epoch is not None:
            self.offset_ms = 1e3 * (self._unix_mid - (wall_epoch + self._sup_t))
        if self.offset_ms is not None:
            out["offset_ms"] = round(self.offset_ms, 3)
        return out

    # --- join ------------------------------------------------------------------------------------
    def join(self, groups: list[str], info: dict, timeout: float) -> dict | None:
        """Ask to fly ``groups``; the supervisor's answer, or None if none came in ``timeout``."""
        ask = wire.encode_json({"worker": self.name, "groups": groups, "zid": str(self.session.info.zid()), **info})
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for r in self.session.get(self.k["join"], payload=ask, timeout=QUERY_TIMEOUT):
                if r.ok is not None:
                    answer = wire.decode_json(r.ok.payload.to_bytes())
                    self.supervisor_zid = str(answer["zid"]) if answer.get("zid") else None
                    return answer
            time.sleep(0.2)
        return None

    # --- in flight -------------------------------------------------------------------------------
    def start(self, bus, wakeups) -> None:
        """Poses onto ``bus`` (waking ``wakeups``), commands and control queued, and the
        liveliness token that tells the supervisor this worker is up."""
        zenoh = self._zenoh
        self._commands = self.session.declare_subscriber(self.k["commands"], zenoh.handlers.FifoChannel(4096))
        self._control = self.session.declare_subscriber(self.k["control"], zenoh.handlers.FifoChannel(16))

        def on_poses(sample) -> None:      # zenoh's thread: the only writer of this bus
            try:
                _, _, rows = wire.decode_poses(sample.payload.to_bytes(), self.n)
            except wire.WireError:
                self.malformed += 1
                return
            with self._lock:
                estimate, shift = self._estimate, self.shift
            rows[:, 0] += shift                     # the sample's time, in this host's node clock
            rows[:, 15] += estimate                 # publication: supervisor flight time -> our monotonic
            bus.publish_rows(rows)
            self.samples += 1
            for w in wakeups:
                w.set()
        self._poses = self.session.declare_subscriber(self.k["poses"], on_poses)
        self._token = self.session.liveliness().declare_token(f"{self.k['alive']}/{self.name}")
        self._supervisor = self.session.liveliness().declare_subscriber(f"{self.k['alive']}/{SUPERVISOR}",
                                                                         zenoh.handlers.FifoChannel(16), history=True)
        self._links = self.session.info.declare_link_events_listener(zenoh.handlers.FifoChannel(64), history=True)

    def supervisor_gone(self) -> bool:
        """True once the supervisor's last link has gone or its liveliness token has been
        deleted (its session ended), whichever came first (bridge/network/remote.py: Liveness)."""
        while self._supervisor is not None and (sample := self._supervisor.try_recv()) is not None:
            if sample.kind == self._zenoh.SampleKind.DELETE:
                self._gone = True
        if self._links is not None and self.supervisor_zid in link_changes(self._links, self._link_count):
            self._gone = True
        return self._gone

    def commands(self) -> list:
        out = []
        while self._commands is not None and (sample := self._commands.try_recv()) is not None:
            try:
                out.append(wire.command_from_dict(wire.decode_json(sample.payload.to_bytes())))
            except wire.WireError:
                self.malformed += 1
        return out

    def stop_requested(self) -> bool:
        stop = False
        while self._control is not None and (sample := self._control.try_recv()) is not None:
            try:
                stop |= bool(wire.decode_json(sample.payload.to_bytes()).get("stop"))
            except wire.WireError:
                self.malformed += 1
        return stop

    def send_status(self, groups, events, clock: dict) -> None:
        self._status.put(wire.encode_json({"kind": "status", **wire.status_to_dict(groups, events), "clock": clock}))

    def send_final(self, final: dict) -> None:
        self._status.put(wire.encode_json({"kind": "final", "final": final}))

    def send_error(self, text: str) -> None:
        self._status.put(wire.encode_json({"kind": "error", "error": text}))

    def close(self) -> None:
        for d in (self._token, self._poses, self._commands, self._control, self._supervisor, self._links, self._status):
            if d is not None:
                try:
                    d.undeclare()
                except Exception:   # noqa: BLE001 - the session may be closing already
                    pass


def json_final(final: dict) -> dict:
    """A local node's final report (bridge/daemon/workers.py) as JSON-able data."""
    out = dict(final)
    if "status" in out:
        out["status"] = wire.status_to_dict(out["status"], [])["groups"]
    if "vehicles" in out:
        out["vehicles"] = {str(s): v for s, v in out["vehicles"].items()}
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in out.items()}
