"""Validated configuration models for a flocktwin scenario.

Every model forbids unknown keys, so a typo in a TOML file is an error that names the
field, never a silently ignored setting. Units are in the field descriptions; the
source of every default is in ``docs/testbed.md`` and in the preset files.
"""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import Field, model_validator

from flocktwin.config.design import (
    CostConfig,
    EnvelopeRating,
    EquipmentConfig,
    FanGroupConfig,
    FlockPlacement,
    FloorDesign,
    GeometryConfig,
    HeaterConfig,
    HouseDesign,
    InletConfig,
    PadConfig,
    SensorDatasheet,
    SensorLayout,
    SiteDesign,
    WelfareConfig,
    _Strict,
)

__all__ = [
    "AsBuiltConfig",
    "CostConfig",
    "EquipmentConfig",
    "FanGroupConfig",
    "GeometryConfig",
    "HeaterConfig",
    "HouseConfig",
    "HouseDesign",
    "InletConfig",
    "PadConfig",
    "WelfareConfig",
]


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
        description="Vapour resistance of the litter's surface crust in series with the air film;"
        " the dry layer of falling-rate drying adds to it. [s/m]",
    )
    litter_particle_density_kg_m3: float = Field(
        1500.0,
        gt=100,
        le=3000,
        description="Particle density of the litter solids (wood cell wall ~1500); sets the porosity. [kg/m³]",
    )
    litter_critical_moisture_wb: float = Field(
        0.25,
        gt=0.05,
        le=0.7,
        description="Moisture below which a dry surface layer forms (Dunlop et al. 2016: Aw 0.95 at 22-33 %),"
        " wet basis. [-]",
    )
    litter_dry_bedding_moisture_wb: float = Field(
        0.10,
        ge=0.0,
        le=0.5,
        description="Moisture at which the dry layer spans the whole depth (UGA: bedding < 10 %), wet basis. [-]",
    )
    litter_ph: float = Field(8.0, ge=5, le=10, description="Litter pH at placement. [-]")
    litter_ph_per_day: float = Field(0.005, ge=-0.1, le=0.1, description="Litter pH drift per day. [1/d]")
    litter_ph_zone_sd: float = Field(0.15, ge=0, le=1, description="Zone-to-zone pH spread (SD). [-]")
    uric_mineralisation_per_d: float = Field(
        0.065,
        gt=0,
        le=10,
        description="Uric-acid N mineralisation rate at 25 °C, 25 % MC; calibrated with the two"
        " pools below to Wheeler et al. (2006) in January (docs/testbed.md). [1/d]",
    )
    tan_sorption_l_kg: float = Field(
        1.0, ge=0, le=20, description="Linear TAN sorption coefficient on litter (Liu Kf 0.56-4.48). [L/kg]"
    )
    acid_utilisation: float = Field(
        1.0,
        gt=0,
        le=1,
        description="Share of a litter acidifier's acid that binds ammonia; the rest meets the litter's other"
        " bases (1 = the stoichiometric upper bound). [-]",
    )
    built_up_litter: bool = Field(True, description="Re-used litter carries N from previous flocks.")
    initial_tan_g_m2: float = Field(
        15.0, ge=0, le=200, description="Initial total ammoniacal N in built-up litter. [g N/m²]"
    )
    initial_uric_n_g_m2: float = Field(
        60.0, ge=0, le=500, description="Initial uric-acid N in built-up litter. [g N/m²]"
    )

    @model_validator(mode="after")
    def _litter_consistent(self) -> FloorConfig:
        if self.litter_dry_bedding_moisture_wb >= self.litter_critical_moisture_wb:
            raise ValueError("litter_dry_bedding_moisture_wb must be below litter_critical_moisture_wb")
        if self.litter_particle_density_kg_m3 <= self.litter_dry_density_kg_m3:
            raise ValueError("litter_particle_density_kg_m3 must exceed litter_dry_density_kg_m3")
        return self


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


Range = tuple[float, float]


def _range(lo: float, hi: float, what: str) -> object:
    return Field((lo, hi), description=what)


class AsBuiltConfig(_Strict):
    """How the hidden as-built house departs from its blueprint (testbed only).

    ``drawn`` (default): every factor is drawn uniformly from its range with the scenario's
    hidden seed; ``exact``: the house is built exactly to the blueprint (ablation). Factors
    multiply the blueprint or scenario value; the other ranges are absolute. The ranges and
    their sources are tabulated in docs/testbed.md ("As-built house")."""

    mode: Literal["drawn", "exact"] = "drawn"
    house_seed: int | None = Field(
        None,
        ge=0,
        description="Seed of the house draws (envelope, equipment, floor); default the scenario seed, so each"
        " seed is another house. Two flocks in one house share it; the flock draws follow the scenario seed.",
    )
    ceiling_rsi_factor: Range = _range(0.6, 0.9, "Ceiling insulation, degraded or wet (RSI -10 to -40 %). [-]")
    wall_rsi_factor: Range = _range(0.6, 0.9, "Side-wall insulation, degraded or wet. [-]")
    curtain_rsi_factor: Range = _range(0.8, 1.0, "Tunnel curtain over the pads. [-]")
    leakage_factor: Range = _range(1.0, 3.0, "Leakage area relative to the scenario value. [-]")
    sidewall_fan_capacity_factor: Range = _range(0.7, 0.95, "Side-wall fan flow (dirty shutters, belt slip). [-]")
    tunnel_fan_capacity_factor: Range = _range(0.7, 0.95, "Tunnel fan flow (dirty shutters, belt slip). [-]")
    pad_efficiency_factor: Range = _range(0.8, 1.0, "Pad saturation efficiency (scale, clogging). [-]")
    heater_output_factor: Range = _range(0.85, 1.0, "Heat delivered per unit commanded (burner wear). [-]")
    heat_capacity_factor: Range = _range(0.7, 1.4, "Envelope areal heat capacities. [-]")
    solar_absorptance: Range = _range(0.4, 0.75, "Roof solar absorptance (aged galvanised to dark). [-]")
    soil_conductivity_w_mk: Range = _range(0.8, 2.0, "Soil conductivity (dry sand to moist clay). [W/(m·K)]")
    soil_heat_capacity_mj_m3k: Range = _range(1.5, 3.0, "Soil volumetric heat capacity. [MJ/(m³·K)]")
    litter_depth_factor: Range = _range(0.75, 1.25, "Litter depth against the plan. [-]")
    litter_initial_moisture_wb: Range = _range(0.15, 0.28, "Litter moisture at placement, wet basis. [-]")
    litter_conductivity_w_mk: Range = _range(0.08, 0.18, "Litter conductivity (shavings to caked). [W/(m·K)]")
    bird_heat_factor: Range = _range(0.9, 1.1, "Flock heat production relative to CIGR. [-]")
    growth_factor: Range = _range(0.93, 1.03, "Daily gain relative to the Ross objective. [-]")
    dark_activity_factor: Range = _range(0.65, 0.85, "Heat production in the dark relative to light. [-]")
    mixing_factor: Range = _range(0.5, 2.0, "Turbulent exchange between zones. [-]")
    co2_outdoor_ppm: Range = _range(415.0, 435.0, "Outdoor CO2 at the site. [ppm]")
    hrv_effectiveness_factor: Range = _range(
        0.6, 0.9, "Heat-recovery cores fouled by dust against the datasheet's effectiveness. [-]"
    )

    @model_validator(mode="after")
    def _ordered(self) -> AsBuiltConfig:
        for name in type(self).model_fields:
            v = getattr(self, name)
            if isinstance(v, tuple) and len(v) == 2 and not v[0] <= v[1]:
                raise ValueError(f"asbuilt.{name}: the range must be (low, high) with low <= high, got {v}")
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
    costs: CostConfig = CostConfig()
    asbuilt: AsBuiltConfig = AsBuiltConfig()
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

    def design_view(self) -> HouseDesign:
        """The blueprint of this scenario: what controllers and the twin may know."""
        fl, se, w = self.flock, self.sensors, self.weather

        def sheet(n: SensorNoise) -> SensorDatasheet:
            return SensorDatasheet(
                accuracy=n.bias_max,
                noise_sd=n.noise_sd,
                drift_per_day=n.drift_per_day,
                tau_s=n.tau_s,
                resolution=n.resolution,
                range_min=n.range_min,
                range_max=n.range_max,
            )

        return HouseDesign(
            name=self.name,
            geometry=self.geometry,
            envelope=EnvelopeRating(
                ceiling_rsi=self.envelope.ceiling_rsi,
                wall_rsi=self.envelope.wall_rsi,
                curtain_rsi=self.envelope.curtain_rsi,
            ),
            floor=FloorDesign(litter_depth_m=self.floor.litter_depth_m, built_up_litter=self.floor.built_up_litter),
            equipment=self.equipment,
            flock=FlockPlacement(
                birds_placed=fl.birds_placed,
                strain=fl.strain,
                cycle_days=fl.cycle_days,
                lighting=fl.lighting,
                dark_start_h=fl.dark_start_h,
            ),
            sensors=SensorLayout(
                climate_positions_m=se.climate_positions_m,
                gas_positions_m=se.gas_positions_m,
                sample_period_s=se.sample_period_s,
                temperature=sheet(se.temperature),
                humidity=sheet(se.humidity),
                co2=sheet(se.co2),
                nh3=sheet(se.nh3),
            ),
            site=SiteDesign(weather_source=w.source, latitude=w.synthetic_latitude, longitude=w.synthetic_longitude),
            welfare=self.welfare,
            costs=self.costs,
            placement_date=self.scenario.start,
        )
