"""Transfer across facilities: the DTS and retention arithmetic against hand values, the
curtain preset (a house different in kind), and a tiny end-to-end ``run_transfer``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from flocktwin.cli import app
from flocktwin.config import load_preset
from flocktwin.control import load_controller
from flocktwin.control.base import controller_context
from flocktwin.study.hybrid_eval import HORIZONS_MIN, VARIABLES
from flocktwin.study.transfer import (
    case_name,
    domain_transfer_score,
    retention_ratio,
    run_transfer,
    summarise,
    transfer_parameters,
    write_transfer,
)
from flocktwin.testbed.house import make_house
from flocktwin.testbed.weather import load_weather
from flocktwin.twin import layout as T
from flocktwin.twin.params import nominal_params


def test_dts_and_retention_by_hand():
    # the reference design's 0.92: RMSE_transfer 8 % of the baseline's
    assert domain_transfer_score(0.08, 1.0) == pytest.approx(0.92, abs=1e-12)
    assert domain_transfer_score(1.2, 1.2) == 0.0
    assert domain_transfer_score(3.0, 1.5) == pytest.approx(-1.0, abs=1e-12)  # worse than the blueprint
    assert math.isnan(domain_transfer_score(0.5, 0.0))
    # accuracy = 1 / RMSE: 0.5 K on A, 0.625 K on B -> (1/0.625) / (1/0.5) = 0.8
    assert retention_ratio(0.5, 0.625) == pytest.approx(0.8, abs=1e-12)
    assert retention_ratio(0.5, 0.4) == pytest.approx(1.25, abs=1e-12)
    assert math.isnan(retention_ratio(0.5, 0.0))


def test_transfer_parameters_carry_factors_onto_b():
    p_nom_a = np.ones(T.NP)
    p_nom_b = np.full(T.NP, 2.0)
    p_cal_a = p_nom_a.copy()
    p_cal_a[T.P_CA] = 1.5  # fitted 1.5 x A's blueprint
    p_cal_a[T.P_VENT_EFF] = 0.8
    p_cal_a[T.P_QSW] = 9.0  # not a fitted parameter: B keeps its blueprint value
    p = transfer_parameters(p_cal_a, p_nom_a, p_nom_b)
    assert p[T.P_CA] == pytest.approx(3.0)
    assert p[T.P_VENT_EFF] == pytest.approx(1.6)
    assert p[T.P_QSW] == 2.0
    assert p.shape == (T.NP,)


def _fake_scores(rmse: dict[str, float]) -> dict:
    return {name: {h: {v: {"rmse": r} for v in VARIABLES} for h in HORIZONS_MIN} for name, r in rmse.items()}


def test_summarise_against_hand_values():
    score_a = _fake_scores({"hybrid": 0.5})
    score_b = _fake_scores(
        {"physics_only": 2.0, "calibrated": 1.5, "transfer": 1.0, "finetune_1d": 0.55, "finetune_3d": 0.5}
    )
    s = summarise(score_a, score_b, [0.0, 1.0, 3.0])
    r = s["t_air"]["1h"]
    assert r["dts"] == pytest.approx(0.5)  # 1 - 1.0 / 2.0
    assert r["retention"] == pytest.approx(0.5)  # 0.5 / 1.0
    assert r["rmse"] == {
        "source_a": 0.5,
        "baseline": 2.0,
        "transfer_physics": 1.5,
        "transfer": 1.0,
        "finetune_1d": 0.55,
        "finetune_3d": 0.5,
    }
    assert r["finetune"]["days"] == [0.0, 1.0, 3.0]
    assert r["finetune"]["dts"] == pytest.approx([0.5, 0.725, 0.75])
    assert r["finetune"]["retention"] == pytest.approx([0.5, 0.5 / 0.55, 1.0])
    assert case_name(0.0) == "transfer" and case_name(7.0) == "finetune_7d"


def test_curtain_preset_differs_in_kind():
    cur, ref = load_preset("curtain"), load_preset("default")
    d = cur.design_view()
    eq = d.equipment
    assert eq.tunnel_fans.count == 0 and ref.equipment.tunnel_fans.count > 0
    assert eq.pads.area_m2 == 0 and eq.tunnel_opening_m2 == 0
    assert eq.heaters.forced_air_count == 0 and eq.heaters.brooder_count > 0
    assert (d.geometry.length_m, d.geometry.width_m, d.flock.birds_placed) == (150.0, 12.0, 20000)
    assert d.envelope.ceiling_rsi < ref.envelope.ceiling_rsi and cur.envelope.leakage_area_m2 > 1.0
    assert d.site.weather_source == "miami"
    p = nominal_params(d)
    assert p[T.P_QTU] == 0.0 and p[T.P_QSW] > 0.0
    assert p[T.P_V] == pytest.approx(150 * 12 * 3.0)  # the blueprint's volume


def test_curtain_house_weather_and_rbc_without_tunnel():
    cfg = load_preset("curtain")
    w = load_weather(cfg.weather, cfg.geometry, cfg.scenario.start, 30.0)
    # pvlib's Miami TMY2 (WBAN 12839): 25.8 N; a January mean well above Greensboro's ~4 C
    assert w.latitude == pytest.approx(25.8, abs=0.05)
    assert 15.0 < float(np.mean(w.hourly[: 24 * 30, 0])) < 26.0
    house = make_house(cfg, 1)
    ctl = load_controller("rbc")
    ctl.reset(controller_context(house.spec, house.design))
    temps = {s.name: 32.0 for s in house.spec.measurements}
    u = ctl.step(0.0, temps)
    # hot house without tunnel fans: every side-wall fan, inlets open, no tunnel
    assert u["fan_sidewall"] == 100.0 and u["inlet"] == 100.0 and u["fan_tunnel"] == 0.0


def test_tiny_transfer_run_writes_a_well_formed_report(tmp_path):
    """A few hours per flock, two epochs: the structure of the report, not its values."""
    rep, nets = run_transfer(
        load_preset("default"),
        load_preset("curtain"),
        seed=1,
        calib_hours=7.0,
        test_hours=8.0,
        finetune_days=(0.0, 0.25),
        epochs=2,
        max_windows=10,
    )
    paths = write_transfer(rep, nets, tmp_path)
    data = json.loads((tmp_path / "transfer.json").read_text())
    assert (tmp_path / "transfer.png").read_bytes()[:4] == b"\x89PNG"
    assert set(nets) == {"source", "transfer", "finetune_0.25d"}
    assert len(paths) == 2 + len(nets)
    for v in VARIABLES:
        for h in HORIZONS_MIN:
            r = data["variables"][v][h]
            assert set(r["rmse"]) == {"source_a", "baseline", "transfer_physics", "transfer", "finetune_0.25d"}
            assert all(np.isfinite(x) and x >= 0 for x in r["rmse"].values())
            # the report's DTS and retention are its own RMSEs' (1e-12: the same float arithmetic)
            assert r["dts"] == pytest.approx(1 - r["rmse"]["transfer"] / r["rmse"]["baseline"], abs=1e-12)
            assert r["retention"] == pytest.approx(r["rmse"]["source_a"] / r["rmse"]["transfer"], abs=1e-12)
            assert r["finetune"]["days"] == [0.0, 0.25]
    meta = data["meta"]
    assert meta["target"]["tunnel_fans"] == 0 and meta["source"]["tunnel_fans"] > 0
    assert meta["target"]["weather"] == "miami"
    # the transferred network reads its heater feature against B's capacity
    assert nets["transfer"].heater_kw == pytest.approx(load_preset("curtain").equipment.heaters.capacity_kw)


def test_cli_transfer_bad_input_exits_2(tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["transfer", "--out", str(tmp_path), "--days", "one"])
    assert r.exit_code == 2 and "--days" in r.output
    r = runner.invoke(app, ["transfer", "--out", str(tmp_path), "--test-hours", "5"])
    assert r.exit_code == 2 and "--test-hours" in r.output
    r = runner.invoke(app, ["transfer", "--out", str(tmp_path), "--target", "nosuch"])
    assert r.exit_code == 2 and "nosuch" in r.output
