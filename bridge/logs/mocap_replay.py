"""A recorded flight's motion capture, replayed as a mocap source (``ready(t)``, ``done``).

The ATT_POS_MOCAP samples the bridge logged (system 255, DESIGN.md "Flight logs") are read
by the flight-log reader, already in world ENU / body FLU -> ENU, and handed out again on
the flight clock, one :class:`~microswarm.mocap.frame.MocapBatch` per sample instant.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Mapping

import numpy as np

from microswarm.bridge.logs.reader import read_vehicle
from microswarm.errors import ConfigError
from microswarm.mocap.frame import MocapBatch

_NAME = re.compile(r"vehicle-(\d+)\.tlog$")


class LogReplaySource:
    """The ATT_POS_MOCAP samples of a flight log, replayed on the flight clock.

    ``tlog_path``: one ``vehicle-<sysid>.tlog`` or a flight-log directory (all of its
    vehicle tlogs).  The sysid comes from the file name (ATT_POS_MOCAP is sent by system
    255).  ``sysid_to_index`` maps sysids to vehicle rows (default: sorted sysids ->
    0..n-1).  Duplicates (the same time_usec in one vehicle's log, e.g. the copy also sent
    to the vehicle) are kept once.  A sample of time_usec u is due at
    ``t_start + (u - u_first) * 1e-6`` [s], with ``t_start`` the clock's time at
    construction unless given; samples of one instant form one frame.  Does not block.
    """

    def __init__(self, tlog_path, sysid_to_index: Mapping[int, int] | None, clock,
                 t_start: float | None = None, n: int | None = None):
        path = Path(tlog_path)
        files = sorted(path.glob("vehicle-*.tlog")) if path.is_dir() else [path]
        if not files or not all(f.is_file() for f in files):
            raise ConfigError(str(path), None, "no vehicle-<sysid>.tlog found")
        samples: dict[int, dict[int, np.ndarray]] = {}
        for f in files:
            m = _NAME.search(f.name)
            if m is None:
                raise ConfigError(str(f), None, "a flight-log tlog is named vehicle-<sysid>.tlog")
            log = read_vehicle(f, int(m.group(1)), "?")
            seen: dict[int, np.ndarray] = {}
            for u, p, q in zip(log.mocap_usec.tolist(), log.mocap_pos, log.mocap_quat):
                seen.setdefault(u, np.concatenate([p, q]))
            samples[log.sysid] = seen
        self.sysid_to_index = ({int(k): int(v) for k, v in sysid_to_index.items()} if sysid_to_index
                               else {s: i for i, s in enumerate(sorted(samples))})
        self.n = int(n) if n is not None else max(self.sysid_to_index.values()) + 1
        self.clock = clock
        self.t_start = clock.now() if t_start is None else float(t_start)
        mine = {s: d for s, d in samples.items() if s in self.sysid_to_index}
        times = sorted({u for d in mine.values() for u in d})
        self.u_first = times[0] if times else 0
        self.frames: list[MocapBatch] = []
        for u in times:
            rows = [(self.sysid_to_index[s], d[u]) for s, d in mine.items() if u in d]
            idx = np.array([r for r, _ in rows])
            pose = np.array([v for _, v in rows])
            t = self.t_start + (u - self.u_first) * 1e-6
            b = MocapBatch(t_sample=t, t_arrival=t, pos=np.full((self.n, 3), np.nan),
                           quat=np.full((self.n, 4), np.nan), valid=np.zeros(self.n, bool))
            b.pos[idx], b.quat[idx], b.valid[idx] = pose[:, :3], pose[:, 3:], True
            self.frames.append(b)
        self._next = 0

    def ready(self, t: float) -> list[MocapBatch]:
        """The samples due by flight time t [s], oldest first, each once."""
        start = self._next
        while self._next < len(self.frames) and self.frames[self._next].t_sample <= t:
            self._next += 1
        return self.frames[start:self._next]

    @property
    def done(self) -> bool:
        """True once every sample has been handed over."""
        return self._next >= len(self.frames)

    def close(self) -> None:
        pass

    def __enter__(self) -> "LogReplaySource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
