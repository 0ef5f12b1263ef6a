"""Plans: per-vehicle piecewise polynomials, their check, PLAN.json and the CSV export.

PLAN.json (format 1, documented in the README): world ENU [m], times [s]; per vehicle the
breaks, position coefficients (S, D+1, 3) and yaw coefficients (S, D'+1), in powers of
tau = t - breaks[s], highest first, exactly the layout of
``microswarm.trajectory.PiecewisePolynomial``.
"""
from __future__ import annotations

import dataclasses
import json
import os
import stat

import numpy as np

from microswarm.trajectory import PiecewisePolynomial
from microswarm.errors import ConfigError

from .errors import PlanCheckFailed

FORMAT = 1
CSV_HEADER = "t,vehicle,x,y,z,vx,vy,vz,ax,ay,az,jx,jy,jz,sx,sy,sz,yaw"


@dataclasses.dataclass
class VehiclePlan:
    """One vehicle's trajectory: sysid; breaks (S+1,) [s]; coeffs (S, D+1, 3) [m];
    yaw_coeffs (S, D'+1) [rad], highest power of tau first."""

    sysid: int
    breaks: np.ndarray
    coeffs: np.ndarray
    yaw_coeffs: np.ndarray

    def to_reference(self) -> PiecewisePolynomial:
        """The trajectory as the flight code flies it."""
        return PiecewisePolynomial(self.breaks, self.coeffs, self.yaw_coeffs)


@dataclasses.dataclass
class Plan:
    """Vehicles' trajectories, the sampled check (``check``: CheckResult.to_json()) and
    solver information (``info``).  ``ok`` is False when the check failed: fly refuses it."""

    vehicles: list[VehiclePlan]
    check: dict
    info: dict = dataclasses.field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return bool(self.check.get("ok", False))

    def references(self) -> dict[int, PiecewisePolynomial]:
        """{sysid: PiecewisePolynomial}; raises PlanCheckFailed if the plan failed its check."""
        if not self.ok:
            raise PlanCheckFailed(self.check.get("violations", []))
        return {v.sysid: v.to_reference() for v in self.vehicles}

    def to_json(self) -> dict:
        return {"format": FORMAT, "frame": "ENU", "units": {"position": "m", "time": "s", "yaw": "rad"},
                "coefficients": "powers of (t - breaks[s]), highest first",
                "check": self.check, "info": self.info,
                "vehicles": [{"sysid": v.sysid, "breaks": v.breaks.tolist(),
                              "coeffs": {ax: v.coeffs[:, :, i].tolist() for i, ax in enumerate("xyz")},
                              "yaw_coeffs": v.yaw_coeffs.tolist()} for v in self.vehicles]}

    def save(self, path) -> None:
        with open(path, "w") as f:
            json.dump(self.to_json(), f, indent=1)

    def export_csv(self, path, rate: float) -> None:
        """Uniform samples at ``rate`` [Hz] over the plan's span, one row per vehicle per
        sample, header CSV_HEADER (DESIGN.md "Plans")."""
        refs = [v.to_reference() for v in self.vehicles]
        t0, t1 = min(r.t_start for r in refs), max(r.t_end for r in refs)
        ts = np.linspace(t0, t1, int(round((t1 - t0) * rate)) + 1)
        rows = []
        for v, r in zip(self.vehicles, refs):
            s = r.sample(ts)
            rows.append(np.column_stack([ts, np.full(len(ts), v.sysid), s.pos, s.vel, s.acc, s.jerk, s.snap, s.yaw]))
        data = np.concatenate(rows)
        data = data[np.lexsort((data[:, 1], data[:, 0]))]
        fmt = ["%.4f", "%d"] + ["%.6g"] * 16
        np.savetxt(path, data, delimiter=",", header=CSV_HEADER, comments="", fmt=fmt)


MAX_PLAN_BYTES = 16 << 20   # [bytes] the largest PLAN.json read (a 250-vehicle plan is a few MiB)


def load_plan(path) -> Plan:
    """Read PLAN.json; a malformed file raises ConfigError(file, key, problem)."""
    path = str(path)
    try:
        st = os.stat(path)               # before open: opening a FIFO would block until someone writes
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(path, None, "cannot read plan: not a regular file")
        if st.st_size > MAX_PLAN_BYTES:
            raise ConfigError(path, None, f"cannot read plan: {st.st_size} bytes, more than {MAX_PLAN_BYTES >> 20} MiB")
        with open(path, "rb") as f:
            doc = json.loads(f.read(MAX_PLAN_BYTES + 1))
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise ConfigError(path, None, f"cannot read plan: {e}") from None
    if not isinstance(doc, dict):
        raise ConfigError(path, None, "cannot read plan: not a JSON object")
    if doc.get("format") != FORMAT:
        raise ConfigError(path, "format", f"expected {FORMAT}, got {doc.get('format')!r}")
    vehicles = []
    for i, v in enumerate(doc.get("vehicles", [])):
        try:
            coeffs = np.stack([np.asarray(v["coeffs"][ax], float) for ax in "xyz"], axis=-1)
            vp = VehiclePlan(int(v["sysid"]), np.asarray(v["breaks"], float), coeffs,
                             np.asarray(v["yaw_coeffs"], float))
            vp.to_reference()
        except (KeyError, ValueError, TypeError) as e:
            raise ConfigError(path, f"vehicles[{i}]", f"malformed trajectory: {e}") from None
        vehicles.append(vp)
    if not vehicles:
        raise ConfigError(path, "vehicles", "no vehicles in plan")
    return Plan(vehicles, doc.get("check", {}), doc.get("info", {}))
