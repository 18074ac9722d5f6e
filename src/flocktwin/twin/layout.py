"""Index layout of the twin's state, input, disturbance, output and parameter vectors."""

from __future__ import annotations

# state x
X_TA, X_TW, X_CO2, X_NH3, X_W, X_M, X_MET, X_UA, X_GN, X_VE, X_GW = range(11)
NX = 11
STATE_NAMES = (
    "t_air_c",
    "t_struct_c",
    "co2_ppm",
    "nh3_ppm",
    "w_g_kg",
    "bird_mass_kg",
    "theta_met",
    "theta_ua",
    "nh3_emission_g_s",
    "theta_vent",
    "moisture_source_g_s",
)
STATE_UNITS = ("°C", "°C", "ppm", "ppm", "g/kg", "kg", "-", "-", "g/s", "-", "g/s")

# inputs u (plant positions; fans, inlet and pad as fractions 0..1, heater in kW)
U_SW, U_TU, U_IN, U_HT, U_PAD = range(5)
NU = 5
INPUT_NAMES = ("fan_sidewall", "fan_tunnel", "inlet", "heater", "pad")

# disturbances w
W_TOUT, W_WOUT, W_TWB, W_GHI, W_AGE, W_ACT = range(6)
NW = 6
DIST_NAMES = ("t_out_c", "w_out_g_kg", "t_wb_out_c", "ghi_w_m2", "age_d", "activity")

# measurement groups: every sensor of a group sees the same model output
Y_T, Y_RH, Y_CO2, Y_NH3 = range(4)
NYG = 4
GROUP_PREFIX = ("temp_", "rh_", "co2_", "nh3_")

# parameters p (flat float array; the Ross gain table follows at P_TABLE)
(
    P_CA,
    P_CW,
    P_GOS,
    P_GSA,
    P_GF,
    P_TG,
    P_RHOCP,
    P_RHO,
    P_V,
    P_QSW,
    P_QTU,
    P_QLEAK,
    P_PAD_ETA,
    P_SOL,
    P_BIRDS,
    P_HEAT_CO2,
    P_HEAT_H2O,
    P_CO2_OUT,
    P_PATM,
    P_VENT_EFF,
    P_HEAT_EFF,
    P_RHO_NH3,
    P_SURV,
    P_LAT,
) = range(24)
P_TABLE = 24
N_TABLE = 71  # daily Ross weight table, days 0..70 [kg]
# heat-recovery ventilators after the table (appended so that earlier indices keep their place):
# balanced flow through the cores [m³/s] and their sensible effectiveness [-]
P_HRV_Q = P_TABLE + N_TABLE
P_HRV_EFF = P_HRV_Q + 1
NP = P_HRV_EFF + 1
PARAM_NAMES = (
    "c_air_j_k",
    "c_struct_j_k",
    "g_out_struct_w_k",
    "g_struct_air_w_k",
    "g_floor_w_k",
    "t_ground_c",
    "rho_cp",
    "rho",
    "volume_m3",
    "q_sidewall_m3_s",
    "q_tunnel_m3_s",
    "q_leak_m3_s",
    "pad_efficiency",
    "solar_aperture_m2",
    "birds_placed",
    "heater_co2_m3_per_j",
    "heater_h2o_kg_per_j",
    "co2_out_ppm",
    "pressure_pa",
    "vent_effectiveness",
    "heater_effectiveness",
    "rho_nh3",
    "survival_loss_per_d",
    "latent_multiplier",
)
