"""The cloud's alert rules (deduplication, hysteresis, raise and clear times from the
records) and escalation along a farm's chain by e-mail and webhook, with the service's
clock injected (SimClock), against a local SMTP server (aiosmtpd) and a local HTTP sink.

The traces are built so each rule's outcome is known exactly; times are checked to the
1-min grid the rules run on (the door-rebuilt trace is within half a sensor's accuracy of
every 1-Hz sample, far from every threshold used here)."""

from __future__ import annotations

import json
import socket
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import ClassVar

import numpy as np
import pytest
import sqlalchemy as sa

from flocktwin.cloud import alerts, db, escalation, rules
from flocktwin.cloud.auth import Role, load_principal
from test_cloud_support import DAY0, NAMES, feed, make_service, records_from, traces

H = 3600.0
GRID = 60.0  # the rules' grid [s]


def _set(v, name, h0, h1, value):
    t = np.arange(1.0, v.shape[0] + 1.0) / H
    j = NAMES.index(name)
    m = (t > h0) & (t <= h1)
    v[m, j] = value(t[m]) if callable(value) else value


def rule_traces():
    """Six hours: an NH3 spike too short to count (01:10-01:20), a sustained one
    (02:00-02:40) followed by an hour between 19 and 21 ppm in 20-min steps (above the
    18-ppm clear level: one alert, never cleared until NH3 falls to 8 ppm at 03:40), runs of 8
    min above 20 ppm (under the 15-min hold) 04:30-05:30; CO2 3,100 ppm 04:00-04:10; RH
    93 % 05:00-05:20; nh3_2 without a valid sample 05:00-06:00 (a sensor fault)."""
    t, v = traces(6, nh3_peak=None)
    for name in ("nh3_1", "nh3_2"):
        _set(v, name, 1 + 10 / 60, 1 + 20 / 60, 26.0)
        _set(v, name, 2.0, 2 + 40 / 60, 26.0)
        # 20 min at 19, 20 at 21, 20 at 19: without the 2-ppm margin this clears at 02:55 and raises again at 03:15
        _set(v, name, 2 + 40 / 60, 3 + 40 / 60, lambda h: np.where(np.floor((h - 2 - 40 / 60) * 3) == 1, 21.0, 19.0))
        _set(v, name, 4.5, 5.5, lambda h: np.where(((h - 4.5) * 60) % 12 < 8, 26.0, 8.0))
    for name in ("co2_1", "co2_2"):
        _set(v, name, 4.0, 4 + 10 / 60, 3100.0)
    for i in range(1, 7):
        _set(v, f"rh_{i}", 5.0, 5 + 20 / 60, 93.0)
    _set(v, "nh3_2", 5.0, 6.0, np.nan)
    return t, v


def _cloud_alerts(svc, farm):
    with svc.engine.connect() as conn:
        rows = conn.execute(sa.select(db.alerts).where(db.alerts.c.farm_id == farm).order_by(db.alerts.c.id)).all()
    return [dict(r._mapping) for r in rows]


@pytest.mark.filterwarnings("ignore:Mean of empty slice")  # the edge's snapshot of the sensor without samples
def test_rules_dedup_hysteresis_and_times(tmp_path):
    svc = make_service(str(tmp_path / "c.db"), escalation_tick_s=0)
    try:
        t, v = rule_traces()
        recs = records_from("farm-r", t, v)
        assert feed(svc, recs) == len(recs)
        got = [a for a in _cloud_alerts(svc, "farm-r") if a["source"] == "cloud"]
        by = {}
        for a in got:
            by.setdefault(a["code"], []).append(a)
        # NH3: one alert for the sustained rise (15 min after 02:00), none for the short spike or the
        # 8-min runs, the flapping hour neither clears nor re-raises it; cleared 15 min after 03:40
        assert len(by["NH3_HIGH"]) == 1, by["NH3_HIGH"]
        nh3 = by["NH3_HIGH"][0]
        assert abs(nh3["raised_at"] - (DAY0 + 2 * H + 15 * 60)) <= GRID
        assert abs(nh3["cleared_at"] - (DAY0 + 3 * H + 40 * 60 + 15 * 60)) <= GRID
        assert nh3["severity"] == "critical" and json.loads(nh3["detail_json"])["peak"] == pytest.approx(26.0, abs=0.75)
        # CO2 at once (one minute's mean), cleared 15 min after it fell back
        (co2,) = by["CO2_HIGH"]
        assert abs(co2["raised_at"] - (DAY0 + 4 * H + GRID)) <= GRID
        assert abs(co2["cleared_at"] - (DAY0 + 4 * H + 25 * 60)) <= GRID
        (rh,) = by["RH_HIGH"]
        assert abs(rh["raised_at"] - (DAY0 + 5 * H + GRID)) <= GRID and rh["severity"] == "major"
        # the sensor without samples, at the end of its hour; the others are fine
        (fault,) = by["SENSOR_FAULT"]
        assert fault["dedup_key"] == "SENSOR_FAULT:nh3_2" and fault["raised_at"] == DAY0 + 6 * H
        assert "no valid sample" in fault["title"]
        # the edge's own instant crossings are alerts too (NH3_ABOVE per crossing), apart from the rules
        edge_codes = {a["code"] for a in _cloud_alerts(svc, "farm-r") if a["source"] == "edge"}
        assert {"NH3_ABOVE", "CO2_ABOVE", "RH_ABOVE"} <= edge_codes
        # evaluating the same hours again (a replay, a restart) raises nothing twice
        n = len(_cloud_alerts(svc, "farm-r"))
        assert feed(svc, recs) == 0
        with svc.tx() as conn:
            for k in range(1, 7):
                assert rules.evaluate_hour(conn, "farm-r", svc.design("farm-r"), DAY0 + k * H) == []
        assert len(_cloud_alerts(svc, "farm-r")) == n
    finally:
        svc.stop()


class _Sink(BaseHTTPRequestHandler):
    got: ClassVar[list] = []

    def do_POST(self):
        body = self.rfile.read(int(self.headers["Content-Length"]))
        type(self).got.append(json.loads(body))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args):
        pass


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def sinks():
    from aiosmtpd.controller import Controller

    class Mail:
        def __init__(self):
            self.got = []

        async def handle_DATA(self, server, session, envelope):  # noqa: N802 (aiosmtpd's name)
            self.got.append((envelope.rcpt_tos, envelope.content.decode()))
            return "250 OK"

    mail = Mail()
    smtp = Controller(mail, hostname="127.0.0.1", port=_free_port())
    smtp.start()
    _Sink.got = []
    http = HTTPServer(("127.0.0.1", 0), _Sink)
    th = threading.Thread(target=http.serve_forever, daemon=True)
    th.start()
    yield smtp.port, mail.got, f"http://127.0.0.1:{http.server_address[1]}/hook", _Sink.got
    http.shutdown()
    smtp.stop()


def test_link_down_and_escalation_by_mail_then_webhook(tmp_path, sinks):
    smtp_port, mails, hook, posts = sinks
    svc = make_service(str(tmp_path / "c.db"), escalation_tick_s=0, smtp_port=smtp_port, link_alert_after_h=6.0,
                       public_url="http://cloud.example")  # fmt: skip
    try:
        t, v = traces(2, nh3_peak=None)
        feed(svc, records_from("farm-e", t, v))
        with svc.tx() as conn:
            escalation.set_chain(conn, "farm-e", [
                {"name": "manager", "channel": "email", "address": "manager@farm.example", "after_min": 10},
                {"name": "integrator on call", "channel": "webhook", "address": hook, "after_min": 10},
            ])  # fmt: skip
            with pytest.raises(escalation.EscalationError, match="channel 'sms'"):
                escalation.set_chain(conn, "farm-x", [{"name": "x", "channel": "sms", "address": "1"}])
        assert svc.tick() == []  # nothing open yet
        svc.clock.advance(6 * H - 1.0)
        assert svc.tick() == []  # silent for 6 h less a second: not yet
        svc.clock.advance(2.0)
        sent = svc.tick()  # LINK_DOWN, and at once to the first contact
        (link,) = [a for a in _cloud_alerts(svc, "farm-e") if a["code"] == "LINK_DOWN"]
        assert sent == [(link["id"], "manager")] and link["raised_at"] == pytest.approx(DAY0 + 6 * H)
        assert len(mails) == 1 and mails[0][0] == ["manager@farm.example"]
        assert "farm-e" in mails[0][1] and "no record from the edge for more than 6 h" in mails[0][1]
        assert "http://cloud.example/alerts" in mails[0][1]
        svc.clock.advance(9 * 60.0)
        assert svc.tick() == [] and posts == []  # within the manager's 10 min
        svc.clock.advance(2 * 60.0)
        assert svc.tick() == [(link["id"], "integrator on call")]
        assert len(posts) == 1 and posts[0]["alert_id"] == link["id"] and posts[0]["level"] == 2
        assert posts[0]["code"] == "LINK_DOWN" and posts[0]["farm"] == "farm-e"
        svc.clock.advance(3600.0)
        assert svc.tick() == []  # the end of the chain
        # the edge comes back: LINK_DOWN clears (its acknowledgement is still the users' to give)
        t2, v2 = traces(3, nh3_peak=None)
        feed(svc, records_from("farm-e", t2, v2)[-30:])  # the third hour's records (new seqs)
        (link,) = [a for a in _cloud_alerts(svc, "farm-e") if a["code"] == "LINK_DOWN"]
        assert link["cleared_at"] == pytest.approx(svc.clock.now())
        # an alert acknowledged within the first contact's time goes no further
        with svc.tx() as conn:
            aid = rules.raise_alert(conn, "farm-e", "MANUAL", "MANUAL", "minor", "test alert", DAY0, {})
        assert svc.tick() == [(aid, "manager")]
        with svc.tx() as conn:
            uid = svc.create_user(conn, "someone", "someone-pw-1", Role.INTEGRATOR)
            who = load_principal(conn, uid, "someone", Role.INTEGRATOR)
            assert alerts.acknowledge(conn, aid, who, svc.clock.now(), "on it")
        svc.clock.advance(3600.0)
        assert svc.tick() == [] and len(posts) == 1
        with svc.engine.connect() as conn:
            notes = conn.execute(sa.select(db.audit.c.target).where(db.audit.c.action == "alert.notify")).scalars()
            assert sorted(notes) == sorted([f"alert/{link['id']}"] * 2 + [f"alert/{aid}"])
    finally:
        svc.stop()


def test_a_failed_delivery_is_retried(tmp_path):
    svc = make_service(str(tmp_path / "c.db"), escalation_tick_s=0, smtp_port=_free_port())  # nothing listens
    try:
        with svc.tx() as conn:
            svc.register_farm("farm-f", conn=conn)
            escalation.set_chain(conn, "farm-f", [{"name": "m", "channel": "email", "address": "m@x.example"}])
            aid = rules.raise_alert(conn, "farm-f", "MANUAL", "MANUAL", "minor", "test", DAY0, {})
        assert svc.tick() == [] and svc.escalator.failures == 1
        (a,) = _cloud_alerts(svc, "farm-f")
        assert a["id"] == aid and a["escalation_level"] == 0  # not moved: the next tick tries again
    finally:
        svc.stop()


def test_felt_temperature_and_mortality_spike(tmp_path):
    """Felt temperature: 27 degC air at day 21 (band 19.7-23.7 degC by the Ross target
    +-2 K) is out of the band with the tunnel fans off, and inside it at 40 % tunnel
    (40 % of 11 fans x 80 % of 13 m3/s over 42 m2 = 1.1 m/s: 3 K per m/s by the published
    chill rule, times 1.5 for three-week birds); a day's deaths triple the week's median
    and above 0.1 % raise a spike."""
    from flocktwin import standards
    from flocktwin.cloud import farms as farm_db

    svc = make_service(str(tmp_path / "c.db"), escalation_tick_s=0)
    try:
        t, v = traces(3, nh3_peak=None)
        for i in range(1, 7):
            v[:, NAMES.index(f"temp_{i}")] = 27.0
        v[3600:, NAMES.index("pos_fan_tunnel")] = 40.0  # hours 2 and 3 at 40 % tunnel
        with svc.tx() as conn:
            svc.register_farm("farm-t", conn=conn)
            fid = farm_db.create_flock(conn, "farm-t", DAY0 - 21 * 86400.0, 25000, "Ross 308")
        feed(svc, records_from("farm-t", t, v))
        chill = float(standards.wind_chill(21.0 + 2 / 24, 0.4 * 11 * 0.8 * 13.0 / 42.0))
        lo, hi = standards.welfare_band(svc.design("farm-t").welfare, 21.0 + 2 / 24)
        assert lo + 0.5 <= 27.0 - chill <= hi - 0.5, (27.0 - chill, lo, hi)  # the test's premise
        (felt,) = [a for a in _cloud_alerts(svc, "farm-t") if a["code"] == "FELT_T_OUT_OF_BAND"]
        assert felt["raised_at"] == DAY0 + H and felt["cleared_at"] == DAY0 + 2 * H
        assert "above the welfare band" in felt["title"]
        # mortality: 10 a day for a week, then 40 (> 3 x 10 and > 25 = 0.1 % of 24,930)
        with svc.tx() as conn:
            for day in range(7):
                farm_db.put_day(conn, fid, day, {"mortality": 10}, None, DAY0)
            assert rules.mortality_spike(conn, "farm-t", farm_db.get_flock(conn, "farm-t", fid),
                                         farm_db.days(conn, fid), 6) is None  # fmt: skip
            farm_db.put_day(conn, fid, 7, {"mortality": 40}, None, DAY0)
            fl, days = farm_db.get_flock(conn, "farm-t", fid), farm_db.days(conn, fid)
            aid = rules.mortality_spike(conn, "farm-t", fl, days, 7)
            assert aid is not None and rules.mortality_spike(conn, "farm-t", fl, days, 7) is None  # once
        (spike,) = [a for a in _cloud_alerts(svc, "farm-t") if a["code"] == "MORTALITY_SPIKE"]
        assert spike["raised_at"] == DAY0 - 21 * 86400.0 + 8 * 86400.0 and "40 birds" in spike["title"]
    finally:
        svc.stop()


def test_a_rejected_override_is_an_alert_and_sets_the_plan(tmp_path):
    """A plan the cloud's check let through but the edge refused (its OVERRIDE_REJECTED
    event, priority 1) becomes an alert with the edge's reason, once, and the plan's
    status; an accepted one sets its plan accepted and raises nothing."""
    from flocktwin.cloud import plans
    from flocktwin.edge.protocol import Event, SetpointPlan

    svc = make_service(str(tmp_path / "c.db"), escalation_tick_s=0)
    try:
        with svc.tx() as conn:
            svc.register_farm("farm-p", conn=conn)
            for pid in ("plan-a", "plan-b"):
                plan = SetpointPlan(farm="farm-p", plan_id=pid, t_start=DAY0, step_s=3600.0,
                                    setpoints={"heater": [10.0]})  # fmt: skip
                plans.store(conn, plan, None, DAY0, plans.SENT, "")
        evs = [
            Event(farm="farm-p", stream="events", seq=0, t=DAY0 + 5.0, priority=1, code="OVERRIDE_REJECTED",
                  detail={"plan_id": "plan-a", "reason": "t_air_setpoint_c 35 outside the welfare band"}),
            Event(farm="farm-p", stream="events", seq=1, t=DAY0 + 6.0, priority=2, code="OVERRIDE_ACCEPTED",
                  detail={"plan_id": "plan-b", "override": False}),
        ]  # fmt: skip
        assert feed(svc, evs) == 2 and feed(svc, evs) == 0  # a replay changes nothing
        svc.catch_up()  # nor does a restart's catch-up
        (a,) = _cloud_alerts(svc, "farm-p")
        assert a["code"] == "OVERRIDE_REJECTED" and a["raised_at"] == DAY0 + 5.0 and a["severity"] == "major"
        assert "outside the welfare band" in a["title"]
        with svc.engine.connect() as conn:
            st = {p["id"]: (p["status"], p["reason"]) for p in plans.list_plans(conn, "farm-p")}
        assert st["plan-a"] == ("rejected", "t_air_setpoint_c 35 outside the welfare band")
        assert st["plan-b"] == ("accepted", "")
    finally:
        svc.stop()
