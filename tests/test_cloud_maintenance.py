"""Sensor-drift detection (cloud/maintenance.py) on synthetic hourly means whose truth is
known: six sensors with fixed offsets along the house (the tunnel's gradient), a shared
diurnal swing, noise of 0.05 K (hourly means of 1-Hz samples of a 0.2-K sensor), and one
sensor drifting at a known rate from a known hour. The testbed evaluation (seeded drifts
in the simulated house, precision, recall, delay, rate error) is `flocktwin bench drift`,
its figures in docs/cloud.md."""

from __future__ import annotations

import numpy as np
import pytest

from flocktwin.cloud.maintenance import hinge_fit, sensor_drift


def _stats(hours=96, drift=None, seed=0):
    rng = np.random.default_rng(seed)
    k = np.arange(hours)
    offsets = np.array([-1.5, -0.7, 0.0, 0.1, 0.2, 0.15])
    m = 22.0 + 1.5 * np.sin(2 * np.pi * k / 24)[:, None] + offsets + rng.normal(0, 0.05, (hours, 6))
    if drift is not None:
        j, start, rate = drift
        m[:, j] += rate * np.maximum(0.0, k + 1 - start)  # an hour's mean ends at k + 1
    return [{"t": 3600.0 * (h + 1), "signals": {f"temp_{i + 1}": {"mean": float(m[h, i])} for i in range(6)}}
            for h in range(hours)]  # fmt: skip


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("rate", [0.03, 0.05, 0.08])
def test_a_drifting_sensor_is_found_with_its_rate(rate, seed):
    found = sensor_drift(_stats(drift=(2, 40, rate), seed=seed))
    assert [f.sensor for f in found] == ["temp_3"]  # and no other
    f = found[0]
    # found once the offset passes 0.3 K with the 6 hours before past 0.15 K: 0.3 K / rate plus at most
    # the 6-h window, +-2 h for the 0.05-K noise (measured: 7-15 h for these rates)
    delay_h = f.t_detect / 3600.0 - 40
    assert 0.3 / rate - 2.0 <= delay_h <= 0.3 / rate + 8.0, delay_h
    # the hinge fit sees 7-15 hours of the drift under 0.05-K noise: within 40 % (measured: 1-35 %)
    assert f.rate_per_h == pytest.approx(rate, rel=0.4)
    assert f.calibration_due_t == f.t_detect  # past the 0.2-K accuracy at detection


def test_no_drift_no_finding_and_small_groups_are_not_judged():
    for seed in range(5):
        assert sensor_drift(_stats(seed=seed)) == []
    two = [{"t": r["t"], "signals": {k: v for k, v in r["signals"].items() if k in ("temp_1", "temp_2")}}
           for r in _stats(drift=(0, 40, 0.1))]  # fmt: skip
    assert sensor_drift(two) == []  # two sensors cannot tell which one drifts


def test_hinge_fit_recovers_rate_and_onset():
    k = np.arange(30, dtype=float)
    rate, onset = hinge_fit(0.3 + 0.07 * np.maximum(0.0, k - 12))
    assert rate == pytest.approx(0.07, abs=1e-9) and onset == 12
