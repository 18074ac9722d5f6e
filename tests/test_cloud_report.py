"""The per-flock welfare report (EU 2007/43/EC) from the stored data alone: a simulated
day at 21 days of age (its NH3 hour above 20 ppm), the flock's daily sheet and an
acknowledged alert; JSON, HTML and a PDF drawn by matplotlib that is the same bytes
every time it is made from the same data."""

from __future__ import annotations

import hashlib

import httpx
import pytest

from flocktwin.cloud import farms
from flocktwin.cloud.auth import Role
from test_cloud_support import DAY0, day_records, feed, make_service

PW = "report-pw-12"


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    svc = make_service(str(tmp_path_factory.mktemp("rep") / "c.db"))
    feed(svc, day_records("farm-a"))
    svc.ensure_admin(PW)
    with svc.tx() as conn:
        svc.create_user(conn, "vet-a", PW, Role.VETERINARIAN, ["farm-a"])
        svc.create_user(conn, "mgr-b", PW, Role.MANAGER, [])
        fid = farms.create_flock(conn, "farm-a", DAY0 - 21 * 86400.0, 25000, "Ross 308", "flock 7")
        farms.put_day(conn, fid, 21, {"mortality": 9, "culls": 3, "feed_kg": 2600.0, "weight_kg": 0.95}, None, DAY0)
    svc.start()
    c = httpx.Client(base_url=svc.url, timeout=30)
    tok = {u: c.post("/api/v1/token", data={"username": u, "password": PW}).json()["access_token"]
           for u in ("admin", "vet-a", "mgr-b")}  # fmt: skip
    yield svc, c, tok, fid
    c.close()
    svc.stop()


def _get(served, user, path, **kw):
    _, c, tok, _ = served
    return c.get(path, headers={"Authorization": f"Bearer {tok[user]}"}, **kw)


def test_report_content(served):
    _, c, tok, fid = served
    al = _get(served, "admin", "/api/v1/alerts", params={"farm": "farm-a"}).json()
    nh3 = next(a for a in al if a["code"] == "NH3_ABOVE")
    c.post(f"/api/v1/alerts/{nh3['id']}/ack", json={"note": "litter turned"},
           headers={"Authorization": f"Bearer {tok['admin']}"})  # fmt: skip
    r = _get(served, "vet-a", f"/api/v1/farms/farm-a/flocks/{fid}/welfare-report").json()  # welfare data: the vet may
    (day,) = r["days"]
    assert day["day"] == 21 and day["hours"] == 24
    # the NH3 rise 14:00-15:00 is one hour whose mean is above 20 ppm; nothing else over a limit
    assert r["hours_over"] == {"nh3": 1, "co2": 0, "rh": 0, "heat": 0, "rh48": 0}
    assert day["nh3_max"] == pytest.approx(26.3)  # the upper sensor's 26 + 0.3 ppm offset
    # density: (25,000 - 12) birds x 0.95 kg sample weight / the blueprint's 1,800 m²
    assert day["density_kg_m2"] == pytest.approx(24988 * 0.95 / 1800.0) and day["weight_source"] == "sample"
    assert r["density_note"] == "within 33 kg/m²"
    assert day["cum_mortality_pct"] == pytest.approx(100 * 12 / 25000)
    handled = next(a for a in r["alerts"] if a["id"] == nh3["id"])
    assert handled["acked_by_name"] == "admin" and handled["ack_note"] == "litter turned"
    assert {"NH3_ABOVE", "NH3_HIGH"} <= {a["code"] for a in r["alerts"]}


def test_report_html_and_reproducible_pdf(served):
    _, _, _, fid = served
    path = f"/api/v1/farms/farm-a/flocks/{fid}/welfare-report"
    a = _get(served, "admin", path, params={"format": "pdf"})
    b = _get(served, "admin", path, params={"format": "pdf"})
    assert a.status_code == 200 and a.headers["content-type"] == "application/pdf"
    assert a.content.startswith(b"%PDF") and a.content == b.content  # the same data, the same bytes
    html = _get(served, "admin", path, params={"format": "html"}).text
    assert "2007/43/EC" in html and "litter turned" in html
    assert hashlib.sha256(a.content).hexdigest() in html
    assert _get(served, "mgr-b", path).status_code == 404  # another tenant's flock
    assert _get(served, "admin", path, params={"format": "docx"}).status_code == 422


def test_archived_report_is_listed_and_downloaded_as_made(served):
    _, c, tok, fid = served
    hdr = {"Authorization": f"Bearer {tok['admin']}"}
    vet = {"Authorization": f"Bearer {tok['vet-a']}"}
    assert c.post(f"/api/v1/farms/farm-a/flocks/{fid}/reports", headers=vet).status_code == 403  # read-only role
    made = c.post(f"/api/v1/farms/farm-a/flocks/{fid}/reports", headers=hdr)
    assert made.status_code == 201
    rid = made.json()["id"]
    listed = _get(served, "vet-a", "/api/v1/reports").json()  # the vet reads the archive of their farm
    row = next(r for r in listed if r["id"] == rid)
    assert row["flock_id"] == fid and row["days"] == 1 and row["hours"] == 24 and row["created_by"] == "admin"
    pdf = _get(served, "vet-a", f"/api/v1/reports/{rid}", params={"format": "pdf"})
    assert pdf.content.startswith(b"%PDF") and hashlib.sha256(pdf.content).hexdigest() == row["sha256"]
    # the archived PDF equals the one made on request from the same stored data
    live = _get(served, "admin", f"/api/v1/farms/farm-a/flocks/{fid}/welfare-report", params={"format": "pdf"})
    assert live.content == pdf.content
    html = _get(served, "admin", f"/api/v1/reports/{rid}", params={"format": "html"}).text
    assert "2007/43/EC" in html and row["sha256"] in html
    assert _get(served, "mgr-b", f"/api/v1/reports/{rid}").status_code == 404  # another tenant's report
    assert _get(served, "mgr-b", "/api/v1/reports").json() == []
    audit = _get(served, "admin", "/api/v1/audit").json()
    assert any(a["action"] == "report.archive" and a["target"] == f"report/{rid}" for a in audit)
