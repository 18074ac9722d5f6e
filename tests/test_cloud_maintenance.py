"""Sensor-drift detection (cloud/maintenance.py) on synthetic hourly means whose truth is
known: six sensors with fixed offsets along the house (the tunnel's gradient), a shared
diurnal swing, noise of 0.05 K (hourly means of 1-Hz samples of a 0.2-K sensor), and one
sensor drifting at a known rate from a known hour. The testbed evaluation (seeded drifts
in the simulated house, precision, recall, delay, rate error) is `flocktwin bench drift`,
its figures in docs/cloud.md."""

from __future__ import annotations

import numpy as np
import pytest

from flocktwin.cloud.maintenance import hinge_fit, sensor_drift


def _stats(hours=96, drift=None, seed=0):
    rng = np.random.default_rng(seed)
    k = np.arange(hours)
    offsets = np.array([-1.5, -0.7, 0.0, 0.1, 0.2, 0.15])
    m = 22.0 + 1.5 * np.sin(2 * np.pi * k / 24)[:, None] + offsets + rng.normal(0, 0.05, (hours, 6))
    if drift is not None:
        j, start, rate = drift
        m[:, j] += rate * np.maximum(0.0, k + 1 - start)  # an hour's mean ends at k + 1
    return [{"t": 3600.0 * (h + 1), "signals": {f"temp_{i + 1}": {"mean": float(m[h, i])} for i in range(6)}}
            for h in range(hours)]  # fmt: skip


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("rate", [0.03, 0.05, 0.08])
def test_a_drifting_sensor_is_found_with_its_rate(rate, seed):
    found = sensor_drift(_stats(drift=(2, 40, rate), seed=seed))
    assert [f.sensor for f in found] == ["temp_3"]  # and no other
    f = found[0]
    # found once the offset passes 0.3 K with the 6 hours before past 0.15 K: 0.3 K / rate plus at most
    # the 6-h window, +-2 h for the 0.05-K noise (measured: 7-15 h for these rates)
    delay_h = f.t_detect / 3600.0 - 40
    assert 0.3 / rate - 2.0 <= delay_h <= 0.3 / rate + 8.0, delay_h
    # the hinge fit sees 7-15 hours of the drift under 0.05-K noise: within 40 % (measured: 1-35 %)
    assert f.rate_per_h == pytest.approx(rate, rel=0.4)
    assert f.calibration_due_t == f.t_detect  # past the 0.2-K accuracy at detection


def test_no_drift_no_finding_and_small_groups_are_not_judged():
    for seed in range(5):
        assert sensor_drift(_stats(seed=seed)) == []
    two = [{"t": r["t"], "signals": {k: v for k, v in r["signals"].items() if k in ("temp_1", "temp_2")}}
           for r in _stats(drift=(0, 40, 0.1))]  # fmt: skip
    assert sensor_drift(two) == []  # two sensors cannot tell which one drifts


def test_hinge_fit_recovers_rate_and_onset():
    k = np.arange(30, dtype=float)
    rate, onset = hinge_fit(0.3 + 0.07 * np.maximum(0.0, k - 12))
    assert rate == pytest.approx(0.07, abs=1e-9) and onset == 12


# ----------------------------------------------------------------------------- fan performance
def _fan_hours(f_of_h, hours=60, seed=0):
    """Hourly means of a house with one side-wall fan of the blueprint's six running (a whole
    fan: the linear curve Q = f Q0 (1 - dp/dp_shut), no trim) against its inlets (orifices,
    no leakage) at a wandering opening; the static pressure solved by this test's own
    bisection of f Q_fan(dp) = Cd A sqrt(2 dp / rho)."""
    from flocktwin.config import load_preset

    eq = load_preset("default").design_view().equipment
    sw, inl = eq.sidewall_fans, eq.inlets
    rng = np.random.default_rng(seed)
    out = []
    for h in range(hours):
        f = f_of_h(h + 1)
        opening = 0.45 + 0.05 * np.sin(2 * np.pi * h / 24) + rng.normal(0, 0.01)
        cda = opening * inl.count * inl.area_each_m2 * inl.discharge_coefficient
        lo, hi = 0.0, sw.shutoff_pressure_pa
        for _ in range(80):
            dp = 0.5 * (lo + hi)
            q_fan = f * sw.free_air_flow_m3_s * (1.0 - dp / sw.shutoff_pressure_pa)
            lo, hi = (dp, hi) if q_fan > cda * np.sqrt(2.0 * dp / 1.2) else (lo, dp)
        sig = {"static_pressure": {"mean": dp}, "pos_fan_sidewall": {"mean": 100.0 / sw.count},
               "pos_fan_tunnel": {"mean": 0.0}, "pos_inlet": {"mean": 100.0 * opening}}  # fmt: skip
        out.append({"t": 3600.0 * (h + 1), "signals": sig})
    return out


def test_fan_theta_is_the_delivered_share_of_the_datasheet():
    from flocktwin.cloud.maintenance import fan_theta
    from flocktwin.config import load_preset

    design = load_preset("default").design_view()
    for f in (1.0, 0.85, 0.6):
        _, th = fan_theta(_fan_hours(lambda h, f=f: f, hours=5), design)
        np.testing.assert_allclose(th, f, rtol=1e-9)  # the balance inverted: exact up to the bisection


def test_a_fan_derate_is_found_with_its_size_and_a_steady_house_is_not():
    from flocktwin.cloud.maintenance import fan_derate
    from flocktwin.config import load_preset

    design = load_preset("default").design_view()
    twin = [{"t": 3600.0 * h, "state": {"theta_vent": 0.9}} for h in range(1, 61)]
    found = fan_derate(_fan_hours(lambda h: 1.0 if h <= 36 else 0.8), design, twin)
    assert found is not None
    # three hours below 90 % of the reference: the third derated hour ends at 39 h
    assert found.t_detect == 39 * 3600.0
    assert found.derate == pytest.approx(0.2, abs=1e-9) and found.twin_theta_vent == 0.9
    assert fan_derate(_fan_hours(lambda h: 1.0), design) is None
    assert fan_derate(_fan_hours(lambda h: 1.0 if h <= 36 else 0.95), design) is None  # 5 %: within the 10 %


def test_findings_become_maintenance_alerts_listed_by_the_api(tmp_path):
    """A derate in the stored hourly statistics: the hourly analytics raise FAN_DERATE once
    (evaluated at every hour), and GET /farms/{farm}/maintenance lists it, to its tenant only."""
    import httpx

    from flocktwin.cloud import rules
    from flocktwin.cloud.auth import Role
    from flocktwin.edge.protocol import HourlyStats, SignalStats
    from test_cloud_support import DAY0, make_service

    svc = make_service(str(tmp_path / "m.db"))
    hours = _fan_hours(lambda h: 1.0 if h <= 36 else 0.8)
    recs = [
        HourlyStats(farm="farm-a", stream="stats", seq=k, t=DAY0 + r["t"], t_start=DAY0 + r["t"] - 3600.0,
                    signals={n: SignalStats(mean=s["mean"], var=0.0, min=s["mean"], max=s["mean"], p90=s["mean"],
                                            n=3600) for n, s in r["signals"].items()})
        for k, r in enumerate(hours)
    ]  # fmt: skip
    assert svc.ingest_many(recs) == len(recs)
    with svc.tx() as conn:
        raised = [a for r in hours for a in rules.analytics_hour(conn, "farm-a", svc.design("farm-a"), DAY0 + r["t"])]
    assert len(raised) == 1  # once, at 39 h, though every later hour still finds it
    PW = "maint-pw-123"
    svc.ensure_admin(PW)
    with svc.tx() as conn:
        svc.create_user(conn, "mgr-b", PW, Role.MANAGER, [])
    svc.start()
    try:
        c = httpx.Client(base_url=svc.url, timeout=30)
        tok = {u: c.post("/api/v1/token", data={"username": u, "password": PW}).json()["access_token"]
               for u in ("admin", "mgr-b")}  # fmt: skip
        got = c.get("/api/v1/farms/farm-a/maintenance", headers={"Authorization": f"Bearer {tok['admin']}"}).json()
        (f,) = got
        assert f["code"] == "FAN_DERATE" and f["raised_at"] == DAY0 + 39 * 3600.0
        assert f["detail"]["derate"] == pytest.approx(0.2, abs=1e-9) and f["status"] == "open"
        assert c.get("/api/v1/farms/farm-a/maintenance", headers={"Authorization": f"Bearer {tok['mgr-b']}"}
                     ).status_code == 404  # fmt: skip
        c.close()
    finally:
        svc.stop()


def test_heat_recovery_ventilators_take_their_share_first():
    """With two HRVs (2.8 m³/s) in the blueprint, a heated house's 3 side-wall fans' worth of
    command runs only the fans beyond the HRVs' flow; theta_fan is judged on those."""
    from flocktwin.cloud.maintenance import _hrv_share, fan_theta
    from flocktwin.config import load_preset

    base = load_preset("default").design_view()
    eq = base.equipment.model_copy(update={"hrv": base.equipment.hrv.model_copy(update={"count": 2})})
    design = base.model_copy(update={"equipment": eq})
    sw = eq.sidewall_fans
    heated = {"temp_1": {"mean": 22.0}, "t_out": {"mean": 0.0}}
    q = sw.count * sw.free_air_flow_m3_s
    assert _hrv_share(design, heated, 0.5, 0.0) == pytest.approx(0.5 - 2.8 / q)
    assert _hrv_share(design, {"temp_1": {"mean": 22.0}, "t_out": {"mean": 21.5}}, 0.5, 0.0) == 0.5  # no recovery
    assert _hrv_share(design, heated, 0.5, 0.2) == 0.5  # tunnel mode: the HRVs stand still
    # the fans' own share runs one whole fan: the same house reads the same theta_fan as one fan
    hours = _fan_hours(lambda h: 0.9, hours=3)
    for r in hours:
        r["signals"].update(heated)
        r["signals"]["pos_fan_sidewall"]["mean"] = 100.0 * (1.0 / sw.count + 2.8 / q)
    np.testing.assert_allclose(fan_theta(hours, design)[1], 0.9, rtol=1e-9)
