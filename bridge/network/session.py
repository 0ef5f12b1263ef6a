"""A zenoh session for a flight that spans hosts (docs/network.md).

The supervisor listens (``[network] listen``), each worker connects (``[network] connect``
or ``worker --connect``). Scouting is off, multicast and gossip both: many lab networks,
and this machine, have no multicast, and a flight should reach exactly the endpoints its
configuration names. The link lease is short (``[network] lease``, 0.3 s by default), so a
worker that stops (killed, unplugged) loses its liveliness token well within the 0.5 s the
supervisor has to report it. With a :class:`~microswarm.bridge.network.security.Security`
of TLS files, every link is TLS with mutual authentication: each side presents its
certificate, accepts only one signed by the CA, and a connecting side checks that the
listener's certificate names the address it connects to (zenoh's default). zenoh accepts
links of the endpoints' own protocols only, so a TLS session never takes a plain TCP link.
"""
from __future__ import annotations

import json

from microswarm.errors import ConfigError

KEEP_ALIVE_PER_LEASE = 4     # keep-alive messages per lease period (zenoh's default ratio)


def open_session(*, listen=(), connect=(), lease: float = 0.3, where: str = "network", security=None):
    """A zenoh session in peer mode on exactly these endpoints, with ``security``'s TLS files
    if it has them (bridge/network/security.py checked them). ConfigError naming ``where`` if
    zenoh is missing, an endpoint is malformed or cannot be bound."""
    try:
        import zenoh
    except ImportError:
        raise ConfigError(None, where, "eclipse-zenoh is not installed (make setup installs it)") from None
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    protocols = sorted({ep.partition("/")[0] for ep in [*listen, *connect]})
    if protocols:
        conf.insert_json5("transport/link/protocols", json.dumps(protocols))
    if security is not None and security.tls:
        tls = "transport/link/tls/"
        conf.insert_json5(tls + "root_ca_certificate", json.dumps(str(security.ca)))
        for side in ("listen", "connect"):
            conf.insert_json5(f"{tls}{side}_certificate", json.dumps(str(security.cert)))
            conf.insert_json5(f"{tls}{side}_private_key", json.dumps(str(security.key)))
        conf.insert_json5(tls + "enable_mtls", "true")       # the listener asks every peer for its certificate
    lease_ms = max(50, int(round(lease * 1e3)))
    conf.insert_json5("transport/link/tx/lease", str(lease_ms))
    conf.insert_json5("transport/link/tx/keep_alive", str(KEEP_ALIVE_PER_LEASE))
    try:
        return zenoh.open(conf)
    except Exception as exc:    # zenoh raises its own ZError for a bad or busy endpoint
        raise ConfigError(None, where, f"zenoh could not open {list(listen) or list(connect)}: {exc}") from None
