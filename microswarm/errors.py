"""Errors a user can cause; the CLI turns them into one line and exit status 2."""
from __future__ import annotations

import tomllib
from pathlib import Path


class ConfigError(Exception):
    """A usage or configuration error: names the file, the key and what is wrong."""

    def __init__(self, file: str | None, key: str | None, problem: str):
        self.file, self.key, self.problem = file, key, problem
        where = ": ".join(p for p in (file, key) if p)
        super().__init__(f"{where}: {problem}" if where else problem)


class LinkError(Exception):
    """A link failed (closed, unreachable, malformed traffic it cannot recover from)."""


class LinkTimeout(LinkError):
    """A link wait ran out of time."""


MAX_TOML_BYTES = 1 << 20   # [bytes] the largest configuration, airframe or scenario file read


def read_toml(path, what: str) -> dict:
    """The TOML document at ``path`` (a ``what`` file: "config", "airframe", ...); every way
    it can fail is a ConfigError naming the file: missing, a directory, unreadable, larger
    than MAX_TOML_BYTES (``/dev/zero`` is not a config), not UTF-8, not TOML."""
    file = str(path)
    try:
        with open(Path(path), "rb") as f:
            data = f.read(MAX_TOML_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(file, None, f"{what} file not found") from None
    except IsADirectoryError:
        raise ConfigError(file, None, f"is a directory, not a {what} file") from None
    except OSError as exc:
        raise ConfigError(file, None, f"cannot read the {what} file: {exc.strerror or exc}") from None
    if len(data) > MAX_TOML_BYTES:
        raise ConfigError(file, None, f"larger than {MAX_TOML_BYTES >> 20} MiB: not a {what} file")
    try:
        return tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(file, None, f"not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(file, None, f"not valid TOML: {exc}") from None
