"""Validated configuration models for a flocktwin scenario.

Every model forbids unknown keys, so a typo in a TOML file is an error that names the
field, never a silently ignored setting. Units are in the field descriptions; the
source of every default is in ``docs/testbed.md`` and in the preset files.
"""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class GeometryConfig(_Strict):
    """House geometry."""

    length_m: float = Field(120.0, gt=10, le=300, description="House length along the tunnel axis. [m]")
    width_m: float = Field(15.0, gt=5, le=40, description="Inside width. [m]")
    sidewall_height_m: float = Field(2.4, gt=1.5, le=5, description="Side-wall height. [m]")
    mean_height_m: float = Field(3.3, gt=1.5, le=8, description="Mean inside height (volume / floor area). [m]")
    tunnel_cross_section_m2: float = Field(
        42.0, gt=5, le=200, description="Free cross-section for tunnel air speed. [m²]"
    )
    n_zones: int = Field(6, ge=2, le=24, description="Zones along the tunnel axis. [-]")
    roof_pitch_deg: float = Field(15.0, ge=0, le=45, description="Roof pitch. [°]")
    axis_azimuth_deg: float = Field(
        90.0, ge=0, lt=360, description="Azimuth of the house axis (90 = east-west ridge). [°]"
    )


class EnvelopeConfig(_Strict):
    """Thermal envelope: insulation, thermal mass, surface coefficients."""

    ceiling_rsi: float = Field(2.5, gt=0.05, le=10, description="Ceiling insulation RSI. [m²·K/W]")
    ceiling_heat_capacity_kj_m2k: float = Field(
        15.0, gt=0, le=500, description="Ceiling/roof areal heat capacity. [kJ/(m²·K)]"
    )
    wall_rsi: float = Field(1.6, gt=0.05, le=10, description="Solid side-wall insulation RSI. [m²·K/W]")
    wall_heat_capacity_kj_m2k: float = Field(
        20.0, gt=0, le=500, description="Side-wall areal heat capacity. [kJ/(m²·K)]"
    )
    curtain_rsi: float = Field(0.26, gt=0.01, le=5, description="Tunnel curtain (over the pads) RSI. [m²·K/W]")
    roof_solar_absorptance: float = Field(0.5, ge=0, le=1, description="Roof solar absorptance. [-]")
    wall_solar_absorptance: float = Field(0.4, ge=0, le=1, description="Wall solar absorptance. [-]")
    h_inside_w_m2k: float = Field(3.0, gt=0, le=30, description="Inside natural-convection coefficient. [W/(m²·K)]")
    h_inside_per_ms: float = Field(
        2.5, ge=0, le=20, description="Increase of inside coefficient per m/s air speed. [W/(m²·K)/(m/s)]"
    )
    equipment_heat_capacity_mj_k: float = Field(
        6.0, ge=0, le=200, description="Feeders, drinkers and fittings lumped with the air. [MJ/K]"
    )
    leakage_area_m2: float = Field(
        0.6, ge=0, le=20, description="Effective leakage area at Cd = 0.6 (house tightness). [m²]"
    )
    mixing_flow_m3_s: float = Field(
        3.0, ge=0, le=100, description="Turbulent exchange flow between neighbouring zones. [m³/s]"
    )


class FloorConfig(_Strict):
    """Litter bed and ground."""

    litter_depth_m: float = Field(0.08, gt=0.005, le=0.5, description="Litter depth. [m]")
    litter_dry_density_kg_m3: float = Field(140.0, gt=20, le=600, description="Litter dry bulk density. [kg/m³]")
    litter_initial_moisture_wb: float = Field(
        0.25, ge=0.05, le=0.7, description="Initial litter moisture content, wet basis. [-]"
    )
    litter_conductivity_w_mk: float = Field(0.12, gt=0, le=2, description="Litter conductivity. [W/(m·K)]")
    soil_depth_m: float = Field(0.5, gt=0.05, le=3, description="Depth of the soil node. [m]")
    soil_conductivity_w_mk: float = Field(1.2, gt=0, le=5, description="Soil conductivity. [W/(m·K)]")
    soil_heat_capacity_mj_m3k: float = Field(2.0, gt=0, le=5, description="Soil volumetric heat capacity. [MJ/(m³·K)]")
    deep_ground_resistance_m2k_w: float = Field(
        1.0, gt=0, le=20, description="Resistance from soil node to the deep ground. [m²·K/W]"
    )
    litter_surface_resistance_s_m: float = Field(
        300.0,
        ge=0,
        le=20_000,
        description="Vapour resistance of the litter surface layer in series with the air film. [s/m]",
    )
    litter_ph: float = Field(8.0, ge=5, le=10, description="Litter pH at placement. [-]")
    litter_ph_per_day: float = Field(0.005, ge=-0.1, le=0.1, description="Litter pH drift per day. [1/d]")
    litter_ph_zone_sd: float = Field(0.15, ge=0, le=1, description="Zone-to-zone pH spread (SD). [-]")
    nh3_mass_transfer_m_h: float = Field(
        10.0,
        gt=0,
        le=100,
        description="Litter NH3 mass-transfer coefficient at 0.3 m/s (Liu: 1.1-27.6). [m/h]",
    )
    uric_mineralisation_per_d: float = Field(
        0.10, gt=0, le=10, description="Uric-acid N mineralisation rate at 25 °C, 25 % MC. [1/d]"
    )
    tan_sorption_l_kg: float = Field(
        1.0, ge=0, le=20, description="Linear TAN sorption coefficient on litter (Liu Kf 0.56-4.48). [L/kg]"
    )
    built_up_litter: bool = Field(True, description="Re-used litter carries N from previous flocks.")
    initial_tan_g_m2: float = Field(
        6.0, ge=0, le=200, description="Initial total ammoniacal N in built-up litter. [g N/m²]"
    )
    initial_uric_n_g_m2: float = Field(
        10.0, ge=0, le=500, description="Initial uric-acid N in built-up litter. [g N/m²]"
    )


class FanGroupConfig(_Strict):
    """A group of identical fans; the last running fan may run at partial speed (VFD trim)."""

    count: int = Field(ge=0, le=60, description="Number of fans. [-]")
    free_air_flow_m3_s: float = Field(gt=0, le=40, description="Flow per fan at 0 Pa, full speed. [m³/s]")
    shutoff_pressure_pa: float = Field(gt=5, le=500, description="Static pressure at zero flow. [Pa]")
    power_kw: float = Field(gt=0, le=20, description="Electric power per fan at full speed. [kW]")
    min_speed: float = Field(0.15, ge=0, lt=1, description="Below this trim speed the fan stops. [-]")
    rate_pct_s: float = Field(20.0, gt=0, le=1000, description="Command slew rate. [%/s]")
    delay_s: float = Field(2.0, ge=0, le=600, description="Command dead time. [s]")


class InletConfig(_Strict):
    count: int = Field(40, ge=0, le=500, description="Side-wall inlets. [-]")
    area_each_m2: float = Field(0.16, gt=0, le=5, description="Open area per inlet. [m²]")
    discharge_coefficient: float = Field(0.6, gt=0.1, le=1.0, description="Orifice Cd. [-]")
    rate_pct_s: float = Field(1.0, gt=0, le=100, description="Inlet machine stroke rate. [%/s]")
    delay_s: float = Field(1.0, ge=0, le=600, description="Command dead time. [s]")


class HeaterConfig(_Strict):
    """Unvented propane heaters: combustion CO2 and water stay in the house."""

    brooder_count: int = Field(16, ge=0, le=200, description="Radiant brooders. [-]")
    brooder_kw: float = Field(9.0, ge=0, le=50, description="Heat output per brooder. [kW]")
    brooder_radiant_fraction: float = Field(
        0.5, ge=0, le=1, description="Share of brooder output absorbed by the litter. [-]"
    )
    forced_air_count: int = Field(4, ge=0, le=50, description="Forced-air heaters. [-]")
    forced_air_kw: float = Field(73.0, ge=0, le=300, description="Heat output per forced-air heater. [kW]")
    forced_air_fan_kw: float = Field(0.37, ge=0, le=5, description="Blower power per running heater. [kW]")
    fuel_lhv_mj_kg: float = Field(46.35, gt=10, le=60, description="Propane lower heating value. [MJ/kg]")
    fuel_density_kg_l: float = Field(0.508, gt=0.1, le=1.5, description="Liquid propane density. [kg/L]")
    delay_s: float = Field(20.0, ge=0, le=600, description="Ignition dead time. [s]")
    rate_pct_s: float = Field(50.0, gt=0, le=1000, description="Output slew rate. [%/s]")

    @property
    def capacity_kw(self) -> float:
        return self.brooder_count * self.brooder_kw + self.forced_air_count * self.forced_air_kw


class PadConfig(_Strict):
    area_m2: float = Field(70.0, ge=0, le=500, description="Evaporative pad face area. [m²]")
    saturation_efficiency: float = Field(
        0.72, ge=0, le=1, description="Saturation efficiency at the design face velocity. [-]"
    )
    design_face_velocity_m_s: float = Field(1.78, gt=0.2, le=5, description="Design face velocity. [m/s]")
    pressure_drop_pa: float = Field(12.0, ge=0, le=100, description="Pad pressure drop at design velocity. [Pa]")
    bleed_fraction: float = Field(0.2, ge=0, le=2, description="Bleed-off water as a fraction of evaporation. [-]")
    pump_kw: float = Field(0.75, ge=0, le=20, description="Recirculation pump power at 100 %. [kW]")
    wetting_time_constant_s: float = Field(240.0, gt=0, le=3600, description="Pad wetting lag. [s]")


class EquipmentConfig(_Strict):
    sidewall_fans: FanGroupConfig = FanGroupConfig(
        count=6, free_air_flow_m3_s=5.2, shutoff_pressure_pa=100.0, power_kw=0.56
    )
    tunnel_fans: FanGroupConfig = FanGroupConfig(
        count=11, free_air_flow_m3_s=13.0, shutoff_pressure_pa=125.0, power_kw=1.1, rate_pct_s=10.0
    )
    inlets: InletConfig = InletConfig()
    heaters: HeaterConfig = HeaterConfig()
    pads: PadConfig = PadConfig()
    tunnel_opening_m2: float = Field(
        70.0, ge=0, le=500, description="Tunnel curtain opening in front of the pads when fully open. [m²]"
    )


class FlockConfig(_Strict):
    birds_placed: int = Field(25_000, ge=100, le=200_000, description="Chicks placed. [-]")
    strain: Literal["ross308_as_hatched"] = "ross308_as_hatched"
    cycle_days: int = Field(42, ge=1, le=70, description="Cycle length. [d]")
    heat_scale: float = Field(1.0, gt=0.3, le=2.0, description="Multiplier on CIGR total heat (modern genetics ±). [-]")
    dark_activity_factor: float = Field(
        0.75, gt=0.2, le=1.0, description="Heat production in the dark relative to light. [-]"
    )
    activity_sd: float = Field(0.06, ge=0, le=0.5, description="SD of the stochastic activity process. [-]")
    activity_tau_s: float = Field(1800.0, gt=1, le=86400, description="Activity correlation time. [s]")
    occupancy_tau_s: float = Field(1200.0, gt=1, le=86400, description="Flock redistribution time. [s]")
    occupancy_temp_scale_k: float = Field(2.0, gt=0.1, le=20, description="Temperature scale of zone preference. [K]")
    baseline_mortality_first_week_pct_d: float = Field(0.15, ge=0, le=5, description="[%/d]")
    baseline_mortality_pct_d: float = Field(0.06, ge=0, le=5, description="After day 7. [%/d]")
    lighting: list[tuple[int, float]] = Field(
        default=[(0, 1.0), (7, 6.0)],
        description="(from day of age, hours of darkness per day); darkness starts at dark_start_h.",
    )
    dark_start_h: float = Field(22.0, ge=0, lt=24, description="Local hour darkness begins. [h]")

    @model_validator(mode="after")
    def _lighting_sorted(self) -> FlockConfig:
        days = [d for d, _ in self.lighting]
        if not days or days[0] != 0 or days != sorted(days):
            raise ValueError("lighting must start at day 0 and be sorted by day")
        if any(not 0 <= h < 24 for _, h in self.lighting):
            raise ValueError("lighting dark hours must lie in [0, 24)")
        return self


class SensorNoise(_Strict):
    bias_sd: float = Field(ge=0, description="SD of the fixed calibration offset. [unit]")
    bias_max: float = Field(ge=0, description="Clip of the calibration offset (datasheet accuracy). [unit]")
    noise_sd: float = Field(ge=0, description="White-noise SD per sample. [unit]")
    drift_per_day: float = Field(0.0, description="Zero drift per day. [unit/d]")
    gain_drift_per_day: float = Field(0.0, description="Relative sensitivity drift per day. [1/d]")
    tau_s: float = Field(ge=0, description="First-order response time constant. [s]")
    resolution: float = Field(ge=0, description="Output quantisation step. [unit]")
    range_min: float
    range_max: float


class FaultConfig(_Strict):
    """An injected sensor fault."""

    channel: str = Field(description="Measurement name, e.g. 'temp_3' or 'nh3_1'.")
    kind: Literal["drift", "stuck", "dropout", "spikes", "nan"]
    start_h: float = Field(ge=0, description="Start, hours after placement. [h]")
    duration_h: float = Field(gt=0, description="Duration. [h]")
    magnitude: float = Field(0.0, description="drift: unit/h; spikes: spike size [unit]; others unused.")
    probability: float = Field(0.0, ge=0, le=1, description="spikes, nan: probability per sample. [-]")


class SensorsConfig(_Strict):
    climate_positions_m: list[float] = Field(
        default=[10.0, 30.0, 50.0, 70.0, 90.0, 110.0],
        description="T/RH node positions from the inlet (pad) end. [m]",
    )
    gas_positions_m: list[float] = Field(default=[55.0, 65.0], description="CO2/NH3 positions. [m]")
    sample_period_s: float = Field(1.0, gt=0, le=60, description="Sampling period. [s]")
    temperature: SensorNoise = SensorNoise(
        bias_sd=0.1, bias_max=0.2, noise_sd=0.03, tau_s=8.0, resolution=0.01, range_min=-40, range_max=125
    )
    humidity: SensorNoise = SensorNoise(
        bias_sd=1.0, bias_max=2.0, noise_sd=0.1, tau_s=8.0, resolution=0.01, range_min=0, range_max=100
    )
    co2: SensorNoise = SensorNoise(
        bias_sd=20.0,
        bias_max=50.0,
        noise_sd=10.0,
        drift_per_day=1.0,
        tau_s=60.0,
        resolution=1.0,
        range_min=0,
        range_max=10_000,
    )
    nh3: SensorNoise = SensorNoise(
        bias_sd=0.5,
        bias_max=1.5,
        noise_sd=0.3,
        drift_per_day=0.02,
        gain_drift_per_day=-0.0007,
        tau_s=40.0,
        resolution=0.1,
        range_min=0,
        range_max=100,
    )
    faults: list[FaultConfig] = Field(default_factory=list)


class WeatherConfig(_Strict):
    source: str = Field(
        "greensboro",
        description="'greensboro' (pvlib's TMY3 723170TYA), 'synthetic', or a path to a TMY2/TMY3/EPW file.",
    )
    synthetic_mean_c: float = Field(5.0, ge=-40, le=45, description="Synthetic mean temperature. [°C]")
    synthetic_daily_amplitude_c: float = Field(6.0, ge=0, le=25, description="[K]")
    synthetic_rh_pct: float = Field(70.0, ge=5, le=100, description="[%]")
    synthetic_latitude: float = Field(36.1, ge=-90, le=90, description="[°]")
    synthetic_longitude: float = Field(-79.95, ge=-180, le=180, description="[°]")
    co2_outdoor_ppm: float = Field(420.0, ge=200, le=1000, description="Outdoor CO2. [ppm]")


class WelfareConfig(_Strict):
    tnz_mode: Literal["ross_age", "fixed"] = Field(
        "ross_age", description="'ross_age': band around the Ross target; 'fixed': fixed band."
    )
    tnz_below_k: float = Field(2.0, gt=0, le=10, description="TNZ extends this far below target. [K]")
    tnz_above_k: float = Field(2.0, gt=0, le=10, description="TNZ extends this far above target. [K]")
    fixed_band_c: tuple[float, float] = Field((18.0, 25.0), description="Fixed band (paper). [°C]")
    nh3_max_ppm: float = Field(20.0, gt=0, le=100)
    co2_max_ppm: float = Field(3000.0, gt=0, le=10_000)
    rh_max_pct: float = Field(90.0, gt=0, le=100)

    @model_validator(mode="after")
    def _band(self) -> WelfareConfig:
        lo, hi = self.fixed_band_c
        if not lo < hi:
            raise ValueError("fixed_band_c must be (low, high) with low < high")
        return self


class ScenarioConfig(_Strict):
    start: dt.date = Field(dt.date(2021, 1, 10), description="Placement date (local).")
    days: float = Field(42.0, gt=0, le=70, description="Simulated days. [d]")
    seed: int = Field(1, ge=0)
    step_s: float = Field(1.0, gt=0, le=2.0, description="Plant integration step. [s]")
    log_interval_s: float = Field(60.0, ge=1, le=3600, description="Truth/time-series log step. [s]")
    control_interval_s: float = Field(10.0, gt=0, le=3600, description="Default controller call interval. [s]")
    initial_indoor_c: float = Field(30.0, ge=-20, le=40, description="Pre-heated house at placement. [°C]")


class HouseConfig(_Strict):
    """A complete scenario: the house, its equipment and flock, sensors, weather, welfare rules."""

    name: str = "default"
    geometry: GeometryConfig = GeometryConfig()
    envelope: EnvelopeConfig = EnvelopeConfig()
    floor: FloorConfig = FloorConfig()
    equipment: EquipmentConfig = EquipmentConfig()
    flock: FlockConfig = FlockConfig()
    sensors: SensorsConfig = SensorsConfig()
    weather: WeatherConfig = WeatherConfig()
    welfare: WelfareConfig = WelfareConfig()
    scenario: ScenarioConfig = ScenarioConfig()

    @model_validator(mode="after")
    def _positions_inside(self) -> HouseConfig:
        length = self.geometry.length_m
        for name in ("climate_positions_m", "gas_positions_m"):
            for x in getattr(self.sensors, name):
                if not 0 <= x <= length:
                    raise ValueError(f"sensors.{name}: {x} m lies outside the house (0..{length} m)")
        if len(self.sensors.climate_positions_m) < 1 or len(self.sensors.gas_positions_m) < 1:
            raise ValueError("at least one climate and one gas sensor are required")
        return self
