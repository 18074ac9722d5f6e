"""Flock KPIs in the cloud: growth against the Ross objective, FCR, mortality, energy by
carrier and its cost, and welfare hours.

Growth, feed and mortality come from the flock's daily sheet (``flock_daily``). Energy
and welfare hours come from the hourly statistics the edge sends:

- electricity: each fan group's datasheet power times its mean position, the pad pump
  times its mean position, and the forced-air heaters' blowers for the heat above the
  brooders' capacity (estimates from positions and datasheets; no meter is on the link);
- propane: the mean heat output over the fuel's heating value and density;
- cost: electricity at the peak or off-peak price by the site's local hour, propane at
  its price; CO2e with the blueprint's emission factors;
- welfare hours: hours whose mean (over the house's sensors of a kind) exceeds the
  welfare limit (NH3, CO2, RH), or whose mean air temperature lies outside the welfare
  band for the flock's age.
"""

from __future__ import annotations

import math
from typing import Any

from flocktwin import standards
from flocktwin.config.design import HouseDesign
from flocktwin.standards import welfare_band

CHICK_KG = float(standards.WEIGHT_KG[0])


def _mean(signals: dict[str, Any], name: str) -> float:
    s = signals.get(name)
    if s is None or s.get("mean") is None:
        return 0.0
    v = float(s["mean"])
    return v if math.isfinite(v) else 0.0


def _group(signals: dict[str, Any], prefix: str) -> float | None:
    vs = [
        float(s["mean"])
        for k, s in signals.items()
        if k.startswith(prefix) and k != "rh_out" and s.get("mean") is not None and math.isfinite(float(s["mean"]))
    ]
    return sum(vs) / len(vs) if vs else None


def hour_energy(signals: dict[str, Any], hours: float, design: HouseDesign) -> dict[str, float]:
    """Electricity [kWh] and propane [L] of one hourly-statistics record spanning ``hours``."""
    eq = design.equipment
    sw, tu, ht = eq.sidewall_fans, eq.tunnel_fans, eq.heaters
    fans_kw = sw.count * sw.power_kw * _mean(signals, "pos_fan_sidewall") / 100.0
    fans_kw += tu.count * tu.power_kw * _mean(signals, "pos_fan_tunnel") / 100.0
    pad_kw = eq.pads.pump_kw * _mean(signals, "pos_pad") / 100.0
    heat_kw = max(_mean(signals, "pos_heater"), 0.0)
    forced = max(heat_kw - ht.brooder_count * ht.brooder_kw, 0.0)
    blower_kw = ht.forced_air_fan_kw * (forced / ht.forced_air_kw if ht.forced_air_kw > 0 else 0.0)
    propane_l = heat_kw * hours * 3.6 / (ht.fuel_lhv_mj_kg * ht.fuel_density_kg_l)
    return {
        "electricity_kwh": (fans_kw + pad_kw + blower_kw) * hours,
        "fans_kwh": fans_kw * hours,
        "heat_kwh": heat_kw * hours,
        "propane_l": propane_l,
    }


def energy(stats: list[dict[str, Any]], design: HouseDesign, utc_offset_h: float) -> dict[str, Any]:
    """Energy by carrier, its cost and CO2e over hourly-statistics records."""
    c = design.costs
    out = {"electricity_kwh": 0.0, "propane_l": 0.0, "heat_kwh": 0.0, "electricity_usd": 0.0, "propane_usd": 0.0}
    daily: dict[int, dict[str, float]] = {}
    for r in stats:
        hours = max(float(r["t"]) - float(r["t_start"]), 0.0) / 3600.0
        e = hour_energy(r["signals"], hours, design)
        local_h = ((float(r["t_start"]) / 3600.0 + utc_offset_h) % 24.0 + 24.0) % 24.0
        a, b = c.peak_hours
        peak = a <= local_h < b if a <= b else (local_h >= a or local_h < b)
        price = c.electricity_peak_usd_per_kwh if peak else c.electricity_usd_per_kwh
        out["electricity_kwh"] += e["electricity_kwh"]
        out["propane_l"] += e["propane_l"]
        out["heat_kwh"] += e["heat_kwh"]
        out["electricity_usd"] += e["electricity_kwh"] * price
        out["propane_usd"] += e["propane_l"] * c.propane_usd_per_l
        day = int(float(r["t_start"]) // 86400)
        d = daily.setdefault(day, {"electricity_kwh": 0.0, "propane_l": 0.0, "cost_usd": 0.0})
        d["electricity_kwh"] += e["electricity_kwh"]
        d["propane_l"] += e["propane_l"]
        d["cost_usd"] += e["electricity_kwh"] * price + e["propane_l"] * c.propane_usd_per_l
    out["cost_usd"] = out["electricity_usd"] + out["propane_usd"]
    out["co2e_kg"] = out["electricity_kwh"] * c.electricity_co2e_kg_per_kwh + out["propane_l"] * c.propane_co2e_kg_per_l
    out["hours"] = len(stats)
    out["daily"] = [{"day_epoch": k * 86400.0, **v} for k, v in sorted(daily.items())]
    out["method"] = "estimated from actuator positions and datasheet powers; no meter on the link"
    return out


def welfare_hours(stats: list[dict[str, Any]], design: HouseDesign, placed_at: float | None) -> dict[str, Any]:
    """Hours over each welfare limit, from the hourly means."""
    w = design.welfare
    out = {"nh3": 0.0, "co2": 0.0, "rh": 0.0, "t_out_of_band": 0.0, "hours": 0.0}
    for r in stats:
        hours = max(float(r["t"]) - float(r["t_start"]), 0.0) / 3600.0
        s = r["signals"]
        out["hours"] += hours
        nh3, co2, rh, t = (_group(s, p) for p in ("nh3_", "co2_", "rh_", "temp_"))
        out["nh3"] += hours * (nh3 is not None and nh3 > w.nh3_max_ppm)
        out["co2"] += hours * (co2 is not None and co2 > w.co2_max_ppm)
        out["rh"] += hours * (rh is not None and rh > w.rh_max_pct)
        if t is not None:
            age = 0.0 if placed_at is None else max((float(r["t_start"]) - placed_at) / 86400.0, 0.0)
            lo, hi = welfare_band(w, age)
            out["t_out_of_band"] += hours * (not lo <= t <= hi)
    out["limits"] = {"nh3_ppm": w.nh3_max_ppm, "co2_ppm": w.co2_max_ppm, "rh_pct": w.rh_max_pct}
    return out


def flock_kpis(flock: dict[str, Any], days: list[dict[str, Any]]) -> dict[str, Any]:
    """Growth against the Ross objective, FCR and mortality from the daily sheet."""
    placed = int(flock["birds_placed"])
    dead = 0
    feed = 0.0
    growth, mort = [], []
    last_w: tuple[int, float] | None = None
    for d in days:
        dead += int(d["mortality"]) + int(d["culls"])
        feed += float(d["feed_kg"] or 0.0)
        mort.append({"day": d["day"], "dead": int(d["mortality"]) + int(d["culls"]), "cum_pct": 100.0 * dead / placed})
        if d["weight_kg"] is not None:
            ross = standards.expected_weight(float(d["day"]))
            growth.append(
                {
                    "day": d["day"],
                    "weight_kg": d["weight_kg"],
                    "ross_kg": ross,
                    "pct_of_ross": 100.0 * d["weight_kg"] / ross,
                }
            )
            last_w = (int(d["day"]), float(d["weight_kg"]))
    alive = placed - dead
    fcr = None
    if last_w is not None and feed > 0:
        gain = alive * last_w[1] - placed * CHICK_KG
        fcr = feed / gain if gain > 0 else None
    return {
        "birds_placed": placed,
        "birds_alive": alive,
        "mortality_pct": 100.0 * dead / placed,
        "feed_kg": feed,
        "fcr": fcr,
        "last_weight_kg": None if last_w is None else last_w[1],
        "growth": growth,
        "mortality": mort,
        "ross_objective": [
            {"day": int(d), "ross_kg": float(w)}
            for d, w in zip(standards.WEIGHT_DAYS, standards.WEIGHT_KG, strict=True)
        ],
    }
