"""Weather: pvlib readers (TMY3, TMY2, EPW), date mapping, solar gains, synthetic generator."""

import datetime as dt
import os

import numpy as np
import pytest

from flocktwin.config import load_preset
from flocktwin.testbed import weather as W


@pytest.fixture
def cfg():
    return load_preset("default")


def test_greensboro_january(cfg):
    w = W.load_weather(cfg.weather, cfg.geometry, dt.date(2021, 1, 1), 31)
    t = w.hourly[: 31 * 24, W.T_OUT]
    # NOAA 1991-2020 normal for Greensboro PTI in January: 3.9 °C mean; a TMY month sits
    # within a few K of the normal
    assert 0.0 < t.mean() < 7.0
    assert t.min() < -5.0  # winter nights go well below freezing
    assert w.latitude == pytest.approx(36.1) and 90_000 < w.pressure_pa < 101_325


def test_solar_roof_gain_day_night_and_season(cfg):
    jan = W.load_weather(cfg.weather, cfg.geometry, dt.date(2021, 1, 10), 3)
    jul = W.load_weather(cfg.weather, cfg.geometry, dt.date(2021, 7, 10), 3)
    hour = np.arange(jan.hours) % 24
    night = (hour < 5) | (hour > 20)
    assert np.all(jan.hourly[night, W.ROOF_POA] == 0.0)
    assert jul.hourly[:, W.ROOF_POA].max() > jan.hourly[:, W.ROOF_POA].max()
    assert 700 < jul.hourly[:, W.ROOF_POA].max() < 1100  # clear-sky summer noon on a 15° roof


def test_start_date_mapping_and_year_wrap(cfg):
    w = W.load_weather(cfg.weather, cfg.geometry, dt.date(2021, 12, 20), 30)
    assert w.hours == 30 * 24 + 48
    assert np.all(np.isfinite(w.hourly))
    # same calendar day, different year: the TMY has one typical year
    a = W.load_weather(cfg.weather, cfg.geometry, dt.date(2019, 3, 5), 1)
    b = W.load_weather(cfg.weather, cfg.geometry, dt.date(2021, 3, 5), 1)
    assert np.allclose(a.hourly[:, W.T_OUT], b.hourly[:, W.T_OUT])


def test_interpolation_to_simulation_step(cfg):
    w = W.load_weather(cfg.weather, cfg.geometry, dt.date(2021, 1, 10), 1)
    t0, t1 = w.hourly[3, W.T_OUT], w.hourly[4, W.T_OUT]
    assert w.at(3.5 * 3600, W.T_OUT) == pytest.approx(0.5 * (t0 + t1))


def test_tmy2_reader_units(cfg):
    import pvlib

    path = os.path.join(os.path.dirname(pvlib.__file__), "data", "12839.tm2")  # Miami TMY2
    w = W.load_weather(cfg.weather.model_copy(update={"source": path}), cfg.geometry, dt.date(2021, 7, 1), 10)
    t = w.hourly[:240, W.T_OUT]
    assert 24.0 < t.mean() < 32.0  # Miami July, in °C (TMY2 stores tenths)
    assert w.hourly[:, W.WIND].max() < 20.0


def _write_epw(path, temp=10.0):
    head = [
        "LOCATION,Testville,XX,USA,TMY3,000000,40.00,-80.00,-5.0,300.0",
        "DESIGN CONDITIONS,0",
        "TYPICAL/EXTREME PERIODS,0",
        "GROUND TEMPERATURES,0",
        "HOLIDAYS/DAYLIGHT SAVINGS,No,0,0,0",
        "COMMENTS 1,synthetic",
        "COMMENTS 2,synthetic",
        "DATA PERIODS,1,1,Data,Sunday, 1/ 1,12/31",
    ]
    rows = []
    start = dt.datetime(2001, 1, 1)
    for k in range(8760):
        d = start + dt.timedelta(hours=k)
        t = temp + 5 * np.sin(2 * np.pi * k / 24)
        rows.append(
            f"{d.year},{d.month},{d.day},{d.hour + 1},60,A7A7A7A7*0?9?9?9?9?9?9?9A7A7A7A7A7A7*0E8*0*0,"
            f"{t:.1f},2.0,60,98000,0,0,300,{max(0, 500 * np.sin(np.pi * (d.hour - 6) / 12)):.0f},"
            f"0,{max(0, 200 * np.sin(np.pi * (d.hour - 6) / 12)):.0f},0,0,0,0,180,3.0,5,5,16.0,77777,9,999999999,"
            "10,0.1,0,88,0.2,0,1.0"
        )
    path.write_text("\n".join(head + rows) + "\n")


def test_epw_reader(cfg, tmp_path):
    p = tmp_path / "test.epw"
    _write_epw(p, temp=10.0)
    w = W.load_weather(cfg.weather.model_copy(update={"source": str(p)}), cfg.geometry, dt.date(2021, 4, 1), 2)
    assert w.hourly[:48, W.T_OUT].mean() == pytest.approx(10.0, abs=0.5)
    assert w.pressure_pa == pytest.approx(98000.0)


def test_bad_weather_files(cfg, tmp_path):
    with pytest.raises(W.WeatherError, match="not found"):
        W.load_weather(
            cfg.weather.model_copy(update={"source": str(tmp_path / "x.epw")}), cfg.geometry, dt.date(2021, 1, 1), 1
        )
    bad = tmp_path / "bad.csv"
    bad.write_text("garbage\n1,2,3\n")
    with pytest.raises(W.WeatherError, match="cannot read"):
        W.load_weather(cfg.weather.model_copy(update={"source": str(bad)}), cfg.geometry, dt.date(2021, 1, 1), 1)


def test_synthetic_is_seeded(cfg):
    c = cfg.weather.model_copy(update={"source": "synthetic", "synthetic_mean_c": 25.0})
    a = W.load_weather(c, cfg.geometry, dt.date(2021, 7, 1), 5, np.random.default_rng(4))
    b = W.load_weather(c, cfg.geometry, dt.date(2021, 7, 1), 5, np.random.default_rng(4))
    d = W.load_weather(c, cfg.geometry, dt.date(2021, 7, 1), 5, np.random.default_rng(5))
    assert np.array_equal(a.hourly, b.hourly) and not np.array_equal(a.hourly, d.hourly)
    assert a.hourly[:, W.T_OUT].mean() == pytest.approx(25.0, abs=4.0)
    with pytest.raises(W.WeatherError, match="seeded"):
        W.load_weather(c, cfg.geometry, dt.date(2021, 7, 1), 5, None)
