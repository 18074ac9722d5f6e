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
from test_cloud_support import day_records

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


@pytest.mark.services
def test_cloud_process_ingests_and_serves(tmp_path):
    farm = f"svc-{uuid.uuid4().hex[:8]}"  # a farm of its own on a shared broker
    args = ["cloud", *_broker_args(), "--store", str(tmp_path / "c.db"), "--listen", "127.0.0.1:0",
            "--admin-password", PW, "--duration", "90"]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    p = subprocess.Popen([sys.executable, "-m", "flocktwin.cli", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, env=env)  # fmt: skip
    try:
        url = None
        t_end = time.monotonic() + 60
        while url is None and time.monotonic() < t_end:
            line = p.stdout.readline()
            assert line or p.poll() is None, "the cloud exited before serving"
            m = re.search(r"dashboard at (http://[0-9.:]+)/", line)
            url = m.group(1) if m else None
        assert url is not None
        host, port = args[args.index("--broker") + 1].split(":")
        # an edge's records as it publishes them: frames on flocktwin/<farm>/up, QoS 1
        recs = day_records(farm, hours=2, twin=False)
        acks = []
        c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"edge-{farm}")
        c.on_message = lambda *a: acks.append(a[-1].payload)
        c.connect(host, int(port))
        c.subscribe(ack_topic(farm), qos=1)
        c.loop_start()
        time.sleep(0.5)  # the cloud subscribes on connect; it connected before it printed its address
        for r in recs:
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
            if any(f["id"] == farm for f in farms) and st.status_code == 200 and len(st.json()["series"][0]["t"]) == 2:
                break
            time.sleep(0.2)
        else:
            raise AssertionError(f"farm {farm} never showed up with two hours: {farms}")
        assert acks, "the cloud acknowledged nothing"
        assert h.get("/docs").status_code == 200 and "flocktwin" in h.get("/login").text
        c.loop_stop()
        c.disconnect()
    finally:
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=30)
    assert p.returncode == 0, out
    n = int(re.search(r"cloud: (\d+) records stored", out).group(1))
    assert n >= len(recs)  # at least our farm's (the shared broker may carry others')
