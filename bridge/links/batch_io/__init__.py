"""cffi binding of the batched UDP calls (``bridge/links/batch_io/udp_batch.h``).

A link sends a tick's datagrams and reads what arrived in one C call each, not one Python
call (and one ``select``) per datagram: at 250 vehicles that loop was a quarter of a worker's
tick.  A socket that many vehicles share goes by one sendmmsg and a few recvmmsg a tick.  The library is ``bridge/links/batch_io/build/libmsio.so``
(``make codec``, part of ``make setup``), loaded in cffi ABI mode like the codec.
"""
from __future__ import annotations

import mmap
import select
import socket
from pathlib import Path

import numpy as np

from microswarm.cbinding import compiled_library

_DIR = Path(__file__).resolve().parent
LIBRARY = _DIR / "build" / "libmsio.so"
_HEADER = _DIR / "udp_batch.h"
MAX_DATAGRAM = 65507
RECV_BATCH = 64             # datagrams a recvmmsg (MSIO_RECV_BATCH)


class BatchIoNotBuilt(RuntimeError):
    """The batched UDP library is missing: run ``make codec`` (part of ``make setup``)."""


_ffi, _library = compiled_library([_HEADER], LIBRARY, BatchIoNotBuilt)


def network_address(addr: tuple[str, int]) -> tuple[int, int]:
    """``(host, port)`` as the kernel holds it: the IPv4 address and the port, each as the
    integer whose memory is in network byte order (how sockaddr_in stores them)."""
    ip = int.from_bytes(socket.inet_aton(addr[0]), "little")
    port = int.from_bytes(int(addr[1]).to_bytes(2, "big"), "little")
    return ip, port


def host_address(ip: int, port: int) -> tuple[str, int]:
    """The inverse of :func:`network_address`."""
    return socket.inet_ntoa(int(ip).to_bytes(4, "little")), int.from_bytes(int(port).to_bytes(2, "little"), "big")


class SocketBatch:
    """The sockets of one link, read and written in one call each.

    ``socks`` in the order of their index (``who`` of a read, ``index`` of a send).  ``shared``
    (socket index -> quota): sockets that carry many vehicles' datagrams (told apart by their
    source), read by recvmmsg, at most ``quota`` datagrams each a read; the others are read
    through epoll, one datagram a ready socket a round.  ``capacity`` bytes are read at most per
    call (the rest waits for the next); with shared sockets at least two recvmmsg batches of
    whole datagrams (the buffer is mapped lazily: only the pages written are memory).
    """

    def __init__(self, socks, capacity: int = 1 << 20, max_items: int = 4096, shared: dict | None = None):
        self._lib = _library.get()
        self.fds = np.array([s.fileno() for s in socks], np.int32)
        self._n = len(self.fds)
        shared = {int(i): int(q) for i, q in (shared or {}).items()}
        if any(not 0 <= i < self._n or q < 1 for i, q in shared.items()):
            raise ValueError(f"SocketBatch: shared sockets {shared} outside 0..{self._n - 1} or with no quota")
        if shared:
            capacity = max(int(capacity), 2 * RECV_BATCH * MAX_DATAGRAM)
        self._cap = max(int(capacity), MAX_DATAGRAM)
        self._max = int(max_items)
        self._buf = mmap.mmap(-1, self._cap)
        self._view = memoryview(self._buf)
        self._who = np.zeros(self._max, np.int32)
        self._off = np.zeros(self._max, np.uint32)
        self._len = np.zeros(self._max, np.uint32)
        self._ip = np.zeros(self._max, np.uint32)
        self._port = np.zeros(self._max, np.uint16)
        self._failure = np.zeros(1, np.int32)
        f = _ffi.from_buffer
        self._c = (f("int[]", self.fds), f("uint8_t[]", self._buf), f("int32_t[]", self._who),
                   f("uint32_t[]", self._off), f("uint32_t[]", self._len), f("uint32_t[]", self._ip),
                   f("uint16_t[]", self._port), f("int32_t[]", self._failure))
        self._shared_index = np.array(sorted(shared), np.int32)
        self._shared_fd = np.ascontiguousarray(self.fds[self._shared_index], np.int32)
        self._quota = np.array([shared[i] for i in sorted(shared)], np.int32)
        self._c_shared = ((f("int[]", self._shared_fd), f("int32_t[]", self._shared_index),
                           f("int32_t[]", self._quota)) if shared else (_ffi.NULL,) * 3)
        # the other sockets in one epoll instance: a read costs the ready sockets, not a poll of all
        self._epoll = select.epoll()
        polled = [fd for i, fd in enumerate(self.fds.tolist()) if i not in shared]
        for fd in polled:
            self._epoll.register(fd, select.EPOLLIN)
        self._epfd = self._epoll.fileno() if polled else -1
        self._index_of_fd = np.full(int(self.fds.max(initial=-1)) + 1, -1, np.int32)
        self._index_of_fd[self.fds] = np.arange(self._n, dtype=np.int32)
        self._c_index = f("int32_t[]", self._index_of_fd) if self._n else _ffi.NULL

    def drops(self, out: np.ndarray) -> None:
        """Each socket's kernel count of datagrams dropped on a full buffer (Linux SO_MEMINFO) into
        ``out`` (n,) uint32, in one call; a count that cannot be read leaves its entry as it was."""
        if self._n:
            self._lib.msio_drops(self._n, self._c[0], _ffi.from_buffer("uint32_t[]", out))

    def close(self) -> None:
        """Release the epoll instance (the sockets are the caller's); idempotent."""
        self._epoll.close()

    def recv_arrays(self, rounds: int):
        """What is waiting, as arrays: ``(who, ip, port, off, len, data)``, item k the bytes
        ``data[off[k]:off[k] + len[k]]`` from socket ``who[k]`` (one bytes object for all);
        errors as :meth:`recv`."""
        if self._n == 0:
            z = np.zeros(0, np.uint32)
            return np.zeros(0, np.int32), z, np.zeros(0, np.uint16), z, z, b""
        fds, buf, who, off, ln, ip, port, failure = self._c
        k = self._lib.msio_recv(len(self._shared_index), *self._c_shared, self._epfd, self._c_index,
                                len(self._index_of_fd), rounds, buf, self._cap, self._max, who, off, ln, ip, port,
                                failure)
        if k < 0:
            e = OSError(int(self._failure[0]), "UDP receive failed")
            e.index = -k - 1
            raise e
        if k == 0:
            z = np.zeros(0, np.uint32)
            return np.zeros(0, np.int32), z, np.zeros(0, np.uint16), z, z, b""
        used = int(self._off[k - 1]) + int(self._len[k - 1])
        return (self._who[:k].copy(), self._ip[:k].copy(), self._port[:k].copy(), self._off[:k].copy(),
                self._len[:k].copy(), bytes(self._view[:used]))

    def recv(self, rounds: int):
        """What is waiting: ``(who, ip, port, datagrams)``, the first three numpy arrays of the
        items' socket index and source (network order), the last a list of bytes; each socket's
        in order (the sockets in the order they became ready: epoll, :meth:`recv_arrays`).  An
        error of socket i (not ECONNREFUSED, an ICMP echo of an earlier send) raises ``OSError``
        with ``.index = i``."""
        who, ip, port, off, ln, data = self.recv_arrays(rounds)
        return who, ip, port, [data[o:o + n] for o, n in zip(off.tolist(), ln.tolist())]

    def send(self, index: np.ndarray, ip: np.ndarray, port: np.ndarray, datagrams: list) -> np.ndarray:
        """Send datagram k from socket ``index[k]`` to ``ip[k]:port[k]`` (network order);
        returns each send's errno (0: sent)."""
        n = len(datagrams)
        if n == 0:
            return np.zeros(0, np.int32)
        lens = np.fromiter(map(len, datagrams), np.uint32, n)
        offs = np.zeros(n, np.uint32)
        np.cumsum(lens[:-1], out=offs[1:])
        return self.send_arrays(index, ip, port, b"".join(datagrams), offs, lens)

    def send_arrays(self, index: np.ndarray, ip: np.ndarray, port: np.ndarray, data, off: np.ndarray,
                    length: np.ndarray, sent_at: np.ndarray | None = None) -> np.ndarray:
        """As :meth:`send`, datagram k the bytes ``data[off[k]:off[k] + length[k]]`` of one buffer
        (no bytes object per datagram).  ``sent_at`` ((n,) float64, or None): filled with each
        datagram's time.monotonic() once the kernel had it.  Raises ValueError for an item outside
        ``data``."""
        n = len(index)
        if n == 0:
            return np.zeros(0, np.int32)
        off = np.ascontiguousarray(off, np.uint32)
        length = np.ascontiguousarray(length, np.uint32)
        if len(off) != n or len(length) != n or int((off.astype(np.int64) + length).max()) > len(data):
            raise ValueError("send_arrays: a datagram lies outside data")
        fds = np.ascontiguousarray(self.fds[index], np.int32)
        ip = np.ascontiguousarray(ip, np.uint32)
        port = np.ascontiguousarray(port, np.uint16)
        err = np.zeros(n, np.int32)
        f = _ffi.from_buffer
        if sent_at is not None and (sent_at.dtype != np.float64 or not sent_at.flags.c_contiguous or len(sent_at) != n):
            raise ValueError("send_arrays: sent_at must be a contiguous float64 array of one time per datagram")
        self._lib.msio_send(n, f("int[]", fds), f("uint32_t[]", ip), f("uint16_t[]", port),
                            f("uint8_t[]", data), f("uint32_t[]", off), f("uint32_t[]", length), f("int32_t[]", err),
                            f("double[]", sent_at) if sent_at is not None else _ffi.NULL)
        return err


def write_many(fds, data, off, length) -> tuple[int, int]:
    """Write item k, ``data[off[k]:off[k] + length[k]]``, whole to file ``fds[k]``, all in one C call
    (the GIL released once for all of them: a flight log's buffers).  Returns ``(written, errno)``:
    the items written whole, and 0, or the errno of item ``written``'s failure (the rest not written)."""
    n = len(fds)
    if n == 0:
        return 0, 0
    fds = np.ascontiguousarray(fds, np.int32)
    off = np.ascontiguousarray(off, np.uint64)
    length = np.ascontiguousarray(length, np.uint64)
    failure = np.zeros(1, np.int32)
    f = _ffi.from_buffer
    r = _library.get().msio_write_many(n, f("int[]", fds), f("uint8_t[]", data), f("uint64_t[]", off),
                                       f("uint64_t[]", length), f("int32_t[]", failure))
    return (n, 0) if r >= 0 else (-r - 1, int(failure[0]))


def records(stamp: bytes, data, off: np.ndarray, length: np.ndarray, commands: dict | None = None) -> tuple[bytearray, list]:
    """A tick's tlog records of k vehicles in one C call: vehicle j's are ``stamp`` + its log frame
    ``data[off[j, 1]:off[j, 1] + length[j, 1]]``, ``stamp`` + each of its command frames
    (``commands``: j -> frames, a few vehicles), then ``stamp`` + its setpoint (column 0).
    Returns ``(buffer, end)``: vehicle j's records end at ``end[j]`` (a list).  Raises ValueError
    for a frame outside data."""
    k = len(off)
    off = np.ascontiguousarray(off, np.int64).reshape(k, 2)
    length = np.ascontiguousarray(length, np.int64).reshape(k, 2)
    if k and (off.min() < 0 or length.min() < 0 or int((off + length).max()) > len(data)):
        raise ValueError("records: a frame lies outside data")
    count = np.zeros(k, np.int64)
    frames = []
    if commands:
        at = np.fromiter(commands, np.int64, len(commands))
        count[at] = np.fromiter(map(len, commands.values()), np.int64, len(commands))
        frames = [f for j in sorted(commands) for f in commands[j]]
    cmd_len = np.fromiter(map(len, frames), np.int64, len(frames))
    cmd_off = np.cumsum(cmd_len) - cmd_len
    cmd = b"".join(frames)
    out = bytearray(int(length.sum()) + int(cmd_len.sum()) + len(stamp) * (2 * k + len(frames)))
    end = np.zeros(k, np.int64)
    f = _ffi.from_buffer
    _library.get().msio_records(k, stamp, len(stamp), f("uint8_t[]", data) if len(data) else _ffi.NULL,
                                f("int64_t[]", off), f("int64_t[]", length), f("int64_t[]", count),
                                f("uint8_t[]", cmd) if cmd else _ffi.NULL, f("int64_t[]", cmd_off),
                                f("int64_t[]", cmd_len), f("uint8_t[]", out), f("int64_t[]", end))
    return out, end.tolist()


def stamped(stamp: bytes, data, off: np.ndarray, length: np.ndarray) -> tuple[bytearray, np.ndarray]:
    """k tlog records in one C call: record j is ``stamp`` + the frame ``data[off[j]:off[j] + length[j]]``.
    Returns ``(buffer, end)``: record j ends at ``end[j]`` ((k,) int64).  Raises ValueError for a
    frame outside data."""
    k = len(off)
    off = np.ascontiguousarray(off, np.int64)
    length = np.ascontiguousarray(length, np.int64)
    if len(length) != k or (k and (off.min() < 0 or length.min() < 0 or int((off + length).max()) > len(data))):
        raise ValueError("stamped: a frame lies outside data")
    out = bytearray(int(length.sum()) + len(stamp) * k)
    end = np.zeros(k, np.int64)
    if k:
        f = _ffi.from_buffer
        _library.get().msio_stamped(k, stamp, len(stamp), f("uint8_t[]", data) if len(data) else _ffi.NULL,
                                    f("int64_t[]", off), f("int64_t[]", length), f("uint8_t[]", out),
                                    f("int64_t[]", end))
    return out, end


def gather(data, off: np.ndarray, length: np.ndarray) -> bytearray:
    """The pieces ``data[off[j]:off[j] + length[j]]`` back to back, in one C call.  Raises
    ValueError for a piece outside data."""
    off = np.ascontiguousarray(off, np.int64)
    length = np.ascontiguousarray(length, np.int64)
    k = len(off)
    if len(length) != k or (k and (off.min() < 0 or length.min() < 0 or int((off + length).max()) > len(data))):
        raise ValueError("gather: a piece lies outside data")
    out = bytearray(int(length.sum()))
    if len(out):
        f = _ffi.from_buffer
        _library.get().msio_gather(k, f("uint8_t[]", data), f("int64_t[]", off), f("int64_t[]", length),
                                   f("uint8_t[]", out))
    return out
