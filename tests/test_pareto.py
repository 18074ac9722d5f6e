"""The Pareto front's matched-welfare comparison (study/pareto.py), on synthetic points."""

import pytest

from flocktwin.study.pareto import ParetoPoint, dominance, energy_at_matched_welfare


def _pt(ctl: str, setting: float, hours: float, kwh: float) -> ParetoPoint:
    return ParetoPoint(ctl, setting, {"nh3_hours_over_20ppm": hours, "energy_total_kwh": kwh})


def test_matched_welfare_interpolates_the_non_dominated_front():
    front = [_pt("mpc", 12, 0.0, 200.0), _pt("mpc", 16, 10.0, 150.0), _pt("mpc", 20, 30.0, 130.0)]
    # linear between (10 h, 150) and (30 h, 130): 140 kWh at 20 h; exact arithmetic
    assert energy_at_matched_welfare(front, 20.0) == pytest.approx(140.0, abs=1e-12)
    # a dominated point (more hours and more energy) must not bend the front
    assert energy_at_matched_welfare([*front, _pt("mpc", 18, 20.0, 180.0)], 20.0) == pytest.approx(140.0, abs=1e-12)
    # outside the front's range there is no matched point
    assert energy_at_matched_welfare(front, 31.0) is None


def test_dominance_ratio_is_mpc_energy_over_the_baselines_at_its_welfare():
    pts = [
        _pt("mpc", 12, 0.0, 200.0),
        _pt("mpc", 20, 20.0, 100.0),
        _pt("curve_aq", 11, 10.0, 200.0),  # MPC at 10 h: 150 -> 0.75
        _pt("curve_aq", 17, 40.0, 90.0),  # beyond the MPC front
    ]
    d = dominance(pts)
    assert d["mpc_over_aq_11"] == pytest.approx(0.75, abs=1e-12)
    assert d["mpc_over_aq_17"] is None
