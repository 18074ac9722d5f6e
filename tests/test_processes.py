"""`flocktwin edge` and `flocktwin cloud` as real processes over a real Mosquitto:
kill -9 of the edge during a broker outage loses nothing; a restarted edge drains its
outbox and the cloud holds every record exactly once."""

import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from test_mqtt_sync import _broker, _free_port

pytestmark = [pytest.mark.services, pytest.mark.slow]


def _cli(*args, env=None):
    return subprocess.Popen(
        [sys.executable, "-m", "flocktwin.cli", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env
    )


def _committed(outbox):
    con = sqlite3.connect(outbox)
    try:
        return sum(n for (n,) in con.execute("SELECT next_seq FROM sequences"))
    except sqlite3.OperationalError:
        return 0
    finally:
        con.close()


def _pending(outbox):
    con = sqlite3.connect(outbox)
    try:
        return con.execute("SELECT COUNT(*) FROM records").fetchone()[0]
    finally:
        con.close()


def _edge(port, outbox, hours, speed):
    return _cli(
        "edge",
        "--farm",
        "farm-a",
        "--broker",
        f"127.0.0.1:{port}",
        "--outbox",
        str(outbox),
        "--hours",
        str(hours),
        "--speed",
        str(speed),
    )


def test_kill_9_edge_during_outage_loses_nothing(tmp_path):
    port = _free_port()
    broker = _broker(port, tmp_path)
    store = tmp_path / "cloud.db"
    outbox = tmp_path / "edge.db"
    cloud = _cli("cloud", "--broker", f"127.0.0.1:{port}", "--store", str(store), "--duration", "120")
    edge = _edge(port, outbox, 200, 2000)
    try:
        t0 = time.monotonic()
        while _committed(outbox) < 60 and time.monotonic() - t0 < 60:
            time.sleep(0.2)
        broker.kill()  # outage
        broker.wait()
        n0 = _committed(outbox)
        while _committed(outbox) < n0 + 60 and time.monotonic() - t0 < 90:
            time.sleep(0.2)
        os.kill(edge.pid, signal.SIGKILL)  # power cut at the edge, mid-outage
        edge.wait()
        before = _committed(outbox)
        assert _pending(outbox) > 0
        broker = _broker(port, tmp_path)
        edge = _edge(port, outbox, 1, 3600)
        edge.wait(timeout=90)
        t1 = time.monotonic()
        while _pending(outbox) and time.monotonic() - t1 < 30:
            time.sleep(0.2)
        total = _committed(outbox)
        assert total > before
        con = sqlite3.connect(store)
        stored = con.execute("SELECT COUNT(*) FROM records WHERE farm='farm-a'").fetchone()[0]
        distinct = con.execute("SELECT COUNT(*) FROM (SELECT DISTINCT stream, seq FROM records)").fetchone()[0]
        gaps = con.execute("SELECT stream, COUNT(*), MAX(seq) FROM records GROUP BY stream").fetchall()
        con.close()
        assert _pending(outbox) == 0
        assert stored == total == distinct  # every committed record, exactly once
        assert all(n == mx + 1 for _, n, mx in gaps)  # no holes in any stream
    finally:
        for p in (edge, cloud):
            if p.poll() is None:
                p.kill()
        broker.kill()
