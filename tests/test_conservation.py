"""Conservation: over a simulated day the change in storage equals the integrated boundary
flows, for energy, water, CO2, NH3 in air and litter nitrogen (issue: within 0.1 %)."""

import numpy as np
import pytest

from conftest import constant_weather, house_with
from flocktwin.config import load_preset
from flocktwin.testbed.house import make_house


def _check(house, drive):
    o = house.oracle()
    s0 = o.storage()
    drive(house)
    s1 = o.storage()
    b = o.balances()
    terms = np.abs(list(b["energy_terms"].values())).sum()
    pairs = [
        ("energy_j", "energy_in_j", terms),
        ("water_kg", "water_in_kg", None),
        ("co2_m3", "co2_in_m3", None),
        ("nh3_m3", "nh3_in_m3", None),
        ("litter_n_kg", "litter_n_in_kg", None),
    ]
    for store, flow, scale in pairs:
        change = s1[store] - s0[store]
        # relative to the gross throughput (or the change itself): 0.1 % as the issue asks;
        # explicit Euler with matched accumulators closes to rounding, far inside that
        ref = scale if scale is not None else max(abs(change), abs(b[flow]), 1e-12)
        assert abs(change - b[flow]) <= 1e-3 * ref, (store, change, b[flow])


def test_closure_winter_day_real_weather():
    cfg = load_preset("default", {"scenario": {"days": 2}})
    house = make_house(cfg, seed=2)

    def drive(h):
        for k in range(24 * 6):  # change commands every 10 minutes
            heat = 300.0 if k % 3 else 60.0
            h.advance({"heater": heat, "fan_sidewall": 20.0 + 10 * (k % 4), "inlet": 30.0}, 600.0)

    _check(house, drive)


def test_closure_hot_day_tunnel_pads_and_condensation():
    cfg = load_preset("default", {"flock": {"birds_placed": 25_000}})
    house = house_with(cfg, constant_weather(t_out=33.0, rh=45.0, wind=3.0))
    house.G[1] = 2.5  # 2.5 kg birds (set directly: this test is about bookkeeping)

    def drive(h):
        for k in range(24):
            h.advance(
                {
                    "fan_tunnel": 100.0 if k % 2 else 55.0,
                    "pad": 100.0 if k < 16 else 0.0,
                    "fan_sidewall": 0.0,
                    "inlet": 0.0,
                },
                3600.0,
            )

    _check(house, drive)
    assert house.kpi[9] > 0  # fans ran


def test_closure_cold_saturated_air_condenses():
    house = house_with(load_preset("default"), constant_weather(t_out=-5.0, rh=100.0))

    def drive(h):
        h.advance({"heater": 0.0, "fan_sidewall": 0.0, "inlet": 0.0}, 86400.0)

    _check(house, drive)
    assert house.bal[8] > 0  # latent heat of condensation was booked


@pytest.mark.parametrize("days", [1.0])
def test_nh3_litter_pool_only_loses_what_the_air_gains(days):
    house = house_with(load_preset("default"), constant_weather(t_out=5.0))
    house.advance({"heater": 200.0, "fan_sidewall": 17.0, "inlet": 20.0}, days * 86400.0)
    b = house.bal
    # kg N emitted from litter equals kg NH3 entering the air x 14/17
    from flocktwin.testbed import layout as L

    assert b[L.B_N_EMIT_KGN] == pytest.approx(house.kpi[L.K_NH3_EMIT_KG] * 14.007 / 17.031, rel=1e-9)
