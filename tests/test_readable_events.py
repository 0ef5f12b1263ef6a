"""Events a person can read at 250 vehicles (issue 24 #4): sets of vehicles named by system id
ranges (microswarm/sightings.py vehicle_set) and read back for STATUSTEXT (bridge/mavlink/gcs.py
vehicles_of_event), tick overruns as spells and a counter (bridge/daemon/workers.py Overruns),
one line for one text from many vehicles, and a dashboard by group above 40 vehicles."""
import re

import numpy as np
import pytest

from flights import FAULT_AT, build_flight, fly
from microswarm.bridge.daemon.supervisor import mocap_events
from microswarm.bridge.daemon.workers import Overruns
from microswarm.bridge.mavlink.gcs import vehicles_of_event
from microswarm.bridge.operator.dashboard import (EVERY_VEHICLE_UP_TO, WORST_SHOWN, fit_limits, render_text)
from microswarm.bridge.status import Event, FlightStatus, GroupStatus, VehicleStatus, merge_vehicle_events
from microswarm.mocap.frame import MocapBatch
from microswarm.mocap.node import MocapNode
from microswarm.mocap.pose_bus import PoseBus
from microswarm.sightings import SET_PARTS, vehicle_set

ALL = list(range(1, 251))
BUT_38_39 = [s for s in ALL if s not in (38, 39)]


# --- naming a set of vehicles ----------------------------------------------------------

def test_a_set_of_vehicles_is_named_by_system_id_ranges():
    """GIVEN sets of system ids: one; two apart; two and three consecutive (a pair stays two ids,
    three make a range); 1..250 without 38 and 39, unsorted and with repeats; all 250; every
    other id (125 pieces); none
    WHEN named with vehicle_set, of a flight of 250
    THEN "vehicle 7", "vehicles 3, 5", "vehicles 3, 4", "vehicles 3-5", "vehicles 1-37, 40-250",
    "all 250 vehicles", a count with the first pieces named and the rest counted, "no vehicle";
    and the full set is "all" only when the flight's count is given."""
    assert vehicle_set([7], 250) == "vehicle 7"
    assert vehicle_set([5, 3], 250) == "vehicles 3, 5"
    assert vehicle_set([3, 4], 250) == "vehicles 3, 4"
    assert vehicle_set([3, 4, 5], 250) == "vehicles 3-5"
    assert vehicle_set(BUT_38_39[::-1] + [1, 250], 250) == "vehicles 1-37, 40-250"
    assert vehicle_set(ALL, 250) == "all 250 vehicles"
    assert vehicle_set(ALL) == "vehicles 1-250"
    odd = vehicle_set(ALL[::2], 250)
    named = SET_PARTS - 2
    assert odd == f"125 vehicles: {', '.join(str(s) for s in ALL[::2][:named])} and {125 - named} more"
    assert vehicle_set([], 250) == "no vehicle"


@pytest.mark.parametrize("ids", [[7], [3, 5], [3, 4, 5], BUT_38_39, [1, 2, 3, 100, 200, 201, 202, 250]])
def test_the_named_set_is_read_back_for_statustext(ids):
    """GIVEN a set of vehicles named in a mocap event's text, in a flight of 250
    WHEN vehicles_of_event reads the text (the daemon sends a STATUSTEXT to those it names)
    THEN it gets exactly that set: each range expanded, its ends included (a reader that took
    only the numbers written, 1, 37, 40, 250, would send it to four)."""
    text = f"tracking_lost: {vehicle_set(ids, 250)}: unseen for more than 0.1 s"
    assert vehicles_of_event("mocap", text, ALL) == sorted(ids)


def test_vehicles_of_event_reads_ranges_within_the_known_ids_and_the_older_forms():
    """GIVEN the flight's system ids 11..20 and 101..105 (not contiguous)
    WHEN texts are read: a range over ids of both blocks, a range reaching past the known ids,
    "vehicles 1, 2 and 3" style, "all 15 vehicles", an event whose source is a vehicle
    THEN a range yields the known ids inside it only, the list form still works, "all" and a
    text naming none mean every vehicle, and a vehicle source wins over its text."""
    known = list(range(11, 21)) + list(range(101, 106))
    assert vehicles_of_event("mocap", "vehicles 15-102: unseen", known) == [15, 16, 17, 18, 19, 20, 101, 102]
    assert vehicles_of_event("mocap", "vehicles 104-4000000000: x", known) == [104, 105]
    assert vehicles_of_event("operator", "goto: vehicles 11, 12 and 13 refused", known) == [11, 12, 13]
    assert vehicles_of_event("mocap", "tracking_lost: all 15 vehicles: unseen", known) == sorted(known)
    assert vehicles_of_event("vehicle 12", "vehicles 15-20: x", known) == [12]


# --- the mocap node's events -----------------------------------------------------------

class Seen:
    """A mocap source that sees the rows in ``seen(t)`` at every 10 ms tick (real MocapBatch frames)."""

    def __init__(self, n, seen):
        self.n, self.seen = n, seen

    def ready(self, t):
        valid = np.zeros(self.n, bool)
        valid[self.seen(t)] = True
        pos = np.where(valid[:, None], [0.0, 0.0, 1.0], np.nan)
        quat = np.where(valid[:, None], [1.0, 0.0, 0.0, 0.0], np.nan)
        return [MocapBatch(t, t, pos, quat, valid)]


def test_mocap_events_of_250_vehicles_name_system_ids_not_rows():
    """GIVEN a mocap node over 250 rows whose system ids run backwards (row i is vehicle 250 - i,
    so a text naming rows would say 0-211, 214-249), a source that sees every vehicle, then only
    rows 211 and 212 (vehicles 39 and 38) from 0.2 s, none from 0.5 s, every one from 0.8 s
    WHEN the node ticks 1 s at 100 Hz and its events are taken as flight events (mocap_events)
    THEN there are exactly three tracking events: "vehicles 1-37, 40-250" lost, then
    "vehicles 38, 39" lost, then "all 250 vehicles" tracked again, each one line, and each
    lost text is read back to its vehicles for STATUSTEXT."""
    n = 250
    sysids = np.arange(n, 0, -1)
    rows = np.arange(n)
    def seen(t):
        return rows if t < 0.2 - 1e-9 or t >= 0.8 - 1e-9 else rows[[211, 212]] if t < 0.5 - 1e-9 else rows[:0]
    bus = PoseBus(n)
    try:
        node = MocapNode(Seen(n, seen), n, bus, sysids=sysids)
        taken, events = {}, []
        for k in range(100):
            node.tick(0.01 * k)
            events += mocap_events(node, taken)
    finally:
        bus.close()
    texts = [e.text for e in events if e.source == "mocap"]
    assert texts == ["tracking_lost: vehicles 1-37, 40-250: unseen for more than 0.1 s",
                     "tracking_lost: vehicles 38, 39: unseen for more than 0.1 s",
                     "tracking_regained: all 250 vehicles: tracked again"], texts
    assert vehicles_of_event("mocap", texts[0], sysids.tolist()) == BUT_38_39
    assert vehicles_of_event("mocap", texts[1], sysids.tolist()) == [38, 39]


# --- overruns --------------------------------------------------------------------------

def _feed(o: Overruns, ticks):
    """Feed (start, end) wall times [s] to ``o``, a report after each; the texts with their times."""
    out = []
    for start, end in ticks:
        o.tick(start, end)
        if (text := o.report(end)) is not None:
            out.append((round(end, 3), text))
    return out


def test_overruns_are_two_events_a_spell_and_a_counter_in_the_status():
    """GIVEN an overrun counter for a 10 ms tick, fed 1 s of on-time ticks, then a 4.2 s spell in
    which every tick took 12 ms and one took 55 ms (420 overruns: one event a second would
    have been 5), then 3 s on time, then one late tick (31 ms after the one before), then
    ticks on time until the flight ends 0.5 s later
    WHEN a report is asked for after each tick, the statuses are stamped in and after the
    first spell, and the flight's end is reported
    THEN the events are: began (worst 12.0 ms) at the spell's first tick; ended (420 in 4.2 s,
    worst 55 ms) 2 s (QUIET) after its last; began (worst 31.0 ms) for the late tick; and its
    end only when the flight ends; the status carries the count so far and whether a spell
    is on; the summary's dict keeps the count, worst and spells."""
    o = Overruns(0.010)
    ticks = [(0.01 * k, 0.01 * k + 0.002) for k in range(100)]                     # 1 s on time
    spell = [(1.0 + 0.01 * k, 1.0 + 0.01 * k + (0.055 if k == 200 else 0.012)) for k in range(420)]
    quiet = [(5.2 + 0.01 * k, 5.2 + 0.01 * k + 0.002) for k in range(300)]          # to 8.19 s
    told = _feed(o, ticks + spell)
    stamped = o.stamp([GroupStatus("g1", [], None, None, 1.0, 50.0, 3.0, node="w1")])[0]
    told += _feed(o, quiet)
    after = o.stamp([GroupStatus("g1", [], None, None, 1.0, 50.0, 9.0, node="w1")])[0]
    told += _feed(o, [(8.221, 8.223)] + [(8.23 + 0.01 * k, 8.232 + 0.01 * k) for k in range(50)])
    assert [text for _, text in told] == ["tick overruns began (worst 12.0 ms, period 10 ms)",
                                          "tick overruns ended: 420 in 4.2 s, worst 55 ms",
                                          "tick overruns began (worst 31.0 ms, period 10 ms)"], told
    assert told[0][0] == 1.012
    assert told[1][0] == pytest.approx(1.0 + 4.19 + 0.012 + Overruns.QUIET, abs=0.011)
    assert (stamped.overruns, stamped.overrunning, after.overruns, after.overrunning) == (420, True, 420, False)
    assert stamped.name == "g1" and stamped.node == "w1" and stamped.tick_ms == 1.0   # the rest unchanged
    assert o.end() == "tick overruns ended: 1 in 2 ms, worst 31 ms" and o.end() is None
    assert o.as_dict() == {"count": 421, "worst_ms": 55.0, "spells": 2}


# --- merged events and the dashboard ---------------------------------------------------

def _vehicle(sysid, group, **changes):
    v = VehicleStatus(sysid=sysid, group=group, radio_module=f"radio-{group}", channel=sysid % 100,
                      state="flying", fw_state="flying", pos=(0.5, -0.25, 1.0), error_m=0.012,
                      setpoint_hz=100.0, telemetry_hz=99.0, loss=0.01, setpoint_age_ms=2.5, battery=87)
    for k, val in changes.items():
        setattr(v, k, val)
    return v


def _flight(n, per_group=5, special=None, events=(), workers=2):
    """n vehicles (ids 1..n) in groups g1.. of ``per_group``, shared over ``workers`` workers."""
    special = special or {}
    groups = []
    for gi in range(n // per_group):
        ids = range(1 + gi * per_group, 1 + (gi + 1) * per_group)
        groups.append(GroupStatus(f"g{gi + 1}", [_vehicle(s, f"g{gi + 1}", **special.get(s, {})) for s in ids],
                                  0.01, 0.02, 3.5, 90.0, 42.5, node=f"w{gi % workers + 1}",
                                  overruns=123 if gi % workers == 0 else 0, overrunning=gi % workers == 0))
    return FlightStatus(42.5, 100.0, groups, list(events), title="readable")


UNSEEN = "unseen by mocap for 100 ms: level, descending"


def test_one_text_from_many_vehicles_at_once_is_one_event():
    """GIVEN the events of a 250-vehicle mocap loss: every vehicle but 38 and 39 says the same
    text within 20 ms (two workers' ticks), a supervisor event in between, vehicle 38 says it
    0.6 s later (outside the 0.5 s window), and vehicle 39 another text
    WHEN merged for reading
    THEN there are four lines in time order: the 248 as one ("vehicles 1-37, 40-250", standing
    for 248 events), the supervisor's, vehicle 39's and vehicle 38's as they were."""
    events = ([Event(4.59 + 0.01 * (s % 3 == 0), f"vehicle {s}", UNSEEN) for s in BUT_38_39[:100]]
              + [Event(4.595, "supervisor", "radio collisions on channel 3")]
              + [Event(4.60, f"vehicle {s}", UNSEEN) for s in BUT_38_39[100:]]
              + [Event(4.7, "vehicle 39", "link lost: no telemetry for 0.5 s"), Event(5.2, "vehicle 38", UNSEEN)])
    merged = merge_vehicle_events(events, 250)
    assert [(e.source, e.text, k) for e, k in merged] == [
        ("vehicles 1-37, 40-250", UNSEEN, 248), ("supervisor", "radio collisions on channel 3", 1),
        ("vehicle 39", "link lost: no telemetry for 0.5 s", 1), ("vehicle 38", UNSEEN, 1)]
    assert merged[0][0].t == pytest.approx(4.59)
    everyone = merge_vehicle_events([Event(1.0, f"vehicle {s}", UNSEEN) for s in ALL], 250)
    assert [(e.source, k) for e, k in everyone] == [("all 250 vehicles", 250)]


def test_the_dashboard_of_250_vehicles_is_a_line_per_group_worst_first():
    """GIVEN 250 vehicles in 50 groups of 5 over two workers (w1 overrunning, 123 overruns so
    far), vehicle 250 (the last group) in failsafe, 131 with its tracking lost, 77 with the
    largest error (0.5 m), and 250 events of which 248 are one text of the whole flight but 38
    and 39 (so ids in layout order would show none of these, and an unmerged pane 12 rows of
    the same text)
    WHEN rendered to text at 160 columns, in full and fitted to 160x50 and 110x50
    THEN there are 50 group lines, g50 first, then g27 (tracking lost), then g16 (largest
    error, its worst vehicle 77 named with the value), the WORST_SHOWN vehicle rows start 250,
    131, 77; the node line shows w1's overruns as happening NOW; the event pane has one line
    for the 248; fitted frames stay within the terminal and still show g50 and vehicle 250."""
    special = {250: {"state": "failsafe", "fw_state": "failsafe"}, 131: {"tracking_lost": True},
               77: {"error_m": 0.5}}
    events = [Event(4.6, f"vehicle {s}", UNSEEN) for s in BUT_38_39] + [Event(4.7, "supervisor", "hold")] + \
        [Event(4.8, "vehicle 38", "link back")]
    status = _flight(250, special=special, events=events)
    text = render_text(status, 160)
    lines = text.splitlines()
    group_lines = [ln for ln in lines if re.match(r"g\d+\s+w\d\s+5\s", ln)]
    assert len(group_lines) == 50
    assert [ln.split()[0] for ln in group_lines[:3]] == ["g50", "g27", "g16"]
    assert "failsafe 1, flying 4" in group_lines[0] and "TRACK 1" in group_lines[1]
    assert "50.0 (77)" in group_lines[2] and group_lines[2].split()[-3] == "77"
    rows = [ln.split()[0] for ln in lines if re.match(r"\s*\d+\s+g\d+\s+radio-", ln)]
    assert len(rows) == WORST_SHOWN and rows[:3] == ["250", "131", "77"]
    assert f"{250 - WORST_SHOWN} of 250 vehicles hidden" in text
    assert re.search(r"w1 \(25 groups\) 3\.50 ms 90% overruns 123 NOW", text)
    assert text.count("overruns") == 1                              # w2 has none: not shown
    assert sum(UNSEEN in ln for ln in lines) == 1
    assert re.search(r"4\.60\s+vehicles 1-37, 40-250\s+" + re.escape(UNSEEN), text)
    assert len(lines) < 50 + WORST_SHOWN + 30                       # not 250 rows
    for width, height in ((160, 50), (110, 50)):
        fitted = render_text(status, width, **fit_limits(status, width, height))
        assert len(fitted.rstrip("\n").splitlines()) <= height, (width, height)
        assert re.search(r"^g50\s", fitted, re.M) and re.search(r"^\s*250\s+g50\s", fitted, re.M)
        assert "groups hidden" in fitted


def test_a_small_flight_still_shows_every_vehicle():
    """GIVEN 4 vehicles in one group, and EVERY_VEHICLE_UP_TO (40) vehicles in 8 groups
    WHEN rendered to text
    THEN every vehicle has its row, the group table is the one of e_f and e_l (no by-group
    lines), nothing is hidden."""
    for n, per_group in ((4, 4), (EVERY_VEHICLE_UP_TO, 5)):
        text = render_text(_flight(n, per_group=per_group, workers=1))
        rows = [int(m) for m in re.findall(r"^\s*(\d+)\s+g\d+\s+radio-", text, re.M)]
        assert rows == list(range(1, n + 1)), n
        assert "hidden" not in text and "states" not in text
        assert re.search(r"^g1\s+" + str(per_group) + r"\s+1\.0\s+2\.0", text, re.M)


# --- a real flight ---------------------------------------------------------------------

def test_a_50_vehicle_mocap_loss_reads_as_a_few_lines(tmp_path):
    """GIVEN a 50-vehicle loopback hover in virtual time (the dashboard's by-group view: more than
    40), the mocap losing every vehicle but 38 and 39 (rows 37 and 38) at FAULT_AT
    WHEN flown to 0.3 s past it and its status rendered at 160 columns
    THEN the mocap's tracking-lost events name only system ids, none of 38 and 39 and together
    all 48 others (read back by vehicles_of_event), the 48 group-node failsafe events show as
    one line naming "vehicles 1-37, 40-50", and the frame has a line per group, not a row per
    vehicle."""
    blind = {i: FAULT_AT for i in range(50) if i not in (37, 38)}
    f = fly(build_flight(tmp_path, 50, duration=10.0, blind=blind), max_time=FAULT_AT + 0.3)
    status = f.sup.status()
    lost = [e.text for e in status.events if e.source == "mocap" and e.text.startswith("tracking_lost")]
    assert lost and not any("index" in t or "[" in t for t in lost), lost
    named = sorted(s for t in lost for s in vehicles_of_event("mocap", t, range(1, 51)))
    assert named == [s for s in range(1, 51) if s not in (38, 39)], lost
    text = render_text(status, 160)
    print(text)
    unseen = [ln for ln in text.splitlines() if UNSEEN in ln]
    assert len(unseen) == 1 and "vehicles 1-37, 40-50" in unseen[0], unseen
    assert len(re.findall(r"^g\d+\s+5\s", text, re.M)) == 10
    assert len(re.findall(r"^\s*\d+\s+g\d+\s+radio-", text, re.M)) == WORST_SHOWN
