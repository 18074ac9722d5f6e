"""The dashboard: server-rendered pages (Jinja2 templates shipped in the package, charts
as inline SVG drawn on the server, one small script and one style sheet from the
package; nothing from a CDN).

Pages: ``/login``, ``/`` (the fleet: every farm's status, welfare, open alerts, link and
last contact), ``/farms/{farm}`` (current sensors with quality, actuators, setpoints,
the twin's estimate, and charts of T, RH, CO2 and NH3 per sensor with the twin's
estimate and its band), ``/farms/{farm}/flocks/{id}`` (growth against Ross, mortality,
FCR, welfare hours, energy), ``/alerts`` (with acknowledgement), ``/reports`` (the
archived welfare reports with their HTML and PDF). The session is the API's
bearer token in an HttpOnly, SameSite=Strict cookie; a write from a page goes to the API
with the ``X-Flocktwin-CSRF`` header, which a cross-site form cannot send.
"""

from __future__ import annotations

from importlib import resources
from typing import Annotated, Any

from fastapi import APIRouter, Form, Path, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from flocktwin.cloud import alerts, farms, readings, twinview, views
from flocktwin.cloud.api.deps import COOKIE, NotFoundError, Service, remote, user_of, visible_farm
from flocktwin.cloud.auth import AuthError, Principal
from flocktwin.cloud.svgchart import Band, Chart, Line, line_chart
from flocktwin.cloud.templating import env as _env
from flocktwin.cloud.twin_sync import TWIN_STREAM

router = APIRouter(include_in_schema=False)
STATIC = {"style.css": "text/css; charset=utf-8", "app.js": "text/javascript; charset=utf-8"}
CHARTS = (
    ("t_air", "temp_", "Air temperature", "°C"),
    ("rh", "rh_", "Relative humidity", "%"),
    ("co2", "co2_", "CO2", "ppm"),
    ("nh3", "nh3_", "NH3", "ppm"),
)


def render(request: Request, name: str, code: int = 200, **ctx: Any) -> HTMLResponse:
    html = _env.get_template(name).render(request=request, **ctx)
    return HTMLResponse(html, status_code=code, headers={"Cache-Control": "no-store"})


def page_user(request: Request) -> Principal:
    return user_of(request, request.cookies.get(COOKIE))


@router.get("/static/{name}")
def static(name: str) -> Response:
    if name not in STATIC:
        raise NotFoundError(f"no static file {name!r}")
    body = resources.files("flocktwin.cloud").joinpath("static", name).read_bytes()
    return Response(body, media_type=STATIC[name], headers={"Cache-Control": "max-age=3600"})


@router.get("/login", response_class=HTMLResponse)
def login_page(request: Request) -> HTMLResponse:
    return render(request, "login.html", error=None, user=None)


@router.post("/login")
def login_submit(
    svc: Service, request: Request, username: Annotated[str, Form()], password: Annotated[str, Form()]
) -> Response:
    from flocktwin.cloud.api.routes import login

    try:
        tok, exp = login(svc, username, password, remote(request))
    except AuthError as exc:
        return render(request, "login.html", code=401, error=str(exc), user=None)
    resp = RedirectResponse("/", status_code=303)
    resp.set_cookie(
        COOKIE, tok, max_age=int(exp - svc.clock.now()), httponly=True, samesite="strict",
        secure=svc.settings.cookie_secure, path="/",
    )  # fmt: skip
    return resp


@router.post("/logout")
def logout(svc: Service, request: Request) -> Response:
    from flocktwin.cloud.auth import revoke_token

    tok = request.cookies.get(COOKIE)
    if tok:
        with svc.tx() as conn:
            revoke_token(conn, tok)
    resp = RedirectResponse("/login", status_code=303)
    resp.delete_cookie(COOKIE, path="/")
    return resp


@router.get("/", response_class=HTMLResponse)
def fleet(svc: Service, request: Request) -> HTMLResponse:
    who = page_user(request)
    with svc.engine.connect() as conn:
        rows = views.fleet(svc, conn, who)
    return render(request, "fleet.html", user=who, farms=rows, now=svc.clock.now())


def farm_charts(
    svc: Any, conn: Any, farm: str, hours: float = 24.0, resolution_s: float = 300.0
) -> list[dict[str, Any]]:
    """The farm page's charts: per quantity, each sensor's history over the last ``hours``
    and the twin's estimate with its band (when the edge sends its twin)."""
    t1 = readings.last_record_t(conn, farm)
    if t1 is None:
        return [
            {"key": k, "svg": line_chart(Chart(title, unit)), "n": 0, "bound": 0.0, "unit": unit, "band_source": None}
            for k, _, title, unit in CHARTS
        ]
    t0 = t1 - hours * 3600.0
    names = readings.signal_names(conn, farm)
    est = twinview.estimate(
        readings.bodies(conn, farm, stream=TWIN_STREAM, t0=t0, t1=t1),
        readings.bodies(conn, farm, stream="stats", t0=t0, t1=t1),
        svc.params(farm),
    )
    w = svc.design(farm).welfare
    limits = {"rh": [("limit", w.rh_max_pct)], "co2": [("limit", w.co2_max_ppm)], "nh3": [("limit", w.nh3_max_ppm)]}
    out = []
    for key, prefix, title, unit in CHARTS:
        sig = [n for n in names if n.startswith(prefix) and n != "rh_out"]
        series = readings.history(conn, farm, sig, t0, t1, resolution_s) if sig else []
        chart = Chart(title, unit, [Line(s.signal, s.t, s.v) for s in series], limits=limits.get(key, []))
        e = est["series"].get(key) if est["t"] else None
        if e is not None:
            chart.band = Band("twin", est["t"], e["v"], e["lo"], e["hi"])
        n = sum(sum(v is not None for v in s.v) for s in series)
        bound = max((s.error_bound for s in series), default=0.0)
        out.append(
            {
                "key": key,
                "svg": line_chart(chart),
                "n": n,
                "bound": bound,
                "unit": unit,
                "band_source": None if e is None else e["band_source"],
            }
        )
    return out


@router.get("/farms/{farm}", response_class=HTMLResponse)
def farm_page(svc: Service, request: Request, farm: str) -> HTMLResponse:
    who = page_user(request)
    try:
        visible_farm(svc, who, farm)
    except NotFoundError:
        return render(request, "notfound.html", code=404, user=who, what=f"farm {farm!r}")
    with svc.engine.connect() as conn:
        st = views.farm_state(svc, conn, farm, who)
        charts = farm_charts(svc, conn, farm)
        fl = farms.flocks(conn, farm)
        open_alerts = alerts.list_alerts(conn, who, farm, "open", 20)
    return render(request, "farm.html", user=who, s=st, charts=charts, flocks=fl, alerts=open_alerts)


@router.get("/farms/{farm}/flocks/{flock_id}", response_class=HTMLResponse)
def flock_page(
    svc: Service, request: Request, farm: str, flock_id: Annotated[int, Path(ge=1, le=2_147_483_647)]
) -> HTMLResponse:
    who = page_user(request)
    try:
        visible_farm(svc, who, farm)
    except NotFoundError:
        return render(request, "notfound.html", code=404, user=who, what=f"farm {farm!r}")
    with svc.engine.connect() as conn:
        fl = farms.get_flock(conn, farm, flock_id)
        if fl is None:
            return render(request, "notfound.html", code=404, user=who, what=f"flock {flock_id}")
        v = views.flock_view(svc, conn, farm, fl, who)
    g = v["growth"]
    ross = v["ross_objective"]
    growth = Chart(
        "Body weight against the Ross 308 objective",
        "kg",
        [
            Line("Ross objective", [86400.0 * r["day"] for r in ross], [r["ross_kg"] for r in ross]),
            Line("sample weight", [86400.0 * r["day"] for r in g], [r["weight_kg"] for r in g]),
        ],
    )
    return render(request, "flock.html", user=who, farm=farm, v=v, growth_svg=line_chart(growth))


@router.get("/alerts", response_class=HTMLResponse)
def alerts_page(svc: Service, request: Request, status: str | None = None) -> HTMLResponse:
    who = page_user(request)
    if status not in (None, "open", "acknowledged"):
        status = None
    with svc.engine.connect() as conn:
        rows = alerts.list_alerts(conn, who, None, status, 500)
    return render(request, "alerts.html", user=who, alerts=rows, status=status)


@router.get("/reports", response_class=HTMLResponse)
def reports_page(svc: Service, request: Request) -> HTMLResponse:
    """The report archive (``cloud/report.py``): every stored welfare report of the user's
    farms with its HTML and PDF, and each flock's report made now from the stored data."""
    from flocktwin.cloud import report

    who = page_user(request)
    with svc.engine.connect() as conn:
        visible = [f["id"] for f in farms.list_farms(conn, None if who.all_farms else who.farms)]
        rows = report.archived(conn, visible, 500)
        flocks = [dict(fl, farm_id=f) for f in visible for fl in farms.flocks(conn, f)]
    return render(request, "reports.html", user=who, reports=rows, flocks=flocks)
