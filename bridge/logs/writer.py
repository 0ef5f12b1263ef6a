"""Flight log writer: a directory with ``manifest.json`` and one tlog per vehicle (DESIGN.md).

A tlog record is an 8-byte big-endian count of microseconds since the Unix epoch
followed by one MAVLink v2 frame, so ``pymavlink.mavutil.mavlink_connection(path)``
and every MAVLink tool read it as it is.  Records are buffered per vehicle and
written with one ``os.write`` of whole records at most every ``flush_interval`` of
flight time (50 ms), so a daemon killed with SIGKILL leaves files that read back
to within the last 100 ms and never end inside a record written by a whole write.
With ``background=True`` (the real-time workers) the writes happen in a writer
thread: the tick only copies its buffers and hands them over, so nothing on the
pose-to-setpoint path waits for the disk.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import queue
import struct
import threading
from pathlib import Path

from microswarm import __version__
from microswarm.errors import ConfigError

LOG_FORMAT = 1
_STAMP = struct.Struct(">Q")


def _iso(unix: float | None) -> str:
    """ISO 8601 UTC of a Unix time (None: now)."""
    when = _dt.datetime.now(_dt.timezone.utc) if unix is None else _dt.datetime.fromtimestamp(unix, _dt.timezone.utc)
    return when.isoformat()


def default_log_dir(base: str | Path = "flights") -> Path:
    """A new timestamped directory name under ./flights/ (``--log`` given without a value)."""
    return Path(base) / _dt.datetime.now().strftime("%Y%m%d-%H%M%S")


class FlightLog:
    """Writes one flight's log as the flight goes.  Not thread-safe: one caller per process
    (with ``background``, one caller and the log's own writer thread)."""

    def __init__(self, directory: str | Path, manifest: dict | None, sysids, flush_interval: float = 0.05,
                 background: bool = False, started_unix: float | None = None, append: bool = False):
        """``manifest`` None: only the tlogs of ``sysids`` (a worker process; the
        supervisor writes the manifest).  ``background``: write in a thread of its own.
        ``started_unix``: the flight clock's Unix time at flight time 0, the manifest's
        ``started_at`` (the tlogs' stamps come from the same clock; default: now).
        ``append``: add to the tlogs that are there (a rescue node's landing of a dead
        worker's vehicles goes after what the worker wrote)."""
        self.dir = Path(directory)
        parent = self.dir.resolve().parent
        if not parent.is_dir():
            raise ConfigError(None, "--log", f"parent directory {parent} does not exist")
        try:
            self.dir.mkdir(exist_ok=True)
        except OSError as exc:
            raise ConfigError(None, "--log", f"cannot create {self.dir}: {exc.strerror}") from None
        self.manifest = None
        if manifest is not None:
            # a flight log is never written over: its tlogs would be truncated, silently
            old = sorted(p.name for p in self.dir.iterdir() if p.name == "manifest.json" or
                         (p.name.startswith("vehicle-") and p.name.endswith(".tlog")))
            if old:
                raise ConfigError(str(self.dir), "--log", f"already holds a flight log ({', '.join(old[:3])}"
                                  f"{', ...' if len(old) > 3 else ''}); give a new directory")
            self.manifest = {"format": LOG_FORMAT, "software": f"microswarm {__version__}",
                             "started_at": _iso(started_unix), **manifest}
            try:
                self._write_manifest()
            except OSError as exc:
                raise ConfigError(str(self.dir), "--log", f"cannot write the flight log there: "
                                  f"{exc.strerror or exc}") from None
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (0 if append else os.O_TRUNC)
        self._fd = {s: os.open(self.dir / f"vehicle-{s}.tlog", flags, 0o644) for s in sysids}
        self._buf = {s: bytearray() for s in sysids}
        self.flush_interval = flush_interval
        self._closed = False
        self._last_flush = None
        self.bytes_written = 0
        self.write_error: OSError | None = None     # the first failed write (the writer thread's)
        self._error_told = False
        self.incomplete: str | None = None           # after close: why the log is not whole, if it is not
        self._queue: queue.SimpleQueue | None = None
        self._writer: threading.Thread | None = None
        if background:
            self._queue = queue.SimpleQueue()
            self._writer = threading.Thread(target=self._write_behind, name="flight-log", daemon=True)
            self._writer.start()

    def _write_manifest(self) -> None:
        tmp = self.dir / "manifest.json.tmp"
        tmp.write_text(json.dumps(self.manifest, indent=1) + "\n")
        os.replace(tmp, self.dir / "manifest.json")

    def record(self, sysid: int, unix_time: float, frame: bytes) -> None:
        """Append one frame, stamped with the flight clock's Unix time [s]."""
        buf = self._buf[sysid]
        buf += self.stamp(unix_time)
        buf += frame

    @staticmethod
    def stamp(unix_time: float) -> bytes:
        """A record's 8-byte stamp for Unix time [s] (what ``record`` puts before a frame)."""
        return _STAMP.pack(int(unix_time * 1e6))

    def buffer(self, sysid: int) -> bytearray | None:
        """sysid's record buffer (stamp + frame appended to it is one record; the buffer
        object lives as long as the log), or None if this log has no tlog for sysid."""
        return self._buf.get(sysid)

    def tick(self, flight_time: float) -> None:
        """Call once per control tick; writes out the buffers every ``flush_interval``."""
        if self._last_flush is None or flight_time - self._last_flush >= self.flush_interval:
            self.flush()
            self._last_flush = flight_time

    def flush(self) -> None:
        """Write out every buffer (with ``background``: hand copies to the writer thread)."""
        if self._queue is None:
            for sysid, buf in self._buf.items():
                if buf:
                    self._write(self._fd[sysid], buf)
                    buf.clear()
            return
        batch = []
        for sysid, buf in self._buf.items():
            if buf:
                batch.append((self._fd[sysid], bytes(buf)))
                buf.clear()
        if batch:
            self._queue.put(batch)

    def _write(self, fd: int, data) -> None:
        if self.write_error is not None:
            return         # logging stopped at the first disk error: the files end where it hit
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(fd, view):]
        except OSError as exc:
            if self.write_error is None:
                self.write_error = exc.with_traceback(None)   # no frame keeps the buffer exported
            return
        finally:
            view.release()              # the caller clears its buffer next
        self.bytes_written += len(data)

    def failure(self) -> str | None:
        """Once, after the first failed write: what to report (the flight goes on, unlogged)."""
        if self.write_error is None or self._error_told:
            return None
        self._error_told = True
        err = self.write_error
        return (f"flight log: write failed in {self.dir} ({err.strerror or err}): logging stopped, "
                f"the flight goes on")

    def _write_behind(self) -> None:
        while (batch := self._queue.get()) is not None:
            for fd, data in batch:
                self._write(fd, data)

    def close(self, summary: dict | None = None, ended_unix: float | None = None) -> None:
        """Write what is buffered, close the tlogs and add ``ended_at`` (and a summary) to the
        manifest; ``ended_unix``: the flight clock's Unix time at the end (default: now): in
        virtual time the tlogs' stamps run on the flight clock, ahead of the wall clock."""
        if self._closed:
            return
        self._closed = True
        self.flush()
        reasons = [f"{self.write_error.strerror or self.write_error}"] if self.write_error is not None else []
        reasons += [f"{who}: {why}" for who, why in ((summary or {}).get("log_incomplete") or {}).items()]
        self.incomplete = "; ".join(reasons) or None
        if self._writer is not None:       # everything handed over is on disk before the files close
            self._queue.put(None)
            self._writer.join()
        for fd in self._fd.values():
            os.close(fd)
        self._fd = {}
        if self.manifest is None:
            return
        self.manifest["ended_at"] = _iso(ended_unix)
        if summary is not None:
            self.manifest["summary"] = summary
        if self.incomplete is not None:
            self.manifest["log_incomplete"] = self.incomplete
        try:
            self._write_manifest()
        except OSError as exc:     # the disk is full: the tlogs written so far stay readable
            self.write_error = self.write_error or exc
            (self.dir / "manifest.json.tmp").unlink(missing_ok=True)
