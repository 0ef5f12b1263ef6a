"""zenoh with TLS and mutual authentication (bridge/network/security.py, docs/network.md).

The configuration's checks (endpoints, prefix, plain TCP only with ``network.insecure``, the
three PEM files) each as one ConfigError line naming the file and the key; and over real
zenoh sessions on 127.0.0.1, a supervisor that admits the lab's worker and gives no session
to a stranger without a certificate, one whose certificate another CA signed, or one on
plain TCP. The flight across network namespaces with TLS is in tests/test_network.py.
"""
import json
import os
import socket
import subprocess
import sys
import time

import pytest

from microswarm.config import load_config
from microswarm.errors import ConfigError
from pki import CA

EXE = os.path.join(os.path.dirname(sys.executable), "microswarm")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def lab(tmp_path):
    """A lab CA with the supervisor's certificate (naming 127.0.0.1) and a worker's, and a
    stranger's CA with a certificate of its own, all in tmp_path."""
    ca, other = CA(tmp_path, "lab"), CA(tmp_path, "other")
    ca.issue("sup", ["127.0.0.1"])
    ca.issue("wrk")
    other.issue("stranger", ["127.0.0.1"])
    return tmp_path


def _config(tmp_path, network: str, name="lab.toml"):
    p = tmp_path / name
    p.write_text("[layout]\nvehicles = 6\ngroup_size = 3\n\n[daemon]\nudp_host = \"127.0.0.1\"\nudp_base = 24560\n\n"
                 "[network]\n" + network)
    return p


TLS = 'ca_file = "lab-ca.pem"\ncert_file = "{host}.pem"\nkey_file = "{host}.key"\n'


# --- the configuration's checks -----------------------------------------------------------

@pytest.mark.parametrize("network, key, words", [
    ('listen = ["tcp/10.0.0.1:7447"]\n', "network.listen", "insecure = true"),
    ('connect = ["tcp/10.0.0.1:7447"]\n', "network.connect", "plain TCP"),
    ('listen = ["tls/10.0.0.1:7447"]\nca_file = "ca.pem"\ncert_file = "c.pem"\n', "network.key_file", "not set"),
    ('connect = ["tls/10.0.0.1:7447"]\n', "network.ca_file", "not set"),
    ('listen = ["udp/10.0.0.1:7447"]\ninsecure = true\n', "network.listen", "protocol is one of tls, tcp"),
    ('listen = ["tls/10.0.0.1:0"]\n' + TLS, "network.listen", "PORT 1..65535"),
    ('listen = ["tls/10.0.0.1:65536"]\n' + TLS, "network.listen", "PORT 1..65535"),
    ('connect = ["tls/10.0.0.1"]\n' + TLS, "network.connect", "PORT"),
    ('connect = ["tls/10.0.0.300:7447"]\n' + TLS, "network.connect", "not an IPv4 address"),
    ('connect = ["tls/[::1:7447"]\n' + TLS, "network.connect", "[IPv6]"),
    ('connect = ["tls/lab_sup:7447"]\n' + TLS, "network.connect", "host name"),
    ('connect = ["tls/10.0.0.1:7447#iface=eth0"]\n' + TLS, "network.connect", "expected tls/ADDR:PORT"),
    ('prefix = ""\n', "network.prefix", "non-empty chunks"),
    ('prefix = "lab/*"\n', "network.prefix", "wildcards"),
    ('prefix = "**"\n', "network.prefix", "wildcards"),
    ('prefix = "lab$*"\n', "network.prefix", "wildcards"),
    ('prefix = "lab?x"\n', "network.prefix", "selector"),
    ('prefix = "lab#1"\n', "network.prefix", "selector"),
    ('prefix = "/lab"\n', "network.prefix", "either end"),
    ('prefix = "lab/"\n', "network.prefix", "either end"),
    ('prefix = "lab//a"\n', "network.prefix", "non-empty chunks"),
])
def test_a_bad_network_section_names_the_file_and_the_key(tmp_path, network, key, words):
    """GIVEN a [network] section with one fault each: plain TCP without insecure (listen,
    connect), tls/ without one of the three files, another protocol, a port out of range or
    missing, an address that is none, zenoh endpoint metadata, and prefixes that are empty,
    wildcards (* ** $*), selector characters (? #), or with '/' at an end or twice
    WHEN the configuration is loaded
    THEN a ConfigError names the file and that key, and says what is wrong."""
    path = _config(tmp_path, network.format(host="sup"))
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert (e.value.file, e.value.key) == (str(path), key)
    assert words in e.value.problem, e.value.problem


@pytest.mark.parametrize("prefix", ["microswarm", "lab1/microswarm", "a-b.c_d", "x/y/z", "lab1/"])
def test_an_accepted_prefix_is_a_zenoh_key_expression_that_reaches_no_other_flight(tmp_path, prefix):
    """GIVEN a network.prefix (the last, "lab1/", is refused, the others accepted)
    WHEN the configuration is loaded, and zenoh parses PREFIX/poses
    THEN every prefix we accept is a key expression zenoh accepts, and its poses key
    intersects no other flight's (it holds no wildcard); the refused one is not a valid
    zenoh key expression at all: our check agrees with zenoh's own parser."""
    import zenoh
    path = _config(tmp_path, f'prefix = "{prefix}"\n')
    try:
        load_config(path)
        accepted = True
    except ConfigError:
        accepted = False
    try:
        key = zenoh.KeyExpr(f"{prefix}/poses")
        valid = not key.intersects(zenoh.KeyExpr("another-flight/poses"))
    except Exception:
        valid = False
    assert accepted == valid == (prefix != "lab1/")


def _security(path, listen=(), connect=(), flag=None):
    from microswarm.bridge.network.security import session_security
    cfg = load_config(path)
    if listen:
        return session_security(cfg, list(listen), "network.listen", listening=True)
    return session_security(cfg, list(connect), flag or "network.connect", listening=False)


def test_a_bad_tls_file_names_the_file_and_the_key(lab):
    """GIVEN the lab's files, then one fault at a time: a missing CA file, a CA file holding
    no certificate, a host certificate as ca_file (not a CA), a key readable by group and
    others (0644), a key that is not the certificate's, an encrypted key, a certificate of
    another CA, an expired certificate, the supervisor's certificate not naming the address
    it listens on, and a worker's certificate allowed serverAuth only
    WHEN the session's security is worked out (as `fly` and `worker` do before anything
    starts)
    THEN each is a ConfigError naming that file and the network.* key, and what is wrong;
    the lab's own files pass, for both sides."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID
    ep = ["tls/127.0.0.1:7447"]

    def fault(files: str, key: str, words: str, side="listen"):
        path = _config(lab, files, "fault.toml")
        with pytest.raises(ConfigError) as e:
            _security(path, **{side: ep})
        assert e.value.key == key and words in e.value.problem, (files, str(e.value))
        named = load_config(path)["network"][key.split(".")[1]]        # the file of that key
        assert e.value.file == str(lab / named), (e.value.file, named)
        return e.value

    ok = _security(_config(lab, TLS.format(host="sup")), listen=ep)
    assert ok.tls and ok.warning() is None
    assert _security(_config(lab, TLS.format(host="wrk")), connect=ep).tls
    fault('ca_file = "nope.pem"\ncert_file = "sup.pem"\nkey_file = "sup.key"\n', "network.ca_file", "not found")
    (lab / "text.pem").write_text("not a certificate\n")
    fault('ca_file = "text.pem"\ncert_file = "sup.pem"\nkey_file = "sup.key"\n', "network.ca_file", "not a PEM")
    fault('ca_file = "wrk.pem"\ncert_file = "sup.pem"\nkey_file = "sup.key"\n', "network.ca_file",
          "no certificate here is a certificate authority")
    (lab / "open.key").write_bytes((lab / "sup.key").read_bytes())
    os.chmod(lab / "open.key", 0o644)
    fault('ca_file = "lab-ca.pem"\ncert_file = "sup.pem"\nkey_file = "open.key"\n', "network.key_file",
          "mode 0644: group or others may read")
    fault('ca_file = "lab-ca.pem"\ncert_file = "sup.pem"\nkey_file = "wrk.key"\n', "network.cert_file",
          "not the private key of this certificate")
    key = serialization.load_pem_private_key((lab / "sup.key").read_bytes(), None)
    enc = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.BestAvailableEncryption(b"secret"))
    (lab / "enc.key").write_bytes(enc)
    os.chmod(lab / "enc.key", 0o600)
    fault('ca_file = "lab-ca.pem"\ncert_file = "sup.pem"\nkey_file = "enc.key"\n', "network.key_file", "encrypted")
    fault('ca_file = "lab-ca.pem"\ncert_file = "stranger.pem"\nkey_file = "stranger.key"\n', "network.cert_file",
          "not signed by network.ca_file")
    ca = CA(lab, "lab2")
    ca.issue("old", ["127.0.0.1"], expired=True)
    fault('ca_file = "lab2-ca.pem"\ncert_file = "old.pem"\nkey_file = "old.key"\n', "network.cert_file", "not now")
    fault('ca_file = "lab-ca.pem"\ncert_file = "wrk.pem"\nkey_file = "wrk.key"\n', "network.cert_file",
          "does not name 127.0.0.1")
    ca.issue("server-only", usages=(ExtendedKeyUsageOID.SERVER_AUTH,))
    fault('ca_file = "lab2-ca.pem"\ncert_file = "server-only.pem"\nkey_file = "server-only.key"\n',
          "network.cert_file", "lacks clientAuth", side="connect")


def test_plain_tcp_is_refused_at_the_command_line_and_warned_of_when_allowed(tmp_path):
    """GIVEN a worker's configuration whose network.connect is TLS, and a free port
    WHEN `microswarm worker CONFIG --connect tcp/127.0.0.1:PORT` runs, then the same with
    [network] insecure = true (and nobody listening, a 1 s join timeout)
    THEN the first exits 2 with one line naming the file and --connect, no traceback; the
    second prints the plain-TCP warning as one line at start, then gives up: exit 1."""
    CA(tmp_path, "lab").issue("wrk")
    port = _free_port()
    base = f'connect = ["tls/127.0.0.1:{port}"]\njoin_timeout = 1.0\n' + TLS.format(host="wrk")
    cfg = _config(tmp_path, base)
    argv = [EXE, "worker", str(cfg), "--groups", "g1", "--connect", f"tcp/127.0.0.1:{port}"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{cfg}: --connect: tcp/127.0.0.1:{port} is plain TCP" in lines[0], r.stderr
    _config(tmp_path, base + "insecure = true\n")
    r = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stderr
    warnings = [ln for ln in r.stderr.splitlines() if "warning: zenoh" in ln]
    assert len(warnings) == 1 and warnings[0].startswith("microswarm worker: warning: zenoh on plain TCP")
    assert r.stderr.splitlines()[0] == warnings[0] and "Traceback" not in r.stderr


def test_fly_checks_its_tls_files_before_the_mocap_and_warns_of_plain_tcp(lab):
    """GIVEN a supervisor's configuration (remote group g2, a mocap system nobody serves)
    WHEN `microswarm fly CONFIG` runs with a key file of mode 0644, then with plain TCP and
    insecure = true
    THEN the first exits 2 with one line naming the key file and network.key_file (before
    the mocap connection is tried); the second prints one warning line, then fails on the
    mocap (exit 1): the warning came first, at start."""
    port = _free_port()
    os.chmod(lab / "sup.key", 0o644)
    mocap = f'\n[mocap]\nsystem = "optitrack"\nport = {_free_port()}\nconnect_timeout = 0.5\n'
    net = f'listen = ["tls/127.0.0.1:{port}"]\nremote_groups = ["g2"]\n' + TLS.format(host="sup")
    cfg = _config(lab, net + mocap)
    r = subprocess.run([EXE, "fly", str(cfg), "--headless"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == \
        [f"microswarm fly: {lab / 'sup.key'}: network.key_file: mode 0644: group or others may read the private key; chmod 600 it"], \
        r.stderr
    _config(lab, f'listen = ["tcp/127.0.0.1:{port}"]\nremote_groups = ["g2"]\ninsecure = true\n' + mocap)
    r = subprocess.run([EXE, "fly", str(cfg), "--headless"], capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and lines[0].startswith("microswarm fly: warning: zenoh on plain TCP"), r.stderr
    assert sum("warning: zenoh" in ln for ln in lines) == 1 and "Traceback" not in r.stderr


# --- sessions on 127.0.0.1: who gets one -----------------------------------------------------

STRANGER = """
import json, sys, time
import zenoh
how, ep, ca, cert, key, prefix = sys.argv[1:7]
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
c.insert_json5("listen/endpoints", "[]")
c.insert_json5("connect/endpoints", json.dumps([ep]))
if how != "tcp":
    c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(ca))    # the lab's CA is public
if cert != "-":
    for side in ("listen", "connect"):
        c.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(cert))
        c.insert_json5(f"transport/link/tls/{side}_private_key", json.dumps(key))
    c.insert_json5("transport/link/tls/enable_mtls", "true")         # present the certificate
s = zenoh.open(c)
poses = []
sub = s.declare_subscriber(prefix + "/poses", lambda sample: poses.append(1))
deadline, replies = time.monotonic() + float(sys.argv[7]), 0
while time.monotonic() < deadline and not replies:
    replies += sum(1 for r in s.get(prefix + "/clock", timeout=0.5) if r.ok is not None)
    time.sleep(0.1)
time.sleep(0.3)
print(json.dumps({"peers": len(list(s.info.peers_zid())), "clock_replies": replies, "poses": len(poses)}), flush=True)
s.close()
"""


def probe(how: str, endpoint: str, ca, cert, key, prefix: str, seconds: float, command=lambda a: a) -> dict:
    """What a peer gets from ``endpoint`` in ``seconds``: a zenoh session of its own (not this
    project's code), trusting ``ca``, presenting ``cert`` (or none: "-"); ``how`` "tcp" tries
    plain TCP. Returns its peers, the supervisor's clock replies and the pose samples seen."""
    argv = command([sys.executable, "-c", STRANGER, how, endpoint, str(ca), str(cert), str(key), prefix,
                    str(seconds)])
    r = subprocess.run(argv, capture_output=True, text=True, timeout=seconds + 60)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_only_a_peer_with_a_certificate_of_the_lab_ca_gets_a_session(lab):
    """GIVEN a supervisor's session (TLS, mutual authentication, the lab's files) on
    127.0.0.1 answering P/clock and publishing poses, for remote group g2
    WHEN peers connect, each a zenoh session of its own for up to 3 s: the lab's worker
    (its certificate, the lab CA), a stranger with no certificate, a stranger whose
    certificate another CA signed (both trusting the lab's CA, which is public), a stranger
    on plain TCP to the same port; then the project's worker link joins for g2
    THEN the lab's worker has the supervisor as a peer, clock replies and poses; every
    stranger has no peer, no reply, no pose; the worker link is admitted for g2 and g2 is
    served."""
    import threading
    from microswarm.bridge.daemon.supervisor import groups_of
    from microswarm.bridge.network.remote import RemoteWorkers
    from microswarm.bridge.network.security import session_security
    from microswarm.bridge.network.session import open_session
    from microswarm.bridge.network.worker_link import SupervisorLink
    from microswarm.clock import RealClock
    from microswarm.mocap.pose_bus import PoseBus
    port = _free_port()
    ep = f"tls/127.0.0.1:{port}"
    sup_cfg = load_config(_config(lab, f'listen = ["{ep}"]\nprefix = "t"\n' + TLS.format(host="sup"), "sup.toml"))
    wrk_cfg = load_config(_config(lab, f'connect = ["{ep}"]\nprefix = "t"\n' + TLS.format(host="wrk"), "wrk.toml"))
    security = session_security(sup_cfg, [ep], "network.listen", listening=True)
    session = open_session(listen=[ep], lease=0.3, security=security)
    clock, bus = RealClock(), PoseBus(6)
    remote = RemoteWorkers(session, "t", {"g2": groups_of(sup_cfg)["g2"]}, clock, bus)
    stop = threading.Event()

    def publish():                      # the supervisor's 50 Hz of pose samples
        while not stop.is_set():
            remote.publish_poses()
            time.sleep(0.02)
    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        seen = {
            "worker": probe("tls", ep, lab / "lab-ca.pem", lab / "wrk.pem", lab / "wrk.key", "t", 3.0),
            "no certificate": probe("tls", ep, lab / "lab-ca.pem", "-", "-", "t", 3.0),
            "another CA": probe("tls", ep, lab / "lab-ca.pem", lab / "stranger.pem", lab / "stranger.key", "t", 3.0),
            "plain TCP": probe("tcp", f"tcp/127.0.0.1:{port}", "-", "-", "-", "t", 3.0),
        }
        print(seen)
        assert seen["worker"]["peers"] == 1 and seen["worker"]["clock_replies"] >= 1 and seen["worker"]["poses"] > 0
        for who in ("no certificate", "another CA", "plain TCP"):
            assert seen[who] == {"peers": 0, "clock_replies": 0, "poses": 0}, (who, seen[who])
        assert remote.missing() == ["g2"]
        w_session = open_session(connect=[ep], lease=0.3,
                                 security=session_security(wrk_cfg, [ep], "network.connect", listening=False))
        try:
            link = SupervisorLink(w_session, "t", "W", 6)
            assert link.measure_clock(3) or link.measure_clock(3)
            assert link.join(["g2"], {"host": "here"}, 5.0)["admit"]
            w_bus = PoseBus(6)
            link.start(w_bus, [])
            deadline = time.monotonic() + 5
            while remote.missing() and time.monotonic() < deadline:
                remote.poll(clock.now())
                time.sleep(0.05)
            assert remote.missing() == [] and link.samples > 0
        finally:
            link.close()
            w_session.close()
            w_bus.close()
    finally:
        stop.set()
        t.join()
        remote.close()
        session.close()
        bus.close()
