"""Terminal dashboard: every vehicle, group and event shown; limits, missing values, live view."""
import io
import re
import time

from rich.console import Console

from microswarm.bridge.operator.dashboard import WORST_SHOWN, Dashboard, fit_limits, render, render_text
from microswarm.bridge.status import Event, FlightStatus, GroupStatus, VehicleStatus

GROUPS = ("alpha", "bravo", "charlie", "delta")


def _vehicle(sysid, group, **changes):
    v = VehicleStatus(sysid=sysid, group=group, radio_module=f"rm-{group}", channel=sysid % 100,
                      state="flying", fw_state="flying", pos=(0.5, -0.25, 1.0), error_m=0.012,
                      setpoint_hz=100.0, telemetry_hz=99.0, loss=0.01, setpoint_age_ms=2.5, battery=87)
    for k, val in changes.items():
        setattr(v, k, val)
    return v


def _flight(n_groups=4, per_group=5, special=None, n_events=3, t=42.5):
    """``n_groups`` x ``per_group`` flying vehicles with ids 101.. ; ``special`` maps sysid -> changes.

    Ids start at 101 so that a row is found by its "id group" pair, never by a number
    that happens to appear in another column.
    """
    special = special or {}
    groups = []
    for gi in range(n_groups):
        name = GROUPS[gi] if gi < len(GROUPS) else f"g{gi:02d}"
        ids = range(101 + gi * per_group, 101 + (gi + 1) * per_group)
        groups.append(GroupStatus(name=name, vehicles=[_vehicle(i, name, **special.get(i, {})) for i in ids],
                                  formation_error_m=0.01 * (gi + 1), local_error_m=0.02 * (gi + 1),
                                  tick_ms=0.4, cpu_percent=12.0, t=t))
    events = [Event(t=1.0 + k, source=f"vehicle {101 + k}", text=f"failsafe event number {k:03d}")
              for k in range(n_events)]
    return FlightStatus(t=t, mocap_hz=120.0, groups=groups, events=events, title="test flight")


def _row(text, sysid):
    """The line of vehicle ``sysid``: it starts with the id, then its group."""
    m = re.search(rf"^\s*{sysid}\s+\S+\s.*$", text, re.M)
    assert m, f"no row for vehicle {sysid}"
    return m.group(0)


# A vehicle in failsafe, one with the link lost; 3 failsafe events.
PAPER_TEAM = {103: {"state": "failsafe", "fw_state": "failsafe"},
              117: {"link_lost": True, "telemetry_hz": 0.0, "loss": 1.0}}


def test_twenty_vehicles_show_every_vehicle_group_and_event():
    """GIVEN the paper's team: 20 vehicles in 4 groups of 5 (ids from 101, so a row is found by
    "id group", never by a number in another column), one in failsafe, one with its link lost
    WHEN rendered to text
    THEN every vehicle has a row in its own group, every group a row with 5 vehicles and
    e_f, e_l in cm, every event's text and the header's title, flight time and mocap rate are
    shown, nothing is hidden, and only the failsafe and link-lost vehicles say so on their
    rows (the link-lost one with 100.0 % loss)."""
    status = _flight(special=PAPER_TEAM)
    text = render_text(status)
    for v in status.vehicles:
        assert re.search(rf"^\s*{v.sysid}\s+{v.group}\s", text, re.M), v.sysid
    for gi, name in enumerate(GROUPS):
        assert re.search(rf"^\s*{name}\s+5\s+{gi + 1:.1f}\s+{2 * (gi + 1):.1f}\b", text, re.M), name
    for e in status.events:
        assert e.text in text
    assert "test flight" in text and "00:42.5" in text and "120 Hz" in text
    assert "hidden" not in text
    assert "failsafe" in _row(text, 103)
    assert "LINK" in _row(text, 117) and "100.0" in _row(text, 117)
    assert "failsafe" not in _row(text, 104) and "LINK" not in _row(text, 104)


def test_state_colours():
    """GIVEN the paper's team drawn on a 160-column colour terminal
    WHEN the frame is exported with its ANSI styles
    THEN flying is bold green, failsafe bold red, and the link-lost flag white on red."""
    console = Console(record=True, width=160, file=io.StringIO(), force_terminal=True, color_system="standard")
    console.print(render(_flight(special=PAPER_TEAM), 160))
    ansi = console.export_text(styles=True)
    assert "\x1b[1;32mflying" in ansi
    assert "\x1b[1;31mfailsafe" in ansi
    assert "\x1b[1;37;41mLINK" in ansi


def test_missing_values_render_as_dash():
    """GIVEN vehicle 101 before its first pose and setpoint with battery unknown (-1), and its
    group with no formation or local error yet
    WHEN rendered to text
    THEN its x, y, z, error, age and battery are "-" (six), its neighbour 102 has none, and
    the group's two errors are "-"."""
    status = _flight(n_groups=1, special={101: {"pos": None, "error_m": None, "setpoint_age_ms": None,
                                                "battery": -1}})
    status.groups[0].formation_error_m = None
    status.groups[0].local_error_m = None
    text = render_text(status)
    assert _row(text, 101).split().count("-") == 6
    assert _row(text, 102).split().count("-") == 0
    assert re.search(r"^\s*alpha\s+5\s+-\s+-\s", text, re.M)


def test_events_pane_keeps_the_most_recent_and_counts_the_rest():
    """GIVEN 30 events
    WHEN rendered to text
    THEN the 12 newest (029 down to 018) are shown, newest first, 017 is not, and the 18 older
    ones are counted as hidden."""
    text = render_text(_flight(n_events=30))
    assert "failsafe event number 029" in text and "failsafe event number 018" in text
    assert "failsafe event number 017" not in text
    assert "18 older events hidden" in text
    assert text.index("number 029") < text.index("number 018")


def test_two_hundred_vehicles_limited_rows_show_interesting_first():
    """GIVEN 200 vehicles in 40 groups; the failsafe and the link-lost vehicles are the LAST ids
    and the largest error is in the middle, so truncating in id order would hide all three
    WHEN rendered with at most 10 vehicle rows and 8 group rows
    THEN exactly 10 vehicle rows are shown, failsafe first, then link lost, then the largest
    error; 190 of 200 vehicles and 32 groups are counted as hidden."""
    special = {300: {"state": "failsafe"}, 299: {"link_lost": True}, 200: {"error_m": 0.5}}
    status = _flight(n_groups=40, special=special)
    text = render_text(status, max_rows=10, max_group_rows=8)
    rows = re.findall(r"^\s*(\d{3})\s+(?:alpha|bravo|charlie|delta|g\d\d)\s", text, re.M)
    assert len(rows) == 10
    assert rows[:3] == ["300", "299", "200"]
    assert "190 of 200 vehicles hidden" in text
    assert "32 groups hidden" in text


def test_two_hundred_vehicles_render_in_full_and_limited():
    """GIVEN 200 vehicles in 40 groups, with a failsafe and a link-lost vehicle and 50 events
    WHEN rendered to text in full and with the limits of 40 vehicle and 12 group rows, and
    built as a renderable
    THEN the full text (more than EVERY_VEHICLE_UP_TO vehicles: by group) has a line for each of
    the 40 groups and the rows of the WORST_SHOWN most interesting vehicles, the limited one
    exactly 40 vehicle rows, and building the renderable does not raise."""
    status = _flight(n_groups=40, special=PAPER_TEAM, n_events=50)
    row = r"^\s*\d{3}\s+(?:alpha|bravo|charlie|delta|g\d\d)\s"
    assert len(re.findall(r"^(?:alpha|bravo|charlie|delta|g\d\d)\s", render_text(status), re.M)) == 40
    # (how long a frame takes is measured in tools/bench/, not asserted here)
    for n, limits in ((WORST_SHOWN, {}), (40, {"max_rows": 40, "max_group_rows": 12})):
        text = render_text(status, **limits)
        assert len(re.findall(row, text, re.M)) == n, limits
    render(status)


def test_fit_limits_keep_the_frame_within_the_terminal():
    """GIVEN 200 vehicles in 40 groups and 30 events, the failsafe vehicle last (id 300)
    WHEN rendered with fit_limits for terminals of 160x50, 160x30 and 110x50
    THEN each frame has no more lines than the terminal, says how many vehicles and groups are
    hidden, and shows the failsafe vehicle's row."""
    status = _flight(n_groups=40, special={300: {"state": "failsafe"}}, n_events=30)
    for width, height in ((160, 50), (160, 30), (110, 50)):
        text = render_text(status, width, **fit_limits(status, width, height))
        assert len(text.rstrip("\n").splitlines()) <= height, (width, height)
        assert "of 200 vehicles hidden" in text and "groups hidden" in text
        assert "failsafe" in _row(text, 300)


def test_narrow_terminal_keeps_every_value_readable():
    """GIVEN the paper's team with every flag raised on vehicle 104 (link lost, tracking lost,
    firmware terminated), on a 110-column terminal
    WHEN rendered to text
    THEN no cell is cut short (no ellipsis), every vehicle keeps its row with module/channel,
    the position keeps its signs and digits, 104 shows LINK and FW-TERM, the units are in a
    legend, and the events pane is below the group table, not beside it."""
    status = _flight(special={**PAPER_TEAM, 104: {"link_lost": True, "tracking_lost": True,
                                                  "fw_state": "terminated"}})
    text = render_text(status, width=110)
    assert "\u2026" not in text
    for v in status.vehicles:
        assert re.search(rf"^\s*{v.sysid}\s+{v.group}\s+rm-{v.group}/{v.channel}\s", text, re.M)
    assert "+0.50 -0.25 +1.00" in _row(text, 101)
    assert "LINK" in _row(text, 104) and "FW-TERM" in _row(text, 104)
    assert "err [cm]" in text
    assert text.index("failsafe event number 000") > text.index("delta ")


def test_live_dashboard_update_does_not_render_and_shows_the_latest():
    """GIVEN a live dashboard at 5 Hz on a recording console (a file, so rich prints only the
    final frame)
    WHEN 50 snapshots arrive back to back
    THEN no more frames are drawn than the 0.2 s period allows in the time it took (an update
    that rendered would draw 50), no error is recorded, and the final frame is the last
    snapshot (t = 49 s, vehicle 103 in failsafe)."""
    console = Console(record=True, width=160, file=io.StringIO(), color_system=None)
    with Dashboard(console=console, refresh_hz=5.0) as dash:
        snapshots = [_flight(special=PAPER_TEAM, t=float(k)) for k in range(50)]
        start = time.monotonic()
        for snapshot in snapshots:
            dash.update(snapshot)
        time.sleep(0.05)
    elapsed = time.monotonic() - start
    # The view thread draws at most once per 0.2 s period, plus the final draw on exit.  The
    # bound follows the measured time, so a slow machine cannot fail it (2 or 3 frames on an
    # idle one); an update that drew each snapshot would draw 50.
    assert dash.frames <= 2 + elapsed * 5.0
    assert dash.last_error is None
    text = console.export_text()
    assert "00:49.0" in text
    assert "failsafe" in _row(text, 103)


def test_live_dashboard_survives_a_bad_snapshot():
    """GIVEN a snapshot that cannot be rendered (a position that is a string)
    WHEN the live dashboard draws it
    THEN the view records the error and shows "cannot render snapshot" instead of dying."""
    console = Console(record=True, width=160, file=io.StringIO(), color_system=None)
    bad = _flight()
    bad.groups[0].vehicles[0].pos = "nowhere"
    with Dashboard(console=console) as dash:
        dash.update(bad)
    assert dash.last_error is not None
    assert "cannot render snapshot" in console.export_text()


def test_a_long_flight_status_carries_the_latest_events_and_their_total(tmp_path):
    """GIVEN a loopback flight of two vehicles whose supervisor and group node have 10,000
    events between them, interleaved in time (the node's at odd tenths, the supervisor's at
    even ones, so that a status built from the last events of each list alone would be wrong)
    WHEN its status is taken twice (no event in between) and once more after one new event
    THEN each snapshot holds the latest SNAPSHOT_EVENTS events in time order and the total
    10,000 (then 10,001), the second snapshot is the first one's list (not chosen anew: the
    status re-sorted every event five times a second), and the dashboard says how many
    older events it hides."""
    from flights import build_flight
    from microswarm.bridge.daemon.supervisor import SNAPSHOT_EVENTS
    flight = build_flight(tmp_path, 2, duration=1.0)
    try:
        sup, node = flight.sup, flight.sup.host.nodes[0]
        node.events += [Event(0.1 * (2 * k + 1), "vehicle 1", f"node {k}") for k in range(5000)]
        sup.events += [Event(0.1 * 2 * k, "supervisor", f"sup {k}") for k in range(5000)]
        first, second = sup.status(), sup.status()
        assert first.events_total == 10_000 and len(first.events) == SNAPSHOT_EVENTS
        ts = [e.t for e in first.events]
        assert ts == sorted(ts) and ts[-1] == 0.1 * 9999 and ts[0] == 0.1 * (10_000 - SNAPSHOT_EVENTS)
        assert second.events is first.events
        sup.events.append(Event(2000.0, "supervisor", "late"))
        third = sup.status()
        assert third.events_total == 10_001 and third.events[-1].text == "late"
        text = render_text(third, width=200)
        assert f"{10_001 - 12} older events hidden" in text
    finally:
        flight.sup.close()
