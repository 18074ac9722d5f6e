"""Request and response bodies of the API (requests reject unknown fields)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from flocktwin.cloud.auth import Role

USERNAME = r"^[A-Za-z0-9][A-Za-z0-9_.@-]{0,63}$"
FARM = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TokenOut(BaseModel):
    access_token: str
    token_type: Literal["bearer"] = "bearer"
    expires_at: float = Field(description="Seconds since the epoch. [s]")
    expires_in: float = Field(description="Seconds from now. [s]")


class MeOut(BaseModel):
    username: str
    role: Role
    farms: list[str] | Literal["all"]
    token_expires_at: float


class UserIn(_In):
    username: str = Field(pattern=USERNAME)
    password: str = Field(min_length=1, max_length=256)
    role: Role
    farms: list[str] = Field(default_factory=list, max_length=1000)
    full_name: str = Field("", max_length=200)
    email: str = Field("", max_length=200)


class UserOut(BaseModel):
    id: int
    username: str
    role: Role
    farms: list[str]
    disabled: bool
    full_name: str
    email: str


class GrantIn(_In):
    farm: str = Field(pattern=FARM)


class FarmIn(_In):
    id: str = Field(pattern=FARM)
    name: str | None = Field(None, max_length=200)
    preset: str | None = Field(
        None, max_length=64, description="Blueprint preset of its house (default: the service's)."
    )


class FlockIn(_In):
    placed_at: float = Field(description="Placement time, seconds since the epoch on the records' clock. [s]")
    birds_placed: int = Field(gt=0, le=1_000_000)
    strain: str = Field("Ross 308", max_length=64)
    name: str | None = Field(None, max_length=200)


class DayIn(_In):
    mortality: int = Field(0, ge=0, le=1_000_000)
    culls: int = Field(0, ge=0, le=1_000_000)
    feed_kg: float | None = Field(None, ge=0, le=1e7)
    weight_kg: float | None = Field(None, gt=0, le=10)


class AckIn(_In):
    note: str = Field("", max_length=500)


class PlanIn(_In):
    setpoints: dict[str, list[float]] = Field(
        description="Per key (an input name, or t_air_setpoint_c) one value per step.", min_length=1
    )
    step_s: float = Field(3600.0, gt=0, le=86400)
    t_start: float | None = Field(None, description="Records' clock; default the farm's last record. [s]")
    override: bool = Field(False, description="Hold the input values for the plan's duration (a hard override).")


class PlanOut(BaseModel):
    id: str
    farm_id: str
    status: str
    reason: str
    submitted_at: float
    submitted_by_name: str | None = None
    t_start: float
    step_s: float
    setpoints: dict[str, list[float]]
    override: bool
    edge_t: float | None = None


class ScenarioIn(_In):
    ventilation_pct: float = Field(0.0, ge=-90, le=100, description="Change of the fans' capacity. [%]")
    heater_pct: float = Field(0.0, ge=-100, le=100, description="Change of the heat output. [%]")
    hours: int = Field(24, ge=1, le=72)


class ReportIn(_In):
    kind: Literal["welfare"] = "welfare"
    flock_id: int | None = None


class AlertOut(BaseModel):
    id: int
    farm_id: str
    code: str
    severity: str
    status: str
    title: str
    detail: dict
    raised_at: float
    cleared_at: float | None
    active: bool
    source: str
    acked_by_name: str | None = None
    acked_at: float | None
    ack_note: str | None
    escalation_level: int


class ContactIn(_In):
    name: str = Field(min_length=1, max_length=200)
    channel: Literal["email", "webhook"]
    address: str = Field(min_length=3, max_length=500, description="An e-mail address or an http(s):// URL.")
    after_min: float = Field(30.0, gt=0, le=7 * 24 * 60, description="Wait before the next contact. [min]")
