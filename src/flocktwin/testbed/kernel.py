"""The truth model's time stepper, compiled with numba.

Multi-zone house along the tunnel axis. Per zone: air, ceiling, side-wall, litter and
soil nodes (5 capacitances; resistances outdoor-ceiling, ceiling-air, outdoor-wall,
wall-air, air-litter, litter-soil, soil-deep ground, plus end walls and curtain), mass
balances for water vapour, CO2 and NH3 (V dc/dt = sum Q_in c_in - Q_out c + G), litter
water, uric-acid N and ammoniacal N pools, and flock occupancy. Explicit Euler at the
plant step (1 s by default, far below the smallest time constant of ~10 s at full
tunnel flow). Every boundary flux is accumulated with the same Euler weights as the
states, so conservation can be checked exactly.
"""

from __future__ import annotations

import numpy as np

from flocktwin._jit import njit
from flocktwin.testbed.layout import (
    A_HT,
    A_IN,
    A_PAD,
    A_SW,
    A_TU,
    B_C_SRC,
    B_C_VENT,
    B_E_BIRD,
    B_E_COND,
    B_E_DEEP,
    B_E_END,
    B_E_EVAP,
    B_E_HEAT,
    B_E_ROOF,
    B_E_VENT,
    B_E_WALL,
    B_N_EMIT_KGN,
    B_N_EMIT_M3,
    B_N_EXCR,
    B_N_VENT,
    B_W_BIRD,
    B_W_COMB,
    B_W_LITTER_IN,
    B_W_VENT,
    BN,
    CO2,
    F_DRIFT,
    F_DROPOUT,
    F_NAN,
    F_SPIKES,
    F_STUCK,
    FC_DP,
    FC_IN,
    FC_QSIDE,
    FC_QSW,
    FC_QTU,
    FC_QTUN,
    FC_STRESS,
    FC_SW,
    FC_TU,
    FC_TWB,
    FC_TWB_T,
    FC_VALID,
    G_ACT,
    G_ALIVE,
    G_CLUSTER,
    G_DEAD,
    G_FEED,
    G_LOG_I,
    G_LOG_N,
    G_MASS,
    G_PAD_WET,
    G_PANT,
    G_SAMPLE_I,
    G_T,
    HW,
    K_ABOVE,
    K_BELOW,
    K_BLOWER_J,
    K_CO2,
    K_CO2_ANY,
    K_FAN_J,
    K_FEED_KG,
    K_FIXED,
    K_FIXED_ALL,
    K_FUEL_KG,
    K_HEAT_J,
    K_HEAT_STRESS,
    K_NH3,
    K_NH3_ANY,
    K_NH3_DOSE,
    K_NH3_DOSE_ANY,
    K_NH3_EMIT_KG,
    K_PUMP_J,
    K_RH,
    K_RH_ANY,
    K_RH_LOW_WK1,
    K_TIME,
    K_TNZ,
    K_TNZ_ALL,
    K_WATER_KG,
    LD,
    LW,
    NA,
    NH3,
    NLS,
    OCC,
    S_CO2,
    S_DP,
    S_NH3,
    S_RH,
    S_RHOUT,
    S_TEMP,
    S_TOUT,
    TA,
    TC,
    TG,
    TL,
    TN,
    TW,
    UN,
)
from flocktwin.testbed.physics.airflow import fan_group_power, pad_efficiency, ventilation_state
from flocktwin.testbed.physics.ammonia import (
    M_N,
    M_NH3,
    litter_vapour_resistance,
    litter_water_activity,
    mass_transfer_coefficient,
    nh3_density,
    surface_gas_concentration,
    uric_acid_rate,
)
from flocktwin.testbed.physics.birds import (
    chill_slope,
    cigr_sensible_fraction,
    cigr_total_per_hpu,
    co2_production,
    comfort_referenced_temperature,
    hpu_per_bird,
    ross_target_temperature,
    thi_tao_xin,
    wind_chill_from_slope,
)
from flocktwin.testbed.physics.prng import normal, uniform
from flocktwin.testbed.physics.psychro import (
    CP_AIR,
    H_FG,
    R_VAP,
    saturation_humidity_ratio,
    saturation_pressure,
    wet_bulb,
)

CO2_KG_PER_KG_PROPANE = 3 * 44.01 / 44.10
H2O_KG_PER_KG_PROPANE = 4 * 18.015 / 44.10
RHO_CO2 = 1.84  # kg/m³ at 20 °C, 1 atm
HOUSE_LEVEL_SENSIBLE = 0.83  # Pedersen & Thomsen (2000): house-level sensible ~17 % below animal level
# The 17 % is the heat the litter turns into vapour (ibid.: "the litter evaporates the rest"), so it
# is the share of the birds' sensible heat that reaches the litter (contact, radiation to the floor,
# the warm air among the birds); the air gets the house-level 83 %. Was 0.10 (no source).
BIRD_TO_LITTER = 1.0 - HOUSE_LEVEL_SENSIBLE
FOOTPRINT_3KG = 0.045  # m² per 3 kg bird
URIC_SHARE = 0.7  # uric-acid share of excreted N (Nahm 2003); the rest is slow organic N


@njit(cache=True)
def _interp_weather(W, t):
    h = t / 3600.0
    k = int(h)
    if k >= W.shape[0] - 1:
        k = W.shape[0] - 2
    f = h - k
    return W[k] * (1.0 - f) + W[k + 1] * f


SLOW_EVERY = 10  # litter chemistry and evaporation coefficients refresh every 10 steps
SL_EVAP, SL_RVS, SL_CS, SL_KGA, SL_KU, SL_AEXP = range(6)
NSL = 6


# no "contract": fused multiply-adds differ between a fresh compile and numba's cache, which
# made results depend on the cache state (see twin/ekf.py)
@njit(cache=True, error_model="numpy", fastmath={"nsz", "arcp", "afn", "reassoc"})
def run_kernel(
    P,
    W,
    Z,
    G,
    pos,
    tgt,
    qt,
    qv,
    qhead,
    qtail,
    sens_y,
    sens_bias,
    stuck,
    faults,
    n_steps,
    rs,
    rc,
    meas_out,
    log_sum,
    log_out,
    kpi,
    bal,
    fc,
    slow,
):
    """Advance the truth model n_steps plant steps. Returns the number of sensor rows written."""
    nz = P.nz
    dt = P.dt
    rho = P.rho
    rho_cp = P.rho_cp
    V = P.zone_volume
    Af = P.zone_floor
    cap = qt.shape[1]
    nch = P.sensor_kind.shape[0]
    n_rows = 0
    Fa = np.zeros(nz + 1)
    dZ = np.zeros_like(Z)
    v = np.zeros(nz)
    teff = np.zeros(nz)
    emit = np.zeros(nz)
    occ_t = np.zeros(nz)
    rh_z = np.zeros(nz)
    for _step in range(n_steps):
        t = G[G_T]
        wx = _interp_weather(W, t)
        t_out, rh_out, w_out, wind, ghi, roof_poa, wall_poa, t_sky = (
            wx[0],
            wx[1],
            wx[2],
            wx[3],
            wx[4],
            wx[5],
            wx[6],
            wx[7],
        )
        age = t / 86400.0
        day = min(int(age), P.dark_hours.shape[0] - 2)
        hod = (t / 3600.0) % 24.0
        dark_h = P.dark_hours[day]
        dark = ((hod - P.dark_start_h) % 24.0) < dark_h
        light_mean = ((24.0 - dark_h) + dark_h * P.dark_factor) / 24.0
        act_light = (P.dark_factor if dark else 1.0) / light_mean

        # --- actuators: dead time queue then slew-rate limit
        for a in range(NA):
            while qhead[a] < qtail[a] and qt[a, qhead[a] % cap] <= t + 1e-9:
                tgt[a] = qv[a, qhead[a] % cap]
                qhead[a] += 1
            step = P.act_rate[a] * dt
            d = tgt[a] - pos[a]
            if d > step:
                d = step
            elif d < -step:
                d = -step
            pos[a] += d
        G[G_PAD_WET] += (pos[A_PAD] - G[G_PAD_WET]) * min(dt / P.pad_tau, 1.0)

        # --- heat-recovery ventilators: the first stage of minimum ventilation while the
        # house is heated; the side-wall fans deliver the rest of the commanded flow
        q_hrv = 0.0
        sw_run = pos[A_SW]
        t_hrv = t_out
        if P.hrv_q > 0.0 and pos[A_TU] <= 0.0 and pos[A_SW] > 0.0:
            t_house = 0.0
            for z in range(nz):
                t_house += Z[TA, z] / nz
            if t_out < t_house - 1.0:
                q_fans = P.sw_n * P.sw_q0
                q_hrv = min(pos[A_SW] * q_fans, P.hrv_q)
                sw_run = max(pos[A_SW] - q_hrv / q_fans, 0.0)
                t_hrv = t_out + P.hrv_eff * (t_house - t_out)

        # --- airflow network (re-solved only when an actuator moved)
        if fc[FC_VALID] == 0.0 or fc[FC_SW] != sw_run or fc[FC_TU] != pos[A_TU] or fc[FC_IN] != pos[A_IN]:
            tun_open = P.tunnel_open * min(1.0, 1.25 * pos[A_TU])
            dp, qsw, qtu, qside, qtun = ventilation_state(
                sw_run,
                P.sw_n,
                P.sw_q0,
                P.sw_dps,
                P.sw_min,
                pos[A_TU],
                P.tu_n,
                P.tu_q0,
                P.tu_dps,
                P.tu_min,
                pos[A_IN] * P.inlet_cda + P.leak_cda,
                tun_open,
                P.pad_area,
                P.pad_k,
                rho,
            )
            fc[FC_SW] = sw_run
            fc[FC_TU] = pos[A_TU]
            fc[FC_IN] = pos[A_IN]
            fc[FC_DP] = dp
            fc[FC_QSW] = qsw
            fc[FC_QTU] = qtu
            fc[FC_QSIDE] = qside
            fc[FC_QTUN] = qtun
            fc[FC_VALID] = 1.0
        dp = fc[FC_DP]
        qsw = fc[FC_QSW]
        qtu = fc[FC_QTU]
        qside = fc[FC_QSIDE]
        qtun = fc[FC_QTUN]
        dp_wind = 0.5 * rho * 0.3 * wind * wind
        qnat = 0.0
        if dp_wind > dp:
            qnat = P.leak_cda * np.sqrt(2.0 * (dp_wind - dp) / rho)
        fan_kw = fan_group_power(sw_run, P.sw_n, P.sw_kw, P.sw_min) + fan_group_power(
            pos[A_TU], P.tu_n, P.tu_kw, P.tu_min
        )
        if q_hrv > 0.0:
            fan_kw += P.hrv_kw * q_hrv / P.hrv_q

        refresh = (int(t / dt + 0.5) % SLOW_EVERY) == 0 or slow[SL_AEXP, 0] == 0.0

        # --- supply air through the pads
        t_tsup = t_out
        w_tsup = w_out
        pad_evap = 0.0
        if G[G_PAD_WET] > 1e-3 and qtun > 0.0 and P.pad_area > 0.0:
            eff = pad_efficiency(P.pad_eta, P.pad_vd, qtun / P.pad_area) * G[G_PAD_WET]
            if refresh or fc[FC_TWB_T] != 1.0:
                fc[FC_TWB] = wet_bulb(t_out, w_out, P.p_atm)
                fc[FC_TWB_T] = 1.0
            twb = fc[FC_TWB]
            t_tsup = t_out - eff * (t_out - twb)
            w_tsup = w_out + (CP_AIR + 1860.0 * w_out) * (t_out - t_tsup) / H_FG
            pad_evap = rho * qtun * (w_tsup - w_out)

        # --- zone flows: side inlets and side fans spread evenly, tunnel along the axis
        in_side = (qside + qnat) / nz
        ex_side = (qsw + qnat) / nz
        Fa[0] = qtun
        for z in range(nz):
            Fa[z + 1] = Fa[z] + in_side - ex_side - (qtu if z == nz - 1 else 0.0)
        Fa[nz] = 0.0

        # --- heaters: brooders first, forced-air for the rest
        q_heat = pos[A_HT] * (P.brooder_w + P.forced_w)
        q_brood = min(q_heat, P.brooder_w)
        q_forced = q_heat - q_brood
        n_forced = np.ceil(q_forced / P.forced_unit_w - 1e-9) if q_forced > 0 else 0.0
        fuel = q_heat / (P.lhv * P.heater_eff)
        co2_comb = P.heater_products * fuel * CO2_KG_PER_KG_PROPANE / RHO_CO2 / nz
        w_comb = P.heater_products * fuel * H2O_KG_PER_KG_PROPANE / nz

        # --- birds (bird-weighted effective temperature from the previous state)
        m = G[G_MASS]
        alive = G[G_ALIVE]
        target = ross_target_temperature(age)
        tb = 0.0
        ta_b = 0.0
        slope = chill_slope(age)
        hpu = hpu_per_bird(m)
        for z in range(nz):
            vz = 0.15 + abs(0.5 * (Fa[z] + Fa[z + 1])) / P.cross_section
            v[z] = vz
            teff[z] = Z[TA, z] - wind_chill_from_slope(slope, vz, Z[TA, z])
            tb += Z[OCC, z] * teff[z]
            ta_b += Z[OCC, z] * Z[TA, z]
        act = max(act_light * (1.0 + G[G_ACT]), 0.2)
        huddle = 1.0 - 0.08 * max(0.0, 2.0 * G[G_CLUSTER] - 1.0)
        cover_total = alive * FOOTPRINT_3KG * (m / 3.0) ** (2.0 / 3.0) / (Af * nz)
        feed_rate = 0.0
        ph_age = P.ph_slope * age

        # sol-air temperatures (ASHRAE): absorbed sun minus long-wave loss to the sky
        hout = 5.7 + 3.8 * wind
        tsa_roof = t_out + (P.roof_alpha * roof_poa - P.h_rad * (t_out - t_sky)) / hout
        tsa_wall = t_out + (P.wall_alpha * wall_poa - 0.5 * P.h_rad * (t_out - t_sky)) / hout
        u_roof = P.a_ceiling / (P.r_ceiling + 1.0 / hout)
        u_wall = P.a_wall / (P.r_wall + 1.0 / hout)

        # --- per-zone balances
        for z in range(nz):
            ta = Z[TA, z]
            nb = alive * Z[OCC, z]
            scale = P.heat_scale * hpu * act * huddle
            phi_t = scale * cigr_total_per_hpu(ta)
            # CIGR's sensible share, read at the temperature relative to the age's comfort
            # temperature (chicks at 30 °C are thermoneutral, not heat-stressed; birds.py)
            phi_sh = phi_t * cigr_sensible_fraction(comfort_referenced_temperature(ta, target))
            phi_sa = min(phi_sh / HOUSE_LEVEL_SENSIBLE, 0.95 * phi_t)
            q_bird = nb * phi_sa
            moist = nb * (phi_t - phi_sa) / H_FG
            co2_a, co2_m = co2_production(nb * phi_t, m)
            hin = P.h_in0 + P.h_inv * v[z]
            q_ro = u_roof * (tsa_roof - Z[TC, z])
            q_ra = hin * P.a_ceiling * (Z[TC, z] - ta)
            q_wo = u_wall * (tsa_wall - Z[TW, z])
            q_wa = hin * P.a_wall * (Z[TW, z] - ta)
            g_end = P.g_end[z] + P.g_curtain[z] * (1.0 - min(1.0, 1.25 * pos[A_TU]))
            q_end = g_end * (t_out - ta)
            tl = Z[TL, z]
            if refresh:
                cover = min(cover_total, 0.9)
                a_exp = Af * (1.0 - 0.5 * cover)
                mc_wb = Z[LW, z] / (Z[LW, z] + Z[LD, z])
                aw = litter_water_activity(mc_wb)
                # vapour leaves through the surface layer (thin crust plus the dry layer of
                # falling-rate drying) and the air film (Lewis analogy h_m = h / (rho cp))
                r_layer = litter_vapour_resistance(
                    mc_wb, tl, P.litter_depth, P.litter_porosity, P.litter_mc_crit, P.litter_mc_dry, P.litter_rs
                )
                r_air = rho_cp / hin
                slow[SL_AEXP, z] = a_exp
                slow[SL_RVS, z] = saturation_pressure(tl) * aw / (R_VAP * (tl + 273.15))
                slow[SL_EVAP, z] = a_exp / (r_air + r_layer)
                ph = P.ph[z] + ph_age
                water_eq = Z[LW, z] / 1000.0 + P.sorption_kd * Z[LD, z]
                slow[SL_CS, z] = surface_gas_concentration(Z[TN, z] / water_eq, tl, ph)
                # NH3 takes the same path as the vapour (ammonia.py)
                slow[SL_KGA, z] = mass_transfer_coefficient(r_air, r_layer, tl) * a_exp
                slow[SL_KU, z] = uric_acid_rate(P.k_uric, tl, mc_wb)
            a_exp = slow[SL_AEXP, z]
            q_la = hin * a_exp * (tl - ta)
            q_lg = P.g_litter_ground * (Z[TL, z] - Z[TG, z])
            q_gd = P.g_ground_deep * (P.t_deep - Z[TG, z])
            # litter evaporation through the surface layer and air film (coefficients above)
            pw_air = P.p_atm * Z[HW, z] / (0.621945 + Z[HW, z])
            rv_a = pw_air / (R_VAP * (ta + 273.15))
            evap = slow[SL_EVAP, z] * (slow[SL_RVS, z] - rv_a)
            # heaters in this zone
            qh_air = (q_brood * (1.0 - P.brooder_rad) + q_forced) / nz
            qh_lit = q_brood * P.brooder_rad / nz
            # advection, upwind at internal faces
            left_T = t_tsup if z == 0 else (Z[TA, z - 1] if Fa[z] >= 0 else ta)
            left_W = w_tsup if z == 0 else (Z[HW, z - 1] if Fa[z] >= 0 else Z[HW, z])
            left_C = P.co2_out if z == 0 else (Z[CO2, z - 1] if Fa[z] >= 0 else Z[CO2, z])
            left_N = 0.0 if z == 0 else (Z[NH3, z - 1] if Fa[z] >= 0 else Z[NH3, z])
            if z < nz - 1 and Fa[z + 1] < 0:
                rT, rW, rC, rN = Z[TA, z + 1], Z[HW, z + 1], Z[CO2, z + 1], Z[NH3, z + 1]
            else:
                rT, rW, rC, rN = ta, Z[HW, z], Z[CO2, z], Z[NH3, z]
            ex = ex_side + (qtu if z == nz - 1 else 0.0)
            advT = in_side * t_out + Fa[z] * left_T - Fa[z + 1] * rT - ex * ta
            advW = in_side * w_out + Fa[z] * left_W - Fa[z + 1] * rW - ex * Z[HW, z]
            advC = in_side * P.co2_out + Fa[z] * left_C - Fa[z + 1] * rC - ex * Z[CO2, z]
            advN = Fa[z] * left_N - Fa[z + 1] * rN - ex * Z[NH3, z]
            if q_hrv > 0.0:  # balanced: supply preheated in the cores, the same flow exhausted
                qz = q_hrv / nz
                advT += qz * (t_hrv - ta)
                advW += qz * (w_out - Z[HW, z])
                advC += qz * (P.co2_out - Z[CO2, z])
                advN -= qz * Z[NH3, z]
            mixT = 0.0
            mixW = 0.0
            mixC = 0.0
            mixN = 0.0
            if z > 0:
                mixT += P.mixing * (Z[TA, z - 1] - ta)
                mixW += P.mixing * (Z[HW, z - 1] - Z[HW, z])
                mixC += P.mixing * (Z[CO2, z - 1] - Z[CO2, z])
                mixN += P.mixing * (Z[NH3, z - 1] - Z[NH3, z])
            if z < nz - 1:
                mixT += P.mixing * (Z[TA, z + 1] - ta)
                mixW += P.mixing * (Z[HW, z + 1] - Z[HW, z])
                mixC += P.mixing * (Z[CO2, z + 1] - Z[CO2, z])
                mixN += P.mixing * (Z[NH3, z + 1] - Z[NH3, z])
            # ammonia: uric acid -> TAN -> gas
            rho_n = nh3_density(ta, P.p_atm)
            ca = Z[NH3, z] * 1e-6 * rho_n
            jn = slow[SL_KGA, z] * (slow[SL_CS, z] - ca)
            emit[z] = jn
            ku = slow[SL_KU, z]
            zfeed = nb * P.intake_g[day] / 1000.0 / 86400.0
            feed_rate += zfeed
            n_ex = zfeed * P.n_excr_per_feed
            water_in = zfeed * (P.drop_water_per_feed + P.spill_per_feed)

            dZ[TA, z] = (
                rho_cp * (advT + mixT) + q_ra + q_wa + q_la + q_bird * (1 - BIRD_TO_LITTER) + qh_air + q_end
            ) / P.c_air
            dZ[TC, z] = (q_ro - q_ra) / P.c_roof
            dZ[TW, z] = (q_wo - q_wa) / P.c_wall
            dZ[TL, z] = (q_bird * BIRD_TO_LITTER + qh_lit - q_la - q_lg - evap * H_FG) / P.c_litter
            dZ[TG, z] = (q_lg + q_gd) / P.c_ground
            dZ[HW, z] = (rho * (advW + mixW) + moist + evap + w_comb) / (rho * V)
            dZ[CO2, z] = (advC + mixC + 1e6 * (co2_a + co2_m + co2_comb)) / V
            dZ[NH3, z] = (advN + mixN + 1e6 * jn / rho_n) / V
            dZ[LW, z] = water_in - evap
            dZ[LD, z] = zfeed * P.manure_dm_per_feed
            dZ[UN, z] = URIC_SHARE * n_ex - ku * Z[UN, z]
            # a litter acidifier binds TAN as non-volatile ammonium until its acid is spent
            bind = 0.0
            if Z[BN, z] < P.acid_cap[z]:
                bind = min(P.k_bind * Z[TN, z], (P.acid_cap[z] - Z[BN, z]) / dt)
            dZ[TN, z] = ku * Z[UN, z] - jn * (M_N / M_NH3) - bind
            dZ[BN, z] = bind

            # boundary fluxes for the conservation checks
            bal[B_E_VENT] += dt * rho_cp * (advT)
            bal[B_E_BIRD] += dt * q_bird
            bal[B_E_HEAT] += dt * (qh_air + qh_lit)
            bal[B_E_ROOF] += dt * q_ro
            bal[B_E_WALL] += dt * q_wo
            bal[B_E_END] += dt * q_end
            bal[B_E_DEEP] += dt * q_gd
            bal[B_E_EVAP] -= dt * evap * H_FG
            bal[B_W_VENT] += dt * rho * advW
            bal[B_W_BIRD] += dt * moist
            bal[B_W_COMB] += dt * w_comb
            bal[B_W_LITTER_IN] += dt * water_in
            bal[B_C_VENT] += dt * advC * 1e-6
            bal[B_C_SRC] += dt * (co2_a + co2_m + co2_comb)
            bal[B_N_VENT] += dt * advN * 1e-6
            bal[B_N_EMIT_M3] += dt * jn / rho_n
            bal[B_N_EXCR] += dt * URIC_SHARE * n_ex
            bal[B_N_EMIT_KGN] += dt * jn * (M_N / M_NH3)

        # --- integrate zone states
        for z in range(nz):
            for r in range(OCC):
                Z[r, z] += dt * dZ[r, z]
            # condensation: supersaturation drips onto the litter, latent heat to the air
            ps = saturation_pressure(Z[TA, z])
            ws = 0.621945 * ps / (P.p_atm - ps)
            if Z[HW, z] > ws:
                mcond = (Z[HW, z] - ws) * rho * V
                Z[HW, z] = ws
                Z[LW, z] += mcond
                Z[TA, z] += mcond * H_FG / P.c_air
                bal[B_E_COND] += mcond * H_FG
            pw = P.p_atm * Z[HW, z] / (0.621945 + Z[HW, z])
            rh_z[z] = min(100.0 * pw / ps, 100.0)

        # --- flock: distribution, huddling, growth, intake, mortality, activity
        ssum = 0.0
        for z in range(nz):
            dev = (teff[z] - target) / P.occ_scale
            occ_t[z] = np.exp(-0.5 * dev * dev)
            ssum += occ_t[z]
        for z in range(nz):
            tgt_occ = 0.5 / nz + 0.5 * occ_t[z] / ssum
            Z[OCC, z] += (tgt_occ - Z[OCC, z]) * dt / P.occ_tau
        cl_t = 1.0 / (1.0 + np.exp(-(target - tb) / 1.0))
        G[G_CLUSTER] += (cl_t - G[G_CLUSTER]) * dt / 600.0
        pant_t = 1.0 / (1.0 + np.exp(-(tb - target - 4.0) / 1.5))
        G[G_PANT] += (pant_t - G[G_PANT]) * dt / 300.0
        nh3_b = 0.0
        co2_b = 0.0
        rh_b = 0.0
        nh3_any = 0.0
        co2_any = 0.0
        rh_any = 0.0
        for z in range(nz):
            nh3_b += Z[OCC, z] * Z[NH3, z]
            co2_b += Z[OCC, z] * Z[CO2, z]
            rh_b += Z[OCC, z] * rh_z[z]
            nh3_any = max(nh3_any, Z[NH3, z])
            co2_any = max(co2_any, Z[CO2, z])
            rh_any = max(rh_any, rh_z[z])
        s_gain = max(0.0, 1.0 - 0.03 * max(0.0, target - 2.0 - tb) - 0.05 * max(0.0, tb - target - 3.0))
        s_gain *= max(0.0, 1.0 - 0.0015 * max(0.0, nh3_b - 10.0))
        dwdt = P.growth_factor * (P.weight_g[day + 1] - P.weight_g[day]) / 1000.0 / 86400.0
        G[G_MASS] += dt * dwdt * s_gain
        f_int = (1.0 + 0.015 * max(0.0, target - tb)) * max(0.3, 1.0 - 0.03 * max(0.0, tb - target - 3.0))
        G[G_FEED] += dt * feed_rate * f_int
        hazard = P.mort_week1 if age < 7.0 else P.mort_later
        if refresh:
            fc[FC_STRESS] = 0.0
            if tb > 27.0:
                twb_b = wet_bulb(ta_b, saturation_humidity_ratio(ta_b, P.p_atm) * rh_b / 100.0, P.p_atm)
                thi = thi_tao_xin(ta_b, twb_b) - (ta_b - tb)
                fc[FC_STRESS] = max(thi - 31.0, 0.0)
        heat_stress = fc[FC_STRESS]
        hazard += 0.0005 * heat_stress * heat_stress * (m / 3.0) / 3600.0
        if age < 14.0 and tb < target - 6.0:
            cold = target - 6.0 - tb
            hazard += 2e-5 * cold * cold / 3600.0
        deaths = alive * hazard * dt
        G[G_ALIVE] -= deaths
        G[G_DEAD] += deaths
        G[G_ACT] += -G[G_ACT] * dt / P.act_tau + P.act_sd * np.sqrt(2.0 * dt / P.act_tau) * normal(rs, rc)

        # --- KPIs (bird level)
        kpi[K_TIME] += dt
        if target - P.tnz_below <= tb <= target + P.tnz_above:
            kpi[K_TNZ] += dt
        elif tb < target - P.tnz_below:
            kpi[K_BELOW] += dt
        else:
            kpi[K_ABOVE] += dt
        if P.fixed_lo <= tb <= P.fixed_hi:
            kpi[K_FIXED] += dt
        # worst zone: every zone's felt temperature inside the band (each zone holds birds)
        all_tnz = True
        all_fixed = True
        for z in range(nz):
            if teff[z] < target - P.tnz_below or teff[z] > target + P.tnz_above:
                all_tnz = False
            if teff[z] < P.fixed_lo or teff[z] > P.fixed_hi:
                all_fixed = False
        if all_tnz:
            kpi[K_TNZ_ALL] += dt
        if all_fixed:
            kpi[K_FIXED_ALL] += dt
        if nh3_b > P.nh3_max:
            kpi[K_NH3] += dt
            kpi[K_NH3_DOSE] += dt * (nh3_b - P.nh3_max)
        if nh3_any > P.nh3_max:
            kpi[K_NH3_ANY] += dt
            kpi[K_NH3_DOSE_ANY] += dt * (nh3_any - P.nh3_max)
        if age < 7.0 and rh_b < P.rh_brooding_min:
            kpi[K_RH_LOW_WK1] += dt
        if co2_b > P.co2_max:
            kpi[K_CO2] += dt
        if co2_any > P.co2_max:
            kpi[K_CO2_ANY] += dt
        if rh_b > P.rh_max:
            kpi[K_RH] += dt
        if rh_any > P.rh_max:
            kpi[K_RH_ANY] += dt
        kpi[K_FAN_J] += dt * fan_kw * 1e3
        kpi[K_HEAT_J] += dt * q_heat
        kpi[K_FUEL_KG] += dt * fuel
        kpi[K_WATER_KG] += dt * pad_evap * (1.0 + P.pad_bleed)
        kpi[K_PUMP_J] += dt * P.pad_kw * 1e3 * pos[A_PAD]
        kpi[K_BLOWER_J] += dt * n_forced * P.forced_fan_kw * 1e3
        elec_kw = fan_kw + P.pad_kw * pos[A_PAD] + n_forced * P.forced_fan_kw
        e_sum = 0.0
        for z in range(nz):
            e_sum += emit[z]
        kpi[K_NH3_EMIT_KG] += dt * e_sum
        kpi[K_FEED_KG] += dt * feed_rate * f_int
        if heat_stress > 0:
            kpi[K_HEAT_STRESS] += dt

        t_new = t + dt
        G[G_T] = t_new

        # --- sensors
        G[G_SAMPLE_I] += 1.0
        if G[G_SAMPLE_I] >= P.sample_every:
            G[G_SAMPLE_I] = 0.0
            for c in range(nch):
                kind = P.sensor_kind[c]
                zc = P.sensor_zone[c]
                if kind == S_TEMP:
                    truth = Z[TA, zc]
                elif kind == S_RH:
                    truth = rh_z[zc]
                elif kind == S_CO2:
                    truth = Z[CO2, zc]
                elif kind == S_NH3:
                    truth = Z[NH3, zc]
                elif kind == S_TOUT:
                    truth = t_out
                elif kind == S_RHOUT:
                    truth = rh_out
                elif kind == S_DP:
                    truth = dp
                else:
                    truth = np.nan
                sens_y[c] += P.sensor_alpha[c] * (truth - sens_y[c])
                val = (
                    sens_y[c] * (1.0 + P.sensor_gain_drift[c] * t_new)
                    + sens_bias[c]
                    + P.sensor_drift[c] * t_new
                    + P.sensor_noise[c] * normal(rs, rc)
                )
                for fi in range(faults.shape[0]):
                    if int(faults[fi, 0]) != c or t_new < faults[fi, 2] or t_new >= faults[fi, 3]:
                        continue
                    fk = int(faults[fi, 1])
                    if fk == F_DRIFT:
                        val += faults[fi, 4] * (t_new - faults[fi, 2]) / 3600.0
                    elif fk == F_STUCK:
                        if np.isnan(stuck[fi]):
                            stuck[fi] = val
                        val = stuck[fi]
                    elif fk == F_DROPOUT:
                        val = np.nan
                    elif fk == F_SPIKES:
                        if uniform(rs) < faults[fi, 5]:
                            val += faults[fi, 4] * (1.0 if uniform(rs) < 0.5 else -1.0)
                    elif fk == F_NAN:
                        if uniform(rs) < faults[fi, 5]:
                            val = np.nan
                if not np.isnan(val):
                    res = P.sensor_res[c]
                    if res > 0:
                        val = np.round(val / res) * res
                    val = min(max(val, P.sensor_lo[c]), P.sensor_hi[c])
                meas_out[n_rows, c] = val
            meas_out[n_rows, nch] = t_new
            for a in range(NA):
                meas_out[n_rows, nch + 1 + a] = pos[a]
            meas_out[n_rows, nch + 1 + NA] = 0.0 if dark else 1.0
            n_rows += 1

        # --- truth log (means over the log interval)
        log_sum[0] += tb
        log_sum[1] += ta_b
        tm = 0.0
        lmc = 0.0
        tlm = 0.0
        vb = 0.0
        for z in range(nz):
            tm += Z[TA, z] / nz
            lmc += Z[LW, z] / (Z[LW, z] + Z[LD, z]) / nz
            tlm += Z[TL, z] / nz
            vb += Z[OCC, z] * v[z]
        log_sum[2] += tm
        log_sum[3] += rh_b
        log_sum[4] += co2_b
        log_sum[5] += nh3_b
        log_sum[6] += nh3_any
        log_sum[7] += qsw + qtu + qnat
        log_sum[8] += t_out
        log_sum[9] += rh_out
        log_sum[10] += ghi
        log_sum[11] += dp
        log_sum[12] += fan_kw
        log_sum[13] += q_heat / 1e3
        log_sum[14] += pad_evap
        log_sum[15] += G[G_MASS] * 1000.0
        log_sum[16] += G[G_ALIVE]
        log_sum[17] += act
        log_sum[18] += G[G_CLUSTER]
        log_sum[19] += G[G_PANT]
        log_sum[20] += lmc
        log_sum[21] += tlm
        log_sum[22] += vb
        log_sum[23] += target
        log_sum[24] += 0.0 if dark else 1.0
        log_sum[25] += e_sum * 1000.0
        tan_tot = 0.0
        for z in range(nz):
            tan_tot += Z[TN, z]
        log_sum[26] += tan_tot
        log_sum[27] += elec_kw
        for z in range(nz):
            log_sum[NLS + z] += Z[TA, z]
            log_sum[NLS + nz + z] += rh_z[z]
            log_sum[NLS + 2 * nz + z] += Z[CO2, z]
            log_sum[NLS + 3 * nz + z] += Z[NH3, z]
            log_sum[NLS + 4 * nz + z] += Z[OCC, z]
            log_sum[NLS + 5 * nz + z] += v[z]
        G[G_LOG_N] += 1.0
        if G[G_LOG_N] >= P.log_every:
            li = int(G[G_LOG_I])
            if li < log_out.shape[0]:
                log_out[li, 0] = t_new
                for c in range(log_sum.shape[0]):
                    log_out[li, c + 1] = log_sum[c] / G[G_LOG_N]
                    log_sum[c] = 0.0
            G[G_LOG_I] += 1.0
            G[G_LOG_N] = 0.0
    return n_rows
