"""Alerts: the table, their acknowledgement, and the alerts the edge raises itself.

Today an alert comes from an edge event: a welfare threshold crossed at the edge
(``NH3_ABOVE``, ``CO2_ABOVE``, ``RH_ABOVE``, priority 0; the matching ``*_BELOW`` marks it
cleared), or a cloud override the edge refused (``OVERRIDE_REJECTED``). Each is keyed on
the record that raised it (``events#<seq>``), unique per farm, so an event replayed after an
outage or seen again after a restart raises its alert exactly once, with the event's own
time. The cloud's detection rules, hysteresis and escalation (a later step) write the
same table with ``source = 'cloud'`` and their own keys (``dedup_key``: one open alert per
rule and farm).

An alert is ``open`` until a user acknowledges it (``acknowledged``, by whom, when, with a
note); ``cleared_at`` says when its condition ended, independently.
"""

from __future__ import annotations

import json
from typing import Any

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import Connection

from flocktwin.cloud import db
from flocktwin.cloud.auth import Principal, audit

SEVERITIES = ("critical", "major", "minor", "info")
OPEN, ACKNOWLEDGED = "open", "acknowledged"

EDGE_ALERTS: dict[str, tuple[str, str]] = {
    "NH3_ABOVE": ("critical", "NH3 above the welfare limit"),
    "CO2_ABOVE": ("critical", "CO2 above the welfare limit"),
    "RH_ABOVE": ("major", "relative humidity above the welfare limit"),
    "OVERRIDE_REJECTED": ("major", "the edge refused a cloud override"),
}
CLEARS = {"NH3_BELOW": "NH3_ABOVE", "CO2_BELOW": "CO2_ABOVE", "RH_BELOW": "RH_ABOVE"}


class AlertNotFoundError(LookupError):
    pass


def insert_ignore(conn: Connection, table: sa.Table, values: dict[str, Any]) -> bool:
    """INSERT … ON CONFLICT DO NOTHING on SQLite and PostgreSQL; True if a row went in."""
    ins = (postgresql.insert if conn.dialect.name == "postgresql" else sqlite.insert)(table).values(**values)
    return conn.execute(ins.on_conflict_do_nothing()).rowcount == 1


def from_event(conn: Connection, farm: str, ev: dict[str, Any]) -> int | None:
    """The alert an edge event raises (or clears); returns the new alert's id, or None
    (no alert, or raised already). ``ev`` is the stored Event record's body."""
    code = str(ev.get("code", ""))
    t = float(ev["t"])
    detail = ev.get("detail") or {}
    if code in CLEARS:
        conn.execute(
            sa.update(db.alerts)
            .where(
                db.alerts.c.farm_id == farm,
                db.alerts.c.code == CLEARS[code],
                db.alerts.c.cleared_at.is_(None),
                db.alerts.c.raised_at <= t,
            )
            .values(cleared_at=t)
        )
        return None
    if code in EDGE_ALERTS:
        severity, title = EDGE_ALERTS[code]
    elif int(ev.get("priority", 9)) <= 1 and not code.startswith("OVERRIDE_ACCEPTED"):
        severity, title = ("critical" if int(ev["priority"]) == 0 else "major"), f"edge event {code}"
    else:
        return None
    if code == "OVERRIDE_REJECTED" and detail.get("reason"):
        title = f"{title}: {detail['reason']}"
    return insert_alert(conn, farm, code, severity, title, t, detail, "edge", f"{ev['stream']}#{ev['seq']}")


def insert_alert(
    conn: Connection,
    farm: str,
    code: str,
    severity: str,
    title: str,
    t: float,
    detail: dict[str, Any],
    source: str,
    source_key: str,
    dedup_key: str | None = None,
) -> int | None:
    """Store an open alert once per (farm, source_key): its id, or None if it was there."""
    row = {
        "farm_id": farm,
        "code": code,
        "severity": severity,
        "status": OPEN,
        "title": title[:500],
        "detail_json": json.dumps(detail, separators=(",", ":"), default=str),
        "raised_at": t,
        "source": source,
        "source_key": source_key,
    }
    if dedup_key is not None:
        row["dedup_key"] = dedup_key
    if not insert_ignore(conn, db.alerts, row):
        return None
    return conn.execute(
        sa.select(db.alerts.c.id).where(db.alerts.c.farm_id == farm, db.alerts.c.source_key == source_key)
    ).scalar_one()


def _row(r: Any) -> dict[str, Any]:
    d = dict(r._mapping)
    d["detail"] = json.loads(d.pop("detail_json") or "{}")
    d["active"] = d["cleared_at"] is None
    return d


def list_alerts(
    conn: Connection,
    who: Principal,
    farm: str | None = None,
    status: str | None = None,
    limit: int = 200,
) -> list[dict[str, Any]]:
    a = db.alerts.c
    q = sa.select(db.alerts, db.users.c.username.label("acked_by_name")).outerjoin(
        db.users, db.users.c.id == a.acked_by
    )
    if farm is not None:
        q = q.where(a.farm_id == farm)
    if not who.all_farms:
        q = q.where(a.farm_id.in_(sorted(who.farms)))
    if status is not None:
        q = q.where(a.status == status)
    q = q.order_by(a.raised_at.desc(), a.id.desc()).limit(limit)
    return [_row(r) for r in conn.execute(q)]


def get(conn: Connection, alert_id: int) -> dict[str, Any]:
    r = conn.execute(sa.select(db.alerts, sa.null().label("acked_by_name")).where(db.alerts.c.id == alert_id)).first()
    if r is None:
        raise AlertNotFoundError(alert_id)
    return _row(r)


def acknowledge(conn: Connection, alert_id: int, who: Principal, now: float, note: str, remote: str = "") -> bool:
    """Acknowledge an open alert (audited); False when it was acknowledged already (the
    first acknowledgement stands)."""
    res = conn.execute(
        sa.update(db.alerts)
        .where(db.alerts.c.id == alert_id, db.alerts.c.status == OPEN)
        .values(status=ACKNOWLEDGED, acked_by=who.user_id, acked_at=now, ack_note=note)
    )
    if res.rowcount:
        audit(conn, now, who, "alert.acknowledge", f"alert/{alert_id}", {"note": note}, remote)
    return res.rowcount == 1


def open_counts(conn: Connection) -> dict[str, int]:
    a = db.alerts.c
    rows = conn.execute(sa.select(a.farm_id, sa.func.count()).where(a.status == OPEN).group_by(a.farm_id))
    return {f: int(n) for f, n in rows}
