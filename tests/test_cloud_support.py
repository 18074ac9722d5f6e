"""Helpers of the cloud tests (no tests here): a service on a temporary store, the
PostgreSQL store under CI, and a simulated day of edge records.

The day's records are made by the edge's own record code (``edge.records.hour_records``:
hourly statistics, swinging-door histories, threshold events, snapshots) from 1-Hz
traces with known shape, plus an hourly twin snapshot as a twin-based edge sends it,
then encoded and decoded on the wire format and ingested through the service's store
(``CloudService.ingest``, the code path the MQTT ingester runs per record).

Signals: temperature 21.5 + 1.5 sin(2 pi h / 24) degC at six sensors (offsets 0..0.5 K);
RH 60 + 10 sin; CO2 1500 + 300 sin; NH3 8 ppm, with a rise to 26 ppm from 14:00 to 15:00
(an edge NH3_ABOVE and NH3_BELOW event); outdoor 5 degC.
"""

from __future__ import annotations

import functools
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from flocktwin.clock import SimClock
from flocktwin.edge.protocol import Snapshot, decode, encode
from flocktwin.edge.records import hour_records
from flocktwin.twin import layout as T

DAY0 = 1610236800.0  # 2021-01-10 00:00 UTC [s]
PG_BASE = os.environ.get("FLOCKTWIN_CLOUD_PG_URL", "postgresql://127.0.0.1:5432/test")
NAMES = (
    [f"temp_{i}" for i in range(1, 7)]
    + [f"rh_{i}" for i in range(1, 7)]
    + ["co2_1", "co2_2", "nh3_1", "nh3_2", "t_out", "rh_out"]
    + ["pos_fan_sidewall", "pos_fan_tunnel", "pos_inlet", "pos_heater", "pos_pad"]
)
FAST_HASH = {"argon2_memory_kib": 8192, "argon2_time_cost": 1}  # tests only: the default costs 64 MiB x 3


def pg_available() -> bool:
    if os.environ.get("CI"):
        return True  # under CI the real service is required: a failure to connect fails the test
    try:
        import psycopg

        psycopg.connect(PG_BASE, connect_timeout=2).close()
        return True
    except Exception:
        return False


def backends() -> list[str]:
    return ["sqlite", "postgresql"] if pg_available() else ["sqlite"]


@contextmanager
def store_url(kind: str, tmp_path) -> Iterator[str]:
    """A fresh store: a SQLite file, or a new schema of the PostgreSQL test database
    (dropped afterwards)."""
    if kind == "sqlite":
        yield str(tmp_path / "cloud.db")
        return
    import psycopg

    schema = f"ft_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(PG_BASE, autocommit=True, connect_timeout=5) as c:
        c.execute(f"CREATE SCHEMA {schema}")
    sep = "&" if "?" in PG_BASE else "?"
    try:
        yield f"{PG_BASE}{sep}options=-csearch_path%3D{schema}"
    finally:
        with psycopg.connect(PG_BASE, autocommit=True, connect_timeout=5) as c:
            c.execute(f"DROP SCHEMA {schema} CASCADE")


def make_service(url: str, clock=None, **settings):
    from flocktwin.cloud.service import CloudService
    from flocktwin.cloud.settings import CloudSettings

    # twin_sync off: the soft-sync scoring (tests/test_soft_sync_process.py) compiles the twin's
    # simulator, ~10 s on a cold numba cache, and nothing here reads its figures
    s = CloudSettings(store=url, listen="127.0.0.1:0", broker=None, **{**FAST_HASH, "twin_sync": False, **settings})
    svc = CloudService(s, clock or SimClock(DAY0))
    svc.open()
    return svc


def traces(hours: int = 24, nh3_peak: tuple[float, float] | None = (14.0, 15.0)) -> tuple[np.ndarray, np.ndarray]:
    """(t [s from DAY0], values [n, len(NAMES)]) at 1 Hz over ``hours``."""
    t = np.arange(1.0, hours * 3600.0 + 1.0)
    h = t / 3600.0
    s = np.sin(2 * np.pi * h / 24.0)
    cols = []
    for i in range(6):
        cols.append(21.5 + 1.5 * s + 0.1 * i)
    for i in range(6):
        cols.append(60.0 + 10.0 * s + 0.5 * i)
    cols += [1500.0 + 300.0 * s, 1520.0 + 300.0 * s]
    nh3 = 8.0 + 0.5 * s
    if nh3_peak is not None:
        nh3 = np.where((h >= nh3_peak[0]) & (h < nh3_peak[1]), 26.0, nh3)
    cols += [nh3, nh3 + 0.3, np.full_like(t, 5.0), np.full_like(t, 80.0)]
    cols += [np.full_like(t, 30.0), np.zeros_like(t), np.full_like(t, 25.0), 40.0 + 20.0 * s, np.zeros_like(t)]
    return t, np.column_stack(cols)


def twin_state(v_hour: np.ndarray, age_d: float) -> dict[str, float]:
    """An EKF-like twin state from the hour's last minute (the estimate follows the
    sensors' mean, 0.2 K warm, so its band is visible)."""
    m = v_hour[-60:].mean(axis=0)
    x = np.zeros(T.NX)
    x[T.X_TA] = m[:6].mean() + 0.2
    x[T.X_TW] = m[:6].mean() - 1.0
    x[T.X_CO2] = m[12:14].mean()
    x[T.X_NH3] = m[14:16].mean()
    x[T.X_W] = 11.0
    x[T.X_M] = 0.9
    x[T.X_MET] = x[T.X_UA] = x[T.X_VE] = 1.0
    x[T.X_GN] = 0.01
    x[T.X_GW] = 50.0
    out = {n: float(v) for n, v in zip(T.STATE_NAMES, x, strict=True)}
    out["age_days"] = age_d
    return out


@functools.lru_cache(maxsize=8)
def day_records(farm: str, hours: int = 24, age0_d: float = 21.0, twin: bool = True) -> tuple:
    """The records an edge sends over a simulated day, in sending order (wire-decoded);
    made once per process (the records are immutable)."""
    t, v = traces(hours)
    return records_from(farm, t, v, age0_d, twin)


def records_from(farm: str, t: np.ndarray, v: np.ndarray, age0_d: float = 21.0, twin: bool = False) -> tuple:
    """The records of 1-Hz traces ``v`` (columns NAMES) at plant times ``t`` (whole hours)."""
    state: dict = {}
    seqs: dict[str, int] = {}
    out = []

    def seq(stream: str) -> int:
        seqs[stream] = seqs.get(stream, -1) + 1
        return seqs[stream]

    for k in range(len(t) // 3600):
        sl = slice(k * 3600, (k + 1) * 3600)
        for stream, _prio, _kind, build in hour_records(farm, NAMES, t[sl], v[sl], DAY0, state):
            out.append(decode(encode(build(seq(stream)))))
        if twin:
            th = DAY0 + t[sl][-1]
            age = age0_d + (th - DAY0) / 86400.0
            snap = Snapshot(farm=farm, stream="twin", seq=seq("twin"), t=th, state=twin_state(v[sl], age))
            out.append(decode(encode(snap)))
    return tuple(out)


def feed(svc, records, batch: int = 200) -> int:
    """Ingest through the service's store in batches (one transaction each); the new ones."""
    records = list(records)
    return sum(svc.ingest_many(records[i : i + batch]) for i in range(0, len(records), batch))


def chromium() -> str | None:
    path = shutil.which("chromium")
    if path is None and os.environ.get("CI"):
        raise RuntimeError("CI needs Debian's chromium (.ci/run installs it)")
    return path
