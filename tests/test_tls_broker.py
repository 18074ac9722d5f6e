"""The shipped broker configuration's TLS listener, against the real Mosquitto: a test CA
and a server certificate made here (never committed), per-farm passwords over TLS, the
broker's certificate and host name verified by the edge and the cloud, a wrong CA refused
with a clear reason, and plain MQTT reachable on loopback 127.0.0.1 only."""

import datetime as dt
import getpass
import ipaddress
import os
import re
import shutil
import socket
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from typer.testing import CliRunner

from flocktwin.cli import app
from flocktwin.cloud.store import CloudStore
from flocktwin.edge.mqtt import CloudMqtt, HistoryClient, parse_broker, tls_context
from flocktwin.edge.outbox import Outbox
from flocktwin.edge.protocol import Event, Kind, encode
from test_mqtt_sync import _free_port

pytestmark = pytest.mark.services
DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "mosquitto"
USERS = ("cloud", "farm-a", "farm-b")


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _ca(tmp: Path, cn: str) -> tuple[Path, ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A self-signed CA certificate (PEM at tmp/<cn>.pem) and its key."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(_name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(True, False, False, False, False, True, True, False, False), critical=True
        )  # digital signature, key cert sign, CRL sign
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    path = tmp / f"{cn}.pem"
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return path, key, cert


def _server_cert(tmp: Path, ca_key, ca_cert) -> tuple[Path, Path]:
    """The broker's certificate for the name 'localhost' only (so that connecting to
    127.0.0.1 is a host-name mismatch), signed by the CA."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name("localhost"))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost")]), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    crt, pem_key = tmp / "server.crt", tmp / "server.key"
    crt.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    pem_key.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    pem_key.chmod(0o600)
    return crt, pem_key


def _wait_port(host: str, port: int, proc: subprocess.Popen) -> None:
    for _ in range(200):
        try:
            socket.create_connection((host, port), timeout=0.2).close()
            return
        except OSError:
            if proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited: {proc.stdout.read()}") from None
            time.sleep(0.05)
    raise RuntimeError("mosquitto did not start")


@pytest.fixture(scope="module")
def broker(tmp_path_factory):
    """The shipped mosquitto.conf with only its paths and ports changed: (plain port, TLS
    port, the test CA's PEM, another CA's PEM, the folder)."""
    if shutil.which("mosquitto") is None or shutil.which("mosquitto_passwd") is None:
        if os.environ.get("CI"):
            raise RuntimeError("CI needs mosquitto and mosquitto_passwd")
        pytest.skip("no mosquitto on this machine")
    tmp = tmp_path_factory.mktemp("tls")
    ca, ca_key, ca_cert = _ca(tmp, "flocktwin-test-ca")
    other_ca, _, _ = _ca(tmp, "some-other-ca")
    crt, key = _server_cert(tmp, ca_key, ca_cert)
    pw = tmp / "passwd"
    for user in USERS:
        args = ["mosquitto_passwd", "-b", str(pw), user, f"{user}-secret"]
        if not pw.exists():
            args.insert(1, "-c")
        subprocess.run(args, check=True, capture_output=True)
    plain, tls = _free_port(), _free_port()
    conf = (DEPLOY / "mosquitto.conf").read_text()
    for old, new in {
        "/etc/mosquitto/flocktwin.passwd": str(pw),
        "/etc/mosquitto/flocktwin.acl": str(DEPLOY / "flocktwin.acl"),
        "/etc/mosquitto/certs/server.crt": str(crt),
        "/etc/mosquitto/certs/server.key": str(key),
        "listener 1883 127.0.0.1": f"listener {plain} 127.0.0.1",
        "listener 8883": f"listener {tls}",
        "persistence true": "persistence false",
    }.items():
        assert old in conf, old  # the test runs the shipped file, not a copy of it
        conf = conf.replace(old, new)
    # started as root, mosquitto drops to user 'mosquitto', which cannot read pytest's tmp dir
    conf += f"\nuser {getpass.getuser()}\n"
    (tmp / "m.conf").write_text(conf)
    p = subprocess.Popen(
        ["mosquitto", "-c", str(tmp / "m.conf")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        _wait_port("127.0.0.1", plain, p)
        _wait_port("127.0.0.1", tls, p)
        yield plain, tls, ca, other_ca, tmp
    finally:
        p.kill()
        p.wait()


def _put(ob: Outbox, n: int) -> None:
    for _ in range(n):
        ob.put(
            "events",
            3,
            int(Kind.EVENT),
            time.time(),
            lambda s: encode(Event(farm="farm-a", stream="events", seq=s, t=0.0, priority=3, code="X")),
        )


def _wait(pred, timeout_s: float) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_shipped_plain_listener_is_loopback_only_and_the_other_is_tls():
    """Every listener of the shipped file either binds 127.0.0.1 or has a certificate and
    key (no plain MQTT off this host)."""
    blocks = re.split(r"^(?=listener )", (DEPLOY / "mosquitto.conf").read_text(), flags=re.M)[1:]
    seen = {}
    for b in blocks:
        head = b.splitlines()[0].split()
        port, bind = int(head[1]), head[2] if len(head) > 2 else None
        opts = {ln.split()[0] for ln in b.splitlines()[1:] if ln.strip() and not ln.startswith("#")}
        seen[port] = (bind, opts)
        assert bind == "127.0.0.1" or {"certfile", "keyfile"} <= opts, b
    assert seen[1883] == ("127.0.0.1", set())
    assert seen[8883][0] is None and {"certfile", "keyfile", "tls_version"} <= seen[8883][1]


def test_plain_port_answers_on_127_0_0_1_only(broker):
    """127.0.0.2 is loopback too, but not the address the plain listener is bound to: it is
    refused there while the TLS listener (all interfaces) accepts."""
    plain, tls, *_ = broker
    socket.create_connection(("127.0.0.1", plain), timeout=1).close()
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.2", plain), timeout=1)
    socket.create_connection(("127.0.0.2", tls), timeout=1).close()


def test_tls_port_serves_no_plain_mqtt(broker):
    """A plaintext MQTT CONNECT on the TLS port gets no CONNACK (0x20): the broker expects a
    TLS ClientHello and drops the connection."""
    _, tls, *_ = broker
    connect = bytes.fromhex("101000044d5154540402003c0004") + b"test"  # CONNECT, MQTT 3.1.1, id 'test'
    with socket.create_connection(("127.0.0.1", tls), timeout=2) as s:
        s.sendall(connect)
        try:
            got = s.recv(4)
        except (ConnectionResetError, TimeoutError):
            got = b""
    assert not got.startswith(b"\x20"), got


def test_records_cross_edge_to_cloud_over_tls_with_per_farm_credentials(broker, tmp_path):
    """The processes as deployed: the cloud as user 'cloud', the edge as its farm id, both
    over mqtts:// verifying the broker against the test CA; every record arrives."""
    from test_processes import _pending, _run

    _, tls, ca, _, _ = broker
    url = f"mqtts://localhost:{tls}"
    store, outbox = tmp_path / "cloud.db", tmp_path / "edge.db"
    cloud = subprocess.Popen(
        [*_flocktwin(), "cloud", "--broker", url, "--ca-file", str(ca), "--store", str(store),
         "--username", "cloud", "--listen", f"127.0.0.1:{_free_port()}", "--duration", "60"],
        env={**os.environ, "FLOCKTWIN_MQTT_PASSWORD": "cloud-secret"},
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        assert _wait(store.exists, 30), "the cloud did not open its store"
        time.sleep(2.0)  # the cloud subscribes before the edge's records go
        env = {"FLOCKTWIN_MQTT_PASSWORD": "farm-a-secret"}
        rc, out = _run("edge", "--farm", "farm-a", "--broker", url, "--ca-file", str(ca), "--outbox", str(outbox),
                       "--hours", "0.5", "--speed", "3600", env=env)  # fmt: skip
        assert rc == 0 and _pending(outbox) == 0, out
        assert "Traceback" not in out
        con = sqlite3.connect(store)
        n = con.execute("SELECT COUNT(*) FROM records WHERE farm='farm-a'").fetchone()[0]
        con.close()
        m = re.search(r"(\d+) records, (\d+) publishes", out)
        assert m and n == int(m.group(1)) > 0, (n, out)  # every record the edge made, once
    finally:
        cloud.terminate()
        try:
            out = cloud.communicate(timeout=15)[0]
        except subprocess.TimeoutExpired:
            cloud.kill()
            out = cloud.communicate()[0]
    assert "never connected" not in out and "Traceback" not in out, out


def _flocktwin() -> list[str]:
    import sys

    return [sys.executable, "-m", "flocktwin.cli"]


def test_edge_with_a_wrong_ca_is_refused_with_one_clear_line(broker, tmp_path):
    """A CA that did not sign the broker's certificate: nothing is sent, the records stay,
    exit 1, and the exit line says why (no traceback)."""
    from test_processes import _pending, _run

    _, tls, _, other_ca, _ = broker
    outbox = tmp_path / "edge.db"
    rc, out = _run("edge", "--farm", "farm-a", "--broker", f"mqtts://localhost:{tls}", "--ca-file", str(other_ca),
                   "--outbox", str(outbox), "--hours", "0.1", "--speed", "3600",
                   env={"FLOCKTWIN_MQTT_PASSWORD": "farm-a-secret"})  # fmt: skip
    assert rc == 1, out
    assert "Traceback" not in out, out
    # the exit line (stdout; the log's warnings on stderr say the same once per client)
    last = next((ln for ln in out.splitlines() if re.search(r"\d+ records stay in the outbox", ln)), "")
    assert f"failed TLS verification against the CA file {other_ca}" in last, out
    assert "unable to get local issuer certificate" in last, out  # OpenSSL's reason for an unknown CA
    assert _pending(outbox) > 0


def _history(tls_port, host, password, ca, outbox=None):
    return HistoryClient("farm-a", host, tls_port, "farm-a", password, outbox=outbox, tls=tls_context(str(ca)))


def test_wrong_password_over_tls_is_refused(broker, tmp_path):
    _, tls, ca, _, _ = broker
    c = _history(tls, "localhost", "not-the-secret", ca)
    try:
        assert _wait(lambda: c.status.problem is not None, 10)
        assert not c.connected.is_set()
        # the TLS handshake succeeded; the broker's CONNACK refused the login (3.1.1 code 4 or 5)
        assert re.search(r"refused the connection: (Not authorized|Bad user name or password)", c.status.problem)
    finally:
        c.close()


def test_host_name_is_verified(broker):
    """The broker's certificate names 'localhost' only: reaching it as 127.0.0.1, with the
    right CA, is refused as a mismatch (the chain alone is not enough)."""
    _, tls, ca, _, _ = broker
    c = _history(tls, "127.0.0.1", "farm-a-secret", ca)
    try:
        assert _wait(lambda: c.status.problem is not None, 10)
        assert not c.connected.is_set()
        assert "failed TLS verification" in c.status.problem and "mismatch" in c.status.problem, c.status.problem
    finally:
        c.close()


def test_tls_to_the_plain_port_says_it_is_no_tls_listener(broker):
    """mqtts:// given the plain port: the broker drops the ClientHello; the client says so
    instead of "no broker answers" (and never falls back to plaintext)."""
    plain, _, ca, _, _ = broker
    c = _history(plain, "localhost", "farm-a-secret", ca)
    try:
        assert _wait(lambda: c.status.problem is not None, 10)
        assert not c.connected.is_set()
        assert "TLS handshake" in c.status.problem and "is it a TLS listener?" in c.status.problem, c.status.problem
    finally:
        c.close()


def test_cloud_ingester_and_edge_client_over_tls_and_the_cloud_refuses_a_wrong_ca(broker, tmp_path):
    """In process: records from the edge's history client reach the cloud's store over TLS
    exactly once and are acknowledged (the outbox empties); a cloud given the other CA never
    connects and says why."""
    _, tls, ca, other_ca, _ = broker
    store_path = tmp_path / "cloud.db"
    cloud = CloudMqtt(
        lambda: CloudStore(str(store_path)), "localhost", tls, "cloud", "cloud-secret", tls=tls_context(str(ca))
    )
    bad = CloudMqtt(
        lambda: CloudStore(str(tmp_path / "x.db")),
        "localhost",
        tls,
        "cloud",
        "cloud-secret",
        tls=tls_context(str(other_ca)),
    )
    ob = Outbox(tmp_path / "ob.db")
    _put(ob, 20)
    edge = _history(tls, "localhost", "farm-a-secret", ca, outbox=ob)
    try:
        assert _wait(lambda: cloud.status.ever_connected and edge.connected.is_set(), 10)
        time.sleep(0.3)  # the cloud's subscription is granted
        assert _wait(lambda: edge.flush() >= 0 and not ob.pending(), 15)
        assert cloud.ingested == 20
        assert not bad.status.ever_connected and "failed TLS verification" in (bad.status.problem or "")
    finally:
        edge.close()
        cloud.close()
        bad.close()
        ob.close()


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--broker", "mqtts://localhost:8883", "--ca-file", "/nonexistent/ca.pem"], "--ca-file: no CA file"),
        (["--broker", "127.0.0.1:1883", "--ca-file", "ca.pem"], "--ca-file is for a TLS broker"),
        (["--broker", "http://localhost:8883"], "use HOST:PORT, mqtt://HOST:PORT or mqtts://HOST:PORT"),
    ],
)
def test_edge_bad_tls_options_are_one_line_exit_2(args, says, tmp_path):
    r = CliRunner().invoke(app, ["edge", "--outbox", str(tmp_path / "e.db"), *args], env={"COLUMNS": "200"})
    assert r.exit_code == 2, r.output
    assert says in r.output and "Traceback" not in r.output, r.output


def test_a_ca_file_that_is_no_certificate_is_named(tmp_path):
    bad = tmp_path / "ca.pem"
    bad.write_text("not a certificate\n")
    with pytest.raises(ValueError, match=r"the CA file .*ca\.pem.* holds no PEM certificate"):
        tls_context(str(bad))


def test_parse_broker():
    assert parse_broker("mqtts://broker.example") == parse_broker("mqtts://broker.example:8883")
    assert parse_broker("mqtts://broker.example").tls
    assert parse_broker("127.0.0.1:1883") == parse_broker("mqtt://127.0.0.1")
    assert parse_broker("[::1]:8883").host == str(ipaddress.ip_address("::1"))
    for bad in ("localhost", "ws://h:1", "mqtts://h:99999", "mqtts://:8883"):
        with pytest.raises(ValueError):
            parse_broker(bad)


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (
            ["--broker", "mqtts://localhost:8883", "--ca-file", "/nonexistent/ca.pem"],
            "no CA file '/nonexistent/ca.pem'",
        ),
        (["--broker", "127.0.0.1:1883", "--ca-file", "ca.pem"], "a CA file is given but the broker"),
        (["--broker", "mqtts://localhost:8883", "--embedded-broker"], "--embedded-broker has no TLS listener"),
    ],
)
def test_cloud_bad_tls_options_are_one_line_exit_2(args, says, tmp_path):
    r = CliRunner().invoke(
        app,
        ["cloud", "--store", str(tmp_path / "c.db"), "--listen", "127.0.0.1:0", "--duration", "0.1", *args],
        env={"COLUMNS": "200", "FLOCKTWIN_ADMIN_PASSWORD": "admin-password"},
    )
    assert r.exit_code == 2, r.output
    assert says in r.output and "Traceback" not in r.output, r.output
