"""A flight as the command server sees it, from tables: an implementation of
``bridge/operator/seam.py``'s Flight with real FlightStatus snapshots, no nodes and no
vehicles.  The supervisor's own (``bridge/daemon/supervisor.py`` OperatorSeam) is checked
against the same protocol in tests/test_commands_server.py."""
from __future__ import annotations

from microswarm.bridge.phases import Phase
from microswarm.bridge.status import Event, FlightStatus, GroupStatus, VehicleStatus

STATUS_EVENTS = 30      # the vehicles' events every status carries ("event 0" .. "event 29")


class TableFlight:
    """By default four vehicles in two groups: 1, 2 flying in g1 at hover positions (0, 0, 1)
    and (0.35, 0, 1) m, 3 armed at (0, 0.35, 0) m and 4 disarmed (no pose yet, its link lost)
    in g2, at flight time 12.5 s, in real time.

    ``state`` and ``pos`` are the tables a test may change between requests; ``recorded``
    holds the events the server recorded (the audit trail); ``scenario``: the scenario that
    a shutdown reaches (None: the flight cannot end on request); ``lost``: the groups a
    readmit brings back (each once), ``readmit_asked`` what was asked."""

    def __init__(self, group_of: dict[int, str] | None = None, state: dict[int, Phase] | None = None,
                 pos: dict | None = None, *, t: float = 12.5, scenario=None, lost=(), virtual: bool = False):
        self.group_of = dict(group_of if group_of is not None else {1: "g1", 2: "g1", 3: "g2", 4: "g2"})
        self.state = dict(state if state is not None else
                          {1: Phase.FLYING, 2: Phase.FLYING, 3: Phase.ARMED, 4: Phase.DISARMED})
        self.pos = dict(pos if pos is not None else {1: (0.0, 0.0, 1.0), 2: (0.35, 0.0, 1.0), 3: (0.0, 0.35, 0.0)})
        self.t, self.scenario, self.lost, self._virtual = t, scenario, set(lost), virtual
        self.recorded: list[Event] = []
        self.readmit_asked: list[list[str]] = []

    @property
    def virtual(self) -> bool:
        return self._virtual

    def time(self) -> float:
        return self.t

    def states(self) -> dict[int, Phase]:
        return dict(self.state)

    def layout(self) -> dict[str, list[int]]:
        out: dict[str, list[int]] = {}
        for s, g in self.group_of.items():
            out.setdefault(g, []).append(s)
        return out

    def status(self) -> FlightStatus:
        groups = []
        for g, sysids in self.layout().items():
            vehicles = [VehicleStatus(s, g, f"radio-{g}", s, self.state[s], "ok", self.pos.get(s),
                                      0.004 if self.pos.get(s) else None, 100.0, 50.0, float("nan"), 4.0, 90,
                                      link_lost=s == 4) for s in sysids]
            groups.append(GroupStatus(g, vehicles, None, None, 0.2, 3.0, self.t))
        events = [Event(0.1 * k, "vehicle 1", f"event {k}") for k in range(STATUS_EVENTS)]
        return FlightStatus(self.t, 100.0, groups, events)

    def request_shutdown(self) -> bool:
        if self.scenario is None:
            return False
        self.scenario.request_shutdown()
        return True

    def readmit(self, groups: list[str]) -> list[str]:
        self.readmit_asked.append(list(groups))
        back = [g for g in groups if g in self.lost]
        self.lost.difference_update(back)
        return back

    def record(self, event: Event) -> None:
        self.recorded.append(event)
