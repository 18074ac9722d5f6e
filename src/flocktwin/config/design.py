"""The blueprint: what a farm manager or integrator can read off drawings, datasheets and
the placement sheet.

Controllers and the twin receive a :class:`HouseDesign` and nothing else of the house:
geometry, nominal insulation ratings, equipment datasheets, sensor positions and datasheet
accuracy, the lighting programme, strain and birds placed, the welfare policy, the site
and its weather source, tariffs and emission factors. The testbed builds a hidden
as-built house from the full scenario (:class:`~flocktwin.config.models.HouseConfig`),
which adds what no drawing states (thermal mass, soil, litter chemistry, bird biology,
equipment wear, sensor offsets and faults, the seed).
"""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Strict(BaseModel):
    """Base of every configuration model: unknown keys are errors, values are frozen."""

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
    """Propane heaters. Unvented (the default, the usual broiler-house brooder and forced-air
    heater): all of the fuel's heat and its combustion CO2 and water stay in the house.
    Vented (direct-vent, sealed combustion): the products leave through the flue with part
    of the heat."""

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
    vented: bool = Field(False, description="Direct-vent heaters: no combustion CO2 or water in the house.")
    vented_efficiency: float = Field(
        0.80,
        gt=0.3,
        le=1.0,
        description="Heat delivered per unit of fuel LHV of a vented heater (flue loss); 0.80 is the usual"
        " thermal efficiency of power-vented gas unit heaters (an assumption; docs/testbed.md). [-]",
    )

    @property
    def efficiency(self) -> float:
        """Heat delivered to the house per unit of fuel heat (LHV). [-]"""
        return self.vented_efficiency if self.vented else 1.0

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


class LitterTreatmentConfig(_Strict):
    """A litter acidifier spread before placement (management of the placement sheet).

    Sodium bisulfate (NaHSO4, e.g. PLT): one mole of acid per 120.06 g binds one mole of
    ammonia as non-volatile ammonium until the acid is used up (docs/testbed.md). Datasheet
    rates for litter up to a year old: 75-100 lb/1000 ft² (0.37-0.49 kg/m²)."""

    product: Literal["none", "sodium_bisulfate"] = Field("none", description="Acidifier spread before placement.")
    rate_kg_m2: float = Field(0.49, ge=0, le=3, description="Application rate on the treated area. [kg/m²]")
    area_fraction: float = Field(
        1.0, gt=0, le=1, description="Treated share of the floor, from the pad (inlet) end; 1 = whole house. [-]"
    )


class HRVConfig(_Strict):
    """Air-to-air heat-recovery ventilators (balanced, sensible-only cross-flow cores).

    They are the first stage of minimum ventilation: of the side-wall fans' commanded flow,
    the HRVs deliver up to their capacity through the core while the house is heated, and
    the fans the rest. They stand still in tunnel mode and when outdoor air is not colder
    than the house (no recovery to gain)."""

    count: int = Field(0, ge=0, le=40, description="Units. [-]")
    flow_m3_s: float = Field(1.4, gt=0, le=10, description="Balanced air flow per unit. [m³/s]")
    effectiveness: float = Field(
        0.60, ge=0, le=0.95, description="Sensible effectiveness at rated flow (datasheet). [-]"
    )
    power_kw: float = Field(1.1, ge=0, le=10, description="Electric power per unit, both fans. [kW]")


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
    litter_treatment: LitterTreatmentConfig = LitterTreatmentConfig()
    hrv: HRVConfig = HRVConfig()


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


def check_peak_hours(hours: tuple[int, int]) -> None:
    """A time-of-use window [start, end) in local hours; raises naming the rule. [h]"""
    a, b = hours
    if not (0 <= a <= 24 and 0 <= b <= 24):
        raise ValueError("peak_hours must lie within 0..24")


class CostConfig(_Strict):
    """Tariffs and emission factors the scoring charges (the farm's price list).

    Defaults: see docs/testbed.md, "Scoring", for the sources."""

    propane_usd_per_l: float = Field(0.66, ge=0, le=20, description="Delivered propane price. [$/L]")
    electricity_usd_per_kwh: float = Field(0.12, ge=0, le=10, description="Off-peak electricity price. [$/kWh]")
    electricity_peak_usd_per_kwh: float = Field(0.22, ge=0, le=10, description="Peak electricity price. [$/kWh]")
    peak_hours: tuple[int, int] = Field((14, 20), description="Peak window [start, end) in local hours. [h]")
    propane_co2e_kg_per_l: float = Field(1.52, ge=0, le=10, description="Propane combustion, CO2e. [kg/L]")
    electricity_co2e_kg_per_kwh: float = Field(0.27, ge=0, le=3, description="Grid electricity, CO2e. [kg/kWh]")

    @model_validator(mode="after")
    def _window(self) -> CostConfig:
        check_peak_hours(self.peak_hours)
        return self


# ---------------------------------------------------------------- blueprint-only views


class EnvelopeRating(_Strict):
    """Nominal insulation ratings from the drawings. [m²·K/W]"""

    ceiling_rsi: float
    wall_rsi: float
    curtain_rsi: float


class FloorDesign(_Strict):
    """The litter plan of the placement sheet."""

    litter_depth_m: float  # planned depth [m]
    built_up_litter: bool  # re-used litter from previous flocks


class FlockPlacement(_Strict):
    """The placement sheet and the lighting programme."""

    birds_placed: int
    strain: str
    cycle_days: int
    lighting: list[tuple[int, float]]  # (from day of age, hours of darkness)
    dark_start_h: float  # local hour darkness begins [h]

    def dark_hours(self, n_days: int = 71) -> list[float]:
        """Hours of darkness per day of age, days 0..n_days-1. [h]"""
        out = [0.0] * n_days
        for d0, hours in self.lighting:
            for d in range(min(d0, n_days), n_days):
                out[d] = hours
        return out


class SensorDatasheet(_Strict):
    """What a sensor's datasheet states (the actual offsets and faults are the house's)."""

    accuracy: float  # calibration accuracy, +- [unit]
    noise_sd: float  # repeatability, SD per sample [unit]
    drift_per_day: float  # long-term zero drift [unit/d]
    tau_s: float  # response time constant [s]
    resolution: float  # [unit]
    range_min: float
    range_max: float


class SensorLayout(_Strict):
    """The sensor placement sheet."""

    climate_positions_m: list[float]  # T/RH nodes from the pad end [m]
    gas_positions_m: list[float]  # CO2/NH3 nodes [m]
    sample_period_s: float
    temperature: SensorDatasheet
    humidity: SensorDatasheet
    co2: SensorDatasheet
    nh3: SensorDatasheet


class SiteDesign(_Strict):
    """Where the house stands and which weather source serves it."""

    weather_source: str
    latitude: float
    longitude: float


class HouseDesign(_Strict):
    """The blueprint of one house: everything controllers and the twin may know of it."""

    name: str
    geometry: GeometryConfig
    envelope: EnvelopeRating
    floor: FloorDesign
    equipment: EquipmentConfig
    flock: FlockPlacement
    sensors: SensorLayout
    site: SiteDesign
    welfare: WelfareConfig
    costs: CostConfig
    placement_date: dt.date

    @property
    def floor_area_m2(self) -> float:
        return self.geometry.length_m * self.geometry.width_m
