"""Request plumbing of the API: the service, the authenticated user, the farm check,
errors as JSON, and a JSON response that never carries NaN."""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request
from fastapi.responses import JSONResponse
from fastapi.security import OAuth2PasswordBearer

from flocktwin.cloud import farms
from flocktwin.cloud.auth import AuthError, ForbiddenError, Principal, principal_for
from flocktwin.cloud.views import clean

# the service is typed Any here: importing it would make a cycle (service -> app -> api -> …)

COOKIE = "flocktwin_session"
SAFE_METHODS = ("GET", "HEAD", "OPTIONS")
oauth2 = OAuth2PasswordBearer(tokenUrl="/api/v1/token", auto_error=False)


class SafeJSONResponse(JSONResponse):
    """JSON with non-finite floats as null (``json.dumps`` refuses NaN otherwise: a 500)."""

    def render(self, content: Any) -> bytes:
        return json.dumps(clean(content), ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode()


class NotFoundError(Exception):
    """404 with this message."""


def service(request: Request) -> Any:  # a CloudService
    return request.app.state.service


Service = Annotated[Any, Depends(service)]  # a CloudService


def remote(request: Request) -> str:
    return request.client.host if request.client else ""


def current_user(request: Request, token: Annotated[str | None, Depends(oauth2)]) -> Principal:
    return user_of(request, token)


def user_of(request: Request, token: str | None) -> Principal:
    """The user of a bearer token (``Authorization: Bearer …``) or, for the dashboard, of
    its session cookie; a write authenticated by the cookie alone must carry the
    ``HX-Request`` or ``X-Flocktwin-CSRF`` header (a cross-site form cannot set one)."""
    svc = service(request)
    via_cookie = False
    if not token:
        token = request.cookies.get(COOKIE)
        via_cookie = True
    if not token:
        raise AuthError("not authenticated: send 'Authorization: Bearer <token>' (get one at POST /api/v1/token)")
    if via_cookie and request.method not in SAFE_METHODS:
        if not (request.headers.get("hx-request") or request.headers.get("x-flocktwin-csrf")):
            raise ForbiddenError("a write with the session cookie needs the HX-Request or X-Flocktwin-CSRF header")
    with svc.engine.connect() as conn:
        return principal_for(conn, token, svc.clock.now())


User = Annotated[Principal, Depends(current_user)]


def visible_farm(svc: Any, who: Principal, farm: str) -> None:
    """404 for a farm that does not exist and for another tenant's farm alike (no
    existence is revealed)."""
    if not who.can_see(farm):
        raise NotFoundError(f"no farm {farm!r}")
    with svc.engine.connect() as conn:
        if not farms.farm_exists(conn, farm):
            raise NotFoundError(f"no farm {farm!r}")


def http_error(status: int, detail: str) -> HTTPException:
    return HTTPException(status_code=status, detail=detail)
