"""``flocktwin cloud`` as a service: a real process ingesting over MQTT (the machine's
Mosquitto under CI, must not skip; elsewhere Mosquitto when it answers on 1883, else the
embedded broker) and serving the API and dashboard over HTTP; start-up failures are one
line and exit 2, never a traceback."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
import uuid

import httpx
import paho.mqtt.client as mqtt
import pytest
from typer.testing import CliRunner

from flocktwin.cli import app
from flocktwin.edge.mqtt import ack_topic, up_topic
from flocktwin.edge.protocol import encode
from test_cloud_support import records_from, traces

PW = "service-admin-1"


def _one_line_error(args: list[str], says: str) -> None:
    r = CliRunner().invoke(app, args, env={"COLUMNS": "200"})
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 2, r.output
    assert len(lines) == 1 and lines[0].startswith("error: ") and says in lines[0], r.output
    assert "Traceback" not in r.output


def test_bad_store_fails_at_start_with_one_line(tmp_path):
    _one_line_error(["cloud", "--store", str(tmp_path / "no" / "c.db"), "--duration", "1"], "no folder")


@pytest.mark.services
def test_bad_postgresql_store_fails_at_start_with_one_line():
    # a database that does not exist (with CI's PostgreSQL), or no server at all elsewhere: one line either way
    _one_line_error(["cloud", "--store", "postgresql://127.0.0.1:5432/ft_no_such_db", "--duration", "1"],
                    "cannot open the store 'postgresql://127.0.0.1:5432/ft_no_such_db'")  # fmt: skip


def test_bad_settings_fail_at_start_with_one_line(tmp_path):
    cfg = tmp_path / "cloud.toml"
    cfg.write_text('[cloud]\nstore = "c.db"\nlisten_port = 80\n')
    _one_line_error(["cloud", "--config", str(cfg)], "listen_port: unknown key")
    cfg.write_text("[cloud]\ntoken_ttl_s = -5\n")
    _one_line_error(["cloud", "--config", str(cfg)], "token_ttl_s")
    _one_line_error(["cloud", "--listen", "nowhere", "--store", str(tmp_path / "c.db")], "HOST:PORT")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _broker_args() -> list[str]:
    if os.environ.get("CI"):
        return ["--broker", "127.0.0.1:1883"]  # the machine's Mosquitto (.ci/run starts it)
    try:
        socket.create_connection(("127.0.0.1", 1883), timeout=0.5).close()
        return ["--broker", "127.0.0.1:1883"]
    except OSError:
        return ["--embedded-broker", "--broker", f"127.0.0.1:{_free_port()}"]


def _cloud(args: list[str]) -> tuple[subprocess.Popen, str]:
    """A ``flocktwin cloud`` process and its address, once it serves."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    p = subprocess.Popen([sys.executable, "-m", "flocktwin.cli", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, env=env)  # fmt: skip
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:
        line = p.stdout.readline()
        assert line or p.poll() is None, "the cloud exited before serving"
        m = re.search(r"dashboard at (http://[0-9.:]+)/", line)
        if m:
            return p, m.group(1)
    p.kill()
    raise AssertionError("the cloud did not serve within 60 s")


def _edge_records(farm: str) -> tuple:
    """Two hours of an edge's records whose NH3 is above 20 ppm from 00:30 to 01:30 (one
    NH3_ABOVE event)."""
    t, v = traces(2, nh3_peak=(0.5, 1.5))
    return records_from(farm, t, v)


@pytest.mark.services
def test_cloud_process_ingests_serves_and_survives_a_kill(tmp_path):
    """Ingest over MQTT and serve; then SIGKILL the service mid-ingest, restart it on the
    same store, and let the edge re-send: every record once, the edge's alert once."""
    farm = f"svc-{uuid.uuid4().hex[:8]}"  # a farm of its own on a shared broker
    broker = _broker_args()
    store = tmp_path / "c.db"
    args = ["cloud", *broker, "--store", str(store), "--listen", "127.0.0.1:0", "--admin-password", PW,
            "--duration", "90"]  # fmt: skip
    host, port = broker[broker.index("--broker") + 1].split(":")
    if "--embedded-broker" in broker:  # the restarted cloud must find the same broker: run it apart
        from flocktwin.cloud.broker import EmbeddedBroker

        emb = EmbeddedBroker(int(port), host)
        args = [a for a in args if a != "--embedded-broker"]
    else:
        emb = None
    recs = _edge_records(farm)
    acks = []
    c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"edge-{farm}")
    c.on_message = lambda *a: acks.append(a[-1].payload)
    c.connect(host, int(port))
    c.subscribe(ack_topic(farm), qos=1)
    c.loop_start()
    p, url = _cloud(args)
    try:
        time.sleep(0.5)  # the cloud subscribes on connect; it connected before it printed its address
        half = len(recs) // 2
        for r in recs[:half]:  # an edge's frames on flocktwin/<farm>/up, QoS 1
            c.publish(up_topic(farm), encode(r), qos=1)
        h = httpx.Client(base_url=url, timeout=10)
        assert h.get("/api/v1/farms").status_code == 401
        tok = h.post("/api/v1/token", data={"username": "admin", "password": PW}).json()["access_token"]
        auth = {"Authorization": f"Bearer {tok}"}
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end:
            farms = h.get("/api/v1/farms", headers=auth).json()
            st = h.get(
                f"/api/v1/farms/{farm}/history", headers=auth, params={"signals": "temp_1", "resolution_s": 3600}
            )
            if any(f["id"] == farm for f in farms) and st.status_code == 200 and len(st.json()["series"][0]["t"]) >= 1:
                break
            time.sleep(0.2)
        else:
            raise AssertionError(f"farm {farm} never showed up: {farms}")
        assert acks, "the cloud acknowledged nothing"
        assert h.get("/docs").status_code == 200 and "flocktwin" in h.get("/login").text
        # mid-ingest: the second half on its way, then SIGKILL
        for r in recs[half:]:
            c.publish(up_topic(farm), encode(r), qos=1)
        p.kill()
        p.communicate(timeout=30)
        p, url = _cloud(args)
        time.sleep(0.5)
        for r in recs:  # the edge re-sends what no ack covered (here: everything, the worst case)
            c.publish(up_topic(farm), encode(r), qos=1)
        h = httpx.Client(base_url=url, timeout=10)
        tok = h.post("/api/v1/token", data={"username": "admin", "password": PW}).json()["access_token"]
        auth = {"Authorization": f"Bearer {tok}"}
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end:
            st = h.get(
                f"/api/v1/farms/{farm}/history", headers=auth, params={"signals": "temp_1", "resolution_s": 3600}
            )
            if st.status_code == 200 and len(st.json()["series"][0]["t"]) == 2:
                break
            time.sleep(0.2)
        al = h.get("/api/v1/alerts", headers=auth, params={"farm": farm}).json()
        assert [a["code"] for a in al].count("NH3_ABOVE") == 1, al
    finally:
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=30)
        c.loop_stop()
        c.disconnect()
        if emb is not None:
            emb.kill()
    assert p.returncode == 0, out
    from flocktwin.cloud.store import CloudStore

    s = CloudStore(str(store))
    try:  # every record exactly once: the primary key would refuse a second copy, so count them all
        assert s.count(farm) == len(recs)
        ack = s.ack_for(farm)
        assert ack.sack == {} and sum(w + 1 for w in ack.watermarks.values()) == len(recs)
    finally:
        s.close()
