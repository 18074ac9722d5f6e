"""Load and merge TOML configuration with clear, field-naming errors."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from flocktwin.config.models import HouseConfig


class ConfigError(ValueError):
    """A configuration file or override is invalid; the message names field and reason."""


def preset_names() -> list[str]:
    root = resources.files("flocktwin.config") / "presets"
    return sorted(p.name.removesuffix(".toml") for p in root.iterdir() if p.name.endswith(".toml"))


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def _format(err: ValidationError, source: str) -> str:
    lines = [f"invalid configuration in {source}:"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key (not a field of this section)"
        lines.append(f"  {loc}: {msg} (got {e.get('input')!r})")
    return "\n".join(lines)


def _read_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from exc


def _preset_dict(name: str) -> dict[str, Any]:
    if name not in preset_names():
        raise ConfigError(f"unknown preset {name!r}; available: {', '.join(preset_names())}")
    text = (resources.files("flocktwin.config") / "presets" / f"{name}.toml").read_text("utf-8")
    data = _read_toml(text, f"preset {name!r}")
    base = data.pop("base", None)
    if base is not None:
        data = _deep_merge(_preset_dict(str(base)), data)
    return data


def build(data: dict[str, Any], source: str) -> HouseConfig:
    try:
        return HouseConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format(exc, source)) from exc


def load_preset(name: str = "default", overrides: dict[str, Any] | None = None) -> HouseConfig:
    """Load a shipped preset, optionally deep-merging ``overrides`` on top."""
    data = _preset_dict(name)
    if overrides:
        data = _deep_merge(data, overrides)
    return build(data, f"preset {name!r}")


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> HouseConfig:
    """Load a user TOML file. A top-level ``base = "<preset>"`` key starts from a preset."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"configuration file not found: {p}")
    data = _read_toml(p.read_text("utf-8"), str(p))
    base = data.pop("base", None)
    if base is not None:
        data = _deep_merge(_preset_dict(str(base)), data)
    if overrides:
        data = _deep_merge(data, overrides)
    return build(data, str(p))
