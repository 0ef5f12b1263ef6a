"""One transition table (bridge/phases.py): the command server's replies, the group nodes'
actions and the paper's flight sequence agree on it."""
from __future__ import annotations

import math

import pytest

from microswarm.bridge.commands import BY_NAME
from microswarm.bridge.control import reference as ref_mod
from microswarm.bridge.operator import client, schema
from microswarm.bridge.phases import Phase, Trigger, transition
from microswarm.bridge.supervision import rules

from support.flight import TableFlight
from support.server import Polled, sock_path, time_limit  # noqa: F401 - fixtures


PHASES = list(Phase)          # vehicle k + 1 in PHASES[k]: one vehicle in every phase
NODE_REQUESTS = {             # a valid request of every node command, for all vehicles
    Trigger.ARM: {"cmd": "arm"},
    Trigger.DISARM: {"cmd": "disarm"},
    Trigger.TAKEOFF: {"cmd": "takeoff"},
    Trigger.LAND: {"cmd": "land"},
    Trigger.GOTO: {"cmd": "goto", "position": [0, 0, 1]},
    Trigger.HOLD: {"cmd": "hold"},
    # absolute: no start check (and the table flight has no poses), so no vehicle's phase is refused
    Trigger.TRAJECTORY: {"cmd": "trajectory", "relative": False,
                         "trajectory": schema.trajectory_to_json(ref_mod.smooth_move([0, 0, 1], [0.5, 0, 1], 0.0, 2.0))},
    Trigger.ESTOP: {"cmd": "estop"},
}


def every_phase() -> TableFlight:
    """One group of one vehicle in every phase, system ids 1..9 in the order of Phase."""
    return TableFlight({k + 1: "g1" for k in range(len(PHASES))}, {k + 1: ph for k, ph in enumerate(PHASES)}, {})


@pytest.mark.flight
def test_the_servers_ignored_reply_is_what_the_group_nodes_do(sock_path, loopback_flight):
    """GIVEN one vehicle in each of the 9 phases, both behind the command server (the table
    flight) and in the real group nodes of an unflown 9-vehicle loopback flight (two
    nodes), so that a server or a node with its own idea of the phases disagrees somewhere
    WHEN each of the 8 node commands is sent to all through the socket, and the command the
    server hands on is applied to the nodes, every vehicle first put back in its phase
    THEN for every (phase, command) pair the reply lists the vehicle as ignored (with its
    phase) exactly when phases.transition(phase, command) is None, and exactly then the node
    leaves it alone (same reference, no arm or disarm wanted, no termination, same phase);
    otherwise the node acts and moves it to the table's phase."""
    f = loopback_flight(n=len(PHASES))
    try:
        nodes = f.sup.host.nodes
        vehicles = {v.sysid: (node, v) for node in nodes for v in node.vehicles}
        assert sorted(vehicles) == list(range(1, len(PHASES) + 1)) and len(nodes) > 1
        for trigger, request in NODE_REQUESTS.items():
            with Polled(sock_path, every_phase()) as p:
                r = client.send_command(sock_path, request)
            assert r["ok"] and r["vehicles"] == sorted(vehicles), r
            assert [c.kind for c in p.commands] == [trigger]
            before = {}
            for node in nodes:               # every vehicle back in its phase, nothing wanted or pending
                node.sup = rules.State.initial(len(node.vehicles))
                node.sup.phase[:] = [rules.CODE[PHASES[v.sysid - 1]] for v in node.vehicles]
            for s, (node, v) in vehicles.items():
                before[s] = node.references[v.index]
            for node in nodes:
                node.command(p.commands[0])
            for s, (node, v) in vehicles.items():
                phase, after = PHASES[s - 1], transition(PHASES[s - 1], trigger)
                i = v.index
                acted = (node.references[i] is not before[s] or node.sup.want[i] != rules.NONE
                         or not math.isnan(node.sup.estop_until[i]) or v.state != phase
                         or node.sup.takeoff_pending[i])
                assert (str(s) in r.get("ignored", {})) == (after is None), (trigger, phase, r)
                assert acted == (after is not None), (trigger, phase)
                if after is None:
                    assert r["ignored"][str(s)] == phase.value
                assert v.state == (after or phase), (trigger, phase, v.state)
    finally:
        f.sup.close()
        f.log.close()


# The paper's flight sequence (section 6.1) and failsafes (6.2), and the table of
# docs/commands.md, written out here, not read from bridge/phases.py.
EVERY = {"disarmed", "arming", "armed", "taking off", "flying", "landing", "failsafe", "terminated", "failed"}


AIRBORNE = {"taking off", "flying", "landing", "failsafe"}


GROUND = {"disarmed", "arming", "armed", "failed", "terminated"}


APPLIES_IN = {                          # command -> the phases it acts in
    # on the ground only: in the air an arm stopped the setpoints while it waited (the vehicle's
    # failsafe) and a disarm drops the vehicle; estop everywhere (the firmware's answer moves
    # the phase)
    "arm": GROUND, "disarm": GROUND, "estop": EVERY,
    "takeoff": {"armed", "arming"},                     # while arming: kept, flown once armed
    "land": AIRBORNE,
    "goto": {"taking off", "flying"},
    "trajectory": {"taking off", "flying"},
    "hold": {"taking off", "flying", "landing"},        # a hold stops a landing where it is
}


MOVES_TO = {"takeoff": "taking off", "land": "landing", "goto": "flying", "trajectory": "flying",
            "hold": "flying"}          # arm, disarm, estop leave the phase to the vehicle's answer


SEQUENCE = [                            # (phase, trigger, next phase) of one flight and its failsafes
    ("disarmed", "arm sent", "arming"),
    ("arming", "arm accepted", "armed"),
    ("armed", "takeoff", "taking off"),
    ("taking off", "climbed", "flying"),
    ("flying", "goto", "flying"),
    ("flying", "trajectory", "flying"),
    ("flying", "land", "landing"),
    ("landing", "vehicle disarmed", "disarmed"),
    ("flying", "mocap lost", "failsafe"),
    ("failsafe", "land", "landing"),
    ("flying", "left room", "landing"),
    ("flying", "battery low", "landing"),
    ("flying", "estop", "flying"),
    ("flying", "termination done", "terminated"),
    ("arming", "arm failed", "failed"),
]


def test_the_transition_table_is_the_papers_flight_sequence():
    """GIVEN the phases each operator command acts in and moves to, and one flight's sequence
    with its failsafes, written out by hand from the paper and docs/commands.md (not derived
    from the table, so a wrong entry in the table fails here)
    WHEN phases.transition is asked for every (phase, command) pair and every step
    THEN a command applies exactly in its listed phases and moves to its listed phase (arm,
    disarm and estop keep it): arm and disarm only on the ground, take-off from armed (or
    kept while arming),
    land from every airborne phase,
    estop from every phase, goto and trajectory never from disarmed or landing; and each step
    of the sequence goes to its next phase."""
    assert set(APPLIES_IN) == set(BY_NAME) == set(NODE_REQUESTS)    # every operator command, once
    assert {ph.value for ph in Phase} == EVERY
    for cmd, phases in APPLIES_IN.items():
        for ph in EVERY:
            got = transition(Phase(ph), Trigger(cmd))
            want = (MOVES_TO.get(cmd, ph) if ph in phases else None)
            if (cmd, ph) == ("takeoff", "arming"):       # the node keeps it until the arm's answer
                want = ph
            assert got == want, (cmd, ph, got, want)
    assert all(transition(Phase(ph), Trigger.ESTOP) is not None for ph in EVERY)
    assert not {"disarmed", "landing"} & APPLIES_IN["goto"]
    for ph, trigger, nxt in SEQUENCE:
        assert transition(Phase(ph), Trigger(trigger)) == nxt, (ph, trigger)
    # a failsafe is not re-entered, and nothing flies a vehicle that is terminated or failed
    assert transition(Phase.FAILSAFE, Trigger.MOCAP_LOST) is None
    for ph in ("terminated", "failed"):
        assert all(transition(Phase(ph), Trigger(c)) is None for c in ("takeoff", "land", "goto", "hold", "trajectory"))
