"""What the shell of a farm says, gathered in one typed object: from the cloud's store
(:func:`from_service`) or from a blueprint alone (:func:`from_design`), so the builder
never touches the database.

Derived welfare figures (:func:`welfare_figures`):

- felt temperature: the hour's mean air temperature less the wind chill at the mean tunnel
  air speed (``cloud/rules.felt_temperature``, the rule the FELT_T alert uses); [°C]
- THI: the broiler temperature-humidity index of Tao & Xin (2003), Trans. ASAE 46(2):491,
  ``0.85 t_db + 0.15 t_wb``, with the wet bulb of Stull (2011), J. Appl. Meteor. Climatol.
  50:2267 (±0.3 K); [°C]
- TNZ status: the felt temperature (the air temperature without fan data) against the
  blueprint's welfare band for the flock's age: ``below``, ``within`` or ``above``.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

import numpy as np

from flocktwin.config.design import HouseDesign

TWIN_PARAMETERS = ("theta_met", "theta_ua", "theta_vent", "nh3_emission_g_s", "moisture_source_g_s")
TWIN_KEEP = (*TWIN_PARAMETERS, "bird_mass_kg")


def software_version() -> str:
    try:
        return metadata.version("flocktwin")
    except metadata.PackageNotFoundError:  # a source tree without an install
        return "0+unknown"


def wet_bulb_stull(t_c: float, rh_pct: float) -> float:
    """Wet-bulb temperature at sea-level pressure, Stull (2011) (valid 5..99 % RH, -20..50 °C). [°C]"""
    t, rh = float(t_c), float(rh_pct)
    return float(
        t * np.arctan(0.151977 * math.sqrt(rh + 8.313659))
        + np.arctan(t + rh)
        - np.arctan(rh - 1.676331)
        + 0.00391838 * rh**1.5 * np.arctan(0.023101 * rh)
        - 4.686035
    )


def thi_broiler(t_c: float, rh_pct: float) -> float:
    """Broiler THI of Tao & Xin (2003): 0.85 t_db + 0.15 t_wb. [°C]"""
    return 0.85 * float(t_c) + 0.15 * wet_bulb_stull(t_c, rh_pct)


@dataclass(frozen=True)
class Endpoints:
    """Where an integrator reaches the farm: the cloud's HTTP API, the MQTT broker the edge
    publishes to, the edge's OPC UA server and the barn controller's Modbus TCP server."""

    cloud_url: str = "http://127.0.0.1:8080"
    mqtt: str = "mqtt://127.0.0.1:1883"
    opcua: str = "opc.tcp://127.0.0.1:4840"
    modbus: str = "modbus+tcp://127.0.0.1:502"
    sparkplug_group: str = "flocktwin"


@dataclass(frozen=True)
class FarmFacts:
    """Everything one farm's shell holds. Times are epoch seconds (records' clock). [s]"""

    farm: str
    name: str
    design: HouseDesign
    endpoints: Endpoints = Endpoints()
    created_at: float | None = None
    last_contact: float | None = None
    last_record_t: float | None = None
    link: str = "never"
    live_t: float | None = None
    live: dict[str, float | None] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)
    signals: tuple[str, ...] = ()
    age_days: float | None = None
    welfare_status: str = "unknown"
    welfare_reasons: tuple[str, ...] = ()
    open_alerts: int = 0
    felt_c: float | None = None
    stats_t: float | None = None
    twin_t: float | None = None
    twin_state: dict[str, float] = field(default_factory=dict)
    history_first_t: float | None = None
    history_last_t: float | None = None
    software: str = field(default_factory=software_version)

    @property
    def registered(self) -> dt.date:
        """The day the farm was registered (the blueprint's placement date without a store)."""
        if self.created_at is not None:
            return dt.datetime.fromtimestamp(self.created_at, tz=dt.UTC).date()
        return self.design.placement_date


def _mean(values: dict[str, float | None], prefix: str) -> float | None:
    vs = [v for k, v in values.items() if k.startswith(prefix) and k != "rh_out" and v is not None and math.isfinite(v)]
    return float(np.mean(vs)) if vs else None


def welfare_figures(f: FarmFacts) -> dict[str, Any]:
    """Air temperature, RH, NH3 and CO2 means, felt temperature, THI, the TNZ band and status."""
    from flocktwin.standards import target_temperature, welfare_band

    t, rh = _mean(f.live, "temp_"), _mean(f.live, "rh_")
    out: dict[str, Any] = {
        "t_air_c": t,
        "rh_pct": rh,
        "nh3_ppm": _mean(f.live, "nh3_"),
        "co2_ppm": _mean(f.live, "co2_"),
        "felt_c": f.felt_c,
        "thi": None if t is None or rh is None else thi_broiler(t, min(max(rh, 5.0), 99.0)),
        "band_c": None,
        "target_c": None,
        "tnz_status": "unknown",
    }
    if f.age_days is not None:
        lo, hi = welfare_band(f.design.welfare, f.age_days)
        out["band_c"] = (lo, hi)
        out["target_c"] = float(target_temperature(f.age_days))
        felt = f.felt_c if f.felt_c is not None else t
        if felt is not None:
            out["tnz_status"] = "below" if felt < lo else ("above" if felt > hi else "within")
    return out


def from_design(
    farm: str, design: HouseDesign, name: str | None = None, endpoints: Endpoints | None = None
) -> FarmFacts:
    """A farm known only by its blueprint (no records)."""
    return FarmFacts(farm=farm, name=name or farm, design=design, endpoints=endpoints or Endpoints())


def from_service(svc: Any, conn: Any, farm: str, endpoints: Endpoints | None = None) -> FarmFacts | None:
    """The farm as the cloud's store holds it now (None if there is no such farm)."""
    import sqlalchemy as sa

    from flocktwin.cloud import alerts, db, farms, readings, rules, views
    from flocktwin.cloud.twin_sync import TWIN_STREAM

    row = farms.get_farm(conn, farm)
    if row is None:
        return None
    design = svc.design(farm)
    raw = readings.raw_latest(conn, farm)
    age = svc.age_days(conn, farm, row["last_record_t"])
    wel = views.welfare_status(raw.values, svc, farm, age)
    st = readings.latest(conn, farm, "stats")
    felt = None if st is None or age is None else rules.felt_temperature(design, st["signals"], age)
    snap = readings.latest(conn, farm, TWIN_STREAM)
    first = conn.execute(sa.select(sa.func.min(db.records.c.t)).where(db.records.c.farm == farm)).scalar()
    names = tuple(readings.signal_names(conn, farm))
    return FarmFacts(
        farm=farm,
        name=row["name"],
        design=design,
        endpoints=endpoints or Endpoints(),
        created_at=row.get("created_at"),
        last_contact=svc.last_contact(row),
        last_record_t=row.get("last_record_t"),
        link=svc.link_state(row),
        live_t=raw.t,
        live={k: v for k, v in raw.values.items()},
        units={k: readings.unit_of(k) for k in set(raw.values) | set(names)},
        signals=names,
        age_days=age,
        welfare_status=str(wel["status"]),
        welfare_reasons=tuple(str(r) for r in wel.get("reasons", ())),
        open_alerts=int(alerts.open_counts(conn).get(farm, 0)),
        felt_c=felt,
        stats_t=None if st is None else float(st["t"]),
        twin_t=None if snap is None else float(snap["t"]),
        twin_state={} if snap is None else {k: float(v) for k, v in snap["state"].items() if k in TWIN_KEEP},
        history_first_t=None if first is None else float(first),
        history_last_t=readings.last_record_t(conn, farm),
    )
