"""Translate a validated :class:`HouseConfig` into the flat parameters of the truth kernel.

This is where the engineering derivations live (areas, capacitances, conductances); the
values and their sources are tabulated in ``docs/testbed.md``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from flocktwin.config.models import HouseConfig, SensorNoise
from flocktwin.testbed.layout import FAULT_KINDS, S_CO2, S_DP, S_NH3, S_RH, S_RHOUT, S_TEMP, S_TOUT
from flocktwin.testbed.physics.birds import ross_daily_intake_table, ross_daily_weight_table
from flocktwin.testbed.physics.psychro import CP_AIR, R_DRY


class KernelParams(NamedTuple):
    nz: int
    dt: float
    p_atm: float
    rho: float
    rho_cp: float
    zone_volume: float
    zone_floor: float
    cross_section: float
    c_air: float
    c_roof: float
    c_wall: float
    c_litter: float
    c_ground: float
    a_ceiling: float
    a_wall: float
    r_ceiling: float
    r_wall: float
    g_end: np.ndarray  # W/K per zone, solid end walls
    g_curtain: np.ndarray  # W/K per zone, closed tunnel curtain
    h_in0: float
    h_inv: float
    roof_alpha: float
    wall_alpha: float
    h_rad: float
    g_litter_ground: float
    g_ground_deep: float
    t_deep: float
    litter_dry_kg: float
    litter_rs: float  # s/m, thin surface crust (vapour)
    litter_depth: float  # m
    litter_porosity: float  # -
    litter_mc_crit: float  # wet basis, onset of the dry surface layer
    litter_mc_dry: float  # wet basis, dry layer through the full depth
    mixing: float
    sw_n: float
    sw_q0: float
    sw_dps: float
    sw_kw: float
    sw_min: float
    tu_n: float
    tu_q0: float
    tu_dps: float
    tu_kw: float
    tu_min: float
    inlet_cda: float
    leak_cda: float
    tunnel_open: float
    pad_area: float
    pad_k: float
    pad_eta: float
    pad_vd: float
    pad_bleed: float
    pad_kw: float
    pad_tau: float
    brooder_w: float
    forced_w: float
    forced_unit_w: float
    forced_fan_kw: float
    brooder_rad: float
    lhv: float
    heater_eff: float  # heat delivered per unit of fuel LHV [-]
    heater_products: float  # 1: combustion CO2 and water stay in the house, 0: vented [-]
    hrv_q: float  # heat-recovery ventilators' balanced flow, all units [m³/s]
    hrv_eff: float  # their sensible effectiveness as built [-]
    hrv_kw: float  # their electric power at full flow, all units [kW]
    acid_cap: np.ndarray  # per zone: ammoniacal N the acidifier can bind [kg N]
    k_bind: float  # rate at which the acid binds the litter's TAN [1/s]
    act_rate: np.ndarray  # fraction/s
    birds_placed: float
    heat_scale: float
    dark_factor: float
    act_sd: float
    act_tau: float
    occ_tau: float
    occ_scale: float
    mort_week1: float  # 1/s
    mort_later: float  # 1/s
    weight_g: np.ndarray  # daily Ross weight, days 0..70
    intake_g: np.ndarray  # daily Ross intake
    dark_hours: np.ndarray  # darkness per day of age, days 0..70
    dark_start_h: float
    k_uric: float  # 1/s at 25 °C, 25 % MC
    sorption_kd: float  # m³ water-equivalent per kg dry litter
    ph: np.ndarray  # per zone at placement
    ph_slope: float  # 1/d
    n_excr_per_feed: float  # kg N excreted per kg feed
    drop_water_per_feed: float  # kg water in droppings per kg feed
    spill_per_feed: float
    manure_dm_per_feed: float
    co2_out: float
    tnz_below: float
    tnz_above: float
    fixed_lo: float
    fixed_hi: float
    nh3_max: float
    co2_max: float
    rh_max: float
    rh_brooding_min: float  # week-1 RH floor scored by the KPIs [%]
    growth_factor: float  # as-built daily gain relative to the Ross objective [-]
    sensor_kind: np.ndarray  # int per channel
    sensor_zone: np.ndarray  # int per channel
    sensor_alpha: np.ndarray  # first-order filter factor per step
    sensor_noise: np.ndarray
    sensor_drift: np.ndarray  # unit/s
    sensor_gain_drift: np.ndarray  # 1/s
    sensor_res: np.ndarray
    sensor_lo: np.ndarray
    sensor_hi: np.ndarray
    sample_every: int
    log_every: int


# Sodium bisulfate: one mole of H+ (pKa of HSO4- 1.99) per 120.06 g binds one mole of NH3
# as NH4+; 14.007 g N per mole.
ACID_N_PER_KG = {"none": 0.0, "sodium_bisulfate": 14.007 / 120.06}
ACID_BINDING_PER_S = 1.0 / 600.0  # dissolved acid meets NH3 in the litter water within minutes


def acid_capacity(treat, nz: int, zone_floor: float, utilisation: float) -> np.ndarray:
    """Ammoniacal N the acidifier can bind, per zone, from the pad end. [kg N]

    treat: the placement sheet's ``LitterTreatmentConfig``; zone_floor [m²]; utilisation:
    share of the acid that meets ammonia rather than the litter's other bases [-]."""
    share = np.clip(treat.area_fraction * nz - np.arange(nz), 0.0, 1.0)
    return ACID_N_PER_KG[treat.product] * treat.rate_kg_m2 * zone_floor * share * utilisation


N_EXCRETED_PER_FEED = 0.034 * 0.45  # 3.4 % N in feed (21 % CP), 55 % retained
DROPPINGS_WATER_PER_FEED = 0.5  # kg/kg; cross-checked against CIGR house-level latent heat
MANURE_DM_PER_FEED = 0.25  # excreta dry matter per kg feed (digestibility ~75 %)
SPILL_PER_FEED = 0.036  # 2 % of a water intake of 1.8 kg per kg feed
# week-1 RH floor the KPIs score (rh_hours_below_45pct_week1): Aviagen (2018) recommends 60-70 %
# on days 1-3 and 50-60 % after; 45 % marks air dry enough to dehydrate chicks
RH_BROODING_MIN_PCT = 45.0


def sensor_channels(cfg: HouseConfig) -> list[tuple[str, int, float, str, SensorNoise | None]]:
    """Measured channels: (name, kind, position [m], unit, noise model)."""
    s = cfg.sensors
    ch: list[tuple[str, int, float, str, SensorNoise | None]] = []
    for i, x in enumerate(s.climate_positions_m):
        ch.append((f"temp_{i + 1}", S_TEMP, x, "°C", s.temperature))
    for i, x in enumerate(s.climate_positions_m):
        ch.append((f"rh_{i + 1}", S_RH, x, "%", s.humidity))
    for i, x in enumerate(s.gas_positions_m):
        ch.append((f"co2_{i + 1}", S_CO2, x, "ppm", s.co2))
    for i, x in enumerate(s.gas_positions_m):
        ch.append((f"nh3_{i + 1}", S_NH3, x, "ppm", s.nh3))
    ch.append(("t_out", S_TOUT, 0.0, "°C", s.temperature))
    ch.append(("rh_out", S_RHOUT, 0.0, "%", s.humidity))
    # static pressure transducer, +-1 Pa class
    dp = SensorNoise(bias_sd=0.5, bias_max=1.0, noise_sd=0.3, tau_s=1.0, resolution=0.1, range_min=0.0, range_max=250.0)
    ch.append(("static_pressure", S_DP, 0.0, "Pa", dp))
    return ch


def fault_table(cfg: HouseConfig) -> np.ndarray:
    names = [c[0] for c in sensor_channels(cfg)]
    rows = []
    for f in cfg.sensors.faults:
        if f.channel not in names:
            raise ValueError(f"sensors.faults: unknown channel {f.channel!r}; known: {names}")
        t0 = f.start_h * 3600.0
        rows.append(
            [
                names.index(f.channel),
                FAULT_KINDS[f.kind],
                t0,
                t0 + f.duration_h * 3600.0,
                f.magnitude,
                f.probability,
            ]
        )
    return np.array(rows, dtype=np.float64).reshape(-1, 6)


def build_params(
    cfg: HouseConfig,
    p_atm: float,
    t_deep: float,
    rng: np.random.Generator,
    heater_output_factor: float = 1.0,
    growth_factor: float = 1.0,
) -> KernelParams:
    """The kernel parameters of the (as-built) scenario ``cfg``; the two factors are the
    as-built draws that are not a field of the scenario (see :mod:`flocktwin.testbed.asbuilt`)."""
    g, env, fl, eq, fk = cfg.geometry, cfg.envelope, cfg.floor, cfg.equipment, cfg.flock
    sc = cfg.scenario
    nz = g.n_zones
    dt = sc.step_s
    rho = p_atm / (R_DRY * 293.15)
    rho_cp = rho * CP_AIR
    zl = g.length_m / nz
    floor = g.length_m * g.width_m
    zone_floor = floor / nz
    zone_volume = zone_floor * g.mean_height_m
    ceiling = zone_floor / np.cos(np.radians(g.roof_pitch_deg)) if g.mean_height_m < 4.5 else zone_floor
    wall = 2.0 * zl * g.sidewall_height_m
    end_area = g.width_m * g.mean_height_m
    curtain = min(eq.tunnel_opening_m2, 0.9 * 2 * zl * g.sidewall_height_m)
    g_end = np.zeros(nz)
    g_end[0] = end_area / (env.wall_rsi + 0.17)
    g_end[-1] = end_area / (env.wall_rsi + 0.17) * 1.5  # fan shutters leak heat
    g_curtain = np.zeros(nz)
    g_curtain[0] = curtain / (env.curtain_rsi + 0.17)
    litter_dry = zone_floor * fl.litter_depth_m * fl.litter_dry_density_kg_m3
    mc = fl.litter_initial_moisture_wb
    litter_water = litter_dry * mc / (1 - mc)
    c_litter = litter_dry * 1700.0 + litter_water * 4180.0
    c_ground = zone_floor * fl.soil_depth_m * fl.soil_heat_capacity_mj_m3k * 1e6
    g_lg = zone_floor / (
        fl.litter_depth_m / (2 * fl.litter_conductivity_w_mk) + fl.soil_depth_m / (2 * fl.soil_conductivity_w_mk)
    )
    g_gd = zone_floor / (fl.soil_depth_m / (2 * fl.soil_conductivity_w_mk) + fl.deep_ground_resistance_m2k_w)
    pads = eq.pads
    heaters = eq.heaters
    act_rate = (
        np.array(
            [
                eq.sidewall_fans.rate_pct_s,
                eq.tunnel_fans.rate_pct_s,
                eq.inlets.rate_pct_s,
                heaters.rate_pct_s,
                100.0,
            ]
        )
        / 100.0
    )
    dark = np.zeros(71)
    for day0, hours in fk.lighting:
        dark[day0:] = hours
    chans = sensor_channels(cfg)
    zone_of = lambda x: min(int(x / zl), nz - 1)  # noqa: E731
    kinds = np.array([c[1] for c in chans], dtype=np.int64)
    zones = np.array([zone_of(c[2]) for c in chans], dtype=np.int64)
    noise = [c[4] for c in chans]
    tau = np.array([n.tau_s for n in noise])
    sample_dt = cfg.sensors.sample_period_s
    alpha = np.where(tau > 0, 1.0 - np.exp(-sample_dt / np.maximum(tau, 1e-9)), 1.0)
    ph = (
        fl.litter_ph + rng.normal(0.0, fl.litter_ph_zone_sd, nz)
        if fl.litter_ph_zone_sd > 0
        else np.full(nz, fl.litter_ph)
    )
    sample_every = max(1, round(sample_dt / dt))
    if abs(sample_every * dt - sample_dt) > 1e-9:
        raise ValueError("sensors.sample_period_s must be a multiple of scenario.step_s")
    log_every = max(1, round(sc.log_interval_s / dt))
    if abs(log_every * dt - sc.log_interval_s) > 1e-9:
        raise ValueError("scenario.log_interval_s must be a multiple of scenario.step_s")
    return KernelParams(
        nz=nz,
        dt=dt,
        p_atm=p_atm,
        rho=rho,
        rho_cp=rho_cp,
        zone_volume=zone_volume,
        zone_floor=zone_floor,
        cross_section=g.tunnel_cross_section_m2,
        c_air=rho_cp * zone_volume + env.equipment_heat_capacity_mj_k * 1e6 / nz,
        c_roof=ceiling * env.ceiling_heat_capacity_kj_m2k * 1e3,
        c_wall=wall * env.wall_heat_capacity_kj_m2k * 1e3,
        c_litter=c_litter,
        c_ground=c_ground,
        a_ceiling=ceiling,
        a_wall=wall,
        r_ceiling=env.ceiling_rsi,
        r_wall=env.wall_rsi,
        g_end=g_end,
        g_curtain=g_curtain,
        h_in0=env.h_inside_w_m2k,
        h_inv=env.h_inside_per_ms,
        roof_alpha=env.roof_solar_absorptance,
        wall_alpha=env.wall_solar_absorptance,
        h_rad=5.0,
        g_litter_ground=g_lg,
        g_ground_deep=g_gd,
        t_deep=t_deep,
        litter_dry_kg=litter_dry,
        litter_rs=fl.litter_surface_resistance_s_m,
        litter_depth=fl.litter_depth_m,
        litter_porosity=1.0 - fl.litter_dry_density_kg_m3 / fl.litter_particle_density_kg_m3,
        litter_mc_crit=fl.litter_critical_moisture_wb,
        litter_mc_dry=fl.litter_dry_bedding_moisture_wb,
        mixing=env.mixing_flow_m3_s,
        sw_n=float(eq.sidewall_fans.count),
        sw_q0=eq.sidewall_fans.free_air_flow_m3_s,
        sw_dps=eq.sidewall_fans.shutoff_pressure_pa,
        sw_kw=eq.sidewall_fans.power_kw,
        sw_min=eq.sidewall_fans.min_speed,
        tu_n=float(eq.tunnel_fans.count),
        tu_q0=eq.tunnel_fans.free_air_flow_m3_s,
        tu_dps=eq.tunnel_fans.shutoff_pressure_pa,
        tu_kw=eq.tunnel_fans.power_kw,
        tu_min=eq.tunnel_fans.min_speed,
        inlet_cda=eq.inlets.count * eq.inlets.area_each_m2 * eq.inlets.discharge_coefficient,
        leak_cda=0.6 * env.leakage_area_m2,
        tunnel_open=eq.tunnel_opening_m2,
        pad_area=pads.area_m2,
        pad_k=pads.pressure_drop_pa / pads.design_face_velocity_m_s**2,
        pad_eta=pads.saturation_efficiency,
        pad_vd=pads.design_face_velocity_m_s,
        pad_bleed=pads.bleed_fraction,
        pad_kw=pads.pump_kw,
        pad_tau=pads.wetting_time_constant_s,
        brooder_w=heaters.brooder_count * heaters.brooder_kw * 1e3 * heater_output_factor,
        forced_w=heaters.forced_air_count * heaters.forced_air_kw * 1e3 * heater_output_factor,
        forced_unit_w=max(heaters.forced_air_kw * 1e3 * heater_output_factor, 1.0),
        forced_fan_kw=heaters.forced_air_fan_kw,
        brooder_rad=heaters.brooder_radiant_fraction,
        lhv=heaters.fuel_lhv_mj_kg * 1e6,
        heater_eff=heaters.efficiency,
        heater_products=0.0 if heaters.vented else 1.0,
        hrv_q=eq.hrv.count * eq.hrv.flow_m3_s,
        hrv_eff=eq.hrv.effectiveness,
        hrv_kw=eq.hrv.count * eq.hrv.power_kw,
        acid_cap=acid_capacity(eq.litter_treatment, nz, zone_floor, fl.acid_utilisation),
        k_bind=ACID_BINDING_PER_S,
        act_rate=act_rate,
        birds_placed=float(fk.birds_placed),
        heat_scale=fk.heat_scale,
        dark_factor=fk.dark_activity_factor,
        act_sd=fk.activity_sd,
        act_tau=fk.activity_tau_s,
        occ_tau=fk.occupancy_tau_s,
        occ_scale=fk.occupancy_temp_scale_k,
        mort_week1=fk.baseline_mortality_first_week_pct_d / 100 / 86400,
        mort_later=fk.baseline_mortality_pct_d / 100 / 86400,
        weight_g=ross_daily_weight_table(70),
        intake_g=ross_daily_intake_table(70),
        dark_hours=dark,
        dark_start_h=fk.dark_start_h,
        k_uric=fl.uric_mineralisation_per_d / 86400.0,
        sorption_kd=fl.tan_sorption_l_kg * 1e-3,
        ph=np.asarray(ph, float),
        ph_slope=fl.litter_ph_per_day,
        n_excr_per_feed=N_EXCRETED_PER_FEED,
        drop_water_per_feed=DROPPINGS_WATER_PER_FEED,
        spill_per_feed=SPILL_PER_FEED,
        manure_dm_per_feed=MANURE_DM_PER_FEED,
        co2_out=cfg.weather.co2_outdoor_ppm,
        tnz_below=cfg.welfare.tnz_below_k,
        tnz_above=cfg.welfare.tnz_above_k,
        fixed_lo=cfg.welfare.fixed_band_c[0],
        fixed_hi=cfg.welfare.fixed_band_c[1],
        nh3_max=cfg.welfare.nh3_max_ppm,
        co2_max=cfg.welfare.co2_max_ppm,
        rh_max=cfg.welfare.rh_max_pct,
        rh_brooding_min=RH_BROODING_MIN_PCT,
        growth_factor=growth_factor,
        sensor_kind=kinds,
        sensor_zone=zones,
        sensor_alpha=alpha,
        sensor_noise=np.array([n.noise_sd for n in noise]),
        sensor_drift=np.array([n.drift_per_day for n in noise]) / 86400.0,
        sensor_gain_drift=np.array([n.gain_drift_per_day for n in noise]) / 86400.0,
        sensor_res=np.array([n.resolution for n in noise]),
        sensor_lo=np.array([n.range_min for n in noise], dtype=float),
        sensor_hi=np.array([n.range_max for n in noise], dtype=float),
        sample_every=int(sample_every),
        log_every=int(log_every),
    )


def sensor_biases(cfg: HouseConfig, rng: np.random.Generator) -> np.ndarray:
    """Fixed calibration offsets, normal and clipped at the datasheet accuracy."""
    out = []
    for c in sensor_channels(cfg):
        n = c[4]
        out.append(float(np.clip(rng.normal(0.0, n.bias_sd), -n.bias_max, n.bias_max)))
    return np.array(out)
