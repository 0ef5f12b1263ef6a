"""Flight log writer: a directory with ``manifest.json`` and one tlog per vehicle (DESIGN.md).

A tlog record is an 8-byte big-endian count of microseconds since the Unix epoch
followed by one MAVLink v2 frame, so ``pymavlink.mavutil.mavlink_connection(path)``
and every MAVLink tool read it as it is.  Records are buffered per vehicle and
written with one ``os.write`` of whole records at most every ``flush_interval`` of
flight time (50 ms), so a daemon killed with SIGKILL leaves files that read back
to within the last 100 ms and never end inside a record written by a whole write.
The records of every file go into one buffer, in the order given, each with its file's
number (a tick's records of all vehicles in one append: :meth:`FlightLog.append`, no
Python per vehicle); a flush sorts them by file (stable: each file's records in their
order), gathers them in one C call and writes them in one more (one write(2) per file).
With ``background=True`` (the real-time workers) the writes happen in a writer
thread: the tick only copies its buffers and hands them over, so nothing on the
pose-to-setpoint path waits for the disk.

A full disk stops the tlogs, never the manifest: at open, ``manifest.json.reserve`` is
allocated (``posix_fallocate``) for the final manifest, which is written into those
blocks at close and renamed onto ``manifest.json``.  A final manifest larger than the
reserve is written whole where the disk has room; where it has none, the summary's events
are cut (the first and the last kept, ``events_omitted`` counts the rest) so that it fits.
On copy-on-write filesystems (btrfs snapshots, ZFS) preallocation is not a promise.
"""
from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import queue
import resource
import struct
import threading
from pathlib import Path

import numpy as np

from microswarm import __version__
from microswarm.bridge.links.batch_io import gather, write_many
from microswarm.errors import ConfigError

LOG_FORMAT = 1
_STAMP = struct.Struct(">Q")
RESERVE = "manifest.json.reserve"
SUMMARY_RESERVE = 64 << 10            # [bytes] for the final manifest beyond the first's size ...
SUMMARY_RESERVE_PER_VEHICLE = 2 << 10  # [bytes] ... and per vehicle (a summary entry is ~0.2 kB, events more)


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
        self.reserved = 0                 # [bytes] allocated for the final manifest
        if manifest is not None:
            # a flight log is never written over: its tlogs would be truncated, silently
            old = sorted(p.name for p in self.dir.iterdir() if p.name == "manifest.json" or
                         (p.name.startswith("vehicle-") and p.name.endswith(".tlog")))
            if old:
                raise ConfigError(str(self.dir), "--log", f"already holds a flight log ({', '.join(old[:3])}"
                                  f"{', ...' if len(old) > 3 else ''}); give a new directory")
            self.manifest = {"format": LOG_FORMAT, "software": f"microswarm {__version__}",
                             "started_at": _iso(started_unix), **manifest}
            first = self._manifest_bytes()
            try:
                self.reserved = self._reserve(len(first) + SUMMARY_RESERVE +
                                              SUMMARY_RESERVE_PER_VEHICLE * len(self.manifest.get("vehicles", ())))
                self._write_manifest(first)
            except OSError as exc:
                (self.dir / RESERVE).unlink(missing_ok=True)
                raise ConfigError(str(self.dir), "--log", f"cannot write the flight log there: "
                                  f"{exc.strerror or exc}") from None
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (0 if append else os.O_TRUNC)
        self._fd = {s: os.open(self.dir / f"vehicle-{s}.tlog", flags, 0o644) for s in sysids}
        self._file_of = {s: k for k, s in enumerate(self._fd)}      # sysid -> its file's number
        self._fds = np.array(list(self._fd.values()), np.int32)
        # the records not yet flushed: their bytes back to back, and per record its file's number
        # and where it ends in _data (chunks of arrays, and the single records since the last chunk)
        self._data = bytearray()
        self._files: list[np.ndarray] = []
        self._ends: list[np.ndarray] = []
        self._one_file: list[int] = []
        self._one_end: list[int] = []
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

    def _manifest_bytes(self, manifest: dict | None = None, compact: bool = False) -> bytes:
        m = self.manifest if manifest is None else manifest
        return (json.dumps(m, separators=(",", ":")) if compact else json.dumps(m, indent=1)).encode() + b"\n"

    def _write_manifest(self, data: bytes) -> None:
        tmp = self.dir / "manifest.json.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, self.dir / "manifest.json")

    def _reserve(self, size: int) -> int:
        """Allocate RESERVE's blocks for the final manifest; returns its size [bytes] (no more
        than a file may grow to: RLIMIT_FSIZE).  Raises OSError when the disk has no room."""
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if limit != resource.RLIM_INFINITY:
            size = min(size, limit)
        fd = os.open(self.dir / RESERVE, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            try:
                os.posix_fallocate(fd, 0, size)
            except (AttributeError, OSError) as exc:    # no fallocate here: the blocks written out
                if isinstance(exc, OSError) and exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                    raise
                _write_all(fd, bytes(size), 0)
        finally:
            os.close(fd)
        return size

    def _finish_manifest(self) -> None:
        """Write the final manifest into the reserve's blocks and rename it onto manifest.json;
        the summary's events are cut where the whole does not fit on a full disk."""
        reserve = self.dir / RESERVE
        data = self._manifest_bytes()
        try:
            fd = os.open(reserve, os.O_WRONLY)
        except OSError:                        # no reserve (removed by hand): as before, a new file
            self._write_manifest(data)
            return
        try:
            try:
                _write_all(fd, data, 0)
            except OSError:                    # past the reserve on a full disk: make it fit
                data = self._fitted(self.reserved)
                if data is None:
                    raise
                _write_all(fd, data, 0)
            os.ftruncate(fd, len(data))
        finally:
            os.close(fd)
        os.replace(reserve, self.dir / "manifest.json")

    def _fitted(self, size: int) -> bytes | None:
        """The final manifest, compact and with as many of the summary's events as fit in
        ``size`` bytes (the first and the last, alternately); None if none fits."""
        summary = self.manifest.get("summary") or {}
        events = list(summary.get("events") or [])

        def cut(kept: list, omitted: int) -> dict:
            m = dict(self.manifest)
            if omitted:
                m["summary"] = {**summary, "events": kept, "events_omitted": omitted}
                note = f"manifest: {omitted} of {len(events)} events left out (no space)"
                m["log_incomplete"] = "; ".join(x for x in (m.get("log_incomplete"), note) if x)
            return m
        room = size - len(self._manifest_bytes(cut([], len(events)), compact=True))   # the longest note
        cost = [len(json.dumps(e, separators=(",", ":"))) + 1 for e in events]
        head, tail = 0, len(events)         # events[:head] and events[tail:] are kept
        while head < tail and room >= 0:
            k = head if (head + len(events) - tail) % 2 == 0 else tail - 1
            if cost[k] > room:
                break
            room -= cost[k]
            head, tail = (head + 1, tail) if k == head else (head, tail - 1)
        m = cut(events[:head] + events[tail:], tail - head)
        data = self._manifest_bytes(m, compact=True)
        if len(data) > size:
            return None
        self.incomplete = m.get("log_incomplete")        # the events left out make the log incomplete too
        return data

    def record(self, sysid: int, unix_time: float, frame: bytes) -> None:
        """Append one frame, stamped with the flight clock's Unix time [s]."""
        self.put(self._file_of[sysid], self.stamp(unix_time) + frame)

    def put(self, file: int, data) -> None:
        """Append bytes of whole records to file number ``file`` (:meth:`files`)."""
        self._data += data
        self._one_file.append(file)
        self._one_end.append(len(self._data))

    def append(self, files: np.ndarray, data, end: np.ndarray) -> None:
        """Append k pieces of whole records, piece j ``data[end[j - 1]:end[j]]`` (from 0) to file
        number ``files[j]`` (:meth:`files`), in that order: a tick's records of many vehicles in
        one call (batch_io.records, batch_io.stamped)."""
        if not len(end):
            return
        self._seal()
        base = len(self._data)
        self._data += data
        self._files.append(np.asarray(files, np.intp))
        self._ends.append(np.asarray(end, np.int64) + base)

    def files(self, sysids) -> np.ndarray | None:
        """The file numbers of ``sysids`` (for :meth:`append`), or None if one has no tlog here."""
        try:
            return np.array([self._file_of[s] for s in sysids], np.intp)
        except KeyError:
            return None

    def _seal(self) -> None:
        """The single records as a chunk (before a chunk of many: the order is kept)."""
        if self._one_file:
            self._files.append(np.array(self._one_file, np.intp))
            self._ends.append(np.array(self._one_end, np.int64))
            self._one_file, self._one_end = [], []

    @staticmethod
    def stamp(unix_time: float) -> bytes:
        """A record's 8-byte stamp for Unix time [s] (what ``record`` puts before a frame)."""
        return _STAMP.pack(int(unix_time * 1e6))

    def buffer(self, sysid: int) -> "_FileBuffer | None":
        """sysid's record buffer (``buf += stamp; buf += frame`` appends one record, in order
        with :meth:`record` and :meth:`append`; the object lives as long as the log), or None if
        this log has no tlog for sysid."""
        k = self._file_of.get(sysid)
        return None if k is None else _FileBuffer(self, k)

    def tick(self, flight_time: float) -> None:
        """Call once per control tick; writes out the buffers every ``flush_interval``."""
        if self._last_flush is None or flight_time - self._last_flush >= self.flush_interval:
            self.flush()
            self._last_flush = flight_time

    def flush(self) -> None:
        """Write out every record (with ``background``: hand them to the writer thread, which
        sorts and writes them), all files in one C call (batch_io.write_many: one write(2) per
        file, no Python per file)."""
        batch = self._take()
        if batch is None:
            return
        if self._queue is None:
            self._write_batch(batch)
        else:
            self._queue.put(batch)

    def _take(self):
        """The records since the last flush, taken (no copy): ``(data, files, ends)``, or None."""
        self._seal()
        if not self._data:
            return None
        batch = (self._data, np.concatenate(self._files), np.concatenate(self._ends))
        self._data, self._files, self._ends = bytearray(), [], []
        return batch

    def _by_file(self, batch):
        """``(fds, out, off, length)``: file k's records ``out[off[k]:off[k] + length[k]]``, in the
        order given (a stable sort by file, gathered in one C call)."""
        data, files, ends = batch
        starts = np.empty_like(ends)
        starts[0] = 0
        starts[1:] = ends[:-1]
        sizes = ends - starts
        order = np.argsort(files, kind="stable")
        out = gather(data, starts[order], sizes[order])
        per_file = np.bincount(files, weights=sizes, minlength=len(self._fds)).astype(np.uint64)
        used = np.flatnonzero(per_file)
        length = per_file[used]
        off = np.zeros(len(used), np.uint64)
        np.cumsum(length[:-1], out=off[1:])
        return self._fds[used], out, off, length

    def _write_batch(self, batch) -> None:
        if self.write_error is not None:
            return         # logging stopped at the first disk error: the files end where it hit
        fds, data, off, length = self._by_file(batch)
        written, err = write_many(fds, data, off, length)
        self.bytes_written += int(length[:written].sum())
        if err:
            self.write_error = OSError(err, os.strerror(err))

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
            self._write_batch(batch)

    def close(self, summary: dict | None = None, ended_unix: float | None = None) -> None:
        """Write what is buffered, close the tlogs and add ``ended_at`` (and a summary) to the
        manifest; ``ended_unix``: the flight clock's Unix time at the end (default: now): in
        virtual time the tlogs' stamps run on the flight clock, ahead of the wall clock."""
        if self._closed:
            return
        self._closed = True
        self.flush()
        if self._writer is not None:       # everything handed over is on disk before the files close
            self._queue.put(None)
            self._writer.join()
        for fd in self._fd.values():
            os.close(fd)
        self._fd = {}
        # after the writer thread's last write: its error is one of the reasons
        reasons = [f"{self.write_error.strerror or self.write_error}"] if self.write_error is not None else []
        reasons += [f"{who}: {why}" for who, why in ((summary or {}).get("log_incomplete") or {}).items()]
        self.incomplete = "; ".join(reasons) or None
        if self.manifest is None:
            return
        self.manifest["ended_at"] = _iso(ended_unix)
        if summary is not None:
            self.manifest["summary"] = summary
        if self.incomplete is not None:
            self.manifest["log_incomplete"] = self.incomplete
        try:
            self._finish_manifest()
        except OSError as exc:     # not even the reserve holds it: the first manifest stays, and the tlogs
            self.write_error = self.write_error or exc
            self.incomplete = self.incomplete or f"{exc.strerror or exc}"
            (self.dir / "manifest.json.tmp").unlink(missing_ok=True)
            (self.dir / RESERVE).unlink(missing_ok=True)


def _write_all(fd: int, data, offset: int | None = None) -> None:
    """Write all of ``data`` to ``fd`` (at ``offset`` with pwrite, else at the file's position)."""
    view = memoryview(data)
    try:
        while view:
            n = os.write(fd, view) if offset is None else os.pwrite(fd, view, offset)
            view = view[n:]
            if offset is not None:
                offset += n
    finally:
        view.release()              # the caller may clear its buffer next


class _FileBuffer:
    """One tlog's buffer (:meth:`FlightLog.buffer`): ``+=`` appends bytes of records to it."""

    __slots__ = ("_log", "_file")

    def __init__(self, log: FlightLog, file: int):
        self._log, self._file = log, file

    def __iadd__(self, data):
        self._log.put(self._file, data)
        return self
