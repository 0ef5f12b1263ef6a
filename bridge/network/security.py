"""How a flight's zenoh session is protected (docs/network.md, "Security").

``tls/`` endpoints run zenoh's TLS with mutual authentication: every host presents its
certificate (``[network] cert_file``, ``key_file``), and accepts only peers whose certificate
``ca_file`` signed. A worker checks too that the supervisor's certificate names the address
it connects to. ``tcp/`` endpoints are plain TCP, allowed only with ``network.insecure``,
and the caller prints :meth:`Security.warning` once at start.

zenoh (rustls) reports a bad file only on a listening side, and a connecting one retries
forever in silence. So the files are checked here first, with what rustls would refuse:
each a PEM file of the right kind, the key file unreadable by group and others, the key
matching the certificate, the certificate X.509 v3, in its validity period, signed by
ca_file, allowed its role (extendedKeyUsage), and on a listening host naming the address
listened on.
"""
from __future__ import annotations

import dataclasses
import datetime as dt
import ipaddress
import stat
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID

from microswarm.config import Config, check_network_endpoints
from microswarm.errors import ConfigError

MAX_PEM_BYTES = 1 << 20          # [bytes] a larger "PEM file" is not one (/dev/zero is not a certificate)
WILDCARD_HOSTS = {"0.0.0.0", "[::]"}     # listening on every address: no one name to check


@dataclasses.dataclass(frozen=True)
class Security:
    """The protection of one session: the TLS files (checked), or the plain TCP endpoints."""

    ca: Path | None = None
    cert: Path | None = None
    key: Path | None = None
    plain: tuple[str, ...] = ()          # tcp/ endpoints in use (network.insecure)

    @property
    def tls(self) -> bool:
        return self.ca is not None

    def warning(self) -> str | None:
        """The one line to print at start when plain TCP is in use, else None."""
        if not self.plain:
            return None
        return (f"warning: zenoh on plain TCP ({', '.join(self.plain)}; network.insecure = true): anyone on the "
                f"network can join as a worker, read the poses and send commands; use tls/ (docs/network.md)")


def session_security(cfg: Config, endpoints, key: str, *, listening: bool) -> Security:
    """The Security of a session on ``endpoints`` (``key``: where they come from, e.g.
    "network.listen" or "--connect"); a ConfigError naming the file and key for any problem."""
    check_network_endpoints(cfg["network"], endpoints, cfg.source, key)
    plain = tuple(ep for ep in endpoints if ep.startswith("tcp/"))
    if not any(ep.startswith("tls/") for ep in endpoints):
        return Security(plain=plain)
    ca_path, cert_path, key_path = cfg.network_tls_paths
    cas = _certificates(ca_path, "network.ca_file", "certificate authority")
    if not any(_is_ca(c) for c in cas):
        raise ConfigError(str(ca_path), "network.ca_file", "no certificate here is a certificate authority "
                          "(basicConstraints CA:TRUE)")
    chain = _certificates(cert_path, "network.cert_file", "certificate")
    private = _private_key(key_path)
    _check_certificate(chain, cas, private, cert_path, listening)
    if listening:
        _check_names(chain[0], cert_path, endpoints)
    return Security(ca=ca_path, cert=cert_path, key=key_path, plain=plain)


def _read(path: Path, key: str, what: str) -> bytes:
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(str(path), key, f"the {what} file is not a regular file")
        with open(path, "rb") as f:
            data = f.read(MAX_PEM_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(str(path), key, f"{what} file not found") from None
    except OSError as exc:
        raise ConfigError(str(path), key, f"cannot read the {what} file: {exc.strerror or exc}") from None
    if len(data) > MAX_PEM_BYTES:
        raise ConfigError(str(path), key, f"larger than {MAX_PEM_BYTES >> 20} MiB: not a PEM {what} file")
    return data


def _certificates(path: Path, key: str, what: str) -> list:
    data = _read(path, key, what)
    try:
        return x509.load_pem_x509_certificates(data)
    except ValueError:
        raise ConfigError(str(path), key, f"not a PEM {what} (-----BEGIN CERTIFICATE-----)") from None


def _private_key(path: Path):
    """The private key; like a signing key (microswarm/signing.py), it must be readable by its
    owner only."""
    data = _read(path, "network.key_file", "private key")
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise ConfigError(str(path), "network.key_file", f"mode {mode:04o}: group or others may read the private "
                          f"key; chmod 600 it")
    try:
        return serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise ConfigError(str(path), "network.key_file", "the private key is encrypted; zenoh reads unencrypted "
                          "PEM keys only (openssl pkey -in KEY -out KEY.pem)") from None
    except (ValueError, UnsupportedAlgorithm) as exc:
        raise ConfigError(str(path), "network.key_file", f"not a PEM private key ({exc})") from None


def _is_ca(cert) -> bool:
    try:
        return cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    except x509.ExtensionNotFound:
        return False


def _check_certificate(chain: list, cas: list, private, path: Path, listening: bool) -> None:
    """The host's certificate: its key, v3, valid now, signed by a CA of ca_file (directly or
    through the intermediates after it in cert_file), allowed its role."""
    leaf, key = chain[0], "network.cert_file"
    der = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    if leaf.public_key().public_bytes(*der) != private.public_key().public_bytes(*der):
        raise ConfigError(str(path), key, "network.key_file is not the private key of this certificate")
    if leaf.version != x509.Version.v3:
        raise ConfigError(str(path), key, "an X.509 v1 certificate: zenoh's TLS takes v3 only (give "
                          "`openssl x509 -req` an -extfile, docs/network.md)")
    if _is_ca(leaf):
        raise ConfigError(str(path), key, "a CA certificate (basicConstraints CA:TRUE): give this host a "
                          "certificate of its own, signed by the CA")
    now = dt.datetime.now(dt.timezone.utc)
    for c in chain:
        if not c.not_valid_before_utc <= now <= c.not_valid_after_utc:
            raise ConfigError(str(path), key, f"{c.subject.rfc4514_string()} is valid from "
                              f"{c.not_valid_before_utc:%Y-%m-%d %H:%M} to {c.not_valid_after_utc:%Y-%m-%d %H:%M} "
                              f"UTC, not now")
    for child, parent in zip(chain, chain[1:]):
        if not _issued_by(child, parent):
            raise ConfigError(str(path), key, f"{child.subject.rfc4514_string()} is not signed by the next "
                              f"certificate of the file ({parent.subject.rfc4514_string()})")
    if not any(_issued_by(chain[-1], ca) for ca in cas if _is_ca(ca)):
        raise ConfigError(str(path), key, f"{chain[-1].subject.rfc4514_string()} is not signed by "
                          f"network.ca_file: the other hosts would refuse it")
    usage = ExtendedKeyUsageOID.SERVER_AUTH if listening else ExtendedKeyUsageOID.CLIENT_AUTH
    try:
        usages = leaf.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    except x509.ExtensionNotFound:
        return
    if usage not in usages:
        role = "serverAuth (it listens)" if listening else "clientAuth (it connects)"
        raise ConfigError(str(path), key, f"its extendedKeyUsage lacks {role}")


def _issued_by(child, parent) -> bool:
    try:
        child.verify_directly_issued_by(parent)
        return True
    except (InvalidSignature, ValueError, TypeError):     # a bad signature, another issuer, another key type
        return False


def _check_names(leaf, path: Path, endpoints) -> None:
    """A listening host's certificate names every address it listens on (subjectAltName),
    as a connecting worker checks."""
    try:
        san = leaf.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        san = x509.SubjectAlternativeName([])
    ips = set(san.get_values_for_type(x509.IPAddress))
    names = {n.lower() for n in san.get_values_for_type(x509.DNSName)}
    for ep in endpoints:
        if not ep.startswith("tls/"):
            continue
        host = ep[4:].rpartition(":")[0]
        if host in WILDCARD_HOSTS:
            continue
        try:
            ip = ipaddress.ip_address(host.strip("[]"))
        except ValueError:
            ip = None
        if (ip in ips) if ip is not None else (host.lower() in names):
            continue
        raise ConfigError(str(path), "network.cert_file", f"does not name {host} (subjectAltName), which workers "
                          f"connecting to {ep} check: issue it with subjectAltName={'IP' if ip else 'DNS'}:"
                          f"{host.strip('[]')} (docs/network.md)")
