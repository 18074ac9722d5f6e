"""Equipment that makes welfare affordable (issue 13): heat-recovery ventilators and a litter
acidifier, in the testbed and in the twin.

References: the testbed's own books (energy, water, CO2, NH3 and litter N close to 1e-9 of
the throughput, as in test_conservation.py), the acid's stoichiometry (NaHSO4, 120.06 g per
mole of H+, binds 14.007 g of ammoniacal N), the HRVs' rated power, and central finite
differences for the twin's Jacobians."""

import numpy as np
import pytest

from conftest import constant_weather, house_with
from flocktwin.config import load_preset
from flocktwin.testbed import layout as L
from flocktwin.twin import layout as T
from flocktwin.twin.model import f, jacobians
from flocktwin.twin.params import nominal_params

REL_TOL = 1e-9  # the conservation suite's tolerance (measured residuals ~1e-12)


def _books(o, s0, s1):
    b = o.balances()
    terms = np.abs(list(b["energy_terms"].values())).sum()
    out = {}
    for store, flow, scale in (
        ("energy_j", "energy_in_j", terms),
        ("water_kg", "water_in_kg", None),
        ("co2_m3", "co2_in_m3", None),
        ("nh3_m3", "nh3_in_m3", None),
        ("litter_n_kg", "litter_n_in_kg", None),
    ):
        change = s1[store] - s0[store]
        ref = scale if scale is not None else max(abs(change), abs(b[flow]), 1e-12)
        out[store] = abs(change - b[flow]) / ref
    return out


def _run(preset: str, hours: float, cmd: dict, t_out: float = 0.0, overrides: dict | None = None):
    cfg = load_preset(preset, overrides or {})
    house = house_with(cfg, constant_weather(t_out=t_out))
    o = house.oracle()
    s0 = o.storage()
    house.advance(cmd, hours * 3600.0)
    return house, o, s0, o.storage()


HOURS = 12.0  # long enough for the stores to move, short for the suite's time budget

# 10 % side-wall command asks ~2.6 m³/s of the as-built fans: within the HRVs' 5.6 m³/s
SMALL_VENT = {"heater": 250.0, "fan_sidewall": 10.0, "inlet": 20.0}


@pytest.fixture(scope="module")
def hrv_day():
    return _run("hrv", HOURS, SMALL_VENT)


@pytest.fixture(scope="module")
def plain_day():
    return _run("default", HOURS, SMALL_VENT)


def test_hrv_books_close(hrv_day):
    _, o, s0, s1 = hrv_day
    for store, rel in _books(o, s0, s1).items():
        assert rel <= REL_TOL, (store, rel)


def test_hrv_carries_the_small_flow_alone_at_its_rated_power(hrv_day):
    # asked less than their capacity, the HRVs deliver all of it: the side-wall fans stand
    # still, and the fan energy is the HRVs' rated power x the delivered share of their flow
    _, o, _, _ = hrv_day
    P = o.params()
    q_req = 0.10 * P.sw_n * P.sw_q0
    assert q_req < P.hrv_q
    k, _ = o.accumulators()
    per_s = P.hrv_kw * 1e3 * q_req / P.hrv_q  # [W]
    # the fans start after their dead time and reach 10 % within one 1-s step (20 %/s)
    delay = load_preset("hrv").equipment.sidewall_fans.delay_s
    run_s = HOURS * 3600.0 - delay
    assert (run_s - 1.0) * per_s <= k[L.K_FAN_J] <= run_s * per_s * (1 + 1e-9)  # 1e-9: summation rounding


def test_hrv_keeps_the_house_warmer_on_the_same_heat(hrv_day, plain_day):
    # same heat, same air exchange: the HRV house loses (1 - eff) of the stream's sensible heat
    # instead of all of it, so it ends warmer. Steady state of the stream alone: the gain is
    # rho cp q eff dT; the house's conductance to outside bounds how much warmer it gets.
    t_hrv = hrv_day[1].zone_state()["t_air_c"].mean()
    t_plain = plain_day[1].zone_state()["t_air_c"].mean()
    assert t_hrv > t_plain + 0.5, (t_hrv, t_plain)


def test_hrv_stands_still_in_tunnel_mode():
    _, o, _, _ = _run("hrv", 2.0, {"heater": 0.0, "fan_tunnel": 30.0, "fan_sidewall": 10.0}, t_out=0.0)
    P = o.params()
    k, _ = o.accumulators()
    hrv_only = 2 * 3600.0 * P.hrv_kw * 1e3 * (0.10 * P.sw_n * P.sw_q0) / P.hrv_q
    # the side-wall fans run instead of the HRVs: their power, not the HRVs'
    assert abs(k[L.K_FAN_J] - hrv_only) > 0.05 * hrv_only


# --- the litter acidifier


@pytest.fixture(scope="module")
def acid_days():
    cmd = {"heater": 200.0, "fan_sidewall": 17.0, "inlet": 20.0}
    # a low rate (5.8 g N/m², below the litter's 15 g/m² of TAN at placement), so that the acid
    # is spent within minutes and the release after it is seen
    low = {"equipment": {"litter_treatment": {"rate_kg_m2": 0.05}}}
    return {
        "plain": _run("default", HOURS, cmd, t_out=5.0),
        "acid": _run("acidifier", HOURS, cmd, t_out=5.0),
        "low": _run("acidifier", HOURS, cmd, t_out=5.0, overrides=low),
    }


def test_acidifier_books_close(acid_days):
    for name in ("acid", "low"):
        _, o, s0, s1 = acid_days[name]
        for store, rel in _books(o, s0, s1).items():
            assert rel <= REL_TOL, (name, store, rel)


def test_acid_binds_no_more_than_its_stoichiometry(acid_days):
    cfg = load_preset("acidifier")
    area = cfg.geometry.length_m * cfg.geometry.width_m
    cap = 0.49 * area * 14.007 / 120.06  # kg N: one mole of NaHSO4 binds one mole of NH3
    for name, rate in (("acid", 0.49), ("low", 0.05)):
        _, o, _, _ = acid_days[name]
        assert o.params().acid_cap.sum() == pytest.approx(cap * rate / 0.49, rel=1e-12)
        bound = o.zone_state()["bound_n_kg"].to_numpy()
        assert np.all(bound <= o.params().acid_cap * (1 + 1e-12)), name
    # the low rate is spent: every zone's capacity is used (to 1e-6)
    _, o, _, _ = acid_days["low"]
    assert o.zone_state()["bound_n_kg"].sum() == pytest.approx(o.params().acid_cap.sum(), rel=1e-6)


def test_acid_stops_emission_while_it_lasts_and_not_after(acid_days):
    emitted = {n: d[1].accumulators()[0][L.K_NH3_EMIT_KG] for n, d in acid_days.items()}
    # while acid is left, the litter's free TAN is bound within minutes: < 5 % of the untreated
    # emission over 12 h, because the first ~20 min (two binding time constants of 10 min)
    # emit at the untreated rate: 20 / 720 = 2.8 % (measured 2.5 %)
    assert emitted["acid"] < 0.05 * emitted["plain"], emitted
    # once spent, the TAN left over and formed after it is free again: the low rate emits at
    # least half of what the untreated house does (it bound 5.8 of the 15 g N/m² at the start)
    # and ten times the still-acid house
    assert emitted["low"] > 0.5 * emitted["plain"] and emitted["low"] > 10 * emitted["acid"], emitted


# --- the twin reads both from the blueprint


def test_twin_reads_the_hrvs_from_the_blueprint():
    p0 = nominal_params(load_preset("default").design_view())
    p1 = nominal_params(load_preset("hrv").design_view())
    assert p0[T.P_HRV_Q] == 0.0
    assert p1[T.P_HRV_Q] == pytest.approx(4 * 1.4) and p1[T.P_HRV_EFF] == pytest.approx(0.60)


@pytest.mark.parametrize("u_sw", [0.08, 0.5])  # within and beyond the HRVs' capacity
def test_twin_hrv_jacobians_match_finite_differences(u_sw):
    p = nominal_params(load_preset("hrv").design_view())
    x = np.array([28.0, 15.0, 2500.0, 18.0, 9.0, 0.4, 1.05, 0.9, 0.6, 0.9, 8.0])
    u = np.zeros(T.NU)
    u[T.U_SW], u[T.U_HT] = u_sw, 120.0
    w = np.array([2.0, 3.5, 0.5, 0.0, 5.3, 1.0])  # age off the table's daily knots
    A, B, E = jacobians(0.0, x, u, w, p)
    for M, v, idx in ((A, x, 0), (B, u, 1), (E, w, 2)):
        J = np.zeros_like(M)
        for j in range(len(v)):
            hstep = 1e-6 * max(abs(v[j]), 1.0)
            vp, vm = v.copy(), v.copy()
            vp[j] += hstep
            vm[j] -= hstep
            a_p, a_m = [x, u, w], [x, u, w]
            a_p[idx], a_m[idx] = vp, vm
            J[:, j] = (f(0.0, *a_p, p) - f(0.0, *a_m, p)) / (2 * hstep)
        # as test_twin_model.py: central differences ~1e-8 relative, 1e-5 allows for rounding
        scale = np.maximum(np.abs(J), 1e-12 + 1e-6 * np.abs(J).max())
        ok = np.abs(M - J) <= 1e-5 * scale + 1e-13
        if idx == 1:  # any tunnel command stops the HRVs: a step at u_tu = 0, no derivative there
            ok[:, T.U_TU] = True
        assert np.all(ok), (idx, np.argwhere(~ok))
    # and the recovery is there: the same point without HRVs cools faster
    p0 = p.copy()
    p0[T.P_HRV_Q] = 0.0
    assert f(0.0, x, u, w, p)[T.X_TA] > f(0.0, x, u, w, p0)[T.X_TA]


# --- the equipped comparison's bookkeeping (no simulation)


def test_equipment_comparisons_pair_seeds_within_an_option():
    from flocktwin.study.equipment import KEYS, EquipmentResult, EquipmentRun

    def run(opt, ctl, seed, energy, nh3):
        k = dict.fromkeys(KEYS, 1.0) | {"energy_total_kwh": energy, "nh3_hours_over_20ppm": nh3}
        return EquipmentRun(option=opt, controller=ctl, seed=seed, kpis=k)

    res = EquipmentResult(days=42.0, seeds=(1, 2), options=("default", "package"))
    res.runs = [
        run("default", "curve_aq", 1, 200.0, 10.0),
        run("default", "curve_aq", 2, 100.0, 20.0),
        run("default", "mpc", 1, 100.0, 4.0),
        run("default", "mpc", 2, 100.0, 6.0),
        run("package", "curve_aq", 1, 100.0, 2.0),
        run("package", "curve_aq", 2, 50.0, 2.0),
        run("package", "mpc", 1, 80.0, 0.0),
        run("package", "mpc", 2, 25.0, 1.0),
    ]
    c = res.comparisons()
    # ratios of paired seeds, then their mean (hand values): (100/200 + 100/100) / 2
    assert c["default.mpc_vs_curve_aq"]["energy_total_kwh_ratio"] == pytest.approx(0.75)
    assert c["default.mpc_vs_curve_aq"]["energy_total_kwh_ratio_min"] == pytest.approx(0.5)
    assert c["package.mpc_vs_curve_aq"]["energy_total_kwh_ratio"] == pytest.approx((0.8 + 0.5) / 2)
    assert c["package.mpc_vs_curve_aq"]["nh3_hours_over_20ppm_difference"] == pytest.approx((-2 - 1) / 2)
    # one controller against itself on the base house, never across controllers
    assert c["package.mpc_vs_default"]["energy_total_kwh_ratio"] == pytest.approx((0.8 + 0.25) / 2)
    assert c["package.curve_aq_vs_default"]["energy_total_kwh_ratio"] == pytest.approx(0.5)
    assert "default.mpc_vs_default" not in c
