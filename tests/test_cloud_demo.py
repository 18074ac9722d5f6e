"""``flocktwin demo`` as a newcomer runs it: an embedded broker, the cloud and edges on
accelerated testbed houses in one process; the admin gets a bearer token from
POST /api/v1/token (OAuth2 password flow) and GET /api/v1/farms lists the demo farm
with records arriving; without a token it is 401; a generated password is printed."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import httpx


def _start(*args: str) -> tuple[subprocess.Popen, list[str]]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    p = subprocess.Popen([sys.executable, "-m", "flocktwin.cli", "demo", "--listen", "127.0.0.1:0", *args],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)  # fmt: skip
    lines: list[str] = []
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:
        line = p.stdout.readline()
        if not line and p.poll() is not None:
            break
        lines.append(line)
        if "log in as 'admin'" in line:
            return p, lines
    p.kill()
    raise AssertionError("the demo did not come up: " + "".join(lines))


def _stop(p: subprocess.Popen) -> str:
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=40)
    return out


def test_demo_serves_a_live_fleet():
    # 3,600x: one simulated hour a second, so the first records come within seconds; one edge (not the
    # default three) to keep the suite's time: each house is a 1-Hz simulation competing for two cores
    p, lines = _start("--farms", "1", "--speed", "3600", "--duration", "90")
    try:
        text = "".join(lines)
        url = re.search(r"open (http://[0-9.:]+)/ ", text).group(1)
        pw = re.search(r"generated password: (\S+)", text).group(1)
        c = httpx.Client(base_url=url, timeout=10)
        assert c.get("/api/v1/farms").status_code == 401
        r = c.post("/api/v1/token", data={"username": "admin", "password": pw})
        assert r.status_code == 200 and r.json()["token_type"] == "bearer"
        auth = {"Authorization": f"Bearer {r.json()['access_token']}"}
        t_end = time.monotonic() + 60
        hist = {"signals": "temp_1", "resolution_s": 0}
        while time.monotonic() < t_end:
            farms = c.get("/api/v1/farms", headers=auth).json()
            # the histories go behind the live data (the edge's token bucket): they come last
            st = c.get("/api/v1/farms/farm-north/history", headers=auth, params=hist)
            live = len(farms) == 1 and all(f["link"] == "up" and f["t_air"] is not None for f in farms)
            if live and st.status_code == 200 and len(st.json()["series"][0]["t"]) >= 2:
                break
            time.sleep(0.3)
        else:
            raise AssertionError(f"no live fleet: {farms}")
        assert [f["id"] for f in farms] == ["farm-north"]
        # the testbed's house on placement day, under its curve controller: warm brooding air
        assert all(20.0 < f["t_air"] < 40.0 for f in farms), farms
    finally:
        out = _stop(p)
    assert p.returncode == 0, out
    assert "Traceback" not in out, out
    assert int(re.search(r"demo: (\d+) records stored", out).group(1)) > 0
