"""The cloud API (/api/v1) over a simulated day of edge records, on SQLite and, under CI,
on the real PostgreSQL (must not skip there): tokens (OAuth2 password flow, expiry),
roles and tenants, current state with quality, history at chosen resolutions against
the known 1-Hz traces with the returned error bound, the twin estimate and its band,
alerts exactly once and their audited acknowledgement, flocks and KPIs, clear errors."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
import sqlalchemy as sa

from flocktwin.cloud import db
from flocktwin.cloud.auth import Role
from test_cloud_support import DAY0, NAMES, backends, day_records, feed, make_service, store_url, traces

pytestmark = pytest.mark.services
PW = "correct-horse-1"


@pytest.fixture(scope="module", params=backends())
def env(request, tmp_path_factory):
    with store_url(request.param, tmp_path_factory.mktemp("api")) as url:
        svc = make_service(url, token_ttl_s=3600.0)
        assert feed(svc, day_records("farm-a")) == len(day_records("farm-a"))
        assert feed(svc, day_records("farm-b", hours=3, twin=False)) > 0
        svc.ensure_admin(PW)
        with svc.tx() as conn:
            svc.create_user(conn, "integ", PW, Role.INTEGRATOR)
            svc.create_user(conn, "mgr-a", PW, Role.MANAGER, ["farm-a"])
            svc.create_user(conn, "mgr-b", PW, Role.MANAGER, ["farm-b"])
            svc.create_user(conn, "vet-a", PW, Role.VETERINARIAN, ["farm-a"])
        svc.start()
        client = httpx.Client(base_url=svc.url, timeout=30)
        tokens = {
            u: client.post("/api/v1/token", data={"username": u, "password": PW}).json()["access_token"]
            for u in ("admin", "integ", "mgr-a", "mgr-b", "vet-a")
        }
        yield svc, client, tokens, request.param
        client.close()
        svc.stop()


def get(env, user, path, **kw):
    _, c, tok, _ = env
    return c.get(path, headers={"Authorization": f"Bearer {tok[user]}"}, **kw)


def post(env, user, path, **kw):
    _, c, tok, _ = env
    return c.post(path, headers={"Authorization": f"Bearer {tok[user]}"}, **kw)


def test_token_flow_and_401(env):
    svc, c, _, _ = env
    r = c.get("/api/v1/farms")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert c.get("/api/v1/farms", headers={"Authorization": "Bearer nonsense"}).status_code == 401
    bad = c.post("/api/v1/token", data={"username": "admin", "password": "wrong-password"})
    assert bad.status_code == 401 and "wrong username or password" in bad.json()["detail"]
    ok = c.post("/api/v1/token", data={"username": "admin", "password": PW})
    body = ok.json()
    assert ok.status_code == 200 and body["token_type"] == "bearer" and body["access_token"]
    assert body["expires_in"] == pytest.approx(3600.0, abs=1.0)  # token_ttl_s of the fixture
    # a missing form field is a 422 naming it, not a traceback
    r = c.post("/api/v1/token", data={"username": "admin"})
    assert r.status_code == 422 and "password" in r.json()["detail"]
    # passwords are stored as argon2id hashes, never in clear
    with svc.engine.connect() as conn:
        hashes = conn.execute(sa.select(db.users.c.password_hash)).scalars().all()
    assert hashes and all(h.startswith("$argon2id$") and PW not in h for h in hashes)


def test_token_expires(env):
    svc, c, _, _ = env
    tok = c.post("/api/v1/token", data={"username": "integ", "password": PW}).json()["access_token"]
    h = {"Authorization": f"Bearer {tok}"}
    assert c.get("/api/v1/me", headers=h).status_code == 200
    svc.clock._t += 3601.0  # past the fixture's one-hour lifetime (a SimClock: the service's clock)
    try:
        r = c.get("/api/v1/me", headers=h)
        assert r.status_code == 401 and "expired" in r.json()["detail"]
    finally:
        svc.clock._t -= 3601.0


def test_tenants_and_roles(env):
    assert [f["id"] for f in get(env, "admin", "/api/v1/farms").json()] == ["farm-a", "farm-b"]
    assert [f["id"] for f in get(env, "integ", "/api/v1/farms").json()] == ["farm-a", "farm-b"]
    assert [f["id"] for f in get(env, "mgr-a", "/api/v1/farms").json()] == ["farm-a"]
    # another tenant's farm: 404 exactly like a farm that does not exist, never data
    for path in ("", "/state", "/history", "/twin", "/flocks"):
        r = get(env, "mgr-b", f"/api/v1/farms/farm-a{path}")
        assert r.status_code == 404 and r.json() == {"detail": "no farm 'farm-a'"}
    assert get(env, "mgr-b", "/api/v1/farms/no-such/state").json() == {"detail": "no farm 'no-such'"}
    assert get(env, "mgr-b", "/api/v1/alerts", params={"farm": "farm-a"}).status_code == 404
    assert get(env, "mgr-b", "/api/v1/alerts").json() == []  # farm-b's edge raised nothing
    # only an admin manages users and reads the audit log; only an integrator registers farms
    assert get(env, "integ", "/api/v1/users").status_code == 403
    assert post(env, "mgr-a", "/api/v1/farms", json={"id": "farm-x"}).status_code == 403
    # the veterinarian reads welfare data only
    assert get(env, "vet-a", "/api/v1/farms/farm-a/state").status_code == 200
    assert "plan" not in get(env, "vet-a", "/api/v1/farms/farm-a/state").json()
    assert get(env, "vet-a", "/api/v1/farms/farm-a/plans").status_code == 403
    r = post(env, "vet-a", "/api/v1/farms/farm-a/flocks", json={"placed_at": DAY0, "birds_placed": 100})
    assert r.status_code == 403 and "read-only" in r.json()["detail"]


def test_current_state(env):
    s = get(env, "mgr-a", "/api/v1/farms/farm-a/state").json()
    assert s["t"] == DAY0 + 24 * 3600.0 and s["link"] == "up"
    sensors = {x["name"]: x for x in s["sensors"]}
    assert set(sensors) == {n for n in NAMES if not n.startswith("pos_")}
    # the last minute's mean of temp_1 = 21.5 + 1.5 sin(2 pi h/24) near h = 24 (the snapshot)
    _, v = traces(24)
    assert sensors["temp_1"]["value"] == pytest.approx(v[-60:, 0].mean(), abs=1e-9)
    assert all(x["quality"] == "good" for x in s["sensors"])  # full hours, in range, link up
    tw = s["twin"]["outputs"]
    assert tw["t_air"]["value"] == pytest.approx(v[-60:, :6].mean() + 0.2, abs=1e-6)  # the state's t_air_c
    # band: no EKF SD in these snapshots, so the RMS of twin minus sensor-hour means (0.2 K by construction,
    # +- the hour-mean vs last-minute-mean difference of a 1.5 K diurnal sine: < 0.15 K)
    assert tw["t_air"]["band_source"] == "empirical-rms-vs-sensors"
    half = tw["t_air"]["hi"] - tw["t_air"]["value"]
    assert 0.05 < half < 0.35
    assert {a["name"] for a in s["actuators"]} == {"fan_sidewall", "fan_tunnel", "inlet", "heater", "pad"}


def test_history_resolutions_and_error_bound(env):
    t, v = traces(24)
    j = NAMES.index("temp_1")
    truth = dict(zip(DAY0 + t, v[:, j], strict=True))
    # the archived swinging-door points themselves
    r = get(env, "mgr-a", "/api/v1/farms/farm-a/history", params={"signals": "temp_1", "resolution_s": 0}).json()
    s0 = r["series"][0]
    assert s0["source"] == "history" and s0["error_bound"] == pytest.approx(0.1)  # half the 0.2 K accuracy
    assert 20 < len(s0["t"]) < 5000  # compressed: far fewer than 86,400 samples
    # 1-min grid rebuilt from the door: within the returned bound of the true 1-Hz trace
    window = {"signals": "temp_1", "resolution_s": 60, "start": DAY0 + 600, "end": DAY0 + 86000}
    r = get(env, "mgr-a", "/api/v1/farms/farm-a/history", params=window).json()
    s1 = r["series"][0]
    pairs = [(tt, vv) for tt, vv in zip(s1["t"], s1["v"], strict=True) if vv is not None and tt in truth]
    assert len(pairs) > 0.95 * len(s1["t"])
    err = max(abs(vv - truth[tt]) for tt, vv in pairs)
    assert err <= s1["error_bound"] + 1e-9  # the swinging door's strict bound (docs/edge-cloud.md)
    # hourly: exact aggregates of the 1-Hz samples (bound 0), min and max as the band
    r = get(env, "mgr-a", "/api/v1/farms/farm-a/history", params={"signals": "temp_1", "resolution_s": 3600}).json()
    sh = r["series"][0]
    assert sh["source"] == "stats" and sh["error_bound"] == 0.0 and len(sh["t"]) == 24
    for k, (tt, m) in enumerate(zip(sh["t"], sh["v"], strict=True)):
        assert tt == DAY0 + 3600.0 * (k + 1)
        assert m == pytest.approx(v[k * 3600 : (k + 1) * 3600, j].mean(), abs=1e-9)
        assert sh["lo"][k] <= m <= sh["hi"][k]
    # 6-hourly from the hourly statistics: sample-weighted means of whole hours
    r = get(env, "mgr-a", "/api/v1/farms/farm-a/history", params={"signals": "nh3_1", "resolution_s": 21600}).json()
    s6 = r["series"][0]
    assert len(s6["t"]) == 4
    jn = NAMES.index("nh3_1")
    assert s6["v"][2] == pytest.approx(v[12 * 3600 : 18 * 3600, jn].mean(), abs=1e-9)
    assert s6["hi"][2] == pytest.approx(26.0)  # the injected NH3 rise, kept by the max


def test_history_bad_input_is_a_clear_422(env):
    cases = [
        ({"signals": "temp_1,nope"}, "unknown signals ['nope']"),
        ({"resolution_s": -1}, "resolution_s"),
        ({"resolution_s": 1, "hours": 48}, "at most 20000"),
        ({"start": DAY0 + 10, "end": DAY0}, "end > start"),
        ({"hours": 0}, "hours"),
        ({"start": "yesterday"}, "start"),
        ({"start": "inf"}, "end > start"),
        ({"resolution_s": "nan"}, "resolution_s"),
    ]
    for params, says in cases:
        r = get(env, "mgr-a", "/api/v1/farms/farm-a/history", params=params)
        assert r.status_code == 422 and says in r.json()["detail"], (params, r.text)


def test_twin_series(env):
    r = get(env, "vet-a", "/api/v1/farms/farm-a/twin").json()
    assert len(r["t"]) == 24 and set(r["series"]) == {"t_air", "rh", "co2", "nh3"}
    s = r["series"]["co2"]
    assert all(lo < v < hi for v, lo, hi in zip(s["v"], s["lo"], s["hi"], strict=True))


def test_alerts_exactly_once_and_audited_ack(env):
    svc, _, _, _ = env
    al = get(env, "mgr-a", "/api/v1/alerts", params={"farm": "farm-a"}).json()
    # the NH3 rise 14:00-15:00 is one NH3_ABOVE event at the edge (cleared by NH3_BELOW)
    nh3 = [a for a in al if a["code"] == "NH3_ABOVE"]
    assert len(nh3) == 1
    a = nh3[0]
    assert a["raised_at"] == DAY0 + 14 * 3600.0 + 0.0 or abs(a["raised_at"] - (DAY0 + 14 * 3600.0)) <= 1.0
    assert a["cleared_at"] is not None and abs(a["cleared_at"] - (DAY0 + 15 * 3600.0)) <= 1.0
    assert a["severity"] == "critical" and a["source"] == "edge"
    # a replay of the whole day (an edge re-sending after an outage) raises nothing new
    assert feed(svc, day_records("farm-a")) == 0
    svc.catch_up()  # and a restart's catch-up neither
    assert len([x for x in get(env, "admin", "/api/v1/alerts").json() if x["code"] == "NH3_ABOVE"]) == 1
    # the veterinarian cannot acknowledge; another tenant gets 404
    assert post(env, "vet-a", f"/api/v1/alerts/{a['id']}/ack", json={}).status_code == 403
    assert post(env, "mgr-b", f"/api/v1/alerts/{a['id']}/ack", json={}).status_code == 404
    assert post(env, "mgr-a", "/api/v1/alerts/99999/ack", json={}).status_code == 404
    assert post(env, "mgr-a", f"/api/v1/alerts/{10**30}/ack", json={}).status_code == 422  # not an overflow
    r = post(env, "mgr-a", f"/api/v1/alerts/{a['id']}/ack", json={"note": "fans checked"})
    assert r.status_code == 200
    got = r.json()
    assert got["status"] == "acknowledged" and got["acked_by_name"] == "mgr-a" and got["ack_note"] == "fans checked"
    # the first acknowledgement stands
    again = post(env, "integ", f"/api/v1/alerts/{a['id']}/ack", json={"note": "me too"}).json()
    assert again["acked_by_name"] == "mgr-a"
    log = get(env, "admin", "/api/v1/audit").json()
    acks = [x for x in log if x["action"] == "alert.acknowledge"]
    assert len(acks) == 1 and acks[0]["username"] == "mgr-a" and acks[0]["target"] == f"alert/{a['id']}"
    assert acks[0]["at"] == pytest.approx(svc.clock.now())


def test_flocks_kpis_and_audit(env):
    r = post(env, "mgr-a", "/api/v1/farms/farm-a/flocks",
             json={"placed_at": DAY0 - 21 * 86400.0, "birds_placed": 25000, "name": "flock 7"})  # fmt: skip
    assert r.status_code == 201
    fid = r.json()["id"]
    for day, (dead, feed_kg, w) in {20: (12, 2500.0, None), 21: (10, 2600.0, 0.95)}.items():
        body = {"mortality": dead, "feed_kg": feed_kg, "weight_kg": w}
        assert post(env, "mgr-a", "/api/v1/farms/farm-a/flocks", json={}).status_code == 422  # fields named
        _, c, tok, _ = env
        rr = c.put(f"/api/v1/farms/farm-a/flocks/{fid}/days/{day}", json=body,
                   headers={"Authorization": f"Bearer {tok['mgr-a']}"})  # fmt: skip
        assert rr.status_code == 200, rr.text
    k = get(env, "mgr-a", f"/api/v1/farms/farm-a/flocks/{fid}").json()
    assert k["birds_alive"] == 25000 - 22 and k["mortality_pct"] == pytest.approx(100 * 22 / 25000)
    assert k["growth"][0]["pct_of_ross"] == pytest.approx(100 * 0.95 / k["growth"][0]["ross_kg"])
    # FCR = feed / (alive x weight - placed x chick weight)
    assert k["fcr"] == pytest.approx(5100.0 / (24978 * 0.95 - 25000 * 0.042), rel=0.05)
    assert k["welfare_hours"]["hours"] == pytest.approx(24.0)
    assert k["welfare_hours"]["nh3"] == pytest.approx(1.0)  # the one hour whose mean is above 20 ppm
    assert k["energy"]["electricity_kwh"] > 0 and "no meter" in k["energy"]["method"]
    assert "energy" not in get(env, "vet-a", f"/api/v1/farms/farm-a/flocks/{fid}").json()
    log = get(env, "admin", "/api/v1/audit").json()
    assert {"flock.create", "flock.day"} <= {x["action"] for x in log if x["username"] == "mgr-a"}


def test_plan_goes_through_the_edge_guard(env):
    ok = post(env, "mgr-a", "/api/v1/farms/farm-a/plans", json={"setpoints": {"fan_tunnel": [20.0, 30.0]}}).json()
    assert ok["status"] == "undelivered"  # accepted by the check; no broker in this fixture
    bad = post(env, "mgr-a", "/api/v1/farms/farm-a/plans", json={"setpoints": {"fan_tunnel": [150.0]}}).json()
    assert bad["status"] == "refused" and "fan_tunnel" in bad["reason"]
    assert post(env, "mgr-a", "/api/v1/farms/farm-a/plans", json={"setpoints": {}, "extra": 1}).status_code == 422


def test_openapi_documents_the_api(env):
    _, c, _, _ = env
    spec = c.get("/openapi.json").json()
    assert {"/api/v1/token", "/api/v1/farms", "/api/v1/farms/{farm}/history", "/api/v1/alerts/{alert_id}/ack"} <= set(
        spec["paths"]
    )
    assert c.get("/docs").status_code == 200
    assert np.isfinite(len(spec["paths"]))
