"""The API's interactive documentation (Swagger UI at ``/docs``) served from the package.

FastAPI's own ``/docs`` and ``/redoc`` load their scripts and styles from a CDN, which a
farm office or an isolated network cannot reach (and which would run third-party code
fetched at run time). The app turns both off; this router serves Swagger UI's page with
the files vendored under ``static/swagger/`` from npm's ``swagger-ui-dist`` (its
Apache-2.0 ``LICENSE``, ``NOTICE`` and the bundle's third-party licences beside them). To
update: ``npm pack swagger-ui-dist@5``, then copy ``swagger-ui-bundle.js``,
``swagger-ui.css``, ``swagger-ui-bundle.js.LICENSE.txt``, ``LICENSE`` and ``NOTICE`` from
the tarball's ``package/`` and set :data:`SWAGGER_UI_VERSION`.
"""

from __future__ import annotations

from functools import cache
from importlib import resources

from fastapi import APIRouter, HTTPException, Request
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse, Response

SWAGGER_UI_VERSION = "5.36.0"  # swagger-ui-dist, as vendored
ASSETS = {
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
}
PREFIX = "/docs/static"

router = APIRouter(include_in_schema=False)


@cache
def asset(name: str) -> bytes:
    """The vendored file's bytes (package data; read once per process)."""
    return resources.files("flocktwin.cloud").joinpath("static", "swagger", name).read_bytes()


@router.get("/docs", response_class=HTMLResponse)
def docs(request: Request) -> HTMLResponse:
    return get_swagger_ui_html(
        openapi_url=request.app.openapi_url,
        title=f"{request.app.title} - API",
        swagger_js_url=f"{PREFIX}/swagger-ui-bundle.js?v={SWAGGER_UI_VERSION}",
        swagger_css_url=f"{PREFIX}/swagger-ui.css?v={SWAGGER_UI_VERSION}",
        swagger_favicon_url="data:,",  # FastAPI's default is an image on its own site
        oauth2_redirect_url="/docs/oauth2-redirect",
        # no validator badge: Swagger UI would send the schema's URL to validator.swagger.io
        swagger_ui_parameters={"validatorUrl": None, "persistAuthorization": False},
    )


@router.get("/docs/oauth2-redirect", response_class=HTMLResponse)
def oauth2_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


@router.get(PREFIX + "/{name}")
def static(name: str) -> Response:
    if name not in ASSETS:
        raise HTTPException(404, f"no file {name!r}")
    return Response(asset(name), media_type=ASSETS[name], headers={"Cache-Control": "public, max-age=86400"})
