"""Farms, houses, grants, flocks and the flocks' daily records.

A farm is one edge: its id is the edge's farm id (the MQTT topics, the records, the
broker username). Each farm has houses; a house holds its blueprint (``HouseDesign``),
which the cloud twin, the plan check and the scenarios use. A farm first heard on the
link is registered with the service's default blueprint and one house, ``house-1``;
an integrator can register a farm beforehand with its own. The flock's daily records
(mortality, culls, feed delivered, sample weight) are what a farm manager keeps on the
daily sheet: the link does not carry them.
"""

from __future__ import annotations

import re
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from flocktwin.cloud import db
from flocktwin.cloud.alerts import insert_ignore
from flocktwin.config.design import HouseDesign

FARM_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
DEFAULT_HOUSE = "house-1"


class FarmError(ValueError):
    """A farm, house or flock request that cannot be done (422)."""


def check_farm_id(farm: str) -> None:
    if not FARM_ID.match(farm):
        raise FarmError(
            f"farm id {farm!r}: letters, digits, '.', '_' or '-', at most 64, starting with a letter or digit"
        )


def utc_offset_h(design: HouseDesign) -> float:
    """The site's offset from UTC, from its longitude (solar time, whole hours). [h]"""
    return float(round(design.site.longitude / 15.0))


def ensure_farm(conn: Connection, farm: str, design: HouseDesign, now: float, name: str | None = None) -> bool:
    """Register a farm with one house if it is new; True if it was."""
    new = insert_ignore(
        conn,
        db.farms,
        {"id": farm, "name": name or farm, "created_at": now, "utc_offset_h": utc_offset_h(design)},
    )
    if new:
        conn.execute(
            sa.insert(db.houses).values(
                farm_id=farm, id=DEFAULT_HOUSE, name=design.name, design_json=design.model_dump_json()
            )
        )
    return new


def farm_exists(conn: Connection, farm: str) -> bool:
    return conn.execute(sa.select(db.farms.c.id).where(db.farms.c.id == farm)).first() is not None


def list_farms(conn: Connection, ids: frozenset[str] | None) -> list[dict[str, Any]]:
    """Farms (all when ``ids`` is None), ordered by id."""
    q = sa.select(db.farms).order_by(db.farms.c.id)
    if ids is not None:
        q = q.where(db.farms.c.id.in_(sorted(ids)))
    return [dict(r._mapping) for r in conn.execute(q)]


def get_farm(conn: Connection, farm: str) -> dict[str, Any] | None:
    r = conn.execute(sa.select(db.farms).where(db.farms.c.id == farm)).first()
    return None if r is None else dict(r._mapping)


def houses(conn: Connection, farm: str) -> list[dict[str, Any]]:
    rows = conn.execute(sa.select(db.houses).where(db.houses.c.farm_id == farm).order_by(db.houses.c.id))
    out = []
    for r in rows:
        d = HouseDesign.model_validate_json(r.design_json)
        out.append(
            {
                "id": r.id,
                "name": r.name,
                "floor_area_m2": d.floor_area_m2,
                "birds_placed": d.flock.birds_placed,
                "strain": d.flock.strain,
                "design": d.model_dump(mode="json"),
            }
        )
    return out


def design_of(conn: Connection, farm: str, house: str = DEFAULT_HOUSE) -> HouseDesign | None:
    js = conn.execute(
        sa.select(db.houses.c.design_json).where(db.houses.c.farm_id == farm, db.houses.c.id == house)
    ).scalar()
    return None if js is None else HouseDesign.model_validate_json(js)


def touch(conn: Connection, farm: str, now: float, record_t: float) -> None:
    """The farm was heard from: ``now`` on the cloud's clock, a record of time ``record_t``."""
    f = db.farms.c
    conn.execute(
        sa.update(db.farms)
        .where(f.id == farm)
        .values(
            last_contact=now,
            last_record_t=sa.case(
                (f.last_record_t.is_(None), record_t), (f.last_record_t < record_t, record_t), else_=f.last_record_t
            ),
        )
    )


def grant(conn: Connection, user_id: int, farm: str) -> bool:
    return insert_ignore(conn, db.farm_access, {"user_id": user_id, "farm_id": farm})


def revoke(conn: Connection, user_id: int, farm: str) -> bool:
    res = conn.execute(
        sa.delete(db.farm_access).where(db.farm_access.c.user_id == user_id, db.farm_access.c.farm_id == farm)
    )
    return res.rowcount > 0


# ----------------------------------------------------------------------------- flocks
def create_flock(
    conn: Connection,
    farm: str,
    placed_at: float,
    birds_placed: int,
    strain: str,
    name: str | None = None,
    house: str = DEFAULT_HOUSE,
) -> int:
    if birds_placed <= 0:
        raise FarmError("birds_placed must be positive")
    # the previous flock of the house ends where the new one is placed
    conn.execute(
        sa.update(db.flocks)
        .where(db.flocks.c.farm_id == farm, db.flocks.c.house_id == house, db.flocks.c.ended_at.is_(None))
        .values(ended_at=placed_at)
    )
    res = conn.execute(
        sa.insert(db.flocks).values(
            farm_id=farm,
            house_id=house,
            name=name or f"{farm} {house}",
            strain=strain,
            birds_placed=birds_placed,
            placed_at=placed_at,
        )
    )
    return int(res.inserted_primary_key[0])


def flocks(conn: Connection, farm: str) -> list[dict[str, Any]]:
    rows = conn.execute(sa.select(db.flocks).where(db.flocks.c.farm_id == farm).order_by(db.flocks.c.placed_at.desc()))
    return [dict(r._mapping) for r in rows]


def get_flock(conn: Connection, farm: str, flock_id: int) -> dict[str, Any] | None:
    r = conn.execute(sa.select(db.flocks).where(db.flocks.c.farm_id == farm, db.flocks.c.id == flock_id)).first()
    return None if r is None else dict(r._mapping)


def current_flock(conn: Connection, farm: str, house: str = DEFAULT_HOUSE) -> dict[str, Any] | None:
    r = conn.execute(
        sa.select(db.flocks)
        .where(db.flocks.c.farm_id == farm, db.flocks.c.house_id == house)
        .order_by(db.flocks.c.ended_at.is_not(None), db.flocks.c.placed_at.desc())
        .limit(1)
    ).first()
    return None if r is None else dict(r._mapping)


def put_day(
    conn: Connection,
    flock_id: int,
    day: int,
    values: dict[str, Any],
    user_id: int | None,
    now: float,
) -> None:
    """Write (or overwrite) one day of the flock's daily sheet."""
    if not 0 <= day <= 80:
        raise FarmError(f"day {day}: a flock's day of age lies within 0..80")
    d = db.flock_daily.c
    exists = conn.execute(sa.select(d.day).where(d.flock_id == flock_id, d.day == day)).first()
    row = {**values, "recorded_by": user_id, "recorded_at": now}
    if exists:
        conn.execute(sa.update(db.flock_daily).where(d.flock_id == flock_id, d.day == day).values(**row))
    else:
        conn.execute(sa.insert(db.flock_daily).values(flock_id=flock_id, day=day, **row))


def days(conn: Connection, flock_id: int) -> list[dict[str, Any]]:
    rows = conn.execute(
        sa.select(db.flock_daily).where(db.flock_daily.c.flock_id == flock_id).order_by(db.flock_daily.c.day)
    )
    return [dict(r._mapping) for r in rows]
