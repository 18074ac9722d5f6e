"""The weekly heat decomposition (study/phase3.heat_balance_by_week) closes the house's books."""

import numpy as np
import pytest

from flocktwin.config import load_preset
from flocktwin.study.phase3 import BALANCE_TERMS, heat_balance_by_week
from flocktwin.testbed import layout as TL
from flocktwin.testbed.house import make_house


def test_the_terms_cover_every_energy_accumulator_once():
    named = [k for keys in BALANCE_TERMS.values() for k in keys]
    assert sorted(named) == sorted(k for k in dir(TL) if k.startswith("B_E_"))


def test_per_period_terms_sum_to_the_change_in_stored_heat():
    cfg = load_preset("default", {"scenario": {"days": 1}})
    house = make_house(cfg, seed=3)
    o = house.oracle()
    snaps, stores = [o.accumulators()[1]], [o.storage()["energy_j"]]
    for period in range(2):  # two "weeks" of 6 h each, different commands
        for k in range(36):
            house.advance({"heater": 250.0 if period == 0 else 40.0, "fan_sidewall": 15.0 + 5 * (k % 3)}, 600.0)
        snaps.append(o.accumulators()[1])
        stores.append(o.storage()["energy_j"])
    out = heat_balance_by_week(snaps)
    for n in (1, 2):
        terms = [out[f"balance_kwh_week_{n}_{t}"] for t in BALANCE_TERMS]
        gross = np.abs(terms).sum()
        # 1e-9 of the gross flows: the conservation suite's tolerance (its residuals are ~1e-12)
        assert sum(terms) == pytest.approx((stores[n] - stores[n - 1]) / 3.6e6, abs=1e-9 * gross)
        assert out[f"balance_kwh_week_{n}_heaters"] > 0 and out[f"balance_kwh_week_{n}_ventilation"] < 0
