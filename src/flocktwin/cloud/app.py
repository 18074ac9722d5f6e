"""The HTTP application: the versioned API (``/api/v1``, OpenAPI at ``/docs`` and
``/openapi.json``) and the dashboard (server-rendered pages), over one ``CloudService``.

Errors are JSON ``{"detail": "…"}`` with the status they mean: 401 without a valid token
(with ``WWW-Authenticate: Bearer``), 403 for a role that may not, 404 for a farm that
does not exist or is another tenant's (the two are not told apart), 422 for a request
that cannot be done as asked. No request ends in a traceback: anything unexpected is
logged with its traceback and answered 500 with one line.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, RedirectResponse

from flocktwin.cloud.alerts import AlertNotFoundError
from flocktwin.cloud.api.deps import NotFoundError, SafeJSONResponse
from flocktwin.cloud.auth import AuthError, ForbiddenError
from flocktwin.cloud.farms import FarmError
from flocktwin.cloud.readings import ReadingsError
from flocktwin.cloud.twinview import ScenarioError

# the service is typed Any here: importing it would make a cycle (service -> app -> api -> …)

log = logging.getLogger(__name__)

API = "/api/v1"


def _wants_html(request: Request) -> bool:
    return not request.url.path.startswith(API) and request.url.path not in ("/openapi.json",)


def create_app(svc: Any) -> FastAPI:
    from flocktwin.cloud.aas.api import router as aas_router
    from flocktwin.cloud.api.routes import router
    from flocktwin.cloud.apidocs import router as apidocs
    from flocktwin.cloud.dashboard import router as dashboard

    app = FastAPI(
        title="flocktwin cloud",
        version="1",
        description="Farms, their current state and history, flocks, alerts, plans and scenarios.",
        default_response_class=SafeJSONResponse,
        docs_url=None,  # FastAPI's /docs and /redoc load from a CDN; apidocs serves /docs from the package
        redoc_url=None,
        telemetry={"tracing": False, "metrics": False, "logs": False, "operation_spans": False},
    )
    app.state.service = svc
    app.include_router(router, prefix=API)
    app.include_router(dashboard)
    app.include_router(apidocs)
    app.include_router(aas_router, prefix="/api/v3.0")

    @app.exception_handler(AuthError)
    async def _auth(request: Request, exc: AuthError) -> JSONResponse:
        if _wants_html(request):
            return RedirectResponse("/login", status_code=303)  # type: ignore[return-value]
        return SafeJSONResponse({"detail": str(exc)}, status_code=401, headers={"WWW-Authenticate": "Bearer"})

    @app.exception_handler(ForbiddenError)
    async def _forbidden(request: Request, exc: ForbiddenError) -> JSONResponse:
        return SafeJSONResponse({"detail": str(exc)}, status_code=403)

    @app.exception_handler(NotFoundError)
    async def _notfound(request: Request, exc: NotFoundError) -> JSONResponse:
        return SafeJSONResponse({"detail": str(exc)}, status_code=404)

    @app.exception_handler(AlertNotFoundError)
    async def _noalert(request: Request, exc: AlertNotFoundError) -> JSONResponse:
        return SafeJSONResponse({"detail": f"no alert {exc.args[0]}"}, status_code=404)

    for cls in (FarmError, ReadingsError, ScenarioError):

        @app.exception_handler(cls)
        async def _unprocessable(request: Request, exc: Exception) -> JSONResponse:
            return SafeJSONResponse({"detail": str(exc)}, status_code=422)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errs = exc.errors()
        parts = []
        for e in errs[:5]:
            loc = ".".join(str(p) for p in e.get("loc", ()) if p not in ("body", "query", "path", "form"))
            parts.append(f"{loc or 'request'}: {e.get('msg', 'invalid')}")
        brief = [
            {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))} for e in errs
        ]
        return SafeJSONResponse({"detail": "; ".join(parts), "errors": brief[:5]}, status_code=422)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("cloud: %s %s failed", request.method, request.url.path)
        return SafeJSONResponse({"detail": f"internal error: {type(exc).__name__}"}, status_code=500)

    return app
