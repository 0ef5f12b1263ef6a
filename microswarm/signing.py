"""MAVLink 2 signing keys (DESIGN.md "Signing"): a key file holds 64 hexadecimal characters
(the 32-byte secret) and must not be readable by group or others; the timestamp every
signer starts from is the MAVLink one, units of 10 us since 2015-01-01 (UTC)."""
from __future__ import annotations

import os
import stat
import time
from pathlib import Path

from microswarm.errors import ConfigError

EPOCH_2015 = 1420070400          # [s] Unix time of 2015-01-01 00:00:00 UTC, MAVLink's signing epoch
SIGNING_SLACK = 60 * 100_000     # [10 us] a receiver accepts a new sender's frames this much older than its clock (1 min, as MAVLink)


def load_key(path, what: str = "signing key file") -> bytes:
    """The 32-byte key of a key file; a ConfigError naming the file for a missing or
    unreadable one, one that group or others may read, or one that is not 64 hex digits."""
    p = Path(path)
    try:
        st = p.stat()
        text = p.read_text(encoding="ascii", errors="strict")
    except FileNotFoundError:
        raise ConfigError(str(p), None, f"{what} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(p), None, f"cannot read the {what}: {getattr(exc, 'strerror', None) or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(str(p), None, f"the {what} is not a regular file")
    if st.st_mode & 0o077:
        raise ConfigError(str(p), None, f"mode {stat.S_IMODE(st.st_mode):04o}: group or others may read the "
                          f"{what}; chmod 600 it")
    hexkey = text.strip()
    if len(hexkey) != 64 or any(c not in "0123456789abcdefABCDEF" for c in hexkey):
        raise ConfigError(str(p), None, f"a {what} holds 64 hexadecimal characters (32 bytes), "
                          f"found {len(hexkey)} characters")
    return bytes.fromhex(hexkey)


def timestamp_now(unix_time: float | None = None) -> int:
    """The MAVLink signing timestamp of a Unix time (default now): 10 us since 2015."""
    t = time.time() if unix_time is None else unix_time
    return max(0, int((t - EPOCH_2015) * 1e5))


def write_key(path, key: bytes | None = None) -> bytes:
    """Write a key file (mode 0600) with ``key`` or a new random one; returns the key."""
    key = os.urandom(32) if key is None else key
    fd = os.open(Path(path), os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key
