"""Plans and overrides from the cloud, through the edge's own guard.

A plan (setpoint trajectories, or an override of actuator values) is checked here with
the very function the edge applies on arrival, ``edge.policy.check_override``, against
the farm's blueprint (equipment ranges) and the welfare band for the flock's current
age, before it is sent: a refused plan is stored with the reason (``refused``) and never
leaves the cloud. An accepted one goes to the edge over MQTT (``sent``); the edge checks
it again and answers with an ``OVERRIDE_ACCEPTED`` or ``OVERRIDE_REJECTED`` event, which
sets its status to ``accepted`` or ``rejected``.
"""

from __future__ import annotations

import json
import uuid
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from flocktwin.cloud import db
from flocktwin.config.design import HouseDesign
from flocktwin.edge.policy import check_override
from flocktwin.edge.protocol import SetpointPlan
from flocktwin.interface import InterfaceSpec, Signal

REFUSED, SENT, ACCEPTED, REJECTED, UNDELIVERED = "refused", "sent", "accepted", "rejected", "undelivered"


def cloud_spec(design: HouseDesign) -> InterfaceSpec:
    """The inputs of a house from its blueprint, as the edge's contract states them: the
    percent inputs 0..100 %, the heater 0 to its installed capacity. [input units]"""
    cap = design.equipment.heaters.capacity_kw
    pct = [Signal(n, "%", 0.0, 100.0, n) for n in ("fan_sidewall", "fan_tunnel", "inlet")]
    return InterfaceSpec(
        inputs=(*pct, Signal("heater", "kW", 0.0, cap, "heat output"), Signal("pad", "%", 0.0, 100.0, "pad pump")),
        measurements=(),
    )


def new_plan_id() -> str:
    return f"plan-{uuid.uuid4().hex[:12]}"


def check(plan: SetpointPlan, design: HouseDesign, age_d: float) -> tuple[bool, str]:
    dec = check_override(plan, cloud_spec(design), design.welfare, age_d, plan.farm)
    return dec.accepted, dec.reason


def store(conn: Connection, plan: SetpointPlan, user_id: int | None, now: float, status: str, reason: str) -> None:
    conn.execute(
        sa.insert(db.plans).values(
            id=plan.plan_id,
            farm_id=plan.farm,
            submitted_by=user_id,
            submitted_at=now,
            t_start=plan.t_start,
            step_s=plan.step_s,
            setpoints_json=json.dumps(plan.setpoints, separators=(",", ":")),
            override=plan.override,
            status=status,
            reason=reason,
        )
    )


def set_status(
    conn: Connection, plan_id: str, status: str, reason: str | None = None, edge_t: float | None = None
) -> None:
    vals: dict[str, Any] = {"status": status}
    if reason is not None:
        vals["reason"] = reason
    if edge_t is not None:
        vals["edge_t"] = edge_t
    conn.execute(sa.update(db.plans).where(db.plans.c.id == plan_id).values(**vals))


def from_event(conn: Connection, farm: str, ev: dict[str, Any]) -> None:
    """The edge's answer to a plan (an OVERRIDE_ACCEPTED or OVERRIDE_REJECTED event)."""
    code = ev.get("code")
    pid = (ev.get("detail") or {}).get("plan_id")
    if code not in ("OVERRIDE_ACCEPTED", "OVERRIDE_REJECTED") or not isinstance(pid, str):
        return
    conn.execute(
        sa.update(db.plans)
        .where(db.plans.c.id == pid, db.plans.c.farm_id == farm)
        .values(
            status=ACCEPTED if code == "OVERRIDE_ACCEPTED" else REJECTED,
            edge_t=float(ev["t"]),
            **({"reason": str(ev["detail"].get("reason", ""))} if code == "OVERRIDE_REJECTED" else {}),
        )
    )


def _row(r: Any) -> dict[str, Any]:
    d = dict(r._mapping)
    d["setpoints"] = json.loads(d.pop("setpoints_json"))
    return d


def list_plans(conn: Connection, farm: str, limit: int = 50) -> list[dict[str, Any]]:
    rows = conn.execute(
        sa.select(db.plans, db.users.c.username.label("submitted_by_name"))
        .outerjoin(db.users, db.users.c.id == db.plans.c.submitted_by)
        .where(db.plans.c.farm_id == farm)
        .order_by(db.plans.c.submitted_at.desc())
        .limit(limit)
    )
    return [_row(r) for r in rows]
