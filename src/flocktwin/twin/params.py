"""Nominal twin parameters from the blueprint, as an engineer would derive them from the
drawings, the equipment datasheets and the placement sheet (:class:`HouseDesign`).

What no blueprint states (thermal mass of the construction, the floor and soil, roof
absorptance, outdoor CO2, the birds' activity rule) are the twin's own design
assumptions below, each with its derivation in docs/twin.md; commissioning, the EKF's
multipliers and online calibration find the rest. The twin never imports
:mod:`flocktwin.testbed` (import-linter checks it).
"""

from __future__ import annotations

import numpy as np

from flocktwin import standards
from flocktwin.config.design import HouseDesign
from flocktwin.twin import layout as T

# Design rules the twin uses (documented in docs/twin.md)
AIR_MASS_FACTOR = 2.0  # effective air capacitance = 2 x air (fittings, feeders, drinkers)
H_INSIDE = 3.0  # W/m²K, natural convection inside
H_OUTSIDE = 15.0  # W/m²K, design wind
RATED_STATIC_PA = 25.0  # fans are rated at 0.1 in w.c.
LEAKAGE_ACH = 0.1  # natural infiltration of a tight house, air changes per hour
# construction assumptions (docs/twin.md derives each from a typical US broiler house)
CEILING_HEAT_CAPACITY_KJ_M2K = 10.0  # liner + 150 mm blown insulation + trusses' share
WALL_HEAT_CAPACITY_KJ_M2K = 15.0  # steel or wood siding, frame, batts, inner liner
ROOF_SOLAR_ABSORPTANCE = 0.6  # weathered galvanised steel
LITTER_CONDUCTIVITY_W_MK = 0.1  # wood shavings
SOIL_CONDUCTIVITY_W_MK = 1.2  # moist soil
SOIL_DEPTH_M = 0.5
DEEP_GROUND_RESISTANCE_M2K_W = 1.0  # soil below the node to the annual-mean temperature
CO2_OUTDOOR_PPM = 425.0  # NOAA global marine-surface mean, 2024


def ross_weight_table() -> np.ndarray:
    """Daily expected body weight [kg], days 0..70 (log-linear between weekly objectives)."""
    days = np.arange(T.N_TABLE, dtype=float)
    w = np.exp(np.interp(days, standards.WEIGHT_DAYS, np.log(standards.WEIGHT_KG)))
    late = days > 56
    kg = standards.WEIGHT_KG
    w[late] = kg[-1] + (kg[-1] - kg[-2]) / 7.0 * (days[late] - 56)
    return w


def nominal_params(design: HouseDesign, t_ground_c: float = 15.0, pressure_pa: float = 101325.0) -> np.ndarray:
    """The twin's parameter vector for the blueprint ``design``.

    t_ground_c: deep-ground temperature, e.g. the site's annual mean air temperature. [°C]
    pressure_pa: site pressure. [Pa]
    """
    if not isinstance(design, HouseDesign):
        raise TypeError(f"nominal_params takes the blueprint (HouseDesign), not {type(design).__name__}")
    g, env, fl, eq = design.geometry, design.envelope, design.floor, design.equipment
    p = np.zeros(T.NP)
    floor = g.length_m * g.width_m
    volume = floor * g.mean_height_m
    rho = pressure_pa / (287.055 * 293.15)
    rho_cp = rho * 1006.0
    ceiling = floor / np.cos(np.radians(g.roof_pitch_deg))
    walls = 2 * g.length_m * g.sidewall_height_m + 2 * g.width_m * g.mean_height_m
    p[T.P_CA] = AIR_MASS_FACTOR * rho_cp * volume
    p[T.P_CW] = (ceiling * CEILING_HEAT_CAPACITY_KJ_M2K + walls * WALL_HEAT_CAPACITY_KJ_M2K) * 1e3
    p[T.P_GOS] = ceiling / (env.ceiling_rsi + 1 / H_OUTSIDE) + walls / (env.wall_rsi + 1 / H_OUTSIDE)
    p[T.P_GSA] = H_INSIDE * (ceiling + walls)
    # floor: film, the litter, soil to the deep ground
    p[T.P_GF] = floor / (
        1 / H_INSIDE
        + fl.litter_depth_m / LITTER_CONDUCTIVITY_W_MK
        + SOIL_DEPTH_M / SOIL_CONDUCTIVITY_W_MK
        + DEEP_GROUND_RESISTANCE_M2K_W
    )
    p[T.P_TG] = t_ground_c
    p[T.P_RHOCP] = rho_cp
    p[T.P_RHO] = rho
    p[T.P_V] = volume
    sw, tu = eq.sidewall_fans, eq.tunnel_fans
    p[T.P_QSW] = sw.count * sw.free_air_flow_m3_s * (1 - RATED_STATIC_PA / sw.shutoff_pressure_pa)
    p[T.P_QTU] = tu.count * tu.free_air_flow_m3_s * (1 - RATED_STATIC_PA / tu.shutoff_pressure_pa)
    p[T.P_QLEAK] = LEAKAGE_ACH * volume / 3600.0
    p[T.P_PAD_ETA] = eq.pads.saturation_efficiency
    # sol-air: the roof's absorbed sun reaches the structure through the ceiling conductance
    p[T.P_SOL] = ROOF_SOLAR_ABSORPTANCE * ceiling / (env.ceiling_rsi + 1 / H_OUTSIDE) / H_OUTSIDE
    p[T.P_BIRDS] = design.flock.birds_placed
    # propane: 3 mol CO2 (1.84 kg/m3) and 4 mol H2O per mol, per joule of heat
    lhv = eq.heaters.fuel_lhv_mj_kg * 1e6  # the fuel's datasheet value [J/kg]
    # combustion products per joule delivered (none in the house from vented heaters)
    products = 0.0 if eq.heaters.vented else 1.0
    p[T.P_HEAT_CO2] = products * (3 * 44.01 / 44.10) / 1.84 / lhv
    p[T.P_HEAT_H2O] = products * (4 * 18.015 / 44.10) / lhv
    p[T.P_CO2_OUT] = CO2_OUTDOOR_PPM
    p[T.P_PATM] = pressure_pa
    p[T.P_VENT_EFF] = 1.0
    p[T.P_HEAT_EFF] = 1.0
    p[T.P_RHO_NH3] = pressure_pa * 17.031e-3 / (8.314462618 * 293.15)
    p[T.P_SURV] = 0.0007  # ~3 % mortality over 42 days
    p[T.P_LAT] = 1.0  # multiplier on CIGR house-level moisture (calibrated)
    p[T.P_TABLE : T.P_TABLE + T.N_TABLE] = ross_weight_table()
    hrv = eq.hrv
    p[T.P_HRV_Q] = hrv.count * hrv.flow_m3_s
    p[T.P_HRV_EFF] = hrv.effectiveness
    return p


def param_dict(p: np.ndarray) -> dict[str, float]:
    out = {n: float(p[i]) for i, n in enumerate(T.PARAM_NAMES)}
    out["hrv_flow_m3_s"] = float(p[T.P_HRV_Q])
    out["hrv_effectiveness"] = float(p[T.P_HRV_EFF])
    return out
