"""Fidelity of the truth model against independent references: litter drying, the NH3
transfer path, the week-1 bird heat, and the seasonality of NH3 emission.

Every bound is a published value, a conservation law or an analytic solution; its source
and the reason for its tolerance sit next to the assertion. Where the model cannot meet
a cited bound the test is a strict xfail with the measured figure in the reason.
"""

import numpy as np
import pytest

from flocktwin.config import load_preset
from flocktwin.testbed.params import DROPPINGS_WATER_PER_FEED
from flocktwin.testbed.physics import ammonia, birds, psychro

RHO_CP = 1.2 * 1006.0  # J/(m³ K), air at ~20 °C


def _floor():
    return load_preset("default").floor


def _porosity(fl):
    return 1.0 - fl.litter_dry_density_kg_m3 / fl.litter_particle_density_kg_m3


def _r_vapour(fl, mc, t_c):
    return ammonia.litter_vapour_resistance(
        mc,
        t_c,
        fl.litter_depth_m,
        _porosity(fl),
        fl.litter_critical_moisture_wb,
        fl.litter_dry_bedding_moisture_wb,
        fl.litter_surface_resistance_s_m,
    )


# ---------------------------------------------------------------- litter water and drying


def test_litter_water_activity_matches_dunlop_2016():
    # Dunlop, McAuley, Blackall & Stuetz (2016) J. Environ. Manage. 172:201-206 [V, abstract]:
    # Aw 0.71 at 10 % MC (fresh pine shavings), 0.95 reached at only 22-33 % MC, 1.0 at 60 %.
    # tolerance 0.02 at 10 %: the abstract quotes two digits
    assert ammonia.litter_water_activity(0.10) == pytest.approx(0.71, abs=0.02)
    assert ammonia.litter_water_activity(0.22) <= 0.95 <= ammonia.litter_water_activity(0.33)
    assert ammonia.litter_water_activity(0.60) >= 0.99  # "1.0", two digits
    # the old law 1 - exp(-6 mc_db) gave 0.49 at 10 % and 0.82 at 22 %: outside both
    mc_db = 0.10 / 0.90
    assert 1.0 - np.exp(-6.0 * mc_db) < 0.69


def test_dry_layer_and_its_resistance_are_the_analytic_receding_front():
    fl = _floor()
    L, mcc, mcd = fl.litter_depth_m, fl.litter_critical_moisture_wb, fl.litter_dry_bedding_moisture_wb
    assert ammonia.dry_layer_depth(mcc + 0.05, L, mcc, mcd) == 0.0  # wet surface: constant-rate drying
    assert ammonia.dry_layer_depth(mcd - 0.02, L, mcc, mcd) == L  # dry through the depth
    mid = 0.5 * (mcc + mcd)
    assert ammonia.dry_layer_depth(mid, L, mcc, mcd) == pytest.approx(0.5 * L, rel=1e-12)
    # Millington & Quirk (1961) dry porous medium: D_eff = D eps^(4/3); float rounding only
    eps, d = 0.9, 2.5e-5
    assert ammonia.layer_resistance(0.04, eps, d) == pytest.approx(0.04 / (d * eps ** (4.0 / 3.0)), rel=1e-12)


def _preheat_litter(mc0, law):
    """Litter moisture after UGA's 48 h preheat: 24 h at 24 °C, then 24 h at 33 °C (70-80 °F,
    then 90-95 °F, Czarick, Dunlop & Fairchild 2020), RH 30 %, litter at air temperature
    (forced-air heat), still air h = 3.375 W/m²K (the kernel's h_in at 0.15 m/s)."""
    fl = _floor()
    dry = fl.litter_depth_m * fl.litter_dry_density_kg_m3  # kg/m²
    water = dry * mc0 / (1.0 - mc0)
    r_air = RHO_CP / 3.375
    for minute in range(48 * 60):
        t = 24.0 if minute < 24 * 60 else 33.0
        mc = water / (water + dry)
        rv_air = psychro.saturation_pressure(t) * 0.30 / (psychro.R_VAP * (t + 273.15))
        if law == "new":
            aw = ammonia.litter_water_activity(mc)
            r = r_air + _r_vapour(fl, mc, t)
        else:  # the law before this change: 1 - exp(-6 mc_db), a fixed 300 s/m
            aw = 1.0 - np.exp(-6.0 * water / dry)
            r = r_air + 300.0
        rv_s = psychro.saturation_pressure(t) * aw / (psychro.R_VAP * (t + 273.15))
        water -= 60.0 * (rv_s - rv_air) / r
    return water / (water + dry)


@pytest.mark.parametrize("mc0", [0.25, 0.30, 0.35])
def test_preheat_drying_rate_matches_uga(mc0):
    # Cited drying rate: a house preheated ~48 h brings litter left by a flock (25-35 % at the
    # end of a flock, Czarick & Fairchild 2012) to "approximately 15 - 20 %" before placement
    # (Czarick, Dunlop & Fairchild 2020, UGA Poultry Housing Tips 33(1)) [V]. Tolerance:
    # 2 points either side for "approximately".
    assert 0.13 <= _preheat_litter(mc0, "new") <= 0.22  # 15.4, 16.8, 18.5 %


def test_old_litter_law_failed_the_preheat_rate():
    # the one-layer law before this change (Aw 1 - exp(-6 mc_db), fixed 300 s/m) dried the
    # same litter to 8.8 and 11.1 % from 25 and 30 %: the bound above can fail
    assert _preheat_litter(0.25, "old") < 0.13
    assert _preheat_litter(0.30, "old") < 0.13


# ---------------------------------------------------------------- NH3 transfer


def _kg_m_h(fl, mc, v, t_c=25.0):
    h = 3.0 + 2.5 * v  # the kernel's h_in (envelope defaults h_inside 3.0, 2.5 per m/s)
    return 3600.0 * ammonia.mass_transfer_coefficient(RHO_CP / h, _r_vapour(fl, mc, t_c), t_c)


def test_envelope_defaults_behind_the_h_used_here():
    env = load_preset("default").envelope
    assert (env.h_inside_w_m2k, env.h_inside_per_ms) == (3.0, 2.5)


def test_nh3_transfer_coefficient_in_liu_range():
    # Liu et al. (Trans. ASABE; chamber and wind tunnel on broiler litter) [V, abstract]:
    # K_G 1.11-27.64 m/h. Checked over the litter the testbed visits with birds (20-45 % MC)
    # and bird-level air speeds from still air to full tunnel (0.15-3 m/s).
    fl = _floor()
    for mc in (0.20, 0.25, 0.30, 0.45):
        for v in (0.15, 0.5, 1.0, 2.0, 3.0):
            assert 1.11 <= _kg_m_h(fl, mc, v) <= 27.64


def test_nh3_air_speed_response_bounded_by_the_measured_exponent():
    # The only measured velocity exponent found: emission ~ v^0.26 in a scale model of a
    # dairy-cow house (Trans. ASAE 40(3):713-720, 1997) [V, abstract]. From still air (0.15 m/s)
    # to full tunnel (3 m/s) on wet litter (no dry layer: the strongest air-speed response).
    fl = _floor()
    bound = (3.0 / 0.15) ** 0.26  # 2.18
    ratio = _kg_m_h(fl, 0.35, 3.0) / _kg_m_h(fl, 0.35, 0.15)
    assert 1.0 < ratio <= bound
    # the old law k0 [0.5 + 0.5 (v_litter/0.3)^0.8], v_litter = 0.3 v, exceeded it
    old = lambda v: 0.5 + 0.5 * (0.3 * v / 0.3) ** 0.8  # noqa: E731
    assert old(3.0) / old(0.15) > bound


def test_initial_built_up_litter_pools_within_litter_nitrogen():
    # Miles et al. (2015) ASABE paper 152152501, four Mississippi houses on litter reused for
    # 8-30 flocks: total N 2.76 +- 0.54 % of the litter [V, abstract]. The calibrated initial
    # uric-acid and ammoniacal N pools must fit inside the lower end (2.76 - 0.54 %).
    fl = _floor()
    n_total_g_m2 = fl.litter_depth_m * fl.litter_dry_density_kg_m3 * 1000.0 * (0.0276 - 0.0054)
    assert fl.initial_uric_n_g_m2 + fl.initial_tan_g_m2 < n_total_g_m2


# ---------------------------------------------------------------- week-1 bird heat

H_FG = psychro.H_FG


def _week1_path():
    """Ross 308 body mass and target temperature through days 0-7 (10-min grid)."""
    w = birds.ross_daily_weight_table(70)
    t = np.arange(0, 7 * 144) / 144.0 + 1.0 / 288.0
    m = np.exp(np.interp(t, np.arange(71), np.log(w))) / 1000.0
    target = np.array([birds.ross_target_temperature(x) for x in t])
    return m, target


def _kernel_week1_heat(m, target):
    """The kernel's animal-level total and sensible heat per bird at the Ross target
    temperature (activity and huddling at their mean of ~1), as kernel.py computes them."""
    tot = np.array([birds.cigr_total_heat(mm, tt) for mm, tt in zip(m, target, strict=True)])
    frac = np.array([birds.cigr_sensible_fraction(birds.comfort_referenced_temperature(tt, tt)) for tt in target])
    sens = np.minimum(tot * frac / 0.83, 0.95 * tot)
    return tot, sens


def test_week1_total_heat_within_first_law_band():
    # First law: heat = metabolisable energy eaten - energy retained in gain.
    # Intake days 1-7 and gain 44 -> 213 g: Ross 308 objectives (the testbed's tables).
    # ME of broiler starter 12.4-12.8 MJ/kg (isoenergetic Ross 308 diets; secondary page [S]).
    # Energy of gain: body protein 154-182 g/kg and fat 53-101 g/kg, 5.45 and 8.95 kcal/g
    # (The dynamics of body composition and body energy content in broilers, Poult. Sci. 2019,
    # 98(2):866-877) [V, abstract] -> 5.49-7.93 kJ/g. The band spans both ranges.
    intake = birds.ross_daily_intake_table(70)[1:8].sum()
    w = birds.ross_daily_weight_table(70)
    gain = w[7] - w[0]
    s = 7 * 86400.0 / 1000.0  # W -> kJ per week
    lo = (intake * 12.4 - gain * 1.896 * 4.184) / s
    hi = (intake * 12.8 - gain * 1.313 * 4.184) / s
    m, target = _week1_path()
    tot, _ = _kernel_week1_heat(m, target)
    assert lo <= tot.mean() <= hi  # 1.73 W in 1.17-1.96 W
    # Xin et al. (2001): modern broilers up to 31 % above older data at 0.4 kg [V]. Carried
    # down to week 1 it would break the first law: it is not applied below 0.4 kg.
    assert 1.31 * tot.mean() > hi


def test_week1_bird_evaporation_within_the_chicks_water_balance():
    # Conservation of the chick's water over days 0-7: it cannot evaporate more than it drinks
    # plus its metabolic water, less the water retained in gain and excreted in droppings.
    # Drinking: ~340 ml per chick by day 7 (Czarick, Mou & Fairchild 2020, UGA, 22 houses) [V].
    # Metabolic water <= 0.032 g/kJ (carbohydrate oxidation, the upper end; fat 0.027).
    # Water in gain >= 683 g/kg (body water 683-751 g/kg, Poult. Sci. 2019, 98(2):866) [V].
    # Droppings: the testbed's own 0.5 kg water per kg feed (what its litter receives).
    # Every term is taken at the end that allows the most evaporation.
    m, target = _week1_path()
    tot, sens = _kernel_week1_heat(m, target)
    week = 7 * 86400.0
    hp_kj = tot.mean() * week / 1000.0
    intake = birds.ross_daily_intake_table(70)[1:8].sum()
    w = birds.ross_daily_weight_table(70)
    water_max = 340.0 + 0.032 * hp_kj - 0.683 * (w[7] - w[0]) - DROPPINGS_WATER_PER_FEED * intake
    evaporated = (tot - sens).mean() * week / H_FG * 1000.0  # g
    assert evaporated <= water_max  # 160 g <= 175 g
    # CIGR's split read at the air temperature (the testbed before this change) evaporated
    # 220 g: more water than the chicks had
    hpu = np.array([birds.hpu_per_bird(mm) for mm in m])
    old_sens = np.minimum(hpu * np.array([birds.cigr_sensible_per_hpu(tt) for tt in target]) / 0.83, 0.95 * tot)
    assert (tot - old_sens).mean() * week / H_FG * 1000.0 > water_max


def test_comfort_referenced_split_leaves_grown_birds_unchanged():
    # from day 27 the Ross target is 20 °C: the split is CIGR's at the air temperature
    for t in (15.0, 20.0, 28.0, 35.0):
        tr = birds.comfort_referenced_temperature(t, birds.ross_target_temperature(30.0))
        assert tr == t
        assert birds.cigr_sensible_fraction(tr) * birds.cigr_total_per_hpu(t) == pytest.approx(
            birds.cigr_sensible_per_hpu(t), rel=1e-12
        )


# ---------------------------------------------------------------- NH3 seasonality (full cycles)

SEASONS = {"winter": "2021-01-10", "summer": "2021-07-01"}
SEEDS = (1, 2)


@pytest.fixture(scope="module")
def cycles():
    """Per season and seed (curve controller, default preset as drawn, seeds 1-2): the daily
    NH3 emission [g/bird/d] (divided by the birds placed, as in test_plausible_cycle) and the
    daily mean litter moisture [wet basis] for days 0-41."""
    from concurrent.futures import ProcessPoolExecutor

    jobs = [(season, start, seed) for season, start in SEASONS.items() for seed in SEEDS]
    # four independent 42-day cycles on two cores (deterministic per seed, so order-free)
    with ProcessPoolExecutor(max_workers=2) as ex:
        rows = list(ex.map(_cycle, [start for _, start, _ in jobs], [seed for _, _, seed in jobs]))
    return {(season, seed): r for (season, _, seed), r in zip(jobs, rows, strict=True)}


def _cycle(start, seed):
    from flocktwin.control import load_controller
    from flocktwin.study.closed_loop import run_closed_loop

    cfg = load_preset("default", {"scenario": {"start": start, "seed": seed}})
    res = run_closed_loop(cfg, load_controller("curve"), seed=seed)
    lg = res.house.oracle().log()
    day = (lg.t_s // 86400).astype(int)
    daily = lg.groupby(day)[["nh3_emission_g_s", "litter_mc_wb"]].mean().to_numpy()[:42]
    return {"rate": daily[:, 0] * 86400.0 / cfg.flock.birds_placed, "mc": daily[:, 1]}


@pytest.fixture(scope="module")
def season_rates(cycles):
    return {s: np.mean([cycles[s, seed]["rate"] for seed in SEEDS], axis=0) for s in SEASONS}


def _slope(r):
    return np.polyfit(np.arange(len(r)), r, 1)[0]


@pytest.mark.slow
@pytest.mark.heavy
def test_nh3_slope_in_wheeler_range_in_both_seasons(season_rates):
    # Wheeler et al. (2006) Trans. ASABE 49(5):1495, 12 houses, built-up litter: farm slopes
    # 0.028, 0.034, 0.038 g bird-1 d-1 per day of age, 0.031 +- 0.001 overall; no seasonal
    # trend in emission rate [V]. The season-to-season slope ratio must stay inside the
    # farm-to-farm spread (0.038/0.028), which holds the seasons Wheeler pooled.
    w, s = _slope(season_rates["winter"]), _slope(season_rates["summer"])
    assert 0.028 <= w <= 0.038
    assert 0.028 <= s <= 0.038  # 0.0304 and 0.0378 (seeds 1-2 means)
    assert max(w, s) / min(w, s) <= 0.038 / 0.028


@pytest.mark.slow
@pytest.mark.heavy
@pytest.mark.xfail(
    strict=True,
    reason="summer emits 1.37x the winter per bird placed (28.8 vs 21.1 g, mean of seeds 1-2), just above"
    " the 1.36 of Wheeler's farm spread. Replaying the litter chemistry on the logged drivers, the"
    " winter's litter moisture (0.26-0.28 vs 0.36-0.38 wet basis at day 41, pad-cooled humid air),"
    " bird-level air speed (0.15 vs ~1.4 m/s in weeks 4-6) or litter temperature (24 vs 26 °C in the"
    " last week) closes 2.8-3.5, 2.7-2.8 and 0.7-1.6 g of the 7.5-8 g gap; no cited law found that"
    " removes them",
)
def test_nh3_emission_per_bird_similar_in_both_seasons(season_rates):
    # Wheeler et al. (2006): "similar emission rates at a given bird age ... across the seasons"
    # [V]; Lacey et al.: inside T and RH not significant, 31 g/bird per grow-out [V]. Tolerance:
    # the farm-to-farm spread of Wheeler's slopes, 0.038/0.028 = 1.36, on the flock's rate.
    w, s = season_rates["winter"].sum(), season_rates["summer"].sum()
    assert max(w, s) / min(w, s) <= 0.038 / 0.028


@pytest.mark.slow
@pytest.mark.heavy
@pytest.mark.xfail(
    strict=True,
    reason="January, seeds 1-2: the litter is at 10.3 and 10.9 % on day 7 (from 18.0 and 19.4 %; 7.0 and"
    " 8.8 % before the falling-rate law): brooders put half their heat into the one-layer litter"
    " (31-32 °C) under ~40 % RH air, and even with the dry layer through the full depth the"
    " evaporation matches the chicks' droppings near 10 %; no wet-droppings crust, no"
    " partial-house brooding in the model",
)
def test_week1_litter_stays_above_the_uga_preheat_level_in_january(cycles):
    # UGA: litter is brought to "approximately 15 - 20 %" by preheating (Czarick, Dunlop &
    # Fairchild 2020) and the in-flock goal is 20-25 % (Czarick & Fairchild 2012) [V]; with
    # chicks adding droppings the litter should not dry below the preheat level in week 1.
    # Tolerance: 2 points below 15 % for "approximately".
    for seed in SEEDS:
        assert cycles["winter", seed]["mc"][7] >= 0.13
