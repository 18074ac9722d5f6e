"""The shipped deployment broker config: no anonymous access, and farm A's credentials
cannot publish into farm B's topics."""

import os
import re
import shutil
import socket
import sqlite3
import subprocess
import threading
import time
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest

from test_mqtt_sync import _free_port

pytestmark = pytest.mark.services
DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "mosquitto"


@pytest.fixture
def broker(tmp_path):
    import os

    if shutil.which("mosquitto") is None or shutil.which("mosquitto_passwd") is None:
        if os.environ.get("CI"):
            raise RuntimeError("CI needs mosquitto and mosquitto_passwd")
        pytest.skip("no mosquitto on this machine")
    port = _free_port()
    pw = tmp_path / "passwd"
    for user in ("cloud", "farm-a", "farm-b"):
        args = ["mosquitto_passwd", "-b", str(pw), user, f"{user}-secret"]
        if not pw.exists():
            args.insert(1, "-c")
        subprocess.run(args, check=True, capture_output=True)
    conf = (DEPLOY / "mosquitto.conf").read_text()
    conf = conf.replace("/etc/mosquitto/flocktwin.passwd", str(pw)).replace(
        "/etc/mosquitto/flocktwin.acl", str(DEPLOY / "flocktwin.acl")
    )
    conf = conf.replace("listener 1883 127.0.0.1", f"listener {port} 127.0.0.1").replace(
        "persistence true", "persistence false"
    )
    conf = conf.split("\nlistener 8883")[0]  # the TLS listener is tests/test_tls_broker.py's
    import getpass

    # mosquitto started as root drops to user 'mosquitto', which cannot read pytest's tmp dir
    conf += f"\nuser {getpass.getuser()}\n"
    (tmp_path / "m.conf").write_text(conf)
    p = subprocess.Popen(
        ["mosquitto", "-c", str(tmp_path / "m.conf")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    for _ in range(100):
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            if p.poll() is not None:
                raise RuntimeError(f"mosquitto exited: {p.stdout.read()}") from None
            time.sleep(0.05)
    yield port
    p.kill()


def _client(port, user, received=None):
    c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"{user}-{time.monotonic_ns()}")
    if user is not None:
        c.username_pw_set(user, f"{user}-secret")
    ok = threading.Event()
    c.on_connect = lambda cl, u, f, rc, pr: ok.set() if not rc.is_failure else None
    if received is not None:
        c.on_message = lambda cl, u, m: received.append((m.topic, m.payload))
    c.connect("127.0.0.1", port)
    c.loop_start()
    return c, ok


def test_anonymous_refused(broker):
    c, ok = _client(broker, None)
    assert not ok.wait(2.0)
    c.loop_stop()


def test_farm_a_cannot_publish_to_farm_b(broker):
    got = []
    cloud, ok = _client(broker, "cloud", got)
    assert ok.wait(5)
    cloud.subscribe("flocktwin/+/up", qos=1)
    time.sleep(0.3)
    a, ok_a = _client(broker, "farm-a")
    assert ok_a.wait(5)
    a.publish("flocktwin/farm-b/up", b"forged", qos=1).wait_for_publish(5)
    a.publish("flocktwin/farm-a/up", b"mine", qos=1).wait_for_publish(5)
    t0 = time.monotonic()
    while not got and time.monotonic() - t0 < 5:
        time.sleep(0.05)
    time.sleep(0.5)
    assert ("flocktwin/farm-a/up", b"mine") in got
    assert all(topic != "flocktwin/farm-b/up" for topic, _ in got)
    a.loop_stop()
    cloud.loop_stop()


def test_farm_a_cannot_forge_farm_b_live_data_or_read_its_commands(broker):
    scada_got: list = []
    scada, ok_s = _client(broker, "cloud", scada_got)
    assert ok_s.wait(5)
    scada.subscribe("spBv1.0/flocktwin/#", qos=0)
    a_got: list = []
    a, ok_a = _client(broker, "farm-a", a_got)
    assert ok_a.wait(5)
    a.subscribe([("flocktwin/farm-b/down", 1), ("flocktwin/farm-a/down", 1)])
    time.sleep(0.3)
    a.publish("spBv1.0/flocktwin/NDATA/farm-b", b"forged", qos=1).wait_for_publish(5)
    a.publish("spBv1.0/flocktwin/NDATA/farm-a", b"mine", qos=1).wait_for_publish(5)
    scada.publish("flocktwin/farm-b/down", b"for-b", qos=1).wait_for_publish(5)
    scada.publish("flocktwin/farm-a/down", b"for-a", qos=1).wait_for_publish(5)
    t0 = time.monotonic()
    while (not scada_got or not a_got) and time.monotonic() - t0 < 5:
        time.sleep(0.05)
    time.sleep(0.5)
    assert ("spBv1.0/flocktwin/NDATA/farm-a", b"mine") in scada_got
    assert all(t != "spBv1.0/flocktwin/NDATA/farm-b" for t, _ in scada_got)
    assert ("flocktwin/farm-a/down", b"for-a") in a_got
    assert all(t != "flocktwin/farm-b/down" for t, _ in a_got)
    a.loop_stop()
    scada.loop_stop()


def test_edge_and_cloud_processes_on_the_secured_broker(broker, tmp_path):
    """The farm id is the broker username. Without its password the broker refuses the
    edge: the records stay in the outbox and the edge says why (the issue: '0 publishes',
    exit 0). With it, and the cloud with its own, every record arrives."""
    from test_processes import _cli, _pending, _run

    outbox = tmp_path / "edge.db"
    args = ("edge", "--farm", "farm-a", "--broker", f"127.0.0.1:{broker}", "--outbox", str(outbox), "--hours", "0.5")
    rc, out = _run(*args, "--speed", "3600")
    assert rc == 1 and "26 records stay in the outbox" in out, out
    assert re.search(r"refused the connection: (Not authorized|Bad user name or password)", out), out
    store = tmp_path / "cloud.db"
    env = {**os.environ, "FLOCKTWIN_MQTT_PASSWORD": "cloud-secret"}
    cloud = _cli("cloud", "--broker", f"127.0.0.1:{broker}", "--store", str(store), "--username", "cloud",
                 "--duration", "60", env=env)  # fmt: skip
    try:
        time.sleep(3.0)  # the cloud subscribes first
        rc, out = _run(*args, "--speed", "3600", env={"FLOCKTWIN_MQTT_PASSWORD": "farm-a-secret"})
        assert rc == 0 and _pending(outbox) == 0, out
        con = sqlite3.connect(store)
        assert con.execute("SELECT COUNT(*) FROM records WHERE farm='farm-a'").fetchone()[0] == 52  # both runs
        con.close()
    finally:
        cloud.kill()
