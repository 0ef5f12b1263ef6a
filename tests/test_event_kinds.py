"""Typed events (issue 26 #2): every event carries a kind (bridge/events.py EventKind) with its
text template and whether it is a failsafe ending; `fly`'s exit status, the dashboard's colours
and the flight log read the kind, never the text.  One repeat filter (microswarm/repeats.py)
for the group nodes, the audit and the mocap node; firmware states as an enum generated from
microswarm/onboard.toml."""
import json
import string
import tomllib

import pytest

from flights import FAULT_AT, build_flight, fly
from microswarm.bridge.daemon import group_node
from microswarm.bridge.supervision import limits
from microswarm.bridge.daemon.flight import failed_endings, failsafe_landings
from microswarm.bridge.events import EventKind
from microswarm.bridge.network.wire import decode_json, encode_json, status_from_dict, status_to_dict
from microswarm.bridge.operator.dashboard import _events_table
from microswarm.bridge.status import Event
from microswarm.errors import ConfigError
from microswarm.onboard import DEFAULT_ONBOARD, FwState, fw_state_enum, onboard_from_dict
from microswarm.repeats import RepeatFilter

# the failsafe endings `fly` exited 1 for before kinds (its substring list), by kind
FAILSAFE_KINDS = {"left_room", "mocap_disarm", "vehicle_failsafe", "setpoint_not_finite", "worker_died",
                  "worker_died_unreported", "worker_lost", "estop_sent", "estop_all", "vehicle_disarmed_itself",
                  "battery_low", "stuck_on_floor"}


def test_kinds_are_distinct_names_with_templates_and_the_failsafe_endings_of_before():
    """GIVEN every EventKind
    WHEN its value, template and flags are read
    THEN the values are distinct lower-case names (what a manifest writes), each template
    formats with its own fields, and the failsafe endings are exactly those `fly` exited 1 for
    when it matched texts; a failsafe ending is also a warning."""
    values = [k.value for k in EventKind]
    assert len(set(values)) == len(values) and all(v == k.name.lower() for k, v in zip(EventKind, values))
    for k in EventKind:
        fields = {f for _, f, _, _ in string.Formatter().parse(k.template) if f}
        text = k.text(**{f: 1.0 for f in fields})
        assert isinstance(text, str) and "{" not in text, k
        assert not k.failsafe or k.warning, k
    assert {k.value for k in EventKind if k.failsafe} == FAILSAFE_KINDS
    assert EventKind("left_room") is EventKind.LEFT_ROOM and json.dumps(EventKind.LEFT_ROOM) == '"left_room"'


def test_the_exit_status_reads_kinds_not_texts():
    """GIVEN a summary whose vehicles all ended disarmed, with one event of a failsafe kind whose
    text says nothing of it, and one kindless note whose text reads like a failsafe
    WHEN fly decides its exit status (failed_endings)
    THEN only the kinded failsafe is named; with neither, nothing is (exit 0)."""
    vehicles = {"1": {"state": "disarmed"}, "2": {"state": "disarmed"}}
    events = [{"t": 1.0, "source": "vehicle 1", "text": "whatever the template says", "kind": "stuck_on_floor"},
              {"t": 2.0, "source": "vehicle 2", "text": "left the room's bounds: landing (emergency stop)"}]
    assert failed_endings({"vehicles": vehicles, "events": events}) == ["vehicle 1: whatever the template says"]
    assert failed_endings({"vehicles": vehicles, "events": events[1:]}) == []
    assert failed_endings({"vehicles": {**vehicles, "2": {"state": "failed"}}, "events": []}) == [
        "vehicles 2 did not end disarmed"]


@pytest.mark.flight
def test_a_changed_mocap_disarm_threshold_still_ends_the_flight_as_a_failsafe(tmp_path, monkeypatch):
    """GIVEN the host failsafes' MOCAP_DISARM (bridge/supervision/limits.py) raised from 1.0 s to 1.5 s, and 2 vehicles hovering
    (virtual time) with vehicle 2 unseen by mocap from 4.5 s
    WHEN the flight ends and fly decides its exit status from the summary
    THEN vehicle 2's event says "unseen by mocap for 1.5 s: disarming" with the kind
    mocap_disarm, the manifest writes that kind, and the exit status names vehicle 2 (exit 1):
    with the old substring "unseen by mocap for 1.0 s" this flight exited 0."""
    monkeypatch.setattr(limits, "MOCAP_DISARM", 1.5)
    f = fly(build_flight(tmp_path / "log", 2, duration=8.0, blind={1: FAULT_AT}))
    ev = f.events(2, kind=EventKind.MOCAP_DISARM)
    assert len(ev) == 1 and ev[0]["text"] == "unseen by mocap for 1.5 s: disarming", f.events(2)
    assert ev[0]["t"] == pytest.approx(FAULT_AT + 1.5, abs=0.15)
    assert failsafe_landings(f.summary["events"]) == {"vehicle 2": "unseen by mocap for 1.5 s: disarming"}
    assert "vehicle 2: unseen by mocap for 1.5 s: disarming" in failed_endings(f.summary)
    manifest = json.loads((tmp_path / "log" / "manifest.json").read_text())
    kinds = {e["source"]: e["kind"] for e in manifest["summary"]["events"] if e["kind"] == "mocap_disarm"}
    assert kinds == {"vehicle 2": "mocap_disarm"}
    assert all(EventKind(e["kind"]) for e in manifest["summary"]["events"])
    assert not f.events(1, kind=EventKind.MOCAP_DISARM)


def test_an_event_keeps_its_kind_over_the_wire_and_in_the_dashboard():
    """GIVEN events of a failsafe kind, a warning kind and a plain one
    WHEN sent as a status over the network's JSON wire format and shown in the dashboard
    THEN they come back with their kinds (as enums), and the dashboard colours the rows by
    kind: the failsafe red, the warning yellow, the plain one not at all."""
    events = [Event.of(1.0, "vehicle 1", EventKind.LEFT_ROOM), Event.of(2.0, "vehicle 2", EventKind.LINK_LOST,
                                                                        after=0.5),
              Event.of(3.0, "vehicle 3", EventKind.LINK_BACK)]
    _, back = status_from_dict(decode_json(encode_json(status_to_dict([], events))))
    assert back == events and all(isinstance(e.kind, EventKind) for e in back)
    assert back[1].text == "link lost: no telemetry for 0.5 s"
    rows = _events_table(events, 10).rows                  # newest first
    assert [r.style for r in rows] == [None, "yellow", "bold red"]


def test_one_repeat_filter_counts_repeats_within_its_window():
    """GIVEN a RepeatFilter of 10 s over 3 keys at most
    WHEN one key comes at 0, 1, 2 s (a count of 3 at 2 s) and 10.5 s, another at 5 s, and four
    more keys push the first out
    THEN the first is told at 0 s, the next three counted (5 events), the one at 10.5 s told
    with 5 repeats since 0 s; the other key told at once; a forgotten key is told afresh."""
    r = RepeatFilter(10.0, keys=3)
    told = r.admit(0.0, "a")
    assert told is not None and (told.repeats, told.since) == (0, None)
    assert r.admit(1.0, "a") is None and r.admit(2.0, "a", count=3) is None
    assert r.admit(5.0, "b") is not None
    told = r.admit(10.5, "a")
    assert (told.repeats, told.since) == (4, 0.0)
    assert r.admit(11.0, "a") is None
    for k in "cde":
        r.admit(12.0, k)
    told = r.admit(12.0, "a")
    assert told is not None and told.since is None


def test_group_node_audit_and_mocap_node_share_the_repeat_filter():
    """GIVEN the group node, the operator's audit and the mocap node
    WHEN their repeat windows are read
    THEN each holds a microswarm.repeats.RepeatFilter with its window (REPEAT_WINDOW,
    AUDIT_REPEAT, EVENT_PERIOD): the rule is written once."""
    from microswarm.bridge.operator import audit
    from microswarm.mocap import node
    from microswarm.mocap.pose_bus import PoseBus
    a = audit.Audit(None)
    assert isinstance(a._repeats, RepeatFilter) and a._repeats.window == audit.AUDIT_REPEAT
    with PoseBus(2) as bus:
        m = node.MocapNode(None, 2, bus)
        assert isinstance(m._repeats, RepeatFilter) and m._repeats.window == node.EVENT_PERIOD
    src = open(group_node.__file__).read()
    assert "RepeatFilter(REPEAT_WINDOW)" in src and "_last_event" not in src


def test_firmware_states_are_an_enum_generated_from_onboard_toml():
    """GIVEN the shipped onboard.toml, a copy with the failsafe state renamed, and a copy that
    declares a state called "unknown"
    WHEN their FwState enums are generated
    THEN the shipped one has the five states in value order and UNKNOWN, its members equal to
    their names (the status JSON is unchanged); the renamed one has no FAILSAFE member (code
    that names it fails at once); "unknown" is refused with a ConfigError naming the key."""
    assert [s.value for s in FwState] == ["disarmed", "armed", "flying", "failsafe", "terminated", "unknown"]
    assert FwState.FAILSAFE == "failsafe" and json.dumps({"s": FwState.TERMINATED}) == '{"s": "terminated"}'
    raw = tomllib.loads(DEFAULT_ONBOARD.read_text())
    raw["state"][3]["name"] = "level_descent"
    renamed = fw_state_enum(onboard_from_dict(raw, "x.toml"))
    assert renamed.LEVEL_DESCENT == "level_descent" and not hasattr(renamed, "FAILSAFE")
    raw["state"][3]["name"] = "unknown"
    with pytest.raises(ConfigError) as exc:
        onboard_from_dict(raw, "x.toml")
    assert (exc.value.file, exc.value.key) == ("x.toml", "state.unknown.name")


def test_telemetry_reads_heartbeat_states_as_the_enum():
    """GIVEN a vehicle's telemetry fed real HEARTBEAT frames (pymavlink): armed, custom_mode 2
    (flying), then custom_mode 99 (no such state)
    WHEN its state is read
    THEN it is FwState.FLYING (state_text "flying"), then FwState.UNKNOWN; the table of
    states by custom_mode holds FwState members."""
    from pymavlink.dialects.v20 import common as mavlink
    from microswarm.bridge.mavlink import telemetry
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    tm = telemetry.VehicleTelemetry(sysid=1)

    def heartbeat(custom_mode, now):
        msg = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                                   mavlink.MAV_MODE_FLAG_SAFETY_ARMED, custom_mode, mavlink.MAV_STATE_ACTIVE)
        tm.feed(msg.pack(mav), now)
        mav.seq = (mav.seq + 1) % 256          # pack() does not count, send() would
    heartbeat(2, 0.0)
    assert tm.fw_state is FwState.FLYING and tm.state_text == "flying" and tm.armed
    heartbeat(99, 0.1)
    assert tm.fw_state is FwState.UNKNOWN
    assert all(isinstance(s, FwState) for s in telemetry.FW_STATES)


def test_docs_list_every_kind_under_what_it_means():
    """GIVEN docs/commands.md's list of event kinds
    WHEN each kind's flags are compared with the list it is under
    THEN every kind is listed once, the failsafe endings under failsafe, the warnings under
    warnings: the documentation cannot drift from the enum."""
    import pathlib
    import re
    doc = (pathlib.Path(__file__).parents[1] / "docs" / "commands.md").read_text()
    part = doc[doc.index("#### Events"):]
    failsafe, warnings, rest = re.split(r"\n- ", part[:part.index("\n\nThe same text")])[1:]
    for k in EventKind:
        where = failsafe if k.failsafe else warnings if k.warning else rest
        assert f"`{k.value}`" in where, k
        assert sum(f"`{k.value}`" in p for p in (failsafe, warnings, rest)) == 1, k
