"""Direct-vent heaters (issue 13): no combustion products in the house, more fuel per kWh.

References: the books of the testbed's own balances (energy, water and CO2 close to 1e-9,
as in test_conservation.py) and the combustion stoichiometry C3H8 + 5 O2 -> 3 CO2 + 4 H2O."""

import pytest

from flocktwin.config import load_preset
from flocktwin.testbed import layout as L
from flocktwin.testbed.house import make_house
from flocktwin.twin import layout as T
from flocktwin.twin.params import nominal_params


def _day(preset: str):
    cfg = load_preset(preset, {"scenario": {"days": 1}})
    house = make_house(cfg, seed=2)
    o = house.oracle()
    s0 = o.storage()
    for k in range(24 * 6):
        house.advance({"heater": 300.0 if k % 3 else 60.0, "fan_sidewall": 20.0, "inlet": 30.0}, 600.0)
    return cfg, o, s0, o.storage()


@pytest.fixture(scope="module")
def days():
    return {p: _day(p) for p in ("default", "vented")}


def test_vented_books_close_and_no_combustion_products_enter(days):
    _, o, s0, s1 = days["vented"]
    b = o.balances()
    for store, flow in (("water_kg", "water_in_kg"), ("co2_m3", "co2_in_m3")):
        # 1e-9 relative: the conservation suite's tolerance (rounding is ~1e-12)
        change = s1[store] - s0[store]
        assert abs(change - b[flow]) <= 1e-9 * max(abs(change), abs(b[flow])), store
    raw = o.params()  # kernel parameters: test code may read the truth
    assert raw.heater_products == 0.0 and raw.heater_eff == pytest.approx(0.80)


def test_vented_heaters_burn_fuel_at_the_lhv_over_their_efficiency(days):
    for preset, eff in (("default", 1.0), ("vented", 0.80)):
        cfg, o, _, _ = days[preset]
        k, _ = o.accumulators()
        lhv = cfg.equipment.heaters.fuel_lhv_mj_kg * 1e6
        # fuel [kg] = heat delivered [J] / (LHV x efficiency), both summed per step: 1e-9 covers
        # the rounding of two separate sums over 86,400 steps (seen: 2e-12)
        assert k[L.K_FUEL_KG] == pytest.approx(k[L.K_HEAT_J] / (lhv * eff), rel=1e-9), preset


def test_combustion_water_and_co2_follow_the_stoichiometry_only_when_unvented(days):
    # C3H8 + 5 O2 -> 3 CO2 + 4 H2O: 4 x 18.015 / 44.10 kg water per kg propane
    _, o_u, _, _ = days["default"]
    _, o_v, _, _ = days["vented"]
    (k_u, b_u), (_, b_v) = o_u.accumulators(), o_v.accumulators()
    assert b_u[L.B_W_COMB] == pytest.approx(k_u[L.K_FUEL_KG] * 4 * 18.015 / 44.10, rel=1e-6)
    assert b_v[L.B_W_COMB] == 0.0
    # CO2 from the sources (birds + heaters): the unvented house has the heaters' 3 mol CO2 per
    # mol propane (1.84 kg/m3) more; 2 %: the birds' CO2 differs a little between the rooms
    comb_m3 = k_u[L.K_FUEL_KG] * 3 * 44.01 / 44.10 / 1.84
    assert b_u[L.B_C_SRC] - b_v[L.B_C_SRC] == pytest.approx(comb_m3, rel=0.02)


def test_the_twin_reads_the_vent_from_the_blueprint():
    for preset, present in (("default", True), ("vented", False)):
        design = load_preset(preset).design_view()
        p = nominal_params(design)
        assert (p[T.P_HEAT_CO2] > 0) == present and (p[T.P_HEAT_H2O] > 0) == present, preset
