"""The two-sensor gas rule (issue 13): a drift on one of only two gas sensors is held against
the higher reading, with a maintenance event; agreeing sensors never trigger it.

References: the exponential mean's analytic lag behind a ramp (tau), the rule's own
thresholds and sustain time, and the pure step function against the stateful class."""

import math

import numpy as np
import pytest

from flocktwin.config import load_preset
from flocktwin.control.gas_guard import SUSTAIN_S, TAU_S, TwoSensorGuard, guard_step, guards_for, threshold
from flocktwin.twin import layout as T

ACC = 1.5  # the NH3 datasheet accuracy of the default house [ppm]


def _guard():
    return TwoSensorGuard(channels=("nh3_1", "nh3_2"), accuracy=ACC, state_index=T.X_NH3)


def _feed(g, a, b, t0=0.0, dt=1.0):
    t = t0 + dt * np.arange(len(a))
    g.observe(t, np.column_stack([a, b]))
    return t[-1] + dt


def test_agreeing_sensors_within_their_datasheet_never_trigger():
    rng = np.random.default_rng(4)
    g = _guard()
    n = 8 * 3600
    truth = 15.0 + 3.0 * np.sin(np.arange(n) / 3600.0)
    # offsets at the datasheet's +-accuracy, of opposite sign (the widest honest pair), noise 0.3
    _feed(g, truth + ACC + rng.normal(0, 0.3, n), truth - ACC + rng.normal(0, 0.3, n))
    assert g.events == [] and not g.active
    assert g.margin(np.full(T.NX, 1.0)) == 0.0


def test_a_drifting_sensor_raises_one_event_when_the_analytic_lag_says():
    g = _guard()
    rate = 3.0 / 3600.0  # ppm/s: the low sensor drifts down at 3 ppm/h from t = 1 h
    n = 6 * 3600
    t = np.arange(n, dtype=float)
    a = np.full(n, 15.0)
    b = 15.0 - rate * np.clip(t - 3600.0, 0.0, None)
    _feed(g, a, b)
    assert [e.code for e in g.events] == ["GAS_SENSORS_DISAGREE"]
    # the slow mean lags a ramp by tau: it crosses the threshold max(3 x 1.5, 15 % of 15) = 4.5
    # ppm at 1 h + 4.5 / rate + tau, and the event follows one sustain time later
    thr = threshold(ACC, 15.0)
    assert thr == pytest.approx(4.5)
    expected = 3600.0 + thr / rate + TAU_S + SUSTAIN_S
    # 2 min: the lag is exactly tau only once the ramp has run for several tau (here 6)
    assert g.events[0].t_s == pytest.approx(expected, abs=120.0)
    # the welfare bound is tightened by the higher reading's excess over the estimate (an EKF
    # that averaged the two), not left at the average
    x = np.full(T.NX, 1.0)
    x[T.X_NH3] = 9.0
    assert g.margin(x) == pytest.approx(15.0 - 9.0, abs=1e-6)
    # an estimate already above both readings is never loosened
    x[T.X_NH3] = 30.0
    assert g.margin(x) == 0.0


def test_agreement_ends_the_event_with_hysteresis():
    g = _guard()
    n = 4 * 3600
    t_next = _feed(g, np.full(n, 15.0), np.full(n, 5.0))  # 10 ppm apart: a fault
    assert g.active
    # recalibrated: now 3 ppm apart, below the 4.5 threshold but above half of it: still out
    t_next = _feed(g, np.full(n, 15.0), np.full(n, 12.0), t0=t_next)
    assert g.active and [e.code for e in g.events] == ["GAS_SENSORS_DISAGREE"]
    _feed(g, np.full(n, 15.0), np.full(n, 14.5), t0=t_next)
    assert not g.active and [e.code for e in g.events] == ["GAS_SENSORS_DISAGREE", "GAS_SENSORS_AGREE"]


def test_a_dropped_sensor_keeps_its_mean_and_raises_nothing():
    g = _guard()
    n = 3 * 3600
    b = np.full(n, 15.2)
    b[600:] = np.nan  # dropout after 10 min
    _feed(g, np.full(n, 15.0), b)
    assert g.events == [] and g.mean[1] == pytest.approx(15.2)


def test_pure_step_and_class_agree():
    rng = np.random.default_rng(1)
    y = rng.normal(15.0, 2.0, (500, 2))
    y[rng.random((500, 2)) < 0.1] = np.nan
    m, s = np.zeros(2), np.zeros(2, dtype=bool)
    for row in y:
        m, s = guard_step(m, s, row, 1.0)
    g = _guard()
    _feed(g, y[:, 0], y[:, 1])
    assert np.array_equal(g.mean, m) and np.array_equal(g.seen, s)
    # the exponential mean's weight per 1-s step
    assert 1.0 - math.exp(-1.0 / TAU_S) == pytest.approx(1.0 / TAU_S, rel=1e-3)


def test_guards_only_where_a_gas_has_exactly_two_sensors():
    design = load_preset("default").design_view()
    names = [f"nh3_{i + 1}" for i in range(2)] + [f"co2_{i + 1}" for i in range(2)] + ["temp_1"]
    groups = {"nh3_": (design.sensors.nh3.accuracy, T.X_NH3), "co2_": (design.sensors.co2.accuracy, T.X_CO2)}
    got = guards_for(names, groups)
    assert sorted(g.channels for g in got) == [("co2_1", "co2_2"), ("nh3_1", "nh3_2")]
    assert guards_for([*names, "nh3_3"], groups)[0].channels == ("co2_1", "co2_2")
