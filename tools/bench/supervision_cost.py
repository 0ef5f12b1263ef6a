"""Per-tick cost of a group node's flight supervision (bridge/supervision/) at n vehicles.

A hand-built node (tools/bench/bridge_cost.py's: n vehicles flying, poses on the bus,
telemetry fresh, nothing firing) is ticked to a steady state; then its supervision
(``GroupNode._supervise``: the ArduPilot hooks, conditions.measure, rules.step, the actions)
and, beside it, supervision plus control are timed with timeit.  With ``--before REV`` the
group node of that git revision is built and timed in the same run, alternating with the
current one, so both see the same machine (its ``_supervise``, or before that its per-vehicle
``_sequence``; the supervision modules it imports are this tree's).  With
``--supervision-before REV`` the current group node is built a second time over REV's
bridge/supervision/conditions.py and rules.py: the cost of the supervision's own changes.

    .venv/bin/python tools/bench/supervision_cost.py [--n 250] [--before 9b3e928~1] [--supervision-before 0075fa8]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bridge_cost  # noqa: E402 - the node fixture of the bridge's cost bench

ROOT = Path(__file__).resolve().parents[2]


def _module(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _shown(rev: str, path: str, tmp: str) -> Path:
    """The file ``path`` of git revision ``rev``, written under tmp."""
    out = Path(tmp) / f"{rev}_{Path(path).name}"
    out.write_text(subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"], capture_output=True, text=True,
                                  check=True).stdout)
    return out


def steady_node(mod, n: int, tmp: str, ticks: int = 30):
    """A node of module ``mod`` over n vehicles flying, after ``ticks`` ticks with poses."""
    bridge_cost.GroupNode = mod.GroupNode
    clock, bus, nodes, log, medium, _ = bridge_cost.build(n, False, tmp)
    node = nodes[0]
    idx, quat = np.arange(n), np.tile([1.0, 0, 0, 0], (n, 1))
    pos = np.array([[0.0, 0.0, 1.0]]) + np.random.default_rng(0).normal(0, 0.3, (n, 3)) * [1, 1, 0]
    t = 0.0
    for k in range(ticks):
        t = k * 0.01
        clock.sleep_until(t)
        bus.publish(idx, t - 0.008, pos, quat, pos, np.zeros((n, 3)))
        for v in node.vehicles:
            v.tm.last_frame = t
        node.tick(t)
        log.tick(t)
        medium.take_for_vehicles(t + 1.0)
    node._ms_now, node._stamp = 1000, log.stamp(clock.unix_time())    # as inside a tick
    assert not node.events and {v.state.value for v in node.vehicles} == {"flying"}, node.events[:3]
    return node, t, (log, bus)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=250)
    ap.add_argument("--before", help="git revision whose group node (per-vehicle _sequence) is timed beside")
    ap.add_argument("--supervision-before", metavar="REV",
                    help="git revision whose bridge/supervision/{conditions,rules}.py the node is timed over beside")
    ap.add_argument("--number", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=9)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        cases = {}
        node, t, keep = steady_node(_module(ROOT / "bridge/daemon/group_node.py", "_gn_now"), args.n, f"{tmp}/a")
        cases["supervision"] = lambda: node._supervise(t)
        cases["supervision + control"] = lambda: node._control(t, node._supervise(t))
        kept = [keep]
        if args.before:
            old_src = _shown(args.before, "bridge/daemon/group_node.py", tmp)
            old, t_old, keep = steady_node(_module(old_src, "_gn_before"), args.n, f"{tmp}/b")
            kept.append(keep)
            if hasattr(old, "_supervise"):
                cases["before: supervision"] = lambda: old._supervise(t_old)
            else:
                cases["before: _sequence"] = lambda: old._sequence(t_old)
                cases["before: _sequence + _control"] = lambda: (old._sequence(t_old), old._control(t_old))
        if args.supervision_before:
            rev = args.supervision_before
            node_b = _module(ROOT / "bridge/daemon/group_node.py", "_gn_sup_before")
            node_b.conditions = _module(_shown(rev, "bridge/supervision/conditions.py", tmp), "_conditions_before")
            node_b.rules = _module(_shown(rev, "bridge/supervision/rules.py", tmp), "_rules_before")
            sup_b, t_b, keep = steady_node(node_b, args.n, f"{tmp}/c")
            kept.append(keep)
            cases[f"supervision of {rev}"] = lambda: sup_b._supervise(t_b)
        runs = {k: [] for k in cases}
        for _ in range(args.repeat):                 # alternating: every case sees the same machine
            for name, fn in cases.items():
                runs[name].append(1e6 * timeit.timeit(fn, number=args.number) / args.number)
        out = {name: round(statistics.median(r), 1) for name, r in runs.items()}
        for name, us in out.items():
            print(f"{name:32s} {us:8.1f} us/tick   (n = {args.n}, median of {args.repeat} x {args.number})")
        print(json.dumps({"bench": "supervision_cost", "n": args.n, "us_per_tick": out}))
        for log, bus in kept:
            log.close()
            bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
