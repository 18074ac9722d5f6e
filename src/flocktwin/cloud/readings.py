"""What the records say about a farm: the current state and history at a chosen resolution.

The edge sends, per hour, ``HourlyStats`` (mean, variance, min, max, p90 and sample count
of every signal), one swinging-door ``History`` per signal (archived points whose linear
interpolation stays within ``error_bound`` of every 1-Hz sample), a ``Snapshot`` of the
last minute's means, threshold events and, with a twin-based controller, a ``Snapshot``
of its twin (stream ``twin``). Nothing else is stored, so:

- history finer than an hour comes from the swinging-door points (resampled by linear
  interpolation; the bound is the door's ``error_bound``, exactly what the compression
  guarantees); ``resolution_s = 0`` returns the archived points themselves;
- history of an hour or coarser comes from the hourly statistics (exact aggregates of
  the 1-Hz samples: error bound 0; min and max are returned as the band);
- the current state is the latest snapshot, with a quality per sensor from its hour's
  sample count, its datasheet range and the age of the last contact.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.engine import Connection

from flocktwin.cloud import db
from flocktwin.config.design import HouseDesign
from flocktwin.edge.protocol import Kind

UNITS = (
    ("temp_", "°C"),
    ("rh_out", "%"),
    ("rh_", "%"),
    ("co2_", "ppm"),
    ("nh3_", "ppm"),
    ("t_out", "°C"),
    ("static_pressure", "Pa"),
    ("pos_heater", "kW"),
    ("pos_", "%"),
)
GAP_S = 960.0  # the door archives at least every 900 s; a longer gap is missing data [s]
MAX_POINTS = 20_000  # per series and request
MAX_SPAN_S = 120 * 86400.0
ABSOLUTE_T = 1e8  # history point times below this are the edge's plant clock, not the epoch [s]


class ReadingsError(ValueError):
    """A history request that cannot be answered as asked (422); the message says why."""


def unit_of(name: str) -> str:
    for prefix, unit in UNITS:
        if name.startswith(prefix):
            return unit
    return ""


def _num(v: Any) -> float | None:
    """A JSON number, or None for a missing or non-finite value."""
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def latest(conn: Connection, farm: str, stream: str) -> dict[str, Any] | None:
    """The body of the newest record of a stream (by time)."""
    row = conn.execute(
        sa.select(db.records.c.body)
        .where(db.records.c.farm == farm, db.records.c.stream == stream)
        .order_by(db.records.c.t.desc(), db.records.c.seq.desc())
        .limit(1)
    ).first()
    return None if row is None else json.loads(row.body)


def bodies(
    conn: Connection,
    farm: str,
    *,
    stream: str | None = None,
    kind: Kind | None = None,
    t0: float | None = None,
    t1: float | None = None,
    limit: int | None = None,
    newest_first: bool = False,
) -> list[dict[str, Any]]:
    """Record bodies of a farm, filtered, ordered by time."""
    r = db.records.c
    q = sa.select(r.body).where(r.farm == farm)
    if stream is not None:
        q = q.where(r.stream == stream)
    if kind is not None:
        q = q.where(r.kind == int(kind))
    if t0 is not None:
        q = q.where(r.t >= t0)
    if t1 is not None:
        q = q.where(r.t <= t1)
    q = q.order_by(r.t.desc() if newest_first else r.t, r.seq)
    if limit is not None:
        q = q.limit(limit)
    return [json.loads(b) for b in conn.execute(q).scalars()]


def last_record_t(conn: Connection, farm: str) -> float | None:
    return conn.execute(sa.select(sa.func.max(db.records.c.t)).where(db.records.c.farm == farm)).scalar()


# ----------------------------------------------------------------------------- current state
def datasheet_range(design: HouseDesign, name: str) -> tuple[float, float] | None:
    s = design.sensors
    for prefix, ds in (("temp_", s.temperature), ("rh_", s.humidity), ("co2_", s.co2), ("nh3_", s.nh3)):
        if name.startswith(prefix) and name != "rh_out":
            return ds.range_min, ds.range_max
    return None


def sensor_quality(
    name: str,
    value: float | None,
    n: int | None,
    span_s: float | None,
    design: HouseDesign,
    link_up: bool,
) -> tuple[str, str]:
    """(quality, reason): ``bad`` (no value, or outside the datasheet range), ``stale``
    (the link is down: the value is the last one heard), ``uncertain`` (under 90 % of the
    hour's samples), ``good``."""
    if value is None:
        return "bad", "no valid sample in the last minute"
    rng = datasheet_range(design, name)
    if rng is not None and not rng[0] <= value <= rng[1]:
        return "bad", f"outside the sensor's range {rng[0]:g}..{rng[1]:g}"
    if not link_up:
        return "stale", "the link is down: last value heard"
    if n is not None and span_s and span_s > 0 and n < 0.9 * span_s:
        return "uncertain", f"{n} of {span_s:.0f} samples in the last hour"
    return "good", ""


@dataclass(frozen=True)
class Raw:
    """The latest measurements: a snapshot and the statistics of its hour."""

    t: float | None
    values: dict[str, float | None]
    stats: dict[str, dict[str, Any]]
    stats_span_s: float | None
    stats_t: float | None


def raw_latest(conn: Connection, farm: str) -> Raw:
    snap = latest(conn, farm, "snapshot")
    st = latest(conn, farm, "stats")
    values: dict[str, float | None] = {}
    if snap is not None:
        values = {k: _num(v) for k, v in snap["state"].items()}
    stats = {} if st is None else st["signals"]
    span = None if st is None else float(st["t"]) - float(st["t_start"])
    if st is not None:  # actuator positions travel in the statistics only (hour means)
        for k, s in stats.items():
            values.setdefault(k, _num(s.get("mean")))
    return Raw(
        t=None if snap is None else float(snap["t"]),
        values=values,
        stats=stats,
        stats_span_s=span,
        stats_t=None if st is None else float(st["t"]),
    )


def group_mean(values: dict[str, float | None], prefix: str) -> float | None:
    vs = [v for k, v in values.items() if k.startswith(prefix) and k != "rh_out" and v is not None]
    return float(np.mean(vs)) if vs else None


# ----------------------------------------------------------------------------- history
@dataclass
class Series:
    signal: str
    unit: str
    source: str  # "history" (swinging door) or "stats" (hourly statistics)
    resolution_s: float
    error_bound: float
    t: list[float]
    v: list[float | None]
    lo: list[float | None] | None = None
    hi: list[float | None] | None = None

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "signal": self.signal,
            "unit": self.unit,
            "source": self.source,
            "resolution_s": self.resolution_s,
            "error_bound": self.error_bound,
            "t": self.t,
            "v": self.v,
        }
        if self.lo is not None:
            d["lo"], d["hi"] = self.lo, self.hi
        return d


def check_window(t0: float, t1: float, resolution_s: float) -> None:
    if not (math.isfinite(t0) and math.isfinite(t1)) or t1 <= t0:
        raise ReadingsError(f"the window must have end > start (got start={t0:g}, end={t1:g})")
    if t1 - t0 > MAX_SPAN_S:
        raise ReadingsError(f"the window spans {(t1 - t0) / 86400:.0f} days; at most {MAX_SPAN_S / 86400:.0f}")
    if resolution_s < 0 or not math.isfinite(resolution_s):
        raise ReadingsError("resolution_s must be >= 0 (0: the archived points)")
    if resolution_s > 0 and (t1 - t0) / resolution_s > MAX_POINTS:
        raise ReadingsError(
            f"{(t1 - t0) / resolution_s:.0f} points per series at resolution {resolution_s:g} s;"
            f" at most {MAX_POINTS}: choose a coarser resolution or a shorter window"
        )


def door_points(conn: Connection, farm: str, signal: str, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The archived swinging-door points of a signal around [t0, t1], sorted, unique in
    time, and the door's error bound (the largest of the records used)."""
    # an hour's record is stamped with its end and carries the last point before it
    recs = bodies(conn, farm, stream=f"hist/{signal}", t0=t0 - 2 * 3600.0, t1=t1 + 2 * 3600.0)
    ts: list[float] = []
    vs: list[float] = []
    bound = 0.0
    for r in recs:
        bound = max(bound, float(r["error_bound"]))
        pts = [float(x) for x in r["points_t"]]
        if pts and max(pts) < ABSOLUTE_T:
            # the edge archives plant-clock times (seconds from its start) and always the
            # hour's last sample, whose epoch time is the record's own
            off = float(r["t"]) - pts[-1]
            pts = [x + off for x in pts]
        ts.extend(pts)
        vs.extend(float(x) if x is not None else math.nan for x in r["points_v"])
    if not ts:
        return np.zeros(0), np.zeros(0), bound
    t = np.asarray(ts)
    v = np.asarray(vs)
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    return t[keep], v[keep], bound


def _door_series(
    conn: Connection, farm: str, signal: str, t0: float, t1: float, resolution_s: float, epoch: float | None
) -> Series:
    t, v, bound = door_points(conn, farm, signal, t0, t1)
    unit = unit_of(signal)
    if resolution_s == 0:
        m = (t >= t0) & (t <= t1)
        vals = [None if not math.isfinite(x) else float(x) for x in v[m]]
        return Series(signal, unit, "history", 0.0, bound, [float(x) for x in t[m]], vals)
    base = t0 if epoch is None else epoch + math.ceil((t0 - epoch) / resolution_s) * resolution_s
    grid = np.arange(base, t1 + 1e-9, resolution_s)
    out: list[float | None] = [None] * grid.size
    if t.size >= 2:
        vi = np.interp(grid, t, v)
        j = np.searchsorted(t, grid, side="right")  # t[j-1] <= grid < t[j]
        inside = (j > 0) & (j < t.size)
        ok = np.zeros(grid.size, bool)
        jj = np.clip(j, 1, t.size - 1)
        ok[inside] = (t[jj[inside]] - t[jj[inside] - 1]) <= GAP_S
        exact = np.isin(grid, t)
        ok |= exact
        for i in np.nonzero(ok & np.isfinite(vi))[0]:
            out[i] = float(vi[i])
    elif t.size == 1:
        for i in np.nonzero(np.isclose(grid, t[0]))[0]:
            out[i] = float(v[0])
    return Series(signal, unit, "history", float(resolution_s), bound, [float(x) for x in grid], out)


def _stats_series(conn: Connection, farm: str, signal: str, t0: float, t1: float, resolution_s: float) -> Series:
    recs = bodies(conn, farm, stream="stats", t0=t0, t1=t1 + 3600.0)
    hours = []
    for r in recs:
        s = r["signals"].get(signal)
        if s is None:
            continue
        end = float(r["t"])
        if end < t0 or end > t1 + 1e-6:
            continue
        hours.append((end, _num(s["mean"]), _num(s["min"]), _num(s["max"]), int(s["n"])))
    unit = unit_of(signal)
    series = Series(signal, unit, "stats", float(resolution_s), 0.0, [], [], [], [])
    if not hours:
        return series
    k = max(round(resolution_s / 3600.0), 1)
    for i in range(0, len(hours), k):
        chunk = hours[i : i + k]
        good = [h for h in chunk if h[1] is not None and h[4] > 0]
        series.t.append(chunk[-1][0])
        if not good:
            series.v.append(None)
            series.lo.append(None)  # type: ignore[union-attr]
            series.hi.append(None)  # type: ignore[union-attr]
            continue
        n = sum(h[4] for h in good)
        series.v.append(sum(h[1] * h[4] for h in good) / n)  # type: ignore[operator]
        series.lo.append(min(h[2] for h in good if h[2] is not None))  # type: ignore[union-attr,type-var]
        series.hi.append(max(h[3] for h in good if h[3] is not None))  # type: ignore[union-attr,type-var]
    return series


def history(
    conn: Connection,
    farm: str,
    signals: Sequence[str],
    t0: float,
    t1: float,
    resolution_s: float,
    epoch: float | None = None,
) -> list[Series]:
    """One series per signal over [t0, t1] (records' clock) at ``resolution_s``: 0 for
    the archived points, under 3600 s from the swinging-door histories, 3600 s or more
    from the hourly statistics (whole hours). ``epoch`` aligns the grid. [s]"""
    check_window(t0, t1, resolution_s)
    out = []
    for s in signals:
        if resolution_s >= 3600.0:
            out.append(_stats_series(conn, farm, s, t0, t1, resolution_s))
        else:
            out.append(_door_series(conn, farm, s, t0, t1, resolution_s, epoch))
    return out


def signal_names(conn: Connection, farm: str) -> list[str]:
    """The signals the farm's edge sends (from its history streams)."""
    streams = conn.execute(
        sa.select(db.watermarks.c.stream).where(db.watermarks.c.farm == farm, db.watermarks.c.stream.like("hist/%"))
    ).scalars()
    return sorted(s.removeprefix("hist/") for s in streams)


def hourly(conn: Connection, farm: str, t0: float | None = None, t1: float | None = None) -> list[dict[str, Any]]:
    """The hourly statistics records of a farm, oldest first."""
    return bodies(conn, farm, stream="stats", t0=t0, t1=t1)


def means(stats: Iterable[dict[str, Any]], prefix: str) -> list[float | None]:
    """Per hourly-statistics record, the mean over a sensor group's hourly means."""
    out = []
    for r in stats:
        vs = [
            _num(s["mean"])
            for k, s in r["signals"].items()
            if k.startswith(prefix) and k != "rh_out" and _num(s["mean"]) is not None
        ]
        out.append(float(np.mean(vs)) if vs else None)  # type: ignore[arg-type]
    return out
