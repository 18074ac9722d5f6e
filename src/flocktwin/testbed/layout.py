"""Index layout of the truth kernel's state, accumulator and log arrays.

Kept apart from the kernel so that scoring code and tests can name entries without
importing numba-compiled code.
"""

from __future__ import annotations

# Zone state rows (array shape (NZS, n_zones))
TA, TC, TW, TL, TG, HW, CO2, NH3, LW, UN, TN, LD, BN, OCC = range(14)
NZS = 14
ZONE_STATE_NAMES = (
    "t_air_c",
    "t_ceiling_c",
    "t_wall_c",
    "t_litter_c",
    "t_ground_c",
    "humidity_ratio",
    "co2_ppm",
    "nh3_ppm",
    "litter_water_kg",
    "uric_n_kg",
    "tan_kg",
    "litter_dry_kg",
    "bound_n_kg",
    "occupancy",
)

# Global state
G_T, G_MASS, G_ALIVE, G_ACT, G_FEED, G_CLUSTER, G_LOG_I, G_LOG_N, G_PAD_WET, G_DEAD, G_PANT, G_SAMPLE_I = range(12)
NG = 12

# Actuators (positions are fractions of range; heater is a fraction of capacity)
A_SW, A_TU, A_IN, A_HT, A_PAD = range(5)
NA = 5

# Flow cache
FC_SW, FC_TU, FC_IN, FC_DP, FC_QSW, FC_QTU, FC_QSIDE, FC_QTUN, FC_VALID, FC_TWB, FC_TWB_T, FC_STRESS = range(12)
NFC = 12

# KPI accumulators (seconds, joules, kilograms)
(
    K_TIME,
    K_TNZ,
    K_FIXED,
    K_NH3,
    K_NH3_ANY,
    K_CO2,
    K_CO2_ANY,
    K_RH,
    K_RH_ANY,
    K_FAN_J,
    K_HEAT_J,
    K_FUEL_KG,
    K_WATER_KG,
    K_PUMP_J,
    K_BLOWER_J,
    K_NH3_EMIT_KG,
    K_FEED_KG,
    K_BELOW,
    K_ABOVE,
    K_HEAT_STRESS,
    K_NH3_DOSE,
    K_NH3_DOSE_ANY,
    K_TNZ_ALL,
    K_FIXED_ALL,
    K_RH_LOW_WK1,
) = range(25)
NK = 25

# Closure accumulators
(
    B_E_VENT,
    B_E_BIRD,
    B_E_HEAT,
    B_E_ROOF,
    B_E_WALL,
    B_E_END,
    B_E_DEEP,
    B_E_EVAP,
    B_E_COND,
    B_W_VENT,
    B_W_BIRD,
    B_W_COMB,
    B_W_LITTER_IN,
    B_C_VENT,
    B_C_SRC,
    B_N_VENT,
    B_N_EMIT_M3,
    B_N_EXCR,
    B_N_EMIT_KGN,
) = range(19)
NB = 19

# Scalar log columns; zone blocks follow in the order of ZONE_LOG_BLOCKS
LOG_SCALARS = (
    "t_bird_eff_c",
    "t_bird_air_c",
    "t_mean_c",
    "rh_pct",
    "co2_ppm",
    "nh3_ppm",
    "nh3_max_ppm",
    "flow_m3_s",
    "t_out_c",
    "rh_out_pct",
    "ghi_w_m2",
    "static_pa",
    "fan_kw",
    "heat_kw",
    "pad_water_kg_s",
    "body_mass_g",
    "birds_alive",
    "activity",
    "cluster_index",
    "panting_index",
    "litter_mc_wb",
    "t_litter_c",
    "air_speed_m_s",
    "target_c",
    "lights",
    "nh3_emission_g_s",
    "litter_tan_kg",
    "electric_kw",
)
NLS = len(LOG_SCALARS)
# named positions of the scalar log columns (the kernel writes them by these indices)
LG = {name: i for i, name in enumerate(LOG_SCALARS)}
ZONE_LOG_BLOCKS = ("t_air_c", "rh_pct", "co2_ppm", "nh3_ppm", "occupancy", "air_speed_m_s")


def log_columns(n_zones: int) -> list[str]:
    cols = ["t_s", *LOG_SCALARS]
    for block in ZONE_LOG_BLOCKS:
        cols += [f"{block}_z{z + 1}" for z in range(n_zones)]
    return cols


# Sensor kinds
S_TEMP, S_RH, S_CO2, S_NH3, S_TOUT, S_RHOUT, S_DP = range(7)
# Fault kinds (columns of the fault table: channel, kind, t0, t1, magnitude, probability)
F_DRIFT, F_STUCK, F_DROPOUT, F_SPIKES, F_NAN = range(5)
FAULT_KINDS = {"drift": F_DRIFT, "stuck": F_STUCK, "dropout": F_DROPOUT, "spikes": F_SPIKES, "nan": F_NAN}
