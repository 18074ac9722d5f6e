"""Cycle KPIs from the true state (the keys of ``kpis.json``): scoring code only.

Welfare is scored at bird level (occupancy-weighted over the zones, what the average bird
experiences) and in the worst zone (``*_any_zone``: hours in which any zone breaks the
limit; ``time_in_tnz_all_zones_pct``: every zone inside the band). Energy is reported by
carrier (propane litres and their heat, electricity), with its cost at the scenario's
tariffs and its emissions at the scenario's factors (``[costs]``, sources in
docs/testbed.md). Integrals over the truth log are exact: its rows are means over each
log interval.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from flocktwin.config.models import CostConfig, HouseConfig
from flocktwin.testbed import layout as L
from flocktwin.testbed.physics.birds import humidity_adjusted_target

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
    # welfare in the worst zone, dose, brooding humidity, the EU humidity rule
    "time_in_tnz_all_zones_pct",
    "nh3_hours_over_20ppm_any_zone",
    "co2_hours_over_3000ppm_any_zone",
    "rh_hours_over_90pct_any_zone",
    "nh3_dose_ppm_h",
    "nh3_dose_ppm_h_any_zone",
    "rh_hours_below_45pct_week1",
    "eu_rh48_hours_over_70pct",
    "time_in_rh_adjusted_tnz_pct",
    # energy by carrier, cost and emissions
    "propane_litres",
    "propane_kwh_lhv",
    "electricity_kwh",
    "energy_cost_usd",
    "co2e_kg",
    "stocking_density_kg_m2",
)

EU_RH48_PCT = 70.0  # Directive 2007/43/EC Annex II 3(c): 48-h mean RH <= 70 % ...
EU_RH48_OUTDOOR_C = 10.0  # ... when the outside temperature is below 10 °C
EU_RH48_WINDOW_H = 48.0


@dataclass(frozen=True)
class KpiInputs:
    """What the KPIs are computed from: the kernel's accumulators and flock state, the truth
    log, the scenario (welfare limits, tariffs, fuel), and the plant's command bookkeeping."""

    kpi: np.ndarray  # accumulators, layout K_* [s, J, kg, ppm·s]
    G: np.ndarray  # flock state, layout G_*
    log: pd.DataFrame  # truth log (t_s and LOG_SCALARS, zone blocks)
    cfg: HouseConfig  # the scenario (blueprint welfare rules and costs)
    floor_area_m2: float
    lhv_j_kg: float  # propane lower heating value [J/kg]
    actuation_changes: int
    actuation_travel: np.ndarray  # per input, fractions of range [-]
    clip_count: int


def eu_rh48_hours(log: pd.DataFrame, n_zones: int) -> float:
    """Hours in which the 48-h mean house RH exceeds 70 % while the 48-h mean outdoor
    temperature is below 10 °C (EU 2007/43/EC Annex II 3(c), applied to the trailing 48 h;
    counted from the first full window). [h]"""
    if log.empty:
        return 0.0
    t = log["t_s"].to_numpy()
    step = float(np.median(np.diff(t))) if t.size > 1 else 60.0
    n = round(EU_RH48_WINDOW_H * 3600.0 / step)
    if t.size < n:
        return 0.0
    rh = log[[f"rh_pct_z{z + 1}" for z in range(n_zones)]].to_numpy().mean(axis=1)
    rh48 = pd.Series(rh).rolling(n).mean().to_numpy()
    t48 = pd.Series(log["t_out_c"].to_numpy()).rolling(n).mean().to_numpy()
    bad = (rh48 > EU_RH48_PCT) & (t48 < EU_RH48_OUTDOOR_C)
    return float(bad.sum() * step / 3600.0)


def rh_adjusted_tnz_pct(log: pd.DataFrame, below_k: float, above_k: float) -> float:
    """Share of time the bird-level felt temperature lies within the welfare margins of
    Ross's humidity-adjusted target at the bird-level RH and mean body weight (the log's
    interval means; chicks at 40 % RH need ~6 K more than at 70 %). [%]"""
    if log.empty:
        return 0.0
    tgt = humidity_adjusted_target(log["body_mass_g"].to_numpy(), log["rh_pct"].to_numpy())
    tb = log["t_bird_eff_c"].to_numpy()
    return float(100.0 * np.mean((tb >= tgt - below_k) & (tb <= tgt + above_k)))


def electricity_price(costs: CostConfig, t_s: np.ndarray) -> np.ndarray:
    """Electricity price at ``t_s`` [s after placement; placement is at local midnight],
    the time-of-use tariff of ``costs``. [$/kWh]"""
    hour = (np.asarray(t_s, dtype=float) / 3600.0) % 24.0
    a, b = costs.peak_hours
    peak = (hour >= a) & (hour < b) if a <= b else (hour >= a) | (hour < b)
    return np.where(peak, costs.electricity_peak_usd_per_kwh, costs.electricity_usd_per_kwh)


def electricity_cost_usd(t_s: np.ndarray, electric_kw: np.ndarray, costs: CostConfig, step_s: float) -> float:
    """Cost of logged electric power: a log row at ``t`` is the mean over ``(t - step_s, t]``
    and is priced at its mid-interval time. [$]"""
    if len(t_s) == 0:
        return 0.0
    price = electricity_price(costs, np.asarray(t_s, dtype=float) - 0.5 * step_s)
    return float(np.sum(np.asarray(electric_kw, dtype=float) * step_s / 3600.0 * price))


def electricity_bill_usd(
    log: pd.DataFrame, costs: CostConfig, total_kwh: float, t_end_s: float, step_s: float
) -> float:
    """The whole electricity bill: the logged rows (:func:`electricity_cost_usd`) plus what
    the last, partial log interval used (``total_kwh`` minus the logged energy), priced at
    ``t_end_s``. [$]"""
    logged_kwh, cost = 0.0, 0.0
    if not log.empty:
        kw = log["electric_kw"].to_numpy()
        logged_kwh = float(np.sum(kw * step_s / 3600.0))
        cost = electricity_cost_usd(log["t_s"].to_numpy(), kw, costs, step_s)
    rest = max(total_kwh - logged_kwh, 0.0)
    return cost + rest * float(electricity_price(costs, np.array([t_end_s]))[0])


def log_step_s(log: pd.DataFrame, default: float) -> float:
    """The truth log's row interval. [s]"""
    t = log["t_s"].to_numpy()
    return float(np.median(np.diff(t))) if t.size > 1 else default


def compute_kpis(x: KpiInputs) -> dict[str, float]:
    """The cycle KPIs (see the module docstring and docs/testbed.md)."""
    k, G, cfg = x.kpi, x.G, x.cfg
    span = max(k[L.K_TIME], 1e-9)
    placed = float(cfg.flock.birds_placed)
    alive = G[L.G_ALIVE]
    mass = G[L.G_MASS]
    mean_inventory = placed - 0.5 * G[L.G_DEAD]
    fixed = cfg.welfare.tnz_mode == "fixed"
    tnz_age = 100.0 * k[L.K_TNZ] / span
    tnz_fixed = 100.0 * k[L.K_FIXED] / span
    fuel_l = k[L.K_FUEL_KG] / cfg.equipment.heaters.fuel_density_kg_l
    elec_kwh = (k[L.K_FAN_J] + k[L.K_PUMP_J] + k[L.K_BLOWER_J]) / 3.6e6
    c = cfg.costs
    out = {
        # the welfare policy's band: the Ross age band, or the fixed band ('paper' preset)
        "time_in_tnz_pct": tnz_fixed if fixed else tnz_age,
        "time_in_fixed_band_pct": tnz_fixed,
        "time_in_ross_band_pct": tnz_age,
        "nh3_hours_over_20ppm": k[L.K_NH3] / 3600.0,
        "co2_hours_over_3000ppm": k[L.K_CO2] / 3600.0,
        "rh_hours_over_90pct": k[L.K_RH] / 3600.0,
        "energy_fan_kwh": k[L.K_FAN_J] / 3.6e6,
        "energy_heat_kwh": k[L.K_HEAT_J] / 3.6e6,
        "fuel_litres": fuel_l,
        "cooling_water_m3": k[L.K_WATER_KG] / 1000.0,
        "actuation_changes": float(x.actuation_changes),
        "final_body_weight_g": mass * 1000.0,
        "fcr": G[L.G_FEED] / max(alive * mass, 1e-9),
        "mortality_pct": 100.0 * G[L.G_DEAD] / placed,
        "nh3_emitted_g_per_bird": 1000.0 * k[L.K_NH3_EMIT_KG] / max(mean_inventory, 1.0),
        "time_in_tnz_all_zones_pct": 100.0 * (k[L.K_FIXED_ALL] if fixed else k[L.K_TNZ_ALL]) / span,
        "nh3_hours_over_20ppm_any_zone": k[L.K_NH3_ANY] / 3600.0,
        "co2_hours_over_3000ppm_any_zone": k[L.K_CO2_ANY] / 3600.0,
        "rh_hours_over_90pct_any_zone": k[L.K_RH_ANY] / 3600.0,
        "nh3_dose_ppm_h": k[L.K_NH3_DOSE] / 3600.0,
        "nh3_dose_ppm_h_any_zone": k[L.K_NH3_DOSE_ANY] / 3600.0,
        "rh_hours_below_45pct_week1": k[L.K_RH_LOW_WK1] / 3600.0,
        "eu_rh48_hours_over_70pct": eu_rh48_hours(x.log, cfg.geometry.n_zones),
        "time_in_rh_adjusted_tnz_pct": rh_adjusted_tnz_pct(x.log, cfg.welfare.tnz_below_k, cfg.welfare.tnz_above_k),
        "propane_litres": fuel_l,
        "propane_kwh_lhv": k[L.K_FUEL_KG] * x.lhv_j_kg / 3.6e6,
        "electricity_kwh": elec_kwh,
        "energy_cost_usd": fuel_l * c.propane_usd_per_l
        + electricity_bill_usd(x.log, c, elec_kwh, k[L.K_TIME], log_step_s(x.log, cfg.scenario.log_interval_s)),
        "co2e_kg": fuel_l * c.propane_co2e_kg_per_l + elec_kwh * c.electricity_co2e_kg_per_kwh,
        "stocking_density_kg_m2": alive * mass / x.floor_area_m2,
        # further detail
        "energy_electric_kwh": elec_kwh,
        "energy_total_kwh": elec_kwh + k[L.K_HEAT_J] / 3.6e6,
        "time_below_tnz_pct": 100.0 * k[L.K_BELOW] / span,
        "time_above_tnz_pct": 100.0 * k[L.K_ABOVE] / span,
        "heat_stress_hours": k[L.K_HEAT_STRESS] / 3600.0,
        "actuation_travel_pct": float(100.0 * x.actuation_travel.sum()),
        "input_clip_events": float(x.clip_count),
        "simulated_days": k[L.K_TIME] / 86400.0,
    }
    return {key: float(v) for key, v in out.items()}
