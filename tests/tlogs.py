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
