"""Flight logs read back the independent way, with pymavlink's own parser (``mavutil``),
so that tests check the writer against a reader that is not microswarm's."""
from __future__ import annotations

from pathlib import Path

from pymavlink import mavutil


def read_tlog(path: str | Path, types: tuple[str, ...] | None = None) -> list:
    """Every frame of a tlog, each with ``_timestamp`` [Unix s]; ``types`` filters by MAVLink
    message name.  A record cut short at the end of the file ends the list."""
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    try:
        while (m := conn.recv_match(type=list(types) if types else None)) is not None:
            if m.get_type() != "BAD_DATA":
                out.append(m)
    finally:
        conn.close()
    return out


def assert_written(directory: Path, log, want: dict, counts: dict) -> None:
    """A closed FlightLog wrote exactly ``want`` (sysid -> the bytes of its records) into
    ``directory``'s tlogs, none failed, and pymavlink reads ``counts[sysid]`` frames back from each."""
    assert log.write_error is None
    assert log.bytes_written == sum(map(len, want.values()))
    for sysid, data in want.items():
        path = Path(directory) / f"vehicle-{sysid}.tlog"
        assert path.read_bytes() == data
        m = mavutil.mavlink_connection(str(path), dialect="common")
        assert sum(1 for _ in iter(lambda: m.recv_match(), None)) == counts[sysid], sysid
