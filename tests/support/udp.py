"""Local UDP sockets for the link tests: bound to 127.0.0.1 on free ports, non-blocking."""
from __future__ import annotations

import socket


def local_sockets(n: int) -> list[socket.socket]:
    out = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        out.append(s)
    return out
