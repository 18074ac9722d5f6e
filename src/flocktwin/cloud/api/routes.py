"""The API's routes (``/api/v1``). Every handler checks the user's role and farm before it
reads, and every write is audited in the write's own transaction."""

from __future__ import annotations

from typing import Annotated, Any

import sqlalchemy as sa
from fastapi import APIRouter, Depends, Path, Query, Request
from fastapi.security import OAuth2PasswordRequestForm

from flocktwin.cloud import alerts, auth, db, escalation, farms, plans, readings, rules, twinview, views
from flocktwin.cloud.api import schemas as S
from flocktwin.cloud.api.deps import NotFoundError, Service, User, remote, visible_farm
from flocktwin.cloud.auth import AuthError, ForbiddenError, Role, audit
from flocktwin.cloud.twin_sync import TWIN_STREAM
from flocktwin.edge.protocol import SetpointPlan

router = APIRouter()
MAX_HOURS = 24 * 120
Id = Annotated[int, Path(ge=1, le=2_147_483_647)]  # a 32-bit key: a larger one is a 422, not an overflow


# ----------------------------------------------------------------------------- tokens
def login(svc: Any, username: str, password: str, where: str) -> tuple[str, float]:
    """A token for valid credentials (audited either way); AuthError otherwise."""
    now = svc.clock.now()
    with svc.tx() as conn:
        row = conn.execute(sa.select(db.users).where(db.users.c.username == username[:64])).first()
        ok = svc.passwords.verify(None if row is None else row.password_hash, password)
        if not ok or row is None or row.disabled:
            audit(conn, now, None, "login.failed", f"user/{username[:64]}", {}, where, username=username[:64])
        else:
            tok, exp = auth.issue_token(conn, row.id, now, svc.settings.token_ttl_s)
            if svc.passwords.needs_rehash(row.password_hash):
                conn.execute(
                    sa.update(db.users)
                    .where(db.users.c.id == row.id)
                    .values(password_hash=svc.passwords.hash(password))
                )
            who = auth.load_principal(conn, row.id, row.username, Role(row.role))
            audit(conn, now, who, "login", f"user/{row.username}", {}, where)
            return tok, exp
    raise AuthError("wrong username or password")


@router.post("/token", response_model=S.TokenOut, tags=["auth"])
def token(svc: Service, request: Request, form: Annotated[OAuth2PasswordRequestForm, Depends()]) -> dict[str, Any]:
    """OAuth2 password flow: form fields ``username`` and ``password``; answers a bearer
    token that expires (``expires_in`` seconds)."""
    tok, exp = login(svc, form.username, form.password, remote(request))
    return {"access_token": tok, "token_type": "bearer", "expires_at": exp, "expires_in": exp - svc.clock.now()}


@router.get("/me", response_model=S.MeOut, tags=["auth"])
def me(who: User) -> dict[str, Any]:
    return {
        "username": who.username,
        "role": who.role,
        "farms": "all" if who.all_farms else sorted(who.farms),
        "token_expires_at": who.token_expires_at,
    }


# ----------------------------------------------------------------------------- users
def _user_out(conn: Any, r: Any) -> dict[str, Any]:
    fs = conn.execute(sa.select(db.farm_access.c.farm_id).where(db.farm_access.c.user_id == r.id)).scalars()
    return {
        "id": r.id,
        "username": r.username,
        "role": r.role,
        "farms": sorted(fs),
        "disabled": bool(r.disabled),
        "full_name": r.full_name,
        "email": r.email,
    }


@router.get("/users", response_model=list[S.UserOut], tags=["users"])
def list_users(svc: Service, who: User) -> list[dict[str, Any]]:
    who.require_admin("list users")
    with svc.engine.connect() as conn:
        return [_user_out(conn, r) for r in conn.execute(sa.select(db.users).order_by(db.users.c.username))]


@router.post("/users", response_model=S.UserOut, status_code=201, tags=["users"])
def create_user(svc: Service, who: User, body: S.UserIn, request: Request) -> dict[str, Any]:
    who.require_admin("create users")
    with svc.tx() as conn:
        if conn.execute(sa.select(db.users.c.id).where(db.users.c.username == body.username)).first():
            raise farms.FarmError(f"a user {body.username!r} exists already")
        for f in body.farms:
            if not farms.farm_exists(conn, f):
                raise farms.FarmError(f"no farm {f!r} to grant")
        try:
            uid = svc.create_user(conn, body.username, body.password, body.role, body.farms, body.full_name, body.email)
        except ValueError as exc:
            raise farms.FarmError(str(exc)) from exc
        audit(conn, svc.clock.now(), who, "user.create", f"user/{body.username}",
              {"role": body.role.value, "farms": body.farms}, remote(request))  # fmt: skip
        return _user_out(conn, conn.execute(sa.select(db.users).where(db.users.c.id == uid)).one())


@router.post("/users/{username}/farms", response_model=S.UserOut, tags=["users"])
def grant_farm(svc: Service, who: User, username: str, body: S.GrantIn, request: Request) -> dict[str, Any]:
    who.require_admin("grant farms")
    with svc.tx() as conn:
        r = conn.execute(sa.select(db.users).where(db.users.c.username == username)).first()
        if r is None:
            raise NotFoundError(f"no user {username!r}")
        if not farms.farm_exists(conn, body.farm):
            raise NotFoundError(f"no farm {body.farm!r}")
        farms.grant(conn, r.id, body.farm)
        audit(conn, svc.clock.now(), who, "user.grant", f"user/{username}", {"farm": body.farm}, remote(request))
        return _user_out(conn, r)


@router.get("/audit", tags=["users"])
def audit_log(svc: Service, who: User, limit: Annotated[int, Query(ge=1, le=5000)] = 200) -> list[dict[str, Any]]:
    """The audit log, newest first (admin)."""
    who.require_admin("read the audit log")
    with svc.engine.connect() as conn:
        rows = conn.execute(sa.select(db.audit).order_by(db.audit.c.id.desc()).limit(limit))
        return [dict(r._mapping) for r in rows]


# ----------------------------------------------------------------------------- farms
@router.get("/farms", tags=["farms"])
def list_farms(svc: Service, who: User) -> list[dict[str, Any]]:
    """Every farm the user may see: status, current welfare, open alerts, link state and
    last contact (the fleet overview)."""
    with svc.engine.connect() as conn:
        return views.fleet(svc, conn, who)


@router.post("/farms", status_code=201, tags=["farms"])
def create_farm(svc: Service, who: User, body: S.FarmIn, request: Request) -> dict[str, Any]:
    """Register a farm (its edge's farm id) with its house's blueprint before it is heard."""
    who.require_integrator("register farms")
    design = None
    if body.preset is not None:
        from flocktwin.config import ConfigError, load_preset

        try:
            design = load_preset(body.preset).design_view()
        except (ConfigError, FileNotFoundError, KeyError) as exc:
            raise farms.FarmError(f"preset {body.preset!r}: {exc}") from exc
    with svc.tx() as conn:
        new = svc.register_farm(body.id, body.name, design, conn=conn)
        audit(conn, svc.clock.now(), who, "farm.create" if new else "farm.update", f"farm/{body.id}",
              body.model_dump(), remote(request))  # fmt: skip
        f = farms.get_farm(conn, body.id)
    return {"farm": f, "created": new}


@router.get("/farms/{farm}", tags=["farms"])
def get_farm(svc: Service, who: User, farm: str) -> dict[str, Any]:
    """A farm, its houses and their blueprints."""
    visible_farm(svc, who, farm)
    with svc.engine.connect() as conn:
        f = farms.get_farm(conn, farm)
        assert f is not None
        return views.clean(
            {
                **f,
                "link": svc.link_state(f),
                "houses": farms.houses(conn, farm),
                "signals": readings.signal_names(conn, farm),
            }
        )


@router.get("/farms/{farm}/state", tags=["state"])
def state(svc: Service, who: User, farm: str) -> dict[str, Any]:
    """The current state: the raw sensors with their quality (good, uncertain, stale,
    bad, with the reason), the actuators, the twin's estimate with its band, the
    setpoints for the flock's age and the welfare status."""
    visible_farm(svc, who, farm)
    with svc.engine.connect() as conn:
        return views.farm_state(svc, conn, farm, who)


def _window(conn: Any, farm: str, start: float | None, end: float | None, hours: float) -> tuple[float, float]:
    if end is None:
        end = readings.last_record_t(conn, farm)
        if end is None:
            raise readings.ReadingsError(f"no records from farm {farm!r} yet")
    if start is None:
        start = end - hours * 3600.0
    return float(start), float(end)


@router.get("/farms/{farm}/history", tags=["state"])
def history(
    svc: Service,
    who: User,
    farm: str,
    signals: Annotated[str | None, Query(description="Comma-separated signal names; default every sensor.")] = None,
    start: Annotated[float | None, Query(description="Records' clock; default end - hours. [s]")] = None,
    end: Annotated[float | None, Query(description="Records' clock; default the last record. [s]")] = None,
    hours: Annotated[float, Query(gt=0, le=MAX_HOURS, description="Window when start is not given. [h]")] = 24.0,
    resolution_s: Annotated[
        float,
        Query(
            ge=0,
            description="0: the archived swinging-door points; < 3600: resampled from them;"
            " >= 3600: from the hourly statistics. [s]",
        ),
    ] = 300.0,
) -> dict[str, Any]:
    """History at the chosen resolution, each series with the error bound its source
    guarantees (the door's bound for the histories; 0 for the hourly aggregates, with
    min and max as the band)."""
    visible_farm(svc, who, farm)
    with svc.engine.connect() as conn:
        names = readings.signal_names(conn, farm)
        wanted = (
            [s.strip() for s in signals.split(",") if s.strip()]
            if signals
            else [n for n in names if not n.startswith("pos_")]
        )
        unknown = [s for s in wanted if s not in names]
        if unknown:
            raise readings.ReadingsError(
                f"unknown signals {unknown} (this farm sends: {', '.join(names) or 'none yet'})"
            )
        t0, t1 = _window(conn, farm, start, end, hours)
        series = readings.history(conn, farm, wanted, t0, t1, resolution_s)
    return {"farm": farm, "start": t0, "end": t1, "resolution_s": resolution_s, "series": [s.as_dict() for s in series]}


@router.get("/farms/{farm}/twin", tags=["state"])
def twin(
    svc: Service,
    who: User,
    farm: str,
    start: float | None = None,
    end: float | None = None,
    hours: Annotated[float, Query(gt=0, le=MAX_HOURS)] = 24.0,
) -> dict[str, Any]:
    """The twin's estimate (T, RH, CO2, NH3) at each hourly snapshot, with its band and
    where the band comes from (the EKF's own 2 SD, or the RMS against the sensors)."""
    visible_farm(svc, who, farm)
    with svc.engine.connect() as conn:
        t0, t1 = _window(conn, farm, start, end, hours)
        snaps = readings.bodies(conn, farm, stream=TWIN_STREAM, t0=t0, t1=t1)
        stats = readings.bodies(conn, farm, stream="stats", t0=t0, t1=t1)
    return {"farm": farm, "start": t0, "end": t1, **twinview.estimate(snaps, stats, svc.params(farm))}


# ----------------------------------------------------------------------------- alerts
@router.get("/alerts", response_model=list[S.AlertOut], tags=["alerts"])
def list_alerts(
    svc: Service,
    who: User,
    farm: str | None = None,
    status: Annotated[str | None, Query(pattern="^(open|acknowledged)$")] = None,
    limit: Annotated[int, Query(ge=1, le=2000)] = 200,
) -> list[dict[str, Any]]:
    if farm is not None:
        visible_farm(svc, who, farm)
    with svc.engine.connect() as conn:
        return alerts.list_alerts(conn, who, farm, status, limit)


@router.post("/alerts/{alert_id}/ack", response_model=S.AlertOut, tags=["alerts"])
def ack_alert(svc: Service, who: User, alert_id: Id, request: Request, body: S.AckIn | None = None) -> dict[str, Any]:
    """Acknowledge an alert (audited); the first acknowledgement stands, a second is 409-free
    and answers the alert as it is."""
    with svc.tx() as conn:
        a = alerts.get(conn, alert_id)
        if not who.can_see(a["farm_id"]):
            raise alerts.AlertNotFoundError(alert_id)
        who.require_write("acknowledge alerts")
        alerts.acknowledge(conn, alert_id, who, svc.clock.now(), "" if body is None else body.note, remote(request))
    with svc.engine.connect() as conn:
        return next(x for x in alerts.list_alerts(conn, who, a["farm_id"], None, 10_000) if x["id"] == alert_id)


@router.get("/farms/{farm}/contacts", tags=["alerts"])
def contacts(svc: Service, who: User, farm: str) -> list[dict[str, Any]]:
    """The farm's escalation chain, in order."""
    visible_farm(svc, who, farm)
    with svc.engine.connect() as conn:
        return escalation.chain(conn, farm)


@router.put("/farms/{farm}/contacts", tags=["alerts"])
def set_contacts(svc: Service, who: User, farm: str, body: list[S.ContactIn], request: Request) -> list[dict[str, Any]]:
    """Replace the farm's escalation chain: an unacknowledged alert goes to the first
    contact, then to each next one ``after_min`` minutes after the previous."""
    visible_farm(svc, who, farm)
    who.require_write("change the escalation chain")
    with svc.tx() as conn:
        try:
            escalation.set_chain(conn, farm, [c.model_dump() for c in body])
        except escalation.EscalationError as exc:
            raise farms.FarmError(str(exc)) from exc
        audit(conn, svc.clock.now(), who, "farm.contacts", f"farm/{farm}", {"contacts": [c.model_dump() for c in body]},
              remote(request))  # fmt: skip
        return escalation.chain(conn, farm)


# ----------------------------------------------------------------------------- flocks
@router.get("/farms/{farm}/flocks", tags=["flocks"])
def list_flocks(svc: Service, who: User, farm: str) -> list[dict[str, Any]]:
    visible_farm(svc, who, farm)
    with svc.engine.connect() as conn:
        return farms.flocks(conn, farm)


@router.post("/farms/{farm}/flocks", status_code=201, tags=["flocks"])
def create_flock(svc: Service, who: User, farm: str, body: S.FlockIn, request: Request) -> dict[str, Any]:
    visible_farm(svc, who, farm)
    who.require_write("place flocks")
    with svc.tx() as conn:
        fid = farms.create_flock(conn, farm, body.placed_at, body.birds_placed, body.strain, body.name)
        audit(
            conn, svc.clock.now(), who, "flock.create", f"farm/{farm}/flock/{fid}", body.model_dump(), remote(request)
        )
        return farms.get_flock(conn, farm, fid)  # type: ignore[return-value]


def _flock(conn: Any, farm: str, flock_id: Id) -> dict[str, Any]:
    fl = farms.get_flock(conn, farm, flock_id)
    if fl is None:
        raise NotFoundError(f"no flock {flock_id} on farm {farm!r}")
    return fl


@router.get("/farms/{farm}/flocks/{flock_id}", tags=["flocks"])
def flock(svc: Service, who: User, farm: str, flock_id: Id) -> dict[str, Any]:
    """The flock's KPIs: growth against the Ross objective, FCR, mortality, welfare hours;
    energy by carrier and cost for the management roles."""
    visible_farm(svc, who, farm)
    with svc.engine.connect() as conn:
        return views.flock_view(svc, conn, farm, _flock(conn, farm, flock_id), who)


@router.get("/farms/{farm}/flocks/{flock_id}/welfare-report", tags=["reports"], response_model=None)
def welfare_report(
    svc: Service,
    who: User,
    farm: str,
    flock_id: Id,
    fmt: Annotated[str, Query(alias="format", pattern="^(json|html|pdf)$")] = "json",
) -> Any:
    """The flock's welfare compliance report (EU 2007/43/EC) from the stored data alone:
    ``format=json``, ``html`` or ``pdf`` (the same data give the same PDF bytes)."""
    from fastapi.responses import HTMLResponse, Response

    from flocktwin.cloud import report

    visible_farm(svc, who, farm)
    with svc.engine.connect() as conn:
        fl = _flock(conn, farm, flock_id)
        t1 = fl["ended_at"] if fl["ended_at"] is not None else readings.last_record_t(conn, farm)
        stats = readings.hourly(conn, farm, t0=fl["placed_at"], t1=t1)
        al = [a for a in alerts.list_alerts(conn, who, farm, None, 10_000)
              if a["raised_at"] >= fl["placed_at"] and (t1 is None or a["raised_at"] <= t1)]  # fmt: skip
        rep = report.build(farm, fl, farms.days(conn, flock_id), stats, al[::-1], svc.design(farm))
    if fmt == "json":
        return views.clean(rep)
    data = report.pdf(rep)
    if fmt == "pdf":
        name = f"welfare-{farm}-flock-{flock_id}.pdf"
        disposition = {"Content-Disposition": f'inline; filename="{name}"'}
        return Response(data, media_type="application/pdf", headers=disposition)
    from flocktwin.cloud.templating import render_string

    return HTMLResponse(render_string("report.html", r=views.clean(rep), sha=report.sha256(data)))


@router.put("/farms/{farm}/flocks/{flock_id}/days/{day}", tags=["flocks"])
def put_day(
    svc: Service,
    who: User,
    farm: str,
    flock_id: Id,
    day: Annotated[int, Path(ge=0, le=80)],
    body: S.DayIn,
    request: Request,
) -> dict[str, Any]:
    """One day of the flock's daily sheet (mortality, culls, feed, sample weight)."""
    visible_farm(svc, who, farm)
    who.require_write("write the daily sheet")
    with svc.tx() as conn:
        _flock(conn, farm, flock_id)
        farms.put_day(conn, flock_id, day, body.model_dump(), who.user_id, svc.clock.now())
        rules.mortality_spike(conn, farm, _flock(conn, farm, flock_id), farms.days(conn, flock_id), day)
        audit(conn, svc.clock.now(), who, "flock.day", f"farm/{farm}/flock/{flock_id}/day/{day}", body.model_dump(),
              remote(request))  # fmt: skip
        return {"flock_id": flock_id, "day": day, **body.model_dump()}


# ----------------------------------------------------------------------------- plans, scenarios
@router.get("/farms/{farm}/plans", response_model=list[S.PlanOut], tags=["plans"])
def list_plans(svc: Service, who: User, farm: str) -> list[dict[str, Any]]:
    visible_farm(svc, who, farm)
    who.require_management("read plans")
    with svc.engine.connect() as conn:
        return plans.list_plans(conn, farm)


@router.post("/farms/{farm}/plans", response_model=S.PlanOut, status_code=201, tags=["plans"])
def submit_plan(svc: Service, who: User, farm: str, body: S.PlanIn, request: Request) -> dict[str, Any]:
    """A plan or override, checked with the edge's own guard (equipment ranges, welfare
    band for the flock's age) before it leaves: ``refused`` with the reason, or ``sent``
    (``undelivered`` without a broker); the edge's answer sets ``accepted``/``rejected``."""
    visible_farm(svc, who, farm)
    who.require_write("submit plans")
    who.require_management("submit plans")
    with svc.tx() as conn:
        t_start = body.t_start if body.t_start is not None else readings.last_record_t(conn, farm)
        if t_start is None:
            raise farms.FarmError("no records from this farm yet: give t_start")
        plan = SetpointPlan(
            farm=farm, plan_id=plans.new_plan_id(), t_start=t_start, step_s=body.step_s,
            setpoints=body.setpoints, override=body.override,
        )  # fmt: skip
        age = svc.age_days(conn, farm, t_start) or 0.0
        ok, reason = plans.check(plan, svc.design(farm), age)
        status = plans.REFUSED if not ok else (plans.SENT if svc.deliver(plan) else plans.UNDELIVERED)
        plans.store(conn, plan, who.user_id, svc.clock.now(), status, reason)
        audit(conn, svc.clock.now(), who, "plan.submit", f"farm/{farm}/plan/{plan.plan_id}",
              {"status": status, "reason": reason, "override": body.override}, remote(request))  # fmt: skip
        return plans.list_plans(conn, farm, limit=1)[0]


@router.post("/farms/{farm}/scenario", tags=["plans"])
def scenario(svc: Service, who: User, farm: str, body: S.ScenarioIn) -> dict[str, Any]:
    """What if: the cloud twin over the next hours on the last day's inputs, as they were
    and changed (ventilation and heat output in percent)."""
    visible_farm(svc, who, farm)
    who.require_management("run scenarios")
    with svc.engine.connect() as conn:
        t1 = readings.last_record_t(conn, farm)
        if t1 is None:
            raise twinview.ScenarioError("no records from this farm yet")
        stats = readings.hourly(conn, farm, t0=t1 - 86400.0, t1=t1)
        snap = readings.latest(conn, farm, TWIN_STREAM)
        raw = readings.raw_latest(conn, farm)
        age = svc.age_days(conn, farm, t1) or 0.0
    return views.clean(
        twinview.scenario(
            svc.design(farm),
            svc.params(farm),
            stats,
            snap,
            raw.values,
            age,
            t1,
            body.hours,
            body.ventilation_pct,
            body.heater_pct,
        )
    )


__all__ = ["ForbiddenError", "router"]


# the maintenance findings and the report archive (their own modules)
from flocktwin.cloud.api import maintenance as _maintenance  # noqa: E402
from flocktwin.cloud.api import reports as _reports  # noqa: E402

router.include_router(_maintenance.router)
router.include_router(_reports.router)
