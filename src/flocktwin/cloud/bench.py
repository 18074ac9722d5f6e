"""Cloud benchmarks: ingest throughput into the store, and the API's and dashboard's
latency while it ingests.

The records are the edge's own (``edge.records.hour_records``) from synthetic 1-Hz traces
(a diurnal sine per sensor, no testbed): per farm and hour, the hourly statistics, one
swinging-door history per signal, a snapshot and any threshold events, as an edge sends
them. ``ingest`` writes them through ``CloudService.ingest_many`` (the store, one
transaction per batch, then what each new record changes: farm contact, alerts, rules)
from one thread per farm group, while another thread reads the API and the farm page.
"""

from __future__ import annotations

import statistics
import threading
import time
from typing import Any

import numpy as np

from flocktwin.edge.protocol import Envelope, decode, encode
from flocktwin.edge.records import hour_records

SIGNALS = (
    [f"temp_{i}" for i in range(1, 7)]
    + [f"rh_{i}" for i in range(1, 7)]
    + ["co2_1", "co2_2", "nh3_1", "nh3_2", "t_out", "rh_out"]
    + ["pos_fan_sidewall", "pos_fan_tunnel", "pos_inlet", "pos_heater", "pos_pad"]
)
BASE = (21.5,) * 6 + (60.0,) * 6 + (1500.0, 1520.0, 8.0, 8.3, 5.0, 80.0, 30.0, 0.0, 25.0, 40.0, 0.0)
AMP = (1.5,) * 6 + (10.0,) * 6 + (300.0, 300.0, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 20.0, 0.0)


def farm_hours(farm: str, hours: int, epoch: float, seed: int = 0) -> list[Envelope]:
    """An edge's records over ``hours`` (wire-decoded, in sending order)."""
    rng = np.random.default_rng(seed)
    state: dict = {}
    seqs: dict[str, int] = {}
    out: list[Envelope] = []
    base, amp = np.array(BASE), np.array(AMP)
    for k in range(hours):
        t = np.arange(k * 3600.0 + 1.0, (k + 1) * 3600.0 + 1.0)
        s = np.sin(2 * np.pi * t / 86400.0)[:, None]
        v = base + amp * s + rng.normal(0.0, 0.02, (t.size, base.size)) * (amp > 0)
        for stream, _p, _k, build in hour_records(farm, SIGNALS, t, v, epoch, state):
            seqs[stream] = seqs.get(stream, -1) + 1
            out.append(decode(encode(build(seqs[stream]))))  # type: ignore[arg-type]
    return out


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def ingest(svc: Any, farms: int, hours: int, batch: int, epoch: float, threads: int = 2) -> dict[str, Any]:
    """Ingest ``farms`` x ``hours`` of records into a started service (HTTP listening), with
    a reader measuring GET /api/v1/farms/{farm}/state and the farm page meanwhile."""
    import httpx

    # one farm's records, made once (the door compression is the slow part), re-addressed to each
    template = farm_hours("bench-0000", hours, epoch)
    recs = {f"bench-{i:04d}": [r.model_copy(update={"farm": f"bench-{i:04d}"}) for r in template] for i in range(farms)}
    n = sum(len(r) for r in recs.values())
    names = sorted(recs)
    groups = [names[i::threads] for i in range(threads)]
    admin_pw = "bench-admin-pw"
    svc.ensure_admin(admin_pw)
    done, ready = threading.Event(), threading.Event()
    lat: dict[str, list[float]] = {"api_state": [], "page_farm": []}
    errors: list[str] = []

    def write(group: list[str]) -> None:
        # interleaved by hour across the group's farms, as concurrent edges arrive
        per = {f: recs[f] for f in group}
        pos = dict.fromkeys(group, 0)
        while any(pos[f] < len(per[f]) for f in group):
            for f in group:
                chunk = per[f][pos[f] : pos[f] + batch]
                pos[f] += len(chunk)
                if chunk:
                    svc.ingest_many(chunk)

    def read() -> None:
        from flocktwin.cloud.api.routes import login

        tok, _ = login(svc, "admin", admin_pw, "bench")
        c = httpx.Client(base_url=svc.url, timeout=30, headers={"Authorization": f"Bearer {tok}"})
        page = httpx.Client(base_url=svc.url, timeout=30)
        page.post("/login", data={"username": "admin", "password": admin_pw})
        ready.set()
        k = 0
        while not done.is_set():
            farm = names[k % len(names)]
            k += 1
            for key, cl, path in (
                ("api_state", c, f"/api/v1/farms/{farm}/state"),
                ("page_farm", page, f"/farms/{farm}"),
            ):
                t0 = time.perf_counter()
                r = cl.get(path)
                dt = time.perf_counter() - t0
                if r.status_code == 200:
                    lat[key].append(dt * 1000.0)
                elif r.status_code != 404:  # a farm not heard yet
                    errors.append(f"{path}: {r.status_code}")

    reader = threading.Thread(target=read, daemon=True)
    writers = [threading.Thread(target=write, args=(g,), daemon=True) for g in groups if g]
    reader.start()
    ready.wait(60)
    t0 = time.perf_counter()
    for w in writers:
        w.start()
    for w in writers:
        w.join()
    wall = time.perf_counter() - t0
    done.set()
    reader.join(60)
    return {
        "store": "postgresql" if svc.settings.store.startswith("postgres") else "sqlite",
        "farms": farms,
        "hours": hours,
        "records": n,
        "batch": batch,
        "writer_threads": len(writers),
        "seconds": wall,
        "records_per_s": n / wall,
        "api_state_ms_p50": _pct(lat["api_state"], 50),
        "api_state_ms_p95": _pct(lat["api_state"], 95),
        "page_farm_ms_p50": _pct(lat["page_farm"], 50),
        "page_farm_ms_p95": _pct(lat["page_farm"], 95),
        "requests": len(lat["api_state"]) + len(lat["page_farm"]),
        "request_errors": errors[:5],
        "mean_records_per_farm_hour": statistics.mean(len(r) for r in recs.values()) / hours,
    }
