"""The cloud's alert rules, with deduplication and hysteresis.

Rules on the measurements (limits from the farm's blueprint, ``design.welfare``):

- ``NH3_HIGH`` (critical): the house's NH3 (the mean over its sensors) above the limit
  (20 ppm) for more than 15 min; cleared below limit - 2 ppm for 15 min;
- ``CO2_HIGH`` (critical): CO2 above the limit (3,000 ppm), one minute's mean; cleared
  below limit - 200 ppm for 15 min;
- ``RH_HIGH`` (major): RH above the limit (90 %), one minute's mean; cleared below
  limit - 5 % for 15 min;
- ``SENSOR_FAULT`` (major, per sensor): no valid sample in an hour, or an hour's mean
  outside the datasheet range, or the edge's ``FIELD_SENSOR_FAULT``; cleared by a good
  hour (or ``FIELD_SENSOR_RESTORED``);
- ``LINK_DOWN`` (major): no record for more than ``link_alert_after_h`` hours on the
  cloud's clock; cleared by the next record;
- ``FELT_T_OUT_OF_BAND`` (major): an hour whose felt temperature (the house's mean air
  temperature less the wind chill of the hour's mean tunnel air speed, ``standards.
  wind_chill``) lies outside the welfare band for the flock's age; cleared by an hour
  0.5 K inside the band;
- ``MORTALITY_SPIKE`` (major): a day's dead and culled birds on the daily sheet above
  both 0.1 % of the birds alive and three times the median of the seven days before;
- the anomaly detectors (``anomaly.py``): ``NH3_RISE`` (major), ``ACTIVITY_DROP`` (minor)
  and ``MORTALITY_ANOMALY`` (major), against the flock's own recent baseline;
- maintenance (``maintenance.py``): ``SENSOR_DRIFT`` (minor, per sensor) and
  ``FAN_DERATE`` (major), cleared by nothing but an acknowledgement and repair
  (``GET /farms/{farm}/maintenance`` lists them).

(A cloud override the edge refused is the edge's ``OVERRIDE_REJECTED`` event: see
``alerts.py``.) The measurement rules run when an hour's last record (its snapshot)
arrives, on the swinging-door histories of that hour and the ``hold`` before it, rebuilt
on a 1-min grid (within the door's bound of every 1-Hz sample, half a sensor's accuracy).
Deduplication: one active alert per rule and farm (``dedup_key``); a new one only after the
last cleared. Each alert is keyed on its rule and raise time (``source_key``), so
evaluating the same hours again (a replay, a restart) raises nothing twice. The raise and
clear times are the records' own (the moment the condition held), not the arrival's.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.engine import Connection

from flocktwin.cloud import db, readings
from flocktwin.cloud.alerts import insert_alert
from flocktwin.config.design import HouseDesign

GRID_S = 60.0
CLEAR_HOLD_S = 900.0


@dataclass(frozen=True)
class ThresholdRule:
    code: str
    prefix: str  # the sensor group (their mean is the house's value)
    limit_key: str  # the welfare field of the blueprint
    hold_s: float  # above the limit this long before raising [s]
    margin: float  # cleared below limit - margin for CLEAR_HOLD_S [signal units]
    severity: str
    what: str
    unit: str

    def limit(self, design: HouseDesign) -> float:
        return float(getattr(design.welfare, self.limit_key))


THRESHOLDS = (
    ThresholdRule("NH3_HIGH", "nh3_", "nh3_max_ppm", 900.0, 2.0, "critical", "NH3", "ppm"),
    ThresholdRule("CO2_HIGH", "co2_", "co2_max_ppm", 0.0, 200.0, "critical", "CO2", "ppm"),
    ThresholdRule("RH_HIGH", "rh_", "rh_max_pct", 0.0, 5.0, "major", "RH", "%"),
)


def active(conn: Connection, farm: str, dedup_key: str) -> dict[str, Any] | None:
    a = db.alerts.c
    r = conn.execute(
        sa.select(db.alerts).where(a.farm_id == farm, a.dedup_key == dedup_key, a.cleared_at.is_(None)).limit(1)
    ).first()
    return None if r is None else dict(r._mapping)


def raise_alert(
    conn: Connection,
    farm: str,
    code: str,
    dedup_key: str,
    severity: str,
    title: str,
    t: float,
    detail: dict[str, Any],
    source: str = "cloud",
) -> int | None:
    """A new alert unless one is active for ``dedup_key``; its id, or None."""
    if active(conn, farm, dedup_key) is not None:
        return None
    return insert_alert(conn, farm, code, severity, title, t, detail, source, f"rule:{dedup_key}@{t:.0f}", dedup_key)


def clear_alert(conn: Connection, farm: str, dedup_key: str, t: float) -> bool:
    a = db.alerts.c
    res = conn.execute(
        sa.update(db.alerts)
        .where(a.farm_id == farm, a.dedup_key == dedup_key, a.cleared_at.is_(None), a.raised_at <= t)
        .values(cleared_at=t)
    )
    return res.rowcount > 0


def group_trace(conn: Connection, farm: str, prefix: str, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    """The mean over a sensor group's door-rebuilt traces on a 1-min grid over [t0, t1]
    (NaN where no sensor has data)."""
    names = [n for n in readings.signal_names(conn, farm) if n.startswith(prefix) and n != "rh_out"]
    grid = np.arange(math.ceil(t0 / GRID_S) * GRID_S, t1 + 1e-9, GRID_S)
    if not names or grid.size == 0:
        return grid, np.full(grid.size, np.nan)
    cols = []
    for s in readings.history(conn, farm, names, grid[0], max(grid[-1], grid[0] + GRID_S), GRID_S, epoch=0.0):
        v = np.array([np.nan if x is None else x for x in s.v], dtype=float)[: grid.size]
        cols.append(np.pad(v, (0, grid.size - v.size), constant_values=np.nan))
    m = np.vstack(cols)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN minute is NaN, as meant
        mean = np.nanmean(m, axis=0)
    return grid, mean


def _first_run(t: np.ndarray, cond: np.ndarray, hold_s: float, after: float) -> float | None:
    """The first time after ``after`` at which ``cond`` has held for ``hold_s`` (runs
    on the 1-min grid; a sample counts for the minute it ends)."""
    start = None
    for ti, c in zip(t, cond, strict=True):
        if c:
            if start is None:
                start = ti - GRID_S if hold_s > 0 else ti
            if ti - start >= hold_s and ti > after:
                return float(ti)
        else:
            start = None
    return None


def alert_at(conn: Connection, farm: str, dedup_key: str, t: float) -> dict[str, Any] | None:
    """The rule's alert active at time ``t`` (raised at or before it, not cleared by it)."""
    a = db.alerts.c
    r = conn.execute(
        sa.select(db.alerts)
        .where(a.farm_id == farm, a.dedup_key == dedup_key, a.raised_at <= t)
        .where(sa.or_(a.cleared_at.is_(None), a.cleared_at > t))
        .order_by(a.raised_at.desc())
        .limit(1)
    ).first()
    return None if r is None else dict(r._mapping)


def evaluate_hour(conn: Connection, farm: str, design: HouseDesign, t_end: float, span_s: float = 3600.0) -> list[int]:
    """Run the threshold rules over the hour ending at ``t_end`` (records' clock) and the
    hold before it; the ids of the alerts raised. The alerts already stored are the
    rule's state: an alert active at the hour's start continues (no second one), one
    cleared already stays as it was, so evaluating an hour again changes nothing."""
    new = []
    hour = readings.bodies(conn, farm, stream="stats", t0=t_end - 1.0, t1=t_end + 1.0, limit=1)
    for rule in THRESHOLDS:
        lim = rule.limit(design)
        if hour and alert_at(conn, farm, rule.code, t_end - span_s) is None and active(conn, farm, rule.code) is None:
            # the cheap common case: nothing active and no sensor's hourly max above the limit
            mx = [s.get("max") for k, s in hour[0]["signals"].items() if k.startswith(rule.prefix) and k != "rh_out"]
            if all(m is None or not m > lim for m in mx):
                continue
        look = max(rule.hold_s, CLEAR_HOLD_S) + GRID_S
        t, v = group_trace(conn, farm, rule.prefix, t_end - span_s - look, t_end)
        if t.size == 0:
            continue
        key = rule.code
        after = t_end - span_s
        cur = alert_at(conn, farm, key, after)
        for _ in range(1000):  # bounded: each pass moves ``after`` forward
            if cur is None:
                tr = _first_run(t, np.nan_to_num(v, nan=-np.inf) > lim, rule.hold_s, after)
                if tr is None:
                    break
                peak = float(np.nanmax(np.where(t >= tr - rule.hold_s, v, np.nan)))
                title = f"{rule.what} above {lim:g} {rule.unit}" + (
                    f" for more than {rule.hold_s / 60:.0f} min" if rule.hold_s else ""
                )
                aid = raise_alert(conn, farm, rule.code, key, rule.severity, title, tr,
                                  {"limit": lim, "peak": peak, "hold_s": rule.hold_s})  # fmt: skip
                if aid is not None:
                    new.append(aid)
                cur, after = alert_at(conn, farm, key, tr), tr
                if cur is None:
                    break
            if cur["cleared_at"] is not None:  # its end is known already
                cur, after = None, float(cur["cleared_at"])
                continue
            tc = _first_run(t, np.nan_to_num(v, nan=np.inf) < lim - rule.margin, CLEAR_HOLD_S, after)
            if tc is None:
                break
            clear_alert(conn, farm, key, tc)
            cur, after = None, tc
    return new + analytics_hour(conn, farm, design, t_end)


def sensor_faults(conn: Connection, farm: str, design: HouseDesign, stats: dict[str, Any]) -> list[int]:
    """SENSOR_FAULT per sensor from one hour's statistics (no valid sample, or the mean
    outside the datasheet range); a good hour clears it."""
    new = []
    t = float(stats["t"])
    a = db.alerts.c
    faulty = set(
        conn.execute(
            sa.select(a.dedup_key).where(a.farm_id == farm, a.code == "SENSOR_FAULT", a.cleared_at.is_(None))
        ).scalars()
    )
    for name, s in stats["signals"].items():
        rng = readings.datasheet_range(design, name)
        if rng is None:  # actuator positions, outdoor air from the weather station, pressure
            continue
        mean = s.get("mean")
        n = int(s.get("n", 0))
        reason = None
        if n == 0 or mean is None or not math.isfinite(float(mean)):
            reason = "no valid sample in the hour"
        elif not rng[0] <= float(mean) <= rng[1]:
            reason = f"hour mean {float(mean):g} outside the sensor's range {rng[0]:g}..{rng[1]:g}"
        key = f"SENSOR_FAULT:{name}"
        if reason is not None:
            aid = raise_alert(conn, farm, "SENSOR_FAULT", key, "major", f"sensor {name}: {reason}", t,
                              {"sensor": name, "reason": reason})  # fmt: skip
            if aid is not None:
                new.append(aid)
        elif key in faulty:
            clear_alert(conn, farm, key, t)
    return new


def edge_sensor_event(conn: Connection, farm: str, ev: dict[str, Any]) -> int | None:
    """The edge's FIELD_SENSOR_FAULT / FIELD_SENSOR_RESTORED events (a plant's own
    health report) raise and clear SENSOR_FAULT for the sensor they name."""
    code = ev.get("code")
    detail = ev.get("detail") or {}
    name = str(detail.get("signal") or detail.get("sensor") or detail.get("name") or "plant")
    key = f"SENSOR_FAULT:{name}"
    if code == "FIELD_SENSOR_FAULT":
        return raise_alert(conn, farm, "SENSOR_FAULT", key, "major", f"sensor {name}: fault reported by the edge",
                           float(ev["t"]), detail, source="edge")  # fmt: skip
    if code == "FIELD_SENSOR_RESTORED":
        clear_alert(conn, farm, key, float(ev["t"]))
    return None


def link_down(conn: Connection, now: float, after_s: float) -> list[int]:
    """LINK_DOWN for every farm not heard from for ``after_s`` on the cloud's clock (raised
    at the moment it became true: last contact + after_s)."""
    new = []
    f = db.farms.c
    rows = conn.execute(
        sa.select(f.id, f.last_contact).where(f.last_contact.is_not(None), f.last_contact < now - after_s)
    )
    for farm, last in rows:
        aid = raise_alert(conn, farm, "LINK_DOWN", "LINK_DOWN", "major",
                          f"no record from the edge for more than {after_s / 3600:g} h", float(last) + after_s,
                          {"last_contact": float(last), "after_s": after_s})  # fmt: skip
        if aid is not None:
            new.append(aid)
    return new


def link_up(conn: Connection, farm: str, now: float) -> None:
    clear_alert(conn, farm, "LINK_DOWN", now)


FELT_MARGIN_K = 0.5
SPIKE_FRACTION = 0.001  # of the birds alive [-]
SPIKE_FACTOR = 3.0  # times the median of the previous days [-]


def felt_temperature(design: HouseDesign, signals: dict[str, Any], age_d: float) -> float | None:
    """The hour's felt temperature: mean air temperature less the wind chill at the mean
    tunnel air speed (fan capacity share x 80 % of free-air flow, over the cross-section). [°C]"""
    from flocktwin.standards import wind_chill

    ts = [float(s["mean"]) for k, s in signals.items() if k.startswith("temp_") and s.get("mean") is not None
          and math.isfinite(float(s["mean"]))]  # fmt: skip
    if not ts:
        return None
    tu = signals.get("pos_fan_tunnel", {}).get("mean")
    share = 0.0 if tu is None or not math.isfinite(float(tu)) else max(float(tu), 0.0) / 100.0
    fans = design.equipment.tunnel_fans
    v = share * fans.count * 0.8 * fans.free_air_flow_m3_s / design.geometry.tunnel_cross_section_m2
    return float(np.mean(ts)) - float(wind_chill(age_d, v))


def felt_band(
    conn: Connection, farm: str, design: HouseDesign, stats: dict[str, Any], age_d: float | None
) -> int | None:
    """FELT_T_OUT_OF_BAND from one hour's statistics (see the module docstring)."""
    from flocktwin.standards import welfare_band

    if age_d is None:
        return None
    felt = felt_temperature(design, stats["signals"], age_d)
    if felt is None:
        return None
    lo, hi = welfare_band(design.welfare, age_d)
    t = float(stats["t"])
    if not lo <= felt <= hi:
        side = "below" if felt < lo else "above"
        return raise_alert(conn, farm, "FELT_T_OUT_OF_BAND", "FELT_T_OUT_OF_BAND", "major",
                           f"felt temperature {felt:.1f} °C {side} the welfare band {lo:.1f}..{hi:.1f} °C for day"
                           f" {age_d:.0f}", t, {"felt_c": felt, "band_c": [lo, hi], "age_d": age_d})  # fmt: skip
    if lo + FELT_MARGIN_K <= felt <= hi - FELT_MARGIN_K:
        clear_alert(conn, farm, "FELT_T_OUT_OF_BAND", t)
    return None


def mortality_spike(
    conn: Connection, farm: str, flock: dict[str, Any], days: list[dict[str, Any]], day: int
) -> int | None:
    """MORTALITY_SPIKE for a day of the daily sheet (see the module docstring); raised at
    the end of that day on the records' clock."""
    by = {int(d["day"]): int(d["mortality"]) + int(d["culls"]) for d in days}
    if day not in by:
        return None
    alive = int(flock["birds_placed"]) - sum(v for k, v in by.items() if k < day)
    before = [by.get(k, 0) for k in range(max(day - 7, 0), day)]
    base = float(np.median(before)) if before else 0.0
    dead = by[day]
    anomaly_ids = mortality_anomaly(conn, farm, flock, days)
    if dead > SPIKE_FRACTION * alive and dead > SPIKE_FACTOR * base:
        return raise_alert(conn, farm, "MORTALITY_SPIKE", f"MORTALITY_SPIKE:{flock['id']}:{day}", "major",
                           f"mortality spike on day {day}: {dead} birds ({100 * dead / max(alive, 1):.2f} %),"
                           f" the week before's median {base:g}", float(flock["placed_at"]) + 86400.0 * (day + 1),
                           {"day": day, "dead": dead, "median_before": base, "alive": alive})  # fmt: skip
    return anomaly_ids[0] if anomaly_ids else None


# ----------------------------------------------------------------------------- analytics
MAINTENANCE_CODES = ("SENSOR_DRIFT", "FAN_DERATE")
MAINTENANCE_HOURS = 31  # the drift and fan findings judge the newest hours: 24-h reference + 6-h window + 1 [h]
ANALYTICS_HOURS = 144  # history the hourly analytics read: the 54-h reference after an alarm of up to 48 h [h]


def mortality_anomaly(conn: Connection, farm: str, flock: dict[str, Any], days: list[dict[str, Any]]) -> list[int]:
    """MORTALITY_ANOMALY over the flock's daily sheet (``anomaly.mortality_anomalies``)."""
    from flocktwin.cloud.anomaly import DAY_S, mortality_anomalies

    new = []
    for f in mortality_anomalies(days, int(flock["birds_placed"])):
        what = "one day's" if f.how == "day" else "a sustained"
        aid = raise_alert(conn, farm, "MORTALITY_ANOMALY", f"MORTALITY_ANOMALY:{flock['id']}:{f.day}", "major",
                          f"mortality on day {f.day}: {f.dead} birds against a baseline of {f.baseline:g}"
                          f" ({what} rise, z {f.z:.1f})", float(flock["placed_at"]) + DAY_S * (f.day + 1),
                          {"day": f.day, "dead": f.dead, "baseline": f.baseline, "z": f.z, "how": f.how})  # fmt: skip
        if aid is not None:
            new.append(aid)
    return new


def analytics_hour(conn: Connection, farm: str, design: HouseDesign, t_end: float) -> list[int]:
    """The hourly analytics over the ``ANALYTICS_HOURS`` before ``t_end``: the anomaly
    detectors' alerts and the maintenance findings (sensor drift, fan derate) as alerts.
    Keyed on their raise times, so evaluating again raises nothing twice."""
    from flocktwin.cloud.anomaly import AnomalyDetector
    from flocktwin.cloud.maintenance import fan_derate, sensor_drift

    stats = readings.bodies(conn, farm, stream="stats", t0=t_end - 3600.0 * ANALYTICS_HOURS, t1=t_end + 1.0)
    stats = sorted(stats, key=lambda r: float(r["t"]))
    if len(stats) < 30:
        return []
    new = climate_alerts(conn, farm, AnomalyDetector(design), stats)
    recent = stats[-MAINTENANCE_HOURS:]  # the findings need their reference and hold, no more
    for prefix in ("temp_", "rh_"):
        for f in sensor_drift(recent, prefix):
            aid = raise_alert(conn, farm, "SENSOR_DRIFT", f"SENSOR_DRIFT:{f.sensor}", "minor",
                              f"sensor {f.sensor} drifting {f.rate_per_h:+.3f}/h (offset {f.offset:+.2f} now):"
                              " calibration due", f.t_detect,
                              {"sensor": f.sensor, "rate_per_h": f.rate_per_h, "offset": f.offset,
                               "threshold": f.threshold, "calibration_due_t": f.calibration_due_t})  # fmt: skip
            if aid is not None:
                new.append(aid)
    twin = readings.bodies(conn, farm, stream="twin", t0=t_end - 3600.0 * ANALYTICS_HOURS, t1=t_end + 1.0)
    fd = fan_derate(recent, design, twin)
    if fd is not None:
        aid = raise_alert(conn, farm, "FAN_DERATE", "FAN_DERATE", "major",
                          f"fans delivering {100 * fd.derate:.0f} % less than before against the datasheet",
                          fd.t_detect, {"derate": fd.derate, "theta_before": fd.theta_before,
                                        "theta_now": fd.theta_now, "twin_theta_vent": fd.twin_theta_vent})  # fmt: skip
        if aid is not None:
            new.append(aid)
    return new


def climate_alerts(conn: Connection, farm: str, det: Any, stats: list[dict[str, Any]]) -> list[int]:
    """Alerts of the climate detectors (``det``: an ``anomaly.AnomalyDetector``) over
    ``stats`` (a farm's hourly records, oldest first), run once an hour: an episode raised
    in the last hour raises its alert (one active per code and farm); the alert clears once
    no episode is on at the last hour. The ids of the alerts raised."""
    from flocktwin.cloud.anomaly import TITLES

    if not stats:
        return []
    t_end = float(stats[-1]["t"])
    new = []
    for code, eps in det.climate(stats).items():
        sev, title = TITLES[code]
        for ep in eps:
            if ep.t_raise >= t_end - 3600.0 + 1.0:
                detail = {"onset": ep.t_onset, "peak_z": ep.peak_z, "change": ep.change, "detector": "cusum"}
                aid = raise_alert(conn, farm, code, code, sev, title, ep.t_raise, detail)
                if aid is not None:
                    new.append(aid)
        if active(conn, farm, code) is not None and not any(ep.t_clear is None for ep in eps):
            ends = [ep.t_clear for ep in eps if ep.t_clear is not None]
            clear_alert(conn, farm, code, max(ends) if ends else t_end)
    return new
