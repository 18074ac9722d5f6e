"""Predictive maintenance routes: the findings of ``cloud/maintenance.py`` (sensor drift,
fan performance loss), stored as maintenance alerts by the hourly rules."""

from __future__ import annotations

from typing import Annotated, Any

import sqlalchemy as sa
from fastapi import APIRouter, Query

from flocktwin.cloud import alerts, db
from flocktwin.cloud.api.deps import Service, User, visible_farm
from flocktwin.cloud.rules import MAINTENANCE_CODES

router = APIRouter()


@router.get("/farms/{farm}/maintenance", tags=["maintenance"])
def maintenance(
    svc: Service,
    who: User,
    farm: str,
    active: Annotated[bool | None, Query(description="only findings not cleared (true) or cleared (false)")] = None,
) -> list[dict[str, Any]]:
    """The farm's maintenance findings, newest first: ``SENSOR_DRIFT`` (per sensor: drift
    rate, offset, calibration due) and ``FAN_DERATE`` (the fans' delivered share against
    the datasheet before and now, the derate estimate, the twin's ventilation multiplier),
    each with its alert's status and acknowledgement."""
    visible_farm(svc, who, farm)
    a = db.alerts.c
    q = sa.select(a.id).where(a.farm_id == farm, a.code.in_(MAINTENANCE_CODES))
    if active is not None:
        q = q.where(a.cleared_at.is_(None) if active else a.cleared_at.is_not(None))
    with svc.engine.connect() as conn:
        ids = set(conn.execute(q).scalars())
        rows = [r for r in alerts.list_alerts(conn, who, farm, None, 10_000) if r["id"] in ids]
    keep = ("id", "code", "severity", "title", "raised_at", "cleared_at", "status", "acked_by_name", "acked_at",
            "ack_note", "detail", "active")  # fmt: skip
    return [{k: r.get(k) for k in keep} for r in rows]
