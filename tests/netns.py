"""Hosts for the tests, made of Linux network namespaces on one bridge.

``Hosts(["sim", "sup", "wrk"])`` makes one namespace per name, each with a veth pair to a
bridge in this (the test's) namespace: host k has address 10.<net>.0.(k+1)/24 and the
bridge 10.<net>.0.254, so the test itself reaches every host. Needs root (``ip netns``);
:func:`skip_reason` says why not, for ``pytest.skip``. Everything made is removed on exit,
whatever happened (the namespaces' processes are the caller's to end first).
"""
from __future__ import annotations

import os
import shutil
import subprocess


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def skip_reason() -> str | None:
    """None if namespaces can be made here, else why not."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"mswprobe{os.getpid()}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"`ip netns add` refused: {r.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class Hosts:
    def __init__(self, names: list[str]):
        tag = f"{os.getpid() % 10000}"
        self.net = 100 + os.getpid() % 100                    # 10.<net>.0.0/24, unlikely to be in use
        self.bridge = f"mswbr{tag}"
        self.names = list(names)
        self.ns = {n: f"msw{tag}{n}" for n in names}
        self.addr = {n: f"10.{self.net}.0.{k + 1}" for k, n in enumerate(names)}
        self.gateway = f"10.{self.net}.0.254"
        self._made: list[tuple[str, str]] = []
        self.inner: dict[str, str] = {}

    def __enter__(self) -> "Hosts":
        try:
            _ip("link", "add", self.bridge, "type", "bridge")
            self._made.append(("link", self.bridge))
            _ip("addr", "add", f"{self.gateway}/24", "dev", self.bridge)
            _ip("link", "set", self.bridge, "up")
            for k, name in enumerate(self.names):
                ns, outer, inner = self.ns[name], f"{self.bridge}h{k}", f"{self.bridge}n{k}"
                _ip("netns", "add", ns)
                self._made.append(("netns", ns))
                _ip("link", "add", outer, "type", "veth", "peer", "name", inner)
                self._made.append(("link", outer))
                _ip("link", "set", inner, "netns", ns)
                self.inner[name] = inner
                _ip("link", "set", outer, "master", self.bridge)
                _ip("link", "set", outer, "up")
                _ip("-n", ns, "addr", "add", f"{self.addr[name]}/24", "dev", inner)
                _ip("-n", ns, "link", "set", inner, "up")
                _ip("-n", ns, "link", "set", "lo", "up")
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def command(self, name: str, argv: list[str]) -> list[str]:
        """argv run inside host ``name``."""
        return ["ip", "netns", "exec", self.ns[name], *argv]

    def unplug(self, name: str) -> None:
        """Take host ``name`` off the network, as a pulled cable does: its link goes down, its
        peers get no word (no TCP reset), only silence."""
        _ip("-n", self.ns[name], "link", "set", self.inner[name], "down")

    def __exit__(self, *exc) -> None:
        for kind, what in reversed(self._made):
            if kind == "netns":
                _ip("netns", "del", what, check=False)
            else:
                _ip("link", "del", what, check=False)
        self._made.clear()
