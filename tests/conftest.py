"""Shared fixtures.

hypothesis is imported here, before any test starts a network thread: CPython 3.11.7 can
fail with "AST constructor recursion depth mismatch" when pytest's assertion rewriter
compiles a lazily imported module while another thread compiles code.

Services: under CI (CI=true) tests marked 'services' use the real PostgreSQL and
Mosquitto; elsewhere they use embedded defaults (SQLite, amqtt)."""

from __future__ import annotations

import datetime as dt

import hypothesis.internal.conjecture.utils
import hypothesis.vendor.pretty  # noqa: F401
import numpy as np
import pytest

from flocktwin.config import load_preset
from flocktwin.testbed.house import House
from flocktwin.testbed.weather import COLUMNS, Weather


def constant_weather(
    t_out: float = 0.0, rh: float = 60.0, wind: float = 0.0, hours: int = 24 * 80, pressure: float = 101325.0
) -> Weather:
    """Weather held constant, no sun, sky at air temperature: for hand calculations."""
    from flocktwin.testbed.physics.psychro import humidity_ratio

    w = float(humidity_ratio(t_out, rh, pressure))
    row = np.array([t_out, rh, w, wind, 0.0, 0.0, 0.0, t_out])
    assert len(row) == len(COLUMNS)
    return Weather(
        hourly=np.tile(row, (hours, 1)),
        pressure_pa=pressure,
        annual_mean_c=t_out,
        latitude=36.1,
        longitude=-79.95,
        utc_offset_h=-5.0,
        start=dt.date(2021, 1, 10),
        source="constant",
    )


@pytest.fixture
def default_cfg():
    return load_preset("default")


def house_with(cfg, weather: Weather | None = None, seed: int = 3) -> House:
    return House(cfg, weather or constant_weather(), np.random.default_rng(seed))
