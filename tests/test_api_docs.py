"""The API documentation (Swagger UI at /docs) is served from the package: the page names
no other host, its script and stylesheet come from the app byte for byte as vendored, the
CDN-backed /redoc is off; in a real headless Chromium the page renders every operation of
/openapi.json while every request it makes goes to the app (skips only without chromium;
CI installs Debian's)."""

from __future__ import annotations

import fnmatch
import re
import tomllib
from html.parser import HTMLParser
from importlib import resources
from pathlib import Path

import pytest
from starlette.testclient import TestClient

from flocktwin.cloud.apidocs import ASSETS
from flocktwin.cloud.app import create_app
from test_cloud_support import chromium, make_service

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ("swagger-ui-bundle.js", "swagger-ui.css", "LICENSE", "NOTICE", "swagger-ui-bundle.js.LICENSE.txt")
ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--disable-gpu", "--disable-dev-shm-usage"]  # fmt: skip


class _Refs(HTMLParser):
    """Every URL an element of the page loads or links (src, href)."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.urls += [v for k, v in attrs if k in ("src", "href") and v is not None]


def _vendored(name: str) -> bytes:
    return resources.files("flocktwin.cloud").joinpath("static", "swagger", name).read_bytes()


@pytest.fixture(scope="module")
def client():
    with TestClient(create_app(None)) as c:  # the docs need no service
        yield c


def test_docs_page_names_no_other_host(client):
    r = client.get("/docs")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    refs = _Refs()
    refs.feed(r.text)
    assert len(refs.urls) >= 3, refs.urls  # the stylesheet, the icon, the script
    for url in refs.urls:
        assert (url.startswith("/") and not url.startswith("//")) or url.startswith("data:"), url
    # nothing in the page, its inline script included, is an absolute URL
    assert "://" not in r.text, re.findall(r"\S*://\S*", r.text)
    assert "url: '/openapi.json'" in r.text or 'url: "/openapi.json"' in r.text
    assert client.get("/redoc").status_code == 404  # FastAPI's ReDoc page loads from a CDN: off


def test_the_assets_are_served_as_vendored(client):
    refs = _Refs()
    refs.feed(client.get("/docs").text)
    served = {}
    for url in refs.urls:
        if url.startswith("data:"):
            continue
        r = client.get(url)
        assert r.status_code == 200, url
        served[url.split("?")[0].rsplit("/", 1)[-1]] = r
    assert set(served) == set(ASSETS)
    for name, r in served.items():
        assert r.content == _vendored(name) and r.headers["content-type"] == ASSETS[name]
    # the page's inline script calls SwaggerUIBundle, the global the vendored bundle defines
    assert b".SwaggerUIBundle=" in served["swagger-ui-bundle.js"].content
    assert client.get("/docs/static/LICENSE").status_code == 404  # only the two assets are served
    assert client.get("/docs/static/..%2Fapp.js").status_code == 404
    assert client.get("/docs/oauth2-redirect").status_code == 200
    assert "://" not in client.get("/docs/oauth2-redirect").text


def test_the_vendored_files_and_their_licence_are_package_data():
    """The wheel carries them: each shipped file matches the package-data globs."""
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["flocktwin.cloud"]
    for name in SHIPPED:
        assert _vendored(name), name
        assert any(fnmatch.fnmatch(f"static/swagger/{name}", g) and "/" not in g.rsplit("static/swagger/", 1)[-1]
                   for g in data if g.startswith("static/swagger/")), (name, data)  # fmt: skip
    assert b"Apache License" in _vendored("LICENSE") and b"swagger-ui" in _vendored("NOTICE")


def test_docs_render_in_chromium_with_no_request_off_the_app(tmp_path):
    exe = chromium()
    if exe is None:
        pytest.skip("no chromium on this machine (CI installs Debian's)")
    from playwright.sync_api import expect, sync_playwright

    svc = make_service(str(tmp_path / "cloud.db"))
    svc.start()
    try:
        n_ops = sum(
            1
            for methods in TestClient(create_app(None)).get("/openapi.json").json()["paths"].values()
            for m in methods
            if m in ("get", "put", "post", "delete", "patch", "head", "options")
        )
        seen: list[str] = []
        off: list[str] = []
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=exe, headless=True, args=ARGS)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 900})
                page.set_default_timeout(20_000)

                def route(r):  # every request the page makes: the app's, or refused and noted
                    seen.append(r.request.url)
                    if r.request.url.startswith(svc.url + "/") or r.request.url.startswith("data:"):
                        r.continue_()
                    else:
                        off.append(r.request.url)
                        r.abort()

                page.route("**/*", route)
                page.goto(svc.url + "/docs")
                expect(page.locator(".swagger-ui .info .title")).to_contain_text("flocktwin cloud")
                expect(page.locator(".opblock")).to_have_count(n_ops)
                page.screenshot(path=str(tmp_path / "docs.png"), full_page=False)
            finally:
                browser.close()
        assert not off, off
        assert any(u.endswith("/openapi.json") for u in seen) and any("swagger-ui-bundle.js" in u for u in seen)
    finally:
        svc.stop()
