"""Plan files for the command server's plan requests (``microswarm.planner.plan``; a test
that needs one is skipped where the planner is not installed)."""
from __future__ import annotations

import numpy as np
import pytest

from microswarm.bridge.control import reference as ref_mod


def save_moves(path, moves, duration=2.0, t0s=None):
    """A plan file whose check says it passed: each vehicle sysid of ``moves`` {sysid: (a, b)}
    a smooth move from a to b over ``duration`` [s], starting at ``t0s[sysid]`` (default 0)."""
    plan_mod = pytest.importorskip("microswarm.planner.plan")
    vehicles = []
    for sysid, (a, b) in moves.items():
        tr = ref_mod.smooth_move(a, b, (t0s or {}).get(sysid, 0.0), duration)
        vehicles.append(plan_mod.VehiclePlan(sysid, tr.breaks, tr.coeffs[..., :3], tr.coeffs[..., 3]))
    plan_mod.Plan(vehicles, {"ok": True}).save(path)


def write_plan(path, starts, t0s=None):
    """0.5 m moves along x over 2 s from each vehicle's start {sysid: p0}."""
    save_moves(path, {sysid: (p0, np.add(p0, [0.5, 0, 0])) for sysid, p0 in starts.items()}, t0s=t0s)


def long_plan(path, duration=9000.0):
    """A plan for vehicles 1 and 2 from their hover positions, 0.5 m moves lasting
    ``duration`` [s]: its room check samples 2 x 50 Hz x duration states (a slow load)."""
    save_moves(path, {1: ((0.0, 0.0, 1.0), (0.5, 0.0, 1.0)), 2: ((0.35, 0.0, 1.0), (0.85, 0.0, 1.0))}, duration)
