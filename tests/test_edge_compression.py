"""Edge data reduction: statistics against numpy, deadband, swinging door with a strict
error bound, and reconstruction of a testbed temperature trace within sensor accuracy."""

import numpy as np
import pytest

from flocktwin.config import load_preset
from flocktwin.edge.compression import deadband, hourly_stats, reconstruct, swinging_door
from flocktwin.testbed.house import make_house


def test_hourly_stats_match_numpy():
    rng = np.random.default_rng(0)
    v = rng.normal(20, 1, 3600)
    v[::100] = np.nan
    s = hourly_stats(v)
    ok = v[np.isfinite(v)]
    assert s["mean"] == pytest.approx(ok.mean()) and s["var"] == pytest.approx(ok.var())
    assert s["p90"] == pytest.approx(np.percentile(ok, 90)) and s["n"] == ok.size


def test_deadband_keeps_changes_and_heartbeat():
    t = np.arange(100.0)
    v = np.zeros(100)
    v[50:] = 1.0
    k = deadband(t, v, dev=0.5, max_gap_s=30.0)
    assert list(k) == [0, 30, 50, 80]


@pytest.mark.parametrize("error", [0.05, 0.2, 1.0])
def test_swinging_door_bound_is_strict(error):
    rng = np.random.default_rng(int(error * 100))
    t = np.cumsum(rng.uniform(0.5, 2.0, 5000))
    v = np.cumsum(rng.normal(0, 0.05, 5000)) + 2 * np.sin(t / 300) + rng.normal(0, 0.03, 5000)
    v[rng.random(5000) < 0.02] = np.nan
    kt, kv = swinging_door(t, v, error, max_gap_s=600.0)
    ok = np.isfinite(v)
    err = np.abs(reconstruct(kt, kv, t[ok]) - v[ok])
    assert err.max() <= error * (1 + 1e-9)  # the guarantee, to rounding
    assert np.all(np.diff(kt) <= 600.0 + 2.0)


def test_testbed_trace_rebuilt_within_sensor_accuracy():
    house = make_house(load_preset("default"), seed=2)
    y = house.advance({"heater": 150.0, "fan_sidewall": 17.0, "inlet": 20.0}, 6 * 3600.0)
    t = y.t
    v = y.column("temp_3")
    # the 1-min trace the cloud should rebuild, within SHT31 accuracy (0.2 °C)
    kt, kv = swinging_door(t, v, error=0.1, max_gap_s=900.0)
    m = np.arange(60, len(t), 60)
    rebuilt = reconstruct(kt, kv, t[m])
    assert np.abs(rebuilt - v[m]).max() <= 0.1 + 1e-9
    assert len(kt) < len(t) / 20  # at least 20:1 on a 1-Hz temperature channel
