"""Cycle KPIs from the true state at bird level (the keys of ``kpis.json``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from flocktwin.testbed import layout as L

if TYPE_CHECKING:
    from flocktwin.testbed.house import House

KPI_KEYS = (
    "time_in_tnz_pct",
    "time_in_fixed_band_pct",
    "nh3_hours_over_20ppm",
    "co2_hours_over_3000ppm",
    "rh_hours_over_90pct",
    "energy_fan_kwh",
    "energy_heat_kwh",
    "fuel_litres",
    "cooling_water_m3",
    "actuation_changes",
    "final_body_weight_g",
    "fcr",
    "mortality_pct",
    "nh3_emitted_g_per_bird",
)


def compute_kpis(house: House) -> dict[str, float]:
    k = house.kpi
    G = house.G
    cfg = house.cfg
    span = max(k[L.K_TIME], 1e-9)
    placed = house.P.birds_placed
    alive = G[L.G_ALIVE]
    mass = G[L.G_MASS]
    mean_inventory = placed - 0.5 * G[L.G_DEAD]
    out = {
        "time_in_tnz_pct": 100.0 * k[L.K_TNZ] / span,
        "time_in_fixed_band_pct": 100.0 * k[L.K_FIXED] / span,
        "nh3_hours_over_20ppm": k[L.K_NH3] / 3600.0,
        "co2_hours_over_3000ppm": k[L.K_CO2] / 3600.0,
        "rh_hours_over_90pct": k[L.K_RH] / 3600.0,
        "energy_fan_kwh": k[L.K_FAN_J] / 3.6e6,
        "energy_heat_kwh": k[L.K_HEAT_J] / 3.6e6,
        "fuel_litres": k[L.K_FUEL_KG] / cfg.equipment.heaters.fuel_density_kg_l,
        "cooling_water_m3": k[L.K_WATER_KG] / 1000.0,
        "actuation_changes": float(house.actuation_changes),
        "final_body_weight_g": mass * 1000.0,
        "fcr": G[L.G_FEED] / max(alive * mass, 1e-9),
        "mortality_pct": 100.0 * G[L.G_DEAD] / placed,
        "nh3_emitted_g_per_bird": 1000.0 * k[L.K_NH3_EMIT_KG] / max(mean_inventory, 1.0),
        # extras beyond the reference table
        "energy_electric_kwh": (k[L.K_FAN_J] + k[L.K_PUMP_J] + k[L.K_BLOWER_J]) / 3.6e6,
        "energy_total_kwh": (k[L.K_FAN_J] + k[L.K_PUMP_J] + k[L.K_BLOWER_J] + k[L.K_HEAT_J]) / 3.6e6,
        "time_below_tnz_pct": 100.0 * k[L.K_BELOW] / span,
        "time_above_tnz_pct": 100.0 * k[L.K_ABOVE] / span,
        "nh3_hours_over_20ppm_any_zone": k[L.K_NH3_ANY] / 3600.0,
        "co2_hours_over_3000ppm_any_zone": k[L.K_CO2_ANY] / 3600.0,
        "rh_hours_over_90pct_any_zone": k[L.K_RH_ANY] / 3600.0,
        "heat_stress_hours": k[L.K_HEAT_STRESS] / 3600.0,
        "actuation_travel_pct": float(100.0 * house.actuation_travel.sum()),
        "input_clip_events": float(house.clip_count),
        "simulated_days": k[L.K_TIME] / 86400.0,
    }
    return {key: float(v) for key, v in out.items()}
