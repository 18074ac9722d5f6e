"""Read models shared by the API and the dashboard: the fleet, a farm's current state,
a flock's figures. Plain dicts of JSON values (non-finite numbers become None)."""

from __future__ import annotations

import math
from typing import Any

from sqlalchemy.engine import Connection

from flocktwin.cloud import alerts, farms, kpis, readings, twinview
from flocktwin.cloud.auth import Principal
from flocktwin.cloud.twin_sync import TWIN_STREAM
from flocktwin.standards import target_temperature, welfare_band

# the service is typed Any here: importing it would make a cycle (service -> app -> api -> …)

ACTUATORS = ("pos_fan_sidewall", "pos_fan_tunnel", "pos_inlet", "pos_heater", "pos_pad")


def clean(v: Any) -> Any:
    """``v`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [clean(x) for x in v]
    return v


def welfare_status(values: dict[str, float | None], svc: Any, farm: str, age: float | None) -> dict[str, Any]:
    """``ok``, ``warn`` (within 10 % of a limit or 1 K of the band) or ``alarm`` from the
    current group means against the welfare limits of the farm's blueprint."""
    w = svc.design(farm).welfare
    nh3, co2, rh, t = (readings.group_mean(values, p) for p in ("nh3_", "co2_", "rh_", "temp_"))
    reasons: list[str] = []
    level = 0
    for name, v, lim in (("NH3", nh3, w.nh3_max_ppm), ("CO2", co2, w.co2_max_ppm), ("RH", rh, w.rh_max_pct)):
        if v is None:
            continue
        if v > lim:
            level = 2
            reasons.append(f"{name} {v:.0f} > {lim:g}")
        elif v > 0.9 * lim:
            level = max(level, 1)
            reasons.append(f"{name} {v:.0f} near {lim:g}")
    if t is not None and age is not None:
        lo, hi = welfare_band(w, age)
        if not lo <= t <= hi:
            level = 2
            reasons.append(f"T {t:.1f} °C outside {lo:g}..{hi:g}")
        elif t < lo + 1.0 or t > hi - 1.0:
            level = max(level, 1)
            reasons.append(f"T {t:.1f} °C near the band edge")
    if all(v is None for v in (nh3, co2, rh, t)):
        return {"status": "unknown", "reasons": ["no measurements yet"]}
    return {"status": ("ok", "warn", "alarm")[level], "reasons": reasons}


def fleet(svc: Any, conn: Connection, who: Principal) -> list[dict[str, Any]]:
    """Every visible farm: status, current welfare, open alerts, link state, last contact."""
    rows = farms.list_farms(conn, None if who.all_farms else who.farms)
    n_open = alerts.open_counts(conn)
    out = []
    for f in rows:
        raw = readings.raw_latest(conn, f["id"])
        age = svc.age_days(conn, f["id"], f["last_record_t"])
        link = svc.link_state(f)
        wel = welfare_status(raw.values, svc, f["id"], age)
        n = n_open.get(f["id"], 0)
        status = "offline" if link != "up" else ("alarm" if wel["status"] == "alarm" or n else wel["status"])
        out.append(
            clean(
                {
                    "id": f["id"],
                    "name": f["name"],
                    "status": status,
                    "welfare": wel,
                    "open_alerts": n,
                    "link": link,
                    "last_contact": svc.last_contact(f),
                    "last_record_t": f["last_record_t"],
                    "age_days": age,
                    "t_air": readings.group_mean(raw.values, "temp_"),
                    "nh3": readings.group_mean(raw.values, "nh3_"),
                }
            )
        )
    return out


def farm_state(svc: Any, conn: Connection, farm: str, who: Principal) -> dict[str, Any]:
    """The current state: raw sensors with quality, actuators, the twin's estimate,
    setpoints (the age's Ross target and welfare limits) and the latest plan."""
    f = farms.get_farm(conn, farm)
    assert f is not None
    design = svc.design(farm)
    raw = readings.raw_latest(conn, farm)
    link = svc.link_state(f)
    age = svc.age_days(conn, farm, f["last_record_t"])
    sensors = []
    for name, value in sorted(raw.values.items()):
        if name.startswith("pos_"):
            continue
        st = raw.stats.get(name, {})
        q, why = readings.sensor_quality(name, value, st.get("n"), raw.stats_span_s, design, link == "up")
        sensors.append(
            {"name": name, "value": value, "unit": readings.unit_of(name), "t": raw.t, "quality": q, "reason": why}
        )
    actuators = [
        {"name": n.removeprefix("pos_"), "value": raw.values.get(n), "unit": readings.unit_of(n), "t": raw.stats_t}
        for n in ACTUATORS
        if n in raw.values
    ]
    snap = readings.latest(conn, farm, TWIN_STREAM)
    twin = None
    if snap is not None:
        y = twinview.outputs(snap["state"], svc.params(farm))
        if y is not None:
            stats = readings.bodies(conn, farm, stream="stats", t0=float(snap["t"]) - 86400.0, t1=float(snap["t"]))
            snaps = readings.bodies(conn, farm, stream=TWIN_STREAM, t0=float(snap["t"]) - 86400.0, t1=float(snap["t"]))
            est = twinview.estimate(snaps, stats, svc.params(farm))
            twin = {
                "t": float(snap["t"]),
                "outputs": {
                    k: {
                        "value": y[k],
                        "lo": est["series"][k]["lo"][-1] if est["t"] else None,
                        "hi": est["series"][k]["hi"][-1] if est["t"] else None,
                        "band_source": est["series"][k]["band_source"],
                    }
                    for k in twinview.OUTPUTS
                },
                "state": snap["state"],
            }
    w = design.welfare
    setpoints: dict[str, Any] = {"nh3_max_ppm": w.nh3_max_ppm, "co2_max_ppm": w.co2_max_ppm, "rh_max_pct": w.rh_max_pct}
    if age is not None:
        lo, hi = welfare_band(w, age)
        setpoints.update({"t_target_c": target_temperature(age), "t_band_c": [lo, hi]})
    out: dict[str, Any] = {
        "farm": farm,
        "name": f["name"],
        "t": raw.t,
        "age_days": age,
        "link": link,
        "last_contact": svc.last_contact(f),
        "sensors": sensors,
        "actuators": actuators,
        "twin": twin,
        "setpoints": setpoints,
        "welfare": welfare_status(raw.values, svc, farm, age),
    }
    if who.sees_costs:
        from flocktwin.cloud import plans

        latest = plans.list_plans(conn, farm, limit=1)
        out["plan"] = latest[0] if latest else None
    return clean(out)


def flock_view(svc: Any, conn: Connection, farm: str, flock: dict[str, Any], who: Principal) -> dict[str, Any]:
    """A flock's figures: growth, FCR, mortality, welfare hours; energy and cost for the
    management roles."""
    t_end = flock["ended_at"] if flock["ended_at"] is not None else None
    stats = readings.hourly(conn, farm, t0=flock["placed_at"], t1=t_end)
    design = svc.design(farm)
    out: dict[str, Any] = {
        "flock": flock,
        "age_days": svc.age_days(conn, farm, None) if t_end is None else (t_end - flock["placed_at"]) / 86400.0,
        **kpis.flock_kpis(flock, farms.days(conn, flock["id"])),
        "welfare_hours": kpis.welfare_hours(stats, design, flock["placed_at"]),
    }
    if who.sees_costs:
        f = farms.get_farm(conn, farm)
        out["energy"] = kpis.energy(stats, design, 0.0 if f is None else float(f["utc_offset_h"]))
    return clean(out)
