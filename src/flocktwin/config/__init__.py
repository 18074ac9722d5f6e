"""Configuration: pydantic models loaded from TOML presets or user files."""

from flocktwin.config.loader import ConfigError, load_config, load_preset, preset_names
from flocktwin.config.models import HouseConfig

__all__ = ["ConfigError", "HouseConfig", "load_config", "load_preset", "preset_names"]
