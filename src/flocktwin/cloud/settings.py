"""The cloud service's settings: one validated model (unknown keys are errors), from the
command line and, optionally, a TOML file (``flocktwin cloud --config cloud.toml``)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError, field_validator


class SettingsError(ValueError):
    """Settings that cannot work; the message names the key and why."""


def parse_hostport(value: str, what: str = "address") -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); raises SettingsError naming ``what``."""
    host, _, port = value.rpartition(":")
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise SettingsError(f"{what} {value!r} must be HOST:PORT")
    return host.strip("[]"), int(port)


class CloudSettings(BaseModel):
    """Everything the cloud service is configured with."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    store: str = Field("flocktwin-cloud.db", description="SQLite path or postgresql://… URL.")
    listen: str = Field("127.0.0.1:8080", description="HTTP HOST:PORT (port 0: any free port).")
    broker: str | None = Field(
        "127.0.0.1:1883", description="MQTT broker HOST:PORT, or mqtts://HOST:PORT for TLS; None: no ingester."
    )
    mqtt_ca_file: str | None = Field(
        None, description="CA (PEM) that signed the broker's TLS certificate (mqtts://); default: the system's."
    )
    mqtt_username: str | None = None
    mqtt_password: SecretStr | None = None
    client_id: str | None = Field(None, description="MQTT client id (a persistent session); default unique.")
    design: str = Field("default", description="Preset of the blueprint given to farms first seen on the link.")
    token_ttl_s: float = Field(8 * 3600.0, gt=0, le=30 * 86400, description="Bearer token lifetime. [s]")
    link_down_after_s: float = Field(
        900.0, gt=0, description="Without a record for this long (cloud clock) a farm's link shows down. [s]"
    )
    min_password_length: int = Field(8, ge=4, le=128)
    argon2_time_cost: int = Field(3, ge=1, le=10, description="argon2id passes (OWASP: >= 2).")
    argon2_memory_kib: int = Field(65536, ge=8192, le=1 << 21, description="argon2id memory. [KiB]")
    cookie_secure: bool = Field(False, description="Mark the dashboard's session cookie Secure (behind TLS).")
    link_alert_after_h: float = Field(
        6.0, gt=0, le=24 * 30, description="LINK_DOWN after this long without a record. [h]"
    )
    escalation_tick_s: float = Field(
        30.0,
        ge=0,
        description="How often alerts are checked for escalation and links for LINK_DOWN (0: only by tick()). [s]",
    )
    twin_sync: bool = Field(True, description="Keep a soft-synced cloud twin per farm (scores the sync error).")
    model_registry: str | None = Field(
        None, description="Folder of the residual model registry; set: weekly retraining (cloud/retrain.py)."
    )
    retrain_every_h: float = Field(168.0, gt=0, description="Retraining interval (the service's clock). [h]")
    smtp_host: str = Field("127.0.0.1", description="SMTP relay for e-mail escalation.")
    smtp_port: int = Field(25, ge=1, le=65535)
    smtp_sender: str = Field("flocktwin@localhost", description="From: of escalation e-mail.")
    public_url: str = Field("", description="The dashboard's address as contacts reach it (links in notifications).")
    aas_public_read: bool = Field(False, description="Anonymous reads of the AAS API (/api/v3.0): every farm's shell.")

    @field_validator("listen")
    @classmethod
    def _listen(cls, v: str) -> str:
        try:
            parse_hostport(v, "listen")
        except SettingsError as exc:
            raise ValueError(str(exc)) from exc
        return v

    @field_validator("broker")
    @classmethod
    def _broker(cls, v: str | None) -> str | None:
        if v is not None:
            from flocktwin.edge.mqtt import parse_broker

            parse_broker(v)  # its ValueError names what is wrong
        return v

    @property
    def listen_hostport(self) -> tuple[str, int]:
        return parse_hostport(self.listen)

    @property
    def broker_hostport(self) -> tuple[str, int] | None:
        return None if self.broker is None else (self.broker_address.host, self.broker_address.port)

    @property
    def broker_address(self):  # type: ignore[no-untyped-def]  # edge.mqtt.BrokerAddress
        from flocktwin.edge.mqtt import parse_broker

        return None if self.broker is None else parse_broker(self.broker)


def _first_error(exc: ValidationError) -> str:
    e = exc.errors()[0]
    loc = ".".join(str(p) for p in e["loc"]) or "settings"
    msg = e["msg"]
    if e["type"] == "extra_forbidden":
        msg = f"unknown key (known: {', '.join(CloudSettings.model_fields)})"
    return f"{loc}: {msg}"


def load_settings(path: Path | None = None, overrides: dict[str, Any] | None = None) -> CloudSettings:
    """Settings from an optional TOML file (its top level, or its ``[cloud]`` table), with
    ``overrides`` (the command line's options that were given) on top."""
    data: dict[str, Any] = {}
    if path is not None:
        try:
            raw = tomllib.loads(Path(path).read_text())
        except FileNotFoundError as exc:
            raise SettingsError(f"no settings file {str(path)!r}") from exc
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise SettingsError(f"{path}: not valid TOML: {exc}") from exc
        data = raw.get("cloud", raw) if isinstance(raw.get("cloud"), dict) else raw
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        return CloudSettings(**data)
    except ValidationError as exc:
        raise SettingsError(_first_error(exc)) from exc
