"""Phase 3 end to end (quick study through the CLI) and the MPC's equipment-limit guarantee."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from flocktwin.cli import app
from flocktwin.config import load_preset
from flocktwin.config.control import ControlConfig
from flocktwin.control.base import controller_context
from flocktwin.control.mpc_controller import MPCController
from flocktwin.control.plan import Plan
from flocktwin.study.phase3 import missing_kpis
from flocktwin.testbed.house import make_house
from flocktwin.testbed.kpis import KPI_KEYS
from flocktwin.testbed.weather_service import weather_service_for


@pytest.mark.slow
def test_quick_study_writes_plausible_kpis(tmp_path):
    res = CliRunner().invoke(app, ["study", "--quick", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    # the printed tables fit an 80-column terminal or log: no line is cut or wider
    assert max(len(line) for line in res.output.splitlines()) <= 80
    st = json.loads((tmp_path / "study.json").read_text())
    # every scoring key for every controller, season and as-built mode (drawn at the top level)
    assert missing_kpis(st) == []
    assert st["meta"]["modes"] == ["drawn", "exact"] and set(st["exact"]) == {"rbc", "curve", "curve_aq", "mpc"}
    # the MPC against the welfare-matched baseline, per mode and season: ratios of the means
    for mode in ("drawn", "exact"):
        for season in ("winter", "summer"):
            c = st["comparisons"][f"mpc_vs_curve_aq_{mode}"][season]
            block = st if mode == "drawn" else st["exact"]
            ratio = (
                block["mpc"][season]["mean"]["energy_cost_usd"] / block["curve_aq"][season]["mean"]["energy_cost_usd"]
            )
            assert c["energy_cost_usd_ratio"] == pytest.approx(ratio, rel=1e-12)
    for ctl in ("rbc", "curve", "curve_aq", "mpc"):
        for season in ("winter", "summer"):
            assert set(KPI_KEYS) <= set(st["exact"][ctl][season]["mean"])
            assert set(st["price_of_mismatch"][ctl][season]) >= {"time_in_tnz_pct", "energy_cost_usd"}
    # the phase-2 row rides along: the bandwidth scenarios with their keys, nothing lost edge-first
    bw = st["bandwidth"]["scenarios"]
    assert bw["edge_first"]["records_lost"] == 0 and bw["edge_first"]["duplicates"] == 0
    assert bw["edge_first"]["mb_per_day"] < 18.0 < bw["naive_streaming"]["mb_per_day"]
    assert (tmp_path / "bandwidth.json").is_file()
    assert (tmp_path / "report.md").is_file() and (tmp_path / "kpis.png").stat().st_size > 10_000
    cost = load_preset("default").costs
    for ctl in ("rbc", "curve", "curve_aq", "mpc"):
        for season in ("winter", "summer"):
            m = st[ctl][season]["mean"]
            # Ross 308 day-2 weight is ~70 g (Aviagen 2022: 44 g at hatch, 213 g at 7 d); the
            # drawn flock grows 0.93-1.03 x the objective
            assert 55.0 <= m["final_body_weight_g"] <= 110.0
            # the cost is propane at its price plus electricity between the off-peak and peak prices
            fuel = m["propane_litres"] * cost.propane_usd_per_l
            el = m["electricity_kwh"]
            assert fuel + el * cost.electricity_usd_per_kwh - 1e-6 <= m["energy_cost_usd"]
            assert m["energy_cost_usd"] <= fuel + el * cost.electricity_peak_usd_per_kwh + 1e-6
            # unvented propane: the heat delivered is the fuel's LHV content
            assert m["propane_kwh_lhv"] == pytest.approx(m["energy_heat_kwh"], rel=1e-9)
            # the worst zone is never better than the bird level
            assert m["nh3_hours_over_20ppm_any_zone"] >= m["nh3_hours_over_20ppm"] - 1e-9
            assert m["time_in_tnz_all_zones_pct"] <= m["time_in_tnz_pct"] + 1e-9
    mpc = st["mpc"]
    for season in ("winter", "summer"):
        m = mpc[season]["mean"]
        assert m["input_clip_events"] == 0.0  # never asked the plant for anything outside its limits
        assert mpc[season]["mpc"]["clamp_events"] == 0.0  # nor did its own last clamp have to act
        assert m["nh3_hours_over_20ppm"] == 0.0  # welfare constraints hold at bird level in days 0-2
        assert m["co2_hours_over_3000ppm"] <= 1.0
    # summer days 0-2 are mild: the MPC keeps the chicks in their (age) band all the time but
    # the first warm-up hours; a 2-K band around the Ross target
    assert mpc["summer"]["mean"]["time_in_tnz_pct"] >= 95.0


def test_mpc_never_commands_outside_limits_whatever_plan_or_config():
    cfg = load_preset("default", {"scenario": {"days": 0.5}})
    house = make_house(cfg, 2)
    cc = ControlConfig()
    # an aggressive tuning: no rate limit, the logic constraint relaxed to its maximum
    cc = cc.model_copy(
        update={"mpc": cc.mpc.model_copy(update={"max_rate_per_step": (1.0, 1.0, 1.0, 1.0), "heat_vent_sum_max": 2.0})}
    )
    ctl = MPCController(cc)
    ctl.reset(controller_context(house.spec, house.design, weather_service_for(house, 1)))
    bad = Plan(issued_s=0.0, t0_s=0.0, dt_s=3600.0, reference_c=np.array([100.0] * 24))
    assert not ctl.receive_plan(bad)
    assert "outside" in ctl.plan_rejections[-1]
    nan_plan = Plan(issued_s=0.0, t0_s=0.0, dt_s=3600.0, reference_c=np.array([np.nan, 30.0]))
    assert not ctl.receive_plan(nan_plan)
    hot = Plan(issued_s=0.0, t0_s=0.0, dt_s=3600.0, reference_c=np.full(24, 39.0))  # well formed, too hot
    assert ctl.receive_plan(hot)
    lim = {s.name: (s.min, s.max) for s in house.spec.inputs}
    y = house.advance({}, 1.0)
    ctl.observe(y)
    while house.t < 0.5 * 86400.0:
        u = ctl.step(house.t, y.latest())
        for k, v in u.items():
            assert lim[k][0] <= v <= lim[k][1], (k, v)
        # the plan's 39 °C is clipped into the welfare band before it becomes a reference
        assert ctl.records[-1].reference_c <= 32.0 + 1e-9
        y = house.advance(u, 300.0)
        ctl.observe(y)
    assert house.clip_count == 0
    # the optimiser itself stayed inside the equipment limits: its last clamp never acted
    assert ctl.clamp_events == []


def test_control_file_is_validated_and_only_for_the_mpc(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[mpc]\nhorizn = 12\n")
    r = CliRunner().invoke(app, ["simulate", "--controller", "mpc", "--days", "0.01", "--control", str(bad)])
    assert r.exit_code == 2 and "mpc.horizn" in r.output and "unknown key" in r.output
    ok = tmp_path / "ok.toml"
    ok.write_text("[mpc]\nhorizon = 8\n")
    r = CliRunner().invoke(app, ["simulate", "--controller", "rbc", "--days", "0.01", "--control", str(ok)])
    assert r.exit_code == 2 and "applies to the 'mpc' controller" in r.output


def test_failing_qps_hand_over_to_the_rule_fallback_not_a_frozen_output():
    from flocktwin.study.closed_loop import run_closed_loop

    cfg = load_preset("default", {"scenario": {"days": 1.0, "start": "2021-01-10"}})
    runs = {}
    # 10 ADMM iterations cannot solve the QP: every step is unsolved; 100,000 failures before
    # the fallback = the old behaviour (hold the last inputs), the reference to beat
    for after in (2, 100_000):
        ctl = MPCController(ControlConfig.model_validate({"mpc": {"max_iter": 10, "fallback_after_failures": after}}))
        runs[after] = (ctl, run_closed_loop(cfg, ctl, seed=1))
    ctl, res = runs[2]
    summ = ctl.slack_summary()
    assert summ["unsolved"] >= 0.9 * summ["solves"], summ
    assert summ["fallback_steps"] >= summ["unsolved"] - 1, summ  # from the 2nd failure on
    assert runs[100_000][0].slack_summary()["fallback_steps"] == 0.0
    assert np.ptp(res.inputs["u_heater"].to_numpy()) > 0.0  # regulated, not held
    assert res.house.clip_count == 0  # the plant never had to clip a command
    # the rules keep the flock in its band far longer than holding the inputs (measured
    # 42.5 % vs 0.3 % on this day; the MPC itself reaches ~99 %): a safety net, not a controller
    assert res.kpis["time_in_tnz_pct"] > runs[100_000][1].kpis["time_in_tnz_pct"] + 10.0


def test_welfare_diagnostics_counts_nh3_hours_with_the_heaters_at_capacity():
    import pandas as pd

    from flocktwin.config import load_preset
    from flocktwin.study.phase3 import welfare_diagnostics

    cfg = load_preset("default")
    cap = cfg.equipment.heaters.capacity_kw
    t = np.arange(0, 4 * 3600, 60.0)  # 4 h on the 1-min log grid
    nh3 = np.where(t < 2 * 3600, 25.0, 10.0)  # over the limit for the first 2 h
    heat = np.where(t < 3600, cap, 0.5 * cap)  # at capacity for the first hour only
    target = np.full(t.size, 20.0)
    felt = np.where(t >= 0.5 * 3600, 17.0, 19.0)  # below 20 - 2 K from 0.5 h on
    ts = pd.DataFrame(
        {"t_s": t, "true_nh3_ppm": nh3, "true_heat_kw": heat, "true_target_c": target, "true_t_bird_eff_c": felt}
    )
    d = welfare_diagnostics(ts, cfg)
    # exactly the overlaps on the 1-min grid: NH3 1 h, cold 0.5 h (the heaters' first hour)
    assert d["nh3_hours_heater_at_capacity"] == pytest.approx(1.0, abs=1e-12)
    assert d["below_tnz_hours_heater_at_capacity"] == pytest.approx(0.5, abs=1e-12)
    # heat by week: the sum of kW x 1 min, by hand (1 h at capacity, 3 h at half of it)
    assert d["heat_kwh_week_1"] == pytest.approx(cap * 1.0 + 0.5 * cap * 3.0, rel=1e-12)
    assert "heat_kwh_week_2" not in d  # 4 h lie in week 1 only


def test_sensitivity_member_zero_is_the_plain_run_and_members_are_perturbed():
    from flocktwin.study.closed_loop import run_closed_loop
    from flocktwin.study.sensitivity import _member

    cfg = load_preset("default", {"scenario": {"days": 0.25}})
    plain = run_closed_loop(cfg, MPCController(), seed=2, planner=True)
    k0, r0 = _member(cfg.model_dump_json(), "mpc", 2, 0, with_run=True)
    assert k0 == plain.kpis  # k = 0: no perturbation, the same run
    _, r1 = _member(cfg.model_dump_json(), "mpc", 2, 1, with_run=True)
    # the estimator's 1e-12 reaches the MPC: its commands differ (in their last bits at least)
    assert not r0.inputs.equals(r1.inputs)
    # a rule-based controller sees only rounded sensors: the house's 3e-11 K is invisible to it
    a = _member(cfg.model_dump_json(), "rbc", 2, 0, with_run=True)[1]
    b = _member(cfg.model_dump_json(), "rbc", 2, 1, with_run=True)[1]
    assert a.inputs.equals(b.inputs)


def test_curve_aq_duty_rises_from_its_thresholds_to_full_capacity():
    from flocktwin.control.curve_aq import CurveAQController

    house = make_house(load_preset("default"), 1)
    c = CurveAQController(co2_threshold_ppm=2500.0, nh3_threshold_ppm=15.0)
    c.reset(controller_context(house.spec, house.design))
    y = {n: float("nan") for n in (s.name for s in house.spec.measurements)}
    y.update({"co2_1": 2500.0, "co2_2": 2500.0, "nh3_1": 10.0, "nh3_2": 10.0})
    assert c.air_quality_share(y) == 0.0  # at the thresholds: no extra air
    y.update({"co2_1": 2700.0, "co2_2": 2800.0})  # mean 2750 ppm: half of the 500 ppm span
    assert c.air_quality_share(y) == pytest.approx(0.5, abs=1e-12)
    y.update({"nh3_1": 25.0, "nh3_2": float("nan")})  # one healthy sensor, 10 ppm above: saturated
    assert c.air_quality_share(y) == 1.0
    # the duty is the larger of the Aviagen rate and the air-quality duty, in fans
    assert c.minimum_ventilation_duty(1.0, y) == c.n_sw
