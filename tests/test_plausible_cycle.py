"""Full 42-day cycles on Greensboro weather: plausible ranges against field data."""

import numpy as np
import pytest

from flocktwin.config import load_preset
from flocktwin.control import load_controller
from flocktwin.study.closed_loop import run_closed_loop

pytestmark = [pytest.mark.slow, pytest.mark.heavy]


@pytest.fixture(scope="module")
def jan_rbc():
    return run_closed_loop(load_preset("default"), load_controller("rbc"), seed=1)


@pytest.fixture(scope="module")
def jan_curve():
    return run_closed_loop(load_preset("default"), load_controller("curve"), seed=1)


def _daily(res, col):
    ts = res.timeseries()
    return ts.groupby((ts.t_s // 86400).astype(int))[col].mean()


def test_january_rbc_ranges(jan_rbc):
    k = jan_rbc.kpis
    nh3 = _daily(jan_rbc, "true_nh3_ppm")
    # winter minimum ventilation: tens of ppm (Czarick & Fairchild; Wheeler 2003 cold weather)
    assert 20.0 < nh3.max() < 300.0
    co2 = _daily(jan_rbc, "true_co2_ppm")
    assert 420.0 < co2.min() and co2.max() < 10_000.0
    t = _daily(jan_rbc, "true_t_bird_air_c")
    assert 12.0 < t.min() and t.max() < 35.0
    # the static RBC ignores age: chicks are cold, so the age-based TNZ is poor
    assert k["time_in_tnz_pct"] < k["time_in_fixed_band_pct"]
    assert 1800.0 < k["final_body_weight_g"] < 3200.0
    assert 1.0 < k["mortality_pct"] < 15.0
    # US winter flock: roughly 1,000-4,000 US gal of propane in a 40 x 500 ft house
    assert 3_800.0 < k["fuel_litres"] < 16_000.0


def test_january_curve_controller_matches_field_performance(jan_curve):
    k = jan_curve.kpis
    # Ross 308 objectives: 2,998 g and FCR 1.53 at 42 d under good management (within 10 %)
    assert k["final_body_weight_g"] == pytest.approx(2998.0, rel=0.10)
    assert k["fcr"] == pytest.approx(1.53, rel=0.10)
    assert k["mortality_pct"] < 6.0
    assert k["time_in_tnz_pct"] > 80.0


def test_nh3_per_bird_per_flock_published_range(jan_curve):
    # Wheeler et al. 2006 (12 US houses): ~0.031 g/bird/d per day of age, ~27 g/bird per 42 d;
    # Lacey et al. 2003: 31 g/bird per 7-week flock. Published range ~20-35 g.
    k = jan_curve.kpis
    assert 20.0 <= k["nh3_emitted_g_per_bird"] <= 35.0
    em = _daily(jan_curve, "true_nh3_emission_g_s") * 86400.0 / 25_000.0
    slope = np.polyfit(em.index.to_numpy(), em.to_numpy(), 1)[0]
    assert 0.024 <= slope <= 0.040  # Wheeler: 0.024 (new litter) to 0.038 (built-up)


def _tunnel_run() -> dict[str, float]:
    """A July curve-controller month (seed 2): rows with the tunnel above half, and the mean
    fan-end minus pad-end air temperature and CO2 over them."""
    cfg = load_preset("default", {"scenario": {"start": "2021-07-10", "days": 30}})
    res = run_closed_loop(cfg, load_controller("curve"), seed=2)
    ts = res.timeseries()
    tun = ts[ts["u_fan_tunnel"] > 50]
    return {
        "rows": float(len(tun)),
        "dt": float((tun["true_t_air_c_z6"] - tun["true_t_air_c_z1"]).mean()),
        "dco2": float((tun["true_co2_ppm_z6"] - tun["true_co2_ppm_z1"]).mean()),
        "water": float(res.kpis["cooling_water_m3"]),
    }


@pytest.fixture(scope="module", autouse=True)
def tunnel_month():
    """Started in a worker process when the module starts, so that it runs beside the
    January fixtures on a second core."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=1) as ex:
        yield ex.submit(_tunnel_run)


def test_zones_form_a_gradient_in_tunnel_mode(tunnel_month):
    r = tunnel_month.result()
    assert r["rows"] > 100
    # air warms and gathers CO2/NH3 from the pad end to the fan end
    assert r["dt"] > 0.5
    assert r["dco2"] > 20.0
    assert r["water"] > 0.0
