"""The report archive's routes: make and store a flock's welfare report, list the stored
reports, download one as HTML, PDF or JSON (``cloud/report.py``)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import HTMLResponse, Response

from flocktwin.cloud import alerts, farms, readings, report, views
from flocktwin.cloud.api.deps import NotFoundError, Service, User, remote, visible_farm
from flocktwin.cloud.auth import audit

router = APIRouter()
Id = Annotated[int, Path(ge=1, le=2_147_483_647)]


def build_for_flock(svc: Any, conn: Any, who: Any, farm: str, flock_id: int) -> dict[str, Any]:
    """The flock's welfare report from the stored data (as ``GET …/welfare-report``)."""
    fl = farms.get_flock(conn, farm, flock_id)
    if fl is None:
        raise NotFoundError(f"no flock {flock_id} on farm {farm!r}")
    t1 = fl["ended_at"] if fl["ended_at"] is not None else readings.last_record_t(conn, farm)
    stats = readings.hourly(conn, farm, t0=fl["placed_at"], t1=t1)
    al = [a for a in alerts.list_alerts(conn, who, farm, None, 10_000)
          if a["raised_at"] >= fl["placed_at"] and (t1 is None or a["raised_at"] <= t1)]  # fmt: skip
    return views.clean(report.build(farm, fl, farms.days(conn, flock_id), stats, al[::-1], svc.design(farm)))


@router.post("/farms/{farm}/flocks/{flock_id}/reports", tags=["reports"], status_code=201)
def make_report(svc: Service, who: User, request: Request, farm: str, flock_id: Id) -> dict[str, Any]:
    """Make the flock's welfare report now and archive it (audited); answers its id and
    SHA-256 (of the PDF)."""
    visible_farm(svc, who, farm)
    who.require_write("archive a report")
    now = svc.clock.now()
    with svc.tx() as conn:
        rep = build_for_flock(svc, conn, who, farm, flock_id)
        rid = report.archive(conn, farm, rep, who.user_id, now)
        row = report.load(conn, rid)
        assert row is not None
        audit(conn, now, who, "report.archive", f"report/{rid}", {"farm": farm, "flock": flock_id}, remote(request))
    return row[0]


@router.get("/reports", tags=["reports"])
def list_reports(
    svc: Service, who: User, farm: str | None = None, limit: Annotated[int, Query(ge=1, le=2000)] = 200
) -> list[dict[str, Any]]:
    """The archived reports the user may see, newest first (without their content)."""
    if farm is not None:
        visible_farm(svc, who, farm)
    scope = [farm] if farm is not None else (None if who.all_farms else sorted(who.farms))
    with svc.engine.connect() as conn:
        return report.archived(conn, scope, limit)


@router.get("/reports/{report_id}", tags=["reports"], response_model=None)
def get_report(
    svc: Service,
    who: User,
    report_id: Id,
    fmt: Annotated[str, Query(alias="format", pattern="^(json|html|pdf)$")] = "json",
) -> Any:
    """An archived report: ``format=json`` (its content), ``html`` (rendered from that
    content) or ``pdf`` (the stored bytes; their SHA-256 is in the listing)."""
    with svc.engine.connect() as conn:
        got = report.load(conn, report_id)
    if got is None:
        raise NotFoundError(f"no report {report_id}")
    row, rep, data = got
    if not who.can_see(row["farm_id"]):  # another tenant's report is a 404 like a missing one
        raise NotFoundError(f"no report {report_id}")
    if fmt == "json":
        return {**row, "report": rep}
    if fmt == "pdf":
        name = f"welfare-{row['farm_id']}-report-{report_id}.pdf"
        disposition = {"Content-Disposition": f'inline; filename="{name}"'}
        return Response(data, media_type="application/pdf", headers=disposition)
    from flocktwin.cloud.templating import render_string

    return HTMLResponse(render_string("report.html", r=rep, sha=row["sha256"]))
