"""The dashboard in a real headless Chromium (Debian's, through Playwright's
``executable_path``; under CI it must be there, .ci/run installs it; elsewhere the test
skips only when there is no chromium): log in, see the fleet, open a farm, read a chart
of a simulated day's data points with the twin's estimate and band, acknowledge an
alert. Screenshots go to the test's tmp dir and, when FLOCKTWIN_ARTIFACTS is set (or
under CI), to ``test-artifacts/`` (git-ignored).

The day (test_cloud_support.day_records) goes through the service's store as the
ingester writes it; its NH3 rise raises the alert the test acknowledges."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa

from flocktwin.cloud import db, farms, report
from flocktwin.cloud.api.reports import build_for_flock
from flocktwin.cloud.auth import Role, load_principal
from test_cloud_support import DAY0, backends, chromium, day_records, feed, make_service, store_url

PW = "dashboard-pw-1"
ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--disable-gpu", "--disable-dev-shm-usage"]  # fmt: skip


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    with store_url(backends()[-1], tmp_path_factory.mktemp("dash")) as url:
        svc = make_service(url)
        feed(svc, day_records("farm-a"))
        feed(svc, day_records("farm-b", hours=3, twin=False))
        svc.ensure_admin(PW)
        with svc.tx() as conn:
            svc.create_user(conn, "mgr-b", PW, Role.MANAGER, ["farm-b"])
            svc.flock_b = farms.create_flock(conn, "farm-b", DAY0 - 7 * 86400.0, 20000, "Ross 308", "flock b1")
        with svc.tx() as conn:  # an archived report for the reports page
            uid = conn.execute(sa.select(db.users.c.id).where(db.users.c.username == "admin")).scalar_one()
            admin = load_principal(conn, uid, "admin", Role.ADMIN)
            report.archive(conn, "farm-b", build_for_flock(svc, conn, admin, "farm-b", svc.flock_b), uid, DAY0)
        svc.start()
        yield svc
        svc.stop()


def _save(page, tmp_path: Path, name: str) -> None:
    page.screenshot(path=str(tmp_path / f"{name}.png"), full_page=True)
    if os.environ.get("CI") or os.environ.get("FLOCKTWIN_ARTIFACTS"):
        out = Path(__file__).resolve().parents[1] / "test-artifacts" / "dashboard"
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy(tmp_path / f"{name}.png", out / f"{name}.png")


def test_pages_need_a_session_and_hide_other_tenants(served):
    c = httpx.Client(base_url=served.url)
    r = c.get("/", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/login"
    assert c.post("/login", data={"username": "mgr-b", "password": "wrong-pw-123"}).status_code == 401
    assert c.post("/login", data={"username": "mgr-b", "password": PW}, follow_redirects=False).status_code == 303
    fleet = c.get("/").text
    assert "farm-b" in fleet and "farm-a" not in fleet
    assert c.get("/farms/farm-a").status_code == 404
    # a write with the session cookie alone (a cross-site form) is refused
    assert c.post("/api/v1/alerts/1/ack", json={}).status_code == 403
    # no asset from elsewhere: every src/href is on this server
    page = c.get("/farms/farm-b").text
    assert not re.search(r'(src|href)="(https?:)?//', page)
    # the flock page: growth against the Ross objective, links to the welfare report
    fl = c.get(f"/farms/farm-b/flocks/{served.flock_b}")
    assert fl.status_code == 200 and 'data-signal="Ross objective"' in fl.text
    assert "welfare-report?format=pdf" in fl.text
    # the reports page: farm-b's archived report with its downloads, as the session sees it
    rp = c.get("/reports").text
    assert 'class="report"' in rp and "flock b1" in rp and "farm-a" not in rp
    href = re.search(r'href="(/api/v1/reports/\d+\?format=pdf)"', rp).group(1)
    assert c.get(href).content.startswith(b"%PDF")


def test_log_in_see_fleet_open_farm_read_chart_acknowledge(served, tmp_path):
    exe = chromium()
    if exe is None:
        pytest.skip("no chromium on this machine (CI installs Debian's)")
    from playwright.sync_api import expect, sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, headless=True, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.set_default_timeout(15_000)
            page.goto(served.url + "/")
            expect(page).to_have_url(re.compile(r"/login$"))
            page.fill("#username", "admin")
            page.fill("#password", PW)
            page.click("#login")
            # the fleet: both farms, farm-a with its open alert
            expect(page.locator("#fleet tr.farm")).to_have_count(2)
            row = page.locator('tr.farm[data-farm="farm-a"]')
            expect(row).to_contain_text("1")  # open alerts
            expect(row.locator(".badge.link-up")).to_have_count(1)
            _save(page, tmp_path, "1-fleet")
            row.locator("td a").first.click()
            expect(page.locator("#farm-name")).to_have_text("farm-a")
            # the temperature chart: six sensors over the simulated day at 5 min, the twin hourly with its band
            chart = page.locator("#chart-t_air")
            expect(chart.locator("svg.chart")).to_be_visible()
            sensors = chart.locator("g.series:not(.estimate)")
            expect(sensors).to_have_count(6)
            pts = [int(sensors.nth(i).get_attribute("data-points")) for i in range(6)]
            assert all(280 <= n <= 289 for n in pts), pts  # 24 h / 5 min = 288 (+1 at the end), door-rebuilt
            est = chart.locator("g.series.estimate")
            assert int(est.get_attribute("data-points")) == 24  # one twin snapshot per hour
            expect(est.locator("circle")).to_have_count(24)
            expect(chart.locator("polygon.band")).to_have_count(1)
            # NH3: the day's rise above the 20-ppm limit line is on the chart
            nh3 = page.locator("#chart-nh3")
            expect(nh3.locator('g.limit[data-limit="limit"]')).to_have_count(1)
            expect(page.locator("#sensors")).to_contain_text("good")
            _save(page, tmp_path, "2-farm")
            # the alerts page: acknowledge the NH3 alert
            page.click("#nav-alerts")
            alert = page.locator("tr.alert.open", has_text="NH3 above the welfare limit")
            expect(alert).to_have_count(1)
            _save(page, tmp_path, "3-alerts")
            alert.locator("button.ack").click()
            done = page.locator("tr.alert.acknowledged", has_text="NH3 above the welfare limit")
            expect(done).to_have_count(1)
            expect(done.locator(".status")).to_contain_text("acknowledged by admin")
            _save(page, tmp_path, "4-acknowledged")
            # the reports page: the archived report of flock b1, its PDF as stored
            page.click("#nav-reports")
            row = page.locator("tr.report", has_text="flock b1")
            expect(row).to_have_count(1)
            pdf = page.request.get(served.url + row.locator("a.pdf").get_attribute("href"))
            assert pdf.ok and pdf.body().startswith(b"%PDF")
            _save(page, tmp_path, "5-reports")
        finally:
            browser.close()
    with served.engine.connect() as conn:
        import sqlalchemy as sa

        from flocktwin.cloud import db

        acts = conn.execute(sa.select(db.audit.c.action, db.audit.c.username)).all()
    assert ("alert.acknowledge", "admin") in [tuple(a) for a in acts]
    shots = ("1-fleet", "2-farm", "3-alerts", "4-acknowledged", "5-reports")
    assert all((tmp_path / f"{n}.png").stat().st_size > 10_000 for n in shots)
