"""Anomaly detection (cloud/anomaly.py) on synthetic series whose truth is known: an NH3
step on a trend with a diurnal swing and noise, an activity drop in a CO2 mass balance
built forwards (the detector inverts it), mortality sheets with a one-day spike and a
sustained rise; and the alerts through the store (raised once, cleared, not raised again
on re-evaluation). The testbed evaluation is `flocktwin bench anomaly` (docs/cloud.md)."""

from __future__ import annotations

import numpy as np
import pytest
import sqlalchemy as sa

from flocktwin.cloud import anomaly, db, farms, rules
from flocktwin.cloud.anomaly import (
    NH3_RISE,
    AnomalyDetector,
    MortalityConfig,
    co2_production,
    cusum_episodes,
    mortality_anomalies,
)
from flocktwin.config import load_preset
from flocktwin.twin import layout as T
from flocktwin.twin.params import nominal_params

H = 3600.0
DESIGN = load_preset("default").design_view()


def _nh3(seed: int, hours: int = 120, step_at: float | None = None, step: float = 5.0) -> tuple:
    """Hourly NH3: 8 ppm rising 0.04 ppm/h, a 1.5-ppm diurnal swing, 0.3-ppm noise, and a
    step of ``step`` ppm ramped over 2 h from ``step_at``."""
    rng = np.random.default_rng(seed)
    h = np.arange(1, hours + 1, dtype=float)
    v = 8.0 + 0.04 * h + 1.5 * np.sin(2 * np.pi * h / 24.0 + seed) + rng.normal(0, 0.3, h.size)
    if step_at is not None:
        v += step * np.clip((h - step_at) / 2.0, 0.0, 1.0)
    return H * h, v


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_an_nh3_step_is_found_soon_with_its_onset(seed):
    t, v = _nh3(seed, step_at=80.0)
    eps, _, _ = cusum_episodes(t, v, NH3_RISE)
    assert len(eps) == 1
    # 5 ppm is ~6 spreads (the 0.75-ppm floor): the CUSUM passes h = 6 within the ramp's 2 h
    # plus one hour of allowance, so 4 h bounds the delay
    assert 80.0 * H < eps[0].t_raise <= 84.0 * H
    assert abs(eps[0].t_onset - 80.0 * H) <= 2.0 * H  # the CUSUM's last zero: the ramp's first hours
    assert eps[0].change == pytest.approx(5.0, abs=1.5)  # the step, less the residual's share of noise


def test_no_nh3_alarm_on_trend_swing_and_noise():
    for seed in range(1, 8):
        t, v = _nh3(seed, hours=200)
        assert cusum_episodes(t, v, NH3_RISE)[0] == [], seed
    # a rise slower than the reference can follow is the trend, not an anomaly
    t, v = _nh3(4, hours=200)
    assert cusum_episodes(t, v + 0.02 * t / H, NH3_RISE)[0] == []


def _stats(hours: int, drop_at: float | None = None, seed: int = 0) -> list[dict]:
    """Hourly records of a house whose birds make G(t) m³/s of CO2 (growing 2 %/d, a
    diurnal lighting swing), with heaters adding their combustion CO2, ventilated at a
    constant side-wall position: CO2 from the balance in steady state."""
    p = nominal_params(DESIGN)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(hours):
        h = k + 1.0
        g = 0.006 * (1 + 0.02 * h / 24) * (1 + 0.1 * np.sin(2 * np.pi * h / 24)) * rng.normal(1, 0.02)
        if drop_at is not None and h > drop_at:
            g *= 0.7
        heater = 60.0 + 40.0 * np.sin(2 * np.pi * h / 24 + 1.0) + rng.normal(0, 5.0)
        q = p[T.P_QSW] * 0.2 + p[T.P_QLEAK]
        co2 = p[T.P_CO2_OUT] + 1e6 * (g + 0.8 * p[T.P_HEAT_CO2] * 1e3 * heater) / q
        sig = {"co2_1": {"mean": co2}, "co2_2": {"mean": co2}, "pos_fan_sidewall": {"mean": 20.0},
               "pos_fan_tunnel": {"mean": 0.0}, "pos_heater": {"mean": heater}}  # fmt: skip
        out.append({"t": H * h, "t_start": H * k, "signals": sig})
    return out


def test_co2_production_inverts_the_balance():
    p = nominal_params(DESIGN)
    st = _stats(30)
    _, g, heat = co2_production(st, p)
    q = p[T.P_QSW] * 0.2 + p[T.P_QLEAK]
    co2 = np.array([r["signals"]["co2_1"]["mean"] for r in st])
    # the balance's flow times the rise, plus the store's change between hours (V dC/dt)
    expect = q * (co2 - p[T.P_CO2_OUT]) * 1e-6
    expect[1:] += p[T.P_V] * np.diff(co2) / H * 1e-6
    np.testing.assert_allclose(g, expect, rtol=1e-12)
    np.testing.assert_allclose(heat, [r["signals"]["pos_heater"]["mean"] for r in st])


def test_an_activity_drop_is_found_and_heaters_alone_raise_nothing():
    p = nominal_params(DESIGN)
    det = AnomalyDetector(DESIGN)
    for seed in (1, 2, 3):
        assert anomaly.activity_drop(_stats(140, seed=seed), p) == [], seed  # the heaters' swing is fitted
        (ep,) = det.climate(_stats(140, drop_at=90.0, seed=seed))["ACTIVITY_DROP"]
        # -30 % of the birds' share (about 70 % of the house's CO2 here) is ~3 floors of 8 % below
        # the prediction, 2 after the allowance k = 1: past h = 8 on the 4th hour
        assert 90.0 * H < ep.t_raise <= 94.0 * H
        assert abs(ep.t_onset - 90.0 * H) <= H


def test_mortality_spike_and_sustained_rise():
    sheet = [{"day": d, "mortality": 10, "culls": 0} for d in range(40)]
    sheet[20]["mortality"] = 60
    (f,) = mortality_anomalies(sheet, 10_000)
    # median 10, MAD 0: the spread is the Poisson floor sqrt(10); z = 50 / 3.16
    assert f.day == 20 and f.how == "day" and f.z == pytest.approx(50 / np.sqrt(10))
    rise = [{"day": d, "mortality": 25 if 25 <= d <= 28 else 10, "culls": 0} for d in range(40)]
    # each day 15 above (z 4.7 < 5); the CUSUM (k 1) passes 8 on the third day
    (g,) = mortality_anomalies(rise, 10_000)
    assert g.day == 27 and g.how == "cusum"
    # in a flock of 25,000 the same 15 extra birds are under 0.1 % of the birds: not news
    assert mortality_anomalies(rise, 25_000) == []
    assert mortality_anomalies(rise, 10_000, MortalityConfig(h=20.0)) == []


def _store(tmp_path):
    eng = db.make_engine(str(tmp_path / "a.db"))
    db.upgrade(eng)
    with eng.begin() as conn:
        farms.ensure_farm(conn, "farm-a", DESIGN, 0.0)
    return eng


def test_alerts_raised_once_and_cleared(tmp_path):
    eng = _store(tmp_path)
    t, v = _nh3(1, hours=150, step_at=80.0)
    v[100:] -= 5.0  # the leak repaired at hour 100
    st = [{"t": ti, "t_start": ti - H, "signals": {"nh3_1": {"mean": vi}, "nh3_2": {"mean": vi}}}
          for ti, vi in zip(t, v, strict=True)]  # fmt: skip
    det = AnomalyDetector(DESIGN)
    raised = []
    with eng.begin() as conn:
        for k in range(60, len(st)):  # hour by hour, as the service runs it, over the last 144 h
            raised += rules.climate_alerts(conn, "farm-a", det, st[max(0, k - 143) : k + 1])
        for k in range(60, len(st), 7):  # again: a replay raises nothing new
            assert rules.climate_alerts(conn, "farm-a", det, st[max(0, k - 143) : k + 1]) == []
        rows = conn.execute(sa.select(db.alerts).where(db.alerts.c.code == "NH3_RISE")).all()
    assert len(raised) == 1 and len(rows) == 1
    (a,) = rows
    assert 80 * H < a.raised_at <= 84 * H and a.cleared_at is not None and a.cleared_at > a.raised_at
    eng.dispose()


def test_mortality_anomaly_alert_through_the_rule(tmp_path):
    eng = _store(tmp_path)
    with eng.begin() as conn:
        fid = farms.create_flock(conn, "farm-a", 0.0, 10_000, "Ross 308", "f1")
        for d in range(25):
            farms.put_day(conn, fid, d, {"mortality": 60 if d == 20 else 10}, None, 0.0)
        fl = farms.get_flock(conn, "farm-a", fid)
        for d in range(25):
            rules.mortality_spike(conn, "farm-a", fl, farms.days(conn, fid), d)
        codes = conn.execute(sa.select(db.alerts.c.code, db.alerts.c.raised_at)).all()
    # the anomaly and the rule (60 > 3 x 10 and > 0.1 % of the birds) each once, at day 20's end
    assert sorted(codes) == [("MORTALITY_ANOMALY", 21 * 86400.0), ("MORTALITY_SPIKE", 21 * 86400.0)]
    eng.dispose()
