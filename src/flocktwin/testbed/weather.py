"""Weather for the testbed: real hourly TMY2/TMY3/EPW data through pvlib, or a seeded
synthetic generator for tests.

The default is the Greensboro NC TMY3 file that pvlib ships (USAF 723170); ``miami`` is
pvlib's Miami FL TMY2 file (WBAN 12839). The file's
typical year is wrapped so that a cycle may start on any date, including one that runs
past 31 December. Solar irradiance on the two roof slopes and the side walls comes from
pvlib's solar position and isotropic-sky transposition.
"""

from __future__ import annotations

import datetime as dt
import functools
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from flocktwin.config.models import GeometryConfig, WeatherConfig
from flocktwin.testbed.physics.psychro import humidity_ratio

log = logging.getLogger(__name__)

# Column indices of Weather.hourly
T_OUT, RH_OUT, W_OUT, WIND, GHI, ROOF_POA, WALL_POA, T_SKY = range(8)
COLUMNS = (
    "t_out_c",
    "rh_out_pct",
    "w_out",
    "wind_m_s",
    "ghi_w_m2",
    "roof_poa_w_m2",
    "wall_poa_w_m2",
    "t_sky_c",
)


class WeatherError(ValueError):
    """A weather file is missing, unreadable or lacks a required column."""


@dataclass(frozen=True)
class Weather:
    """Hourly weather from placement (local midnight of the start date).

    hourly: array (n_hours, 8), columns in COLUMNS; row k is the instant k hours after
    placement. Irradiances are hour-centred means. [SI units as named]
    """

    hourly: np.ndarray
    pressure_pa: float
    annual_mean_c: float
    latitude: float
    longitude: float
    utc_offset_h: float
    start: dt.date
    source: str

    @property
    def hours(self) -> int:
        return int(self.hourly.shape[0])

    def at(self, t_s: np.ndarray | float, column: int) -> np.ndarray:
        """Linear interpolation of one column at times t_s [s after placement]."""
        grid, cols = self._interp_data
        return np.interp(t_s, grid, cols[column])

    @functools.cached_property
    def _interp_data(self) -> tuple[np.ndarray, np.ndarray]:
        # the hour grid and contiguous columns, built once (at() runs several times per
        # controller step; rebuilding and copying them each call cost more than the interpolation)
        return np.arange(self.hours) * 3600.0, np.ascontiguousarray(self.hourly.T)

    def frame(self) -> pd.DataFrame:
        idx = pd.Timestamp(self.start) + pd.to_timedelta(np.arange(self.hours), unit="h")
        return pd.DataFrame(self.hourly, index=idx, columns=list(COLUMNS))


# named sources: typical-year files that pvlib ships in pvlib/data (NSRDB TMY3 / TMY2)
PVLIB_TMY = {
    "greensboro": "723170TYA.CSV",  # Greensboro NC, TMY3 USAF 723170
    "miami": "12839.tm2",  # Miami FL, TMY2 WBAN 12839
    "sandpoint": "703165TY.csv",  # Sand Point AK, TMY3 USAF 703165 (cold, maritime)
}


def pvlib_tmy_path(name: str) -> Path:
    """The typical-year file of the named source ``name`` (a key of :data:`PVLIB_TMY`)."""
    import pvlib

    return Path(os.path.dirname(pvlib.__file__)) / "data" / PVLIB_TMY[name]


def greensboro_path() -> Path:
    return pvlib_tmy_path("greensboro")


def _read_any(path: Path) -> tuple[pd.DataFrame, dict]:
    import pvlib

    if not path.is_file():
        raise WeatherError(f"weather file not found: {path}")
    name = path.name.lower()
    try:
        if name.endswith(".epw"):
            data, meta = pvlib.iotools.read_epw(str(path), coerce_year=2001)
            meta = {
                "latitude": meta["latitude"],
                "longitude": meta["longitude"],
                "TZ": meta["TZ"],
                "altitude": meta.get("altitude", 0.0),
            }
        elif name.endswith(".tm2") or name.endswith(".tmy2"):
            data, meta = pvlib.iotools.read_tmy2(str(path))
            # pvlib leaves TMY2 in file units: tenths of °C and of m/s
            data = data.assign(DryBulb=data["DryBulb"] / 10.0, Wspd=data["Wspd"] / 10.0)
            meta = {
                "latitude": meta["latitude"],
                "longitude": meta["longitude"],
                "TZ": meta["TZ"],
                "altitude": meta.get("altitude", 0.0),
            }
        else:
            data, meta = pvlib.iotools.read_tmy3(str(path), coerce_year=2001, map_variables=True)
    except Exception as exc:  # pvlib raises many types; re-raise with the file named
        raise WeatherError(f"cannot read weather file {path}: {exc}") from exc
    rename = {
        "atmospheric_pressure": "pressure",
        "DryBulb": "temp_air",
        "RHum": "relative_humidity",
        "GHI": "ghi",
        "DNI": "dni",
        "DHI": "dhi",
        "Wspd": "wind_speed",
        "Pressure": "pressure",
    }
    data = data.rename(columns={k: v for k, v in rename.items() if k in data.columns})
    need = ["temp_air", "relative_humidity", "ghi", "dni", "dhi", "wind_speed"]
    missing = [c for c in need if c not in data.columns]
    if missing:
        raise WeatherError(f"weather file {path} lacks columns {missing}")
    if len(data) < 8760:
        raise WeatherError(f"weather file {path} has {len(data)} rows; a full year (8760) is needed")
    return data, meta


def _pressure_pa(data: pd.DataFrame, altitude_m: float) -> float:
    if "pressure" in data.columns:
        p = float(np.nanmedian(data["pressure"].to_numpy(dtype=float)))
        # TMY3 gives mbar, EPW Pa, TMY2 mbar
        if 500 < p < 1200:
            return p * 100.0
        if 50_000 < p < 120_000:
            return p
    return 101325.0 * (1 - 2.25577e-5 * altitude_m) ** 5.25588


def _roof_and_wall_irradiance(
    times: pd.DatetimeIndex,
    ghi: np.ndarray,
    dni: np.ndarray,
    dhi: np.ndarray,
    lat: float,
    lon: float,
    geom: GeometryConfig,
) -> tuple[np.ndarray, np.ndarray]:
    import pvlib

    sp = pvlib.solarposition.get_solarposition(times, lat, lon)
    zen = sp["apparent_zenith"].to_numpy()
    azi = sp["azimuth"].to_numpy()
    ax = geom.axis_azimuth_deg
    sides = [(ax + 90.0) % 360.0, (ax - 90.0) % 360.0]

    def poa(tilt: float, az: float) -> np.ndarray:
        r = pvlib.irradiance.get_total_irradiance(tilt, az, zen, azi, dni, ghi, dhi, albedo=0.2, model="isotropic")
        return np.nan_to_num(np.asarray(r["poa_global"], dtype=float), nan=0.0).clip(min=0.0)

    roof = 0.5 * (poa(geom.roof_pitch_deg, sides[0]) + poa(geom.roof_pitch_deg, sides[1]))
    wall = 0.5 * (poa(90.0, sides[0]) + poa(90.0, sides[1]))
    return roof, wall


def _assemble(
    t: np.ndarray,
    rh: np.ndarray,
    wind: np.ndarray,
    ghi: np.ndarray,
    dni: np.ndarray,
    dhi: np.ndarray,
    times: pd.DatetimeIndex,
    lat: float,
    lon: float,
    tz: float,
    pressure: float,
    annual_mean: float,
    start: dt.date,
    geom: GeometryConfig,
    source: str,
) -> Weather:
    roof, wall = _roof_and_wall_irradiance(times, ghi, dni, dhi, lat, lon, geom)
    tk = t + 273.15
    t_sky = 0.0552 * tk**1.5 - 273.15  # Swinbank (1963) clear-sky temperature
    rh = np.clip(rh, 1.0, 100.0)
    w = humidity_ratio(t, rh, pressure)
    hourly = np.column_stack([t, rh, w, np.clip(wind, 0, 40), ghi, roof, wall, t_sky])
    return Weather(
        hourly=hourly,
        pressure_pa=pressure,
        annual_mean_c=annual_mean,
        latitude=lat,
        longitude=lon,
        utc_offset_h=tz,
        start=start,
        source=source,
    )


def load_weather(
    cfg: WeatherConfig,
    geom: GeometryConfig,
    start: dt.date,
    days: float,
    rng: np.random.Generator | None = None,
) -> Weather:
    """Weather for a cycle of `days` from local midnight of `start` (plus a 2-day margin)."""
    n_hours = int(np.ceil(days * 24)) + 48
    if cfg.source == "synthetic":
        if rng is None:
            raise WeatherError("synthetic weather needs a seeded random generator")
        return synthetic_weather(cfg, geom, start, n_hours, rng)
    path = pvlib_tmy_path(cfg.source) if cfg.source in PVLIB_TMY else Path(cfg.source)
    data, meta = _read_any(path)
    data = data.iloc[:8760]
    lat, lon, tz = float(meta["latitude"]), float(meta["longitude"]), float(meta["TZ"])
    # Hour-ending values: row j is the hour ending at (j+1):00 local standard time.
    t_raw = data["temp_air"].to_numpy(dtype=float)
    rh_raw = data["relative_humidity"].to_numpy(dtype=float)
    wind_raw = data["wind_speed"].to_numpy(dtype=float)
    g_raw = data["ghi"].to_numpy(dtype=float)
    n_raw = data["dni"].to_numpy(dtype=float)
    d_raw = data["dhi"].to_numpy(dtype=float)
    start_hoy = (dt.datetime(start.year, start.month, start.day) - dt.datetime(start.year, 1, 1)).days * 24
    if start.month == 2 and start.day == 29:
        raise WeatherError("a 29 February start has no TMY day; choose another date")
    if _is_leap(start.year) and start.month > 2:
        start_hoy -= 24  # TMY years have no 29 February
    k = np.arange(n_hours)
    # value at instant k hours after placement = reading of the hour ending then
    idx_inst = (start_hoy + k - 1) % 8760
    # hour-centred irradiance for [k, k+1): the hour ending at k+1
    idx_mid = (start_hoy + k) % 8760
    t = t_raw[idx_inst]
    rh = rh_raw[idx_inst]
    wind = wind_raw[idx_inst]
    ghi, dni, dhi = g_raw[idx_mid], n_raw[idx_mid], d_raw[idx_mid]
    if not np.all(np.isfinite(t)) or not np.all(np.isfinite(rh)):
        raise WeatherError(f"weather file {path} has missing temperature or humidity values")
    tzinfo = dt.timezone(dt.timedelta(hours=tz))
    times = pd.DatetimeIndex(
        [dt.datetime(start.year, start.month, start.day, tzinfo=tzinfo) + dt.timedelta(hours=int(i) + 0.5) for i in k]
    )
    pressure = _pressure_pa(data, float(meta.get("altitude", 0.0)))
    log.info("weather %s: %d h from %s, p=%.0f Pa", path.name, n_hours, start, pressure)
    return _assemble(
        t,
        rh,
        wind,
        np.nan_to_num(ghi),
        np.nan_to_num(dni),
        np.nan_to_num(dhi),
        times,
        lat,
        lon,
        tz,
        pressure,
        float(np.mean(t_raw)),
        start,
        geom,
        str(path),
    )


def _is_leap(y: int) -> bool:
    return y % 4 == 0 and (y % 100 != 0 or y % 400 == 0)


def synthetic_weather(
    cfg: WeatherConfig, geom: GeometryConfig, start: dt.date, n_hours: int, rng: np.random.Generator
) -> Weather:
    """Seeded synthetic weather: diurnal sine plus AR(1) day-to-day anomalies, RH anti-
    correlated with temperature, Haurwitz clear-sky GHI scaled by a random daily clearness,
    split into beam and diffuse with Erbs."""
    import pvlib

    k = np.arange(n_hours)
    n_days = n_hours // 24 + 2
    anom = np.zeros(n_days)
    for d in range(1, n_days):
        anom[d] = 0.7 * anom[d - 1] + rng.normal(0.0, 2.5)
    day = k // 24
    hour = k % 24
    diurnal = -np.cos(2 * np.pi * (hour - 3.0) / 24.0)  # minimum near 03:00, max near 15:00
    t = cfg.synthetic_mean_c + anom[day] + cfg.synthetic_daily_amplitude_c * diurnal
    rh = np.clip(cfg.synthetic_rh_pct - 12.0 * diurnal + rng.normal(0, 3, n_hours), 15, 100)
    wind = np.clip(3.0 + rng.normal(0, 1.0, n_hours), 0, 15)
    tz = round(cfg.synthetic_longitude / 15.0)
    tzinfo = dt.timezone(dt.timedelta(hours=tz))
    times = pd.DatetimeIndex(
        [dt.datetime(start.year, start.month, start.day, tzinfo=tzinfo) + dt.timedelta(hours=int(i) + 0.5) for i in k]
    )
    sp = pvlib.solarposition.get_solarposition(times, cfg.synthetic_latitude, cfg.synthetic_longitude)
    cs = pvlib.clearsky.haurwitz(sp["apparent_zenith"]).to_numpy().ravel()
    clear = rng.uniform(0.3, 1.0, n_days)[day]
    ghi = np.nan_to_num(cs * clear)
    erbs = pvlib.irradiance.erbs(ghi, sp["zenith"].to_numpy(), times)
    dni = np.nan_to_num(np.asarray(erbs["dni"], dtype=float))
    dhi = np.nan_to_num(np.asarray(erbs["dhi"], dtype=float))
    return _assemble(
        t,
        rh,
        wind,
        ghi,
        dni,
        dhi,
        times,
        cfg.synthetic_latitude,
        cfg.synthetic_longitude,
        float(tz),
        101325.0,
        cfg.synthetic_mean_c,
        start,
        geom,
        "synthetic",
    )
