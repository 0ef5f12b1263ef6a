"""The command server's transport (bridge/operator/transport.py) on a real Unix socket: lines
cut and kept until complete, each client's replies in its order, malformed and endless
lines, clients that leave, the bounds of one poll, floods, an emergency stop through held
connections, the socket file and its private directory, and the peer's user."""
from __future__ import annotations

import os
import socket
import time

import pytest

from microswarm.bridge.commands import Arm
from microswarm.bridge.operator import client, transport
from microswarm.bridge.operator.transport import CommandSocket
from microswarm.errors import ConfigError

from support.flight import TableFlight
from support.server import Polled, raw_client, read_line, read_lines, serving, sock_path, time_limit  # noqa: F401


def test_partial_lines_are_kept_until_complete(sock_path):
    """GIVEN a server polled directly (no thread) and a client that sends half a request line
    WHEN it is polled 5 times, then the rest of the line arrives with a second line and half a
    third, then the end of the third with CRLF and a blank line
    THEN half a line gives no command and no reply; land and hold come out in order with their
    replies once complete; the third becomes Arm() (CRLF and blank lines are accepted)."""
    with serving(sock_path) as server:
        s = raw_client(sock_path)
        s.sendall(b'{"cmd": "la')
        for _ in range(5):
            assert server.poll() == []
        s.setblocking(False)
        with pytest.raises(BlockingIOError):                      # no reply to half a line
            s.recv(100)
        s.setblocking(True)
        s.sendall(b'nd", "id": 1}\n{"cmd": "hold"}\n{"cmd": "ar')  # one and a half more
        out = []
        deadline = time.monotonic() + 3
        while len(out) < 2 and time.monotonic() < deadline:
            out += server.poll()
        assert [c.kind for c in out] == ["land", "hold"]
        assert [r["cmd"] for r in read_lines(s, 2)] == ["land", "hold"]
        s.sendall(b'm"}\r\n\n')                                   # CRLF and blank lines are fine
        deadline = time.monotonic() + 3
        while not out[2:] and time.monotonic() < deadline:
            out += server.poll()
        assert out[2] == Arm()
        s.close()


def test_two_clients_get_their_own_replies_in_order(sock_path):
    """GIVEN two clients of one server, their requests interleaved (a: ping, hold; b: land;
    a: an unknown command)
    WHEN each reads its replies
    THEN each gets only its own, in its order (a1, a2 ok, a3 refused; b1 ok), and hold and land
    reach the nodes."""
    with Polled(sock_path) as p:
        a, b = raw_client(sock_path), raw_client(sock_path)
        a.sendall(b'{"cmd": "ping", "id": "a1"}\n{"cmd": "hold", "id": "a2"}\n')
        b.sendall(b'{"cmd": "land", "id": "b1"}\n')
        a.sendall(b'{"cmd": "nope", "id": "a3"}\n')
        ra, rb = read_lines(a, 3), read_lines(b, 1)
        assert [r["id"] for r in ra] == ["a1", "a2", "a3"] and [r["ok"] for r in ra] == [True, True, False]
        assert rb[0]["id"] == "b1" and rb[0]["ok"]
        a.close()
        b.close()
    assert sorted(c.kind for c in p.commands) == ["hold", "land"]


def test_malformed_json_gets_an_error_and_the_connection_goes_on(sock_path):
    """GIVEN one connection sending four lines: truncated JSON, a JSON list, bytes that are not
    UTF-8, and a valid land
    WHEN the replies are read
    THEN each bad line gets its own error (malformed JSON, not an object, not UTF-8) and the
    land is accepted on the same connection; only land reaches the nodes; 3 refused, 0
    internal errors."""
    with Polled(sock_path) as p:
        s = raw_client(sock_path)
        s.sendall(b'{"cmd": "land",\n[1, 2]\n\xff\xfe\n{"cmd": "land"}\n')
        r = read_lines(s, 4)
        assert "malformed JSON" in r[0]["error"]
        assert "JSON object, got list" in r[1]["error"]
        assert "not UTF-8" in r[2]["error"]
        assert r[3]["ok"] is True
        s.close()
    assert [c.kind for c in p.commands] == ["land"]
    assert p.dispatch.refused == 3 and p.dispatch.internal_errors == 0


def test_a_client_that_disconnects_mid_line_is_dropped_and_nothing_is_sent(sock_path):
    """GIVEN a client that sends an emergency stop without its newline, then closes
    WHEN the server polls on (waiting up to 3 s for the drop)
    THEN the client is dropped, others are still served (ping), and the incomplete estop never
    reaches the nodes: half a line is not a command."""
    with Polled(sock_path) as p:
        s = raw_client(sock_path)
        s.sendall(b'{"cmd": "estop"')                 # no newline: an emergency stop never completed
        time.sleep(0.05)
        s.close()
        deadline = time.monotonic() + 3
        while p.socket.clients and time.monotonic() < deadline:
            time.sleep(0.01)
        assert p.socket.clients == 0
        # the server goes on serving others
        assert client.send_command(sock_path, {"cmd": "ping"})["ok"]
    assert p.commands == []


def test_a_client_that_shuts_its_side_after_a_line_still_gets_the_reply(sock_path):
    """GIVEN a client that sends a complete ping and half a hold, then shuts its writing side
    WHEN it reads
    THEN it gets the ping's reply and then end of file: the complete line is served after the
    client's EOF, the half line dropped without a reply."""
    with Polled(sock_path):
        s = raw_client(sock_path)
        s.sendall(b'{"cmd": "ping"}\n{"cmd": "hold"')   # a complete line, then half of one
        s.shutdown(socket.SHUT_WR)
        assert read_line(s)["cmd"] == "ping"
        assert s.recv(100) == b""                        # then closed: the half line is dropped
        s.close()


def test_an_endless_line_is_refused_and_the_client_closed(sock_path, monkeypatch):
    """GIVEN a longest line of 1000 bytes and a client sending 5000 bytes without a newline
    WHEN it reads
    THEN it gets one error naming the 1000-byte bound, then end of file (closed); nothing
    reaches the nodes."""
    monkeypatch.setattr(transport, "MAX_LINE", 1000)
    with Polled(sock_path) as p:
        s = raw_client(sock_path)
        s.sendall(b"x" * 5000)
        r = read_line(s)
        assert "longer than 1000 bytes" in r["error"]
        assert s.recv(100) == b""
        s.close()
    assert p.commands == []


def test_an_emergency_stop_gets_through_17_idle_connections(sock_path):
    """GIVEN the server's 16 client slots (MAX_CLIENTS) and 17 connections opened one after
    the other and held idle (the first is then the longest idle one), as a stuck script or a
    hostile local process would hold them
    WHEN one more client connects and sends estop
    THEN it is answered ok and the estop reaches the nodes: a new connection is never refused,
    the longest-idle client gives up its slot instead and is told why before it is closed;
    the server never holds more than 16."""
    with Polled(sock_path) as p:
        held = []
        for _ in range(17):
            held.append(raw_client(sock_path))
            time.sleep(0.01)                             # accepted in this order (the poll is 2 ms)
        assert client.send_command(sock_path, {"cmd": "estop"}, timeout=3.0)["ok"]
        assert p.socket.clients <= transport.MAX_CLIENTS and p.socket.evicted >= 2
        told = read_line(held[0])
        assert "closed: idle" in told["error"] and held[0].recv(100) == b""
        for h in held:
            h.close()
    assert [c.kind for c in p.commands] == ["estop"]


def test_a_flood_of_requests_is_spread_over_ticks(sock_path):
    """GIVEN a server polled directly and 100 hold requests sent in one burst (already in the
    socket's buffer when sendall returns)
    WHEN polled until every request is served
    THEN no poll serves more than MAX_REQUESTS_PER_POLL (32) (and, in real time, the polls stop
    serving after POLL_TIME, so there may be more of them); all 100 are served, and 100 replies
    arrive."""
    with serving(sock_path) as server:
        s = raw_client(sock_path)
        s.sendall(b'{"cmd": "hold"}\n' * 100)
        time.sleep(0.05)
        per_poll = []
        while sum(per_poll) < 100 and len(per_poll) < 200:
            per_poll.append(len(server.poll()))
        assert max(per_poll) <= transport.MAX_REQUESTS_PER_POLL and sum(per_poll) == 100, per_poll
        assert len(per_poll) >= 100 / transport.MAX_REQUESTS_PER_POLL
        assert len(read_lines(s, 100)) == 100
        s.close()


def test_a_flood_of_short_requests_is_bounded_and_the_others_are_served(sock_path):
    """GIVEN the server polled as the 100 Hz loop polls it, and a client that sends 200,000
    short `hold` lines as fast as it can (about 3 MB) without reading its replies
    WHEN it floods while a second client asks for the status
    THEN the server holds at most MAX_BUFFERED bytes of unserved lines for the flooder (the
    rest waits in the kernel: the flood grew the daemon from 79 MB to 474 MB in 20 s), the
    audit trail has a handful of events for the flood (one per 10 s, with its count) instead
    of one per request, and the second client gets its status reply in time."""
    import socket as socket_mod
    from microswarm.bridge.operator.transport import MAX_BUFFERED
    flight = TableFlight()
    with Polled(sock_path, flight) as p:
        flooder = socket_mod.socket(socket_mod.AF_UNIX, socket_mod.SOCK_STREAM)
        flooder.connect(str(sock_path))
        flooder.setblocking(False)
        line, sent, peak, dropped = b'{"cmd":"hold"}\n', 0, 0, False
        deadline = time.monotonic() + 5.0
        while sent < 200_000 and time.monotonic() < deadline:
            try:
                flooder.send(line * 1000)
                sent += 1000
            except BlockingIOError:
                time.sleep(0.001)
            except (BrokenPipeError, ConnectionResetError):
                # served fast enough, the flooder's unread replies passed MAX_REPLY_BACKLOG
                # and the server closed it, as designed: the flood is over either way
                dropped = True
                break
            peak = max([peak] + p.socket.buffered())
        # a drop comes only once the unread replies (86 bytes each here) fill the backlog
        assert not dropped or sent >= transport.MAX_REPLY_BACKLOG // 100, sent
        t0 = time.monotonic()
        reply = client.send_command(sock_path, {"cmd": "status"}, timeout=5.0)
        assert reply["ok"] and time.monotonic() - t0 < 5.0
        flooder.close()
    assert peak <= MAX_BUFFERED + 65536, peak
    holds = [e for e in flight.recorded if "hold: ok" in e.text]
    assert 1 <= len(holds) <= 3, len(holds)


def test_socket_file_handling(tmp_path):
    """GIVEN a stale socket file (its listener closed), then a live server's socket, a plain file
    and a path longer than 107 bytes
    WHEN a server is made on each
    THEN the stale one is replaced by a socket of mode 0600; on the live one it is a
    ConfigError and the running server still polls; close() removes the file; the plain file
    is refused and left unchanged; the long path is refused."""
    path = tmp_path / "s.sock"
    # a stale socket (its daemon died) is replaced
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()
    with serving(path) as srv:
        assert oct(path.stat().st_mode & 0o777) == "0o600"
        # a live one (another daemon) is a configuration error naming the path
        with pytest.raises(ConfigError, match="another daemon is listening"):
            CommandSocket(path)
        assert srv.poll() == []
    assert not path.exists()
    plain = tmp_path / "file"
    plain.write_text("x")
    with pytest.raises(ConfigError, match="not a socket"):
        CommandSocket(plain)
    with pytest.raises(ConfigError, match="longer than 107 bytes"):
        CommandSocket(tmp_path / ("x" * 120))
    assert plain.read_text() == "x"


def test_the_daemons_directory_is_made_private_and_anything_else_is_refused(tmp_path, monkeypatch):
    """GIVEN XDG_RUNTIME_DIR pointing at a fresh directory
    WHEN a server starts on the default path, and then its directory is opened to others, is
    replaced by a symbolic link to another directory, or (simulated) belongs to another uid
    THEN the first start makes microswarm/ with mode 0700 and serves there; each of the
    others is refused with a ConfigError naming the directory (a squatter's directory
    would receive the operator's commands)."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    d = tmp_path / "microswarm"
    with CommandSocket() as srv:
        assert srv.path == d / "microswarm.sock" and (d.stat().st_mode & 0o777) == 0o700
    d.chmod(0o755)
    with pytest.raises(ConfigError, match="mode 0755: others may enter it"):
        CommandSocket()
    d.chmod(0o700)
    d.rmdir()
    (tmp_path / "elsewhere").mkdir(mode=0o700)
    d.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ConfigError, match="is not a directory"):
        CommandSocket()
    d.unlink()
    d.mkdir(mode=0o700)
    monkeypatch.setattr(client.os, "getuid", lambda: os.geteuid() + 1)
    with pytest.raises(ConfigError, match="belongs to uid"):
        client.check_private_dir(d, create=False)


def test_the_client_and_the_server_check_each_others_user(sock_path, monkeypatch):
    """GIVEN a server and a client on one socket
    WHEN the client is made to believe it runs as another user (os.getuid patched, so the
    daemon's real uid is not its own)
    THEN the client refuses to send the command (a daemon of another user would receive it),
    and a server that believes the same refuses the client's connection and counts it:
    SO_PEERCRED is read on both sides; root stays trusted."""
    real = os.getuid()
    with Polled(sock_path) as p:
        assert client.send_command(sock_path, {"cmd": "ping"})["ok"]
        monkeypatch.setattr(client.os, "getuid", lambda: real + 1)
        if real != 0:
            with pytest.raises(client.DaemonUnreachable, match="refusing to send it commands"):
                client.send_command(sock_path, {"cmd": "land"})
        else:
            assert client.trusted_uid(0)                # root is trusted by everyone
        monkeypatch.setattr(client, "trusted_uid", lambda uid: False)
        monkeypatch.setattr(transport, "trusted_uid", lambda uid: False)
        s = raw_client(sock_path)
        assert "refused: uid" in read_line(s)["error"]
        s.close()
        assert p.socket.refused_peers == 1
    assert p.commands == []
