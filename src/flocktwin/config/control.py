"""Validated configuration of the supervisory layer: edge MPC, day-ahead planner, tariff.

Kept apart from :class:`~flocktwin.config.models.HouseConfig` because it is the edge's
and the cloud's configuration, not the house's: the testbed never reads it. Unknown
keys are rejected, as everywhere.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, model_validator

from flocktwin.config.design import _Strict, check_peak_hours
from flocktwin.config.loader import ConfigError, _deep_merge, _format, _read_toml


class TariffConfig(_Strict):
    """Energy prices. Electricity may have a time-of-use peak window (local hours)."""

    electricity_per_kwh: float = Field(0.12, ge=0, le=10, description="Off-peak electricity price. [$/kWh]")
    electricity_peak_per_kwh: float = Field(0.22, ge=0, le=10, description="Peak electricity price. [$/kWh]")
    peak_hours: tuple[int, int] = Field((14, 20), description="Peak window [start, end) in local hours. [h]")
    fuel_per_kwh_heat: float = Field(
        0.075, ge=0, le=10, description="Propane price per kWh of heat delivered (about $1.9 per gallon). [$/kWh]"
    )

    @model_validator(mode="after")
    def _window(self) -> TariffConfig:
        check_peak_hours(self.peak_hours)
        return self

    def electricity_price(self, hour_of_day: float) -> float:
        """Price of electricity at a local hour. [$/kWh]"""
        a, b = self.peak_hours
        h = hour_of_day % 24.0
        peak = a <= h < b if a <= b else (h >= a or h < b)
        return self.electricity_peak_per_kwh if peak else self.electricity_per_kwh


class MpcConfig(_Strict):
    """Edge MPC: horizon, weights, welfare back-offs and actuator rate limits."""

    dt_s: float = Field(300.0, ge=60, le=1800, description="Control step and call interval. [s]")
    horizon: int = Field(12, ge=2, le=48, description="Prediction horizon N in steps. [-]")
    q_temp: float = Field(0.5, ge=0, le=1e3, description="Weight on felt-temperature deviation. [$/K² per step]")
    r_input: float = Field(1e-3, ge=0, le=1e3, description="Weight on input magnitude (fractions). [$ per step]")
    r_rate: float = Field(0.05, ge=0, le=1e3, description="Weight on input changes (fractions). [$ per step]")
    slack_linear: float = Field(
        50.0,
        gt=0,
        description="Penalty per unit of welfare slack (K, ppm NH3, 100 ppm CO2, 5 % RH): far above the energy"
        " terms (a full heater for one 5-min step costs about 2.7 $) and above every multiplier seen. [$/unit]",
    )
    slack_quadratic: float = Field(10.0, gt=0, description="Quadratic penalty on welfare slack. [$/unit²]")
    backoff_temp_k: float = Field(
        0.7,
        ge=0,
        le=3,
        description="Band tightening for the spread between the twin (house mean) and bird-level felt"
        " temperature. 0.7 K: see docs/mpc.md for the measured alternative (1.2 K). [K]",
    )
    backoff_nh3_ppm: float = Field(4.0, ge=0, le=15, description="NH3 limit tightening. [ppm]")
    nh3_limit_ppm: float | None = Field(
        None,
        ge=2,
        le=100,
        description="The MPC's own NH3 limit before the back-off, in place of the welfare policy's (the Pareto"
        " sweep; scoring keeps the welfare limit). None: the welfare policy's limit. [ppm]",
    )
    backoff_co2_ppm: float = Field(200.0, ge=0, le=2000, description="CO2 limit tightening. [ppm]")
    backoff_rh_pct: float = Field(5.0, ge=0, le=30, description="RH limit tightening. [%]")
    max_rate_per_step: tuple[float, float, float, float] = Field(
        (0.5, 0.5, 0.6, 1.0),
        description="Largest change per step of side-wall fans, tunnel fans, heater, pad (fractions). [-]",
    )
    heat_vent_sum_max: float = Field(
        1.25,
        ge=1.0,
        le=2.0,
        description="Logic constraint: heater share + ventilation share of maximum <= this, so heating and"
        " maximum ventilation are never both at full power. [-]",
    )
    min_vent_fraction: float = Field(
        0.3, ge=0, le=1.5, description="Floor on ventilation as a share of Aviagen's minimum rate. [-]"
    )
    tunnel_outdoor_margin_k: float = Field(
        6.0,
        ge=0,
        le=30,
        description="Tunnel fans and pads are allowed only when outdoor air is at most this far below the target,"
        " or the house is above its band: cold tunnel air chills the pad end. [K]",
    )
    transitional_tunnel_max: float = Field(
        0.2,
        ge=0,
        le=1,
        description="In cold weather, tunnel fans may add up to this share once the side-wall fans are saturated"
        " (transitional ventilation: late-flock NH3 in winter needs more air than the side walls move). 0 turns it"
        " off; measured in docs/mpc.md. [-]",
    )
    tunnel_heat_lockout_day: float = Field(
        60.0,
        ge=0,
        le=60,
        description="From this flock age, in tunnel mode, stages whose tunnel fans run (>= 5 %) get no heat"
        " (heat blown out by tunnel fans; the house is warmed by running less air). 60 (the default) turns it"
        " off: at 14 it cut July heat 16-24 % and cost 8-13 % but lost 1-2 points of TNZ (docs/mpc.md). [d]",
    )
    two_sensor_gas_rule: bool = Field(
        True,
        description="Where a gas has only two sensors and they disagree beyond their datasheet, hold the"
        " welfare constraint against the higher reading and raise a maintenance event (control/gas_guard.py).",
    )
    substeps: int = Field(10, ge=1, le=100, description="RK4 substeps per control step for the nominal path. [-]")
    eps: float = Field(
        3e-4,
        gt=0,
        le=1e-1,
        description="OSQP absolute and relative tolerance (3e-4: inputs are fractions, actuators resolve"
        " ~5e-3; flocktwin bench loop, seed 1: QP 12.3 s at 1e-4, 10.0 s at 3e-4, same TNZ, NH3 and energy). [-]",
    )
    welfare_strategy: Literal["hard_then_soft", "exact_penalty"] = Field(
        "exact_penalty",
        description="'hard_then_soft': solve with hard welfare bounds, soften only if infeasible;"
        " 'exact_penalty': one softened solve whose penalty exceeds every multiplier, which returns the"
        " hard solution whenever one exists (Kerrigan & Maciejowski 2000) and skips infeasibility detection."
        " Compared in docs/mpc.md (flocktwin bench loop --control FILE).",
    )
    max_iter: int = Field(4000, ge=10, le=100000, description="OSQP iteration cap. [-]")
    fallback_after_failures: int = Field(
        2,
        ge=1,
        le=100_000,
        description="After this many consecutive unsolved QPs the controller regulates on the EKF estimate with"
        " simple rules (heat below the reference, minimum ventilation by bird weight, more air above it, tunnel"
        " above the band) until a QP solves again, instead of holding the last inputs. [-]",
    )


class PlannerConfig(_Strict):
    """Cloud day-ahead planner."""

    horizon_h: float = Field(24.0, ge=6, le=72, description="Planning horizon. [h]")
    reference_band_k: float = Field(
        0.0,
        ge=0,
        le=3,
        description="The plan may move the reference at most this far from the Ross target. 0 = comfort first:"
        " the bird-level felt temperature runs below the twin's house mean, so a lower reference costs TNZ. [K]",
    )
    q_temp: float = Field(0.02, ge=0, le=1e3, description="Comfort weight of the planner. [$/K² per step]")


class ControlConfig(_Strict):
    mpc: MpcConfig = MpcConfig()
    planner: PlannerConfig = PlannerConfig()
    tariff: TariffConfig = TariffConfig()


def load_control_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> ControlConfig:
    """Defaults, or a TOML file with ``[mpc]``, ``[planner]``, ``[tariff]`` tables."""

    data: dict[str, Any] = {}
    source = "control defaults"
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"control configuration file not found: {p}")
        data = _read_toml(p.read_text("utf-8"), str(p))
        source = str(p)
    if overrides:
        data = _deep_merge(data, overrides)
    try:
        return ControlConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format(exc, source)) from exc
