"""EKF consistency on the testbed: time-averaged NIS per measurement group and NEES of
air temperature, CO2 and NH3 against the true house means (scoring code), with the 95 %
chi-square band of a mean of N one-degree-of-freedom terms."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from flocktwin.config.models import HouseConfig
from flocktwin.control import controller_context, load_controller
from flocktwin.testbed.house import make_house
from flocktwin.testbed.weather import GHI
from flocktwin.twin import layout as T
from flocktwin.twin.observe import Observer, start_ekf
from flocktwin.twin.params import nominal_params


def run_consistency(cfg: HouseConfig, days: float = 4.0, seed: int = 3, warmup_h: float = 3.0) -> dict:
    house = make_house(cfg, seed)
    ctl = load_controller("rbc")
    ctl.reset(controller_context(house))
    names = [s.name for s in house.spec.measurements]
    p = nominal_params(cfg, house.weather.annual_mean_c, house.weather.pressure_pa)
    obs = Observer.for_config(cfg, names, house.weather.pressure_pa)
    y = house.advance({}, 1.0)
    ekf = None
    nees = []
    for k in range(int(days * 288)):
        u = ctl.step(house.t, y.latest())
        y = house.advance(u, 300.0)
        U, W, Y = obs.arrays(names, y.values, house.weather.at(y.t, GHI))
        if ekf is None:
            ekf = start_ekf(obs, Y, W, p, cfg.flock.birds_placed)
        ekf.run(U, W, Y)
        if k * 300.0 >= warmup_h * 3600.0:
            Z = house.oracle().zone_state()
            err = np.array(
                [ekf.x[T.X_TA] - Z.t_air_c.mean(), ekf.x[T.X_CO2] - Z.co2_ppm.mean(), ekf.x[T.X_NH3] - Z.nh3_ppm.mean()]
            )
            var = np.array([ekf.P[T.X_TA, T.X_TA], ekf.P[T.X_CO2, T.X_CO2], ekf.P[T.X_NH3, T.X_NH3]])
            nees.append(err**2 / var)
    assert ekf is not None
    n = len(nees)
    ne = np.array(nees)
    nis = ekf.mean_nis()
    return {
        "nis": {g: float(v) for g, v in zip(("t", "rh", "co2", "nh3"), nis, strict=True)},
        "nees": {g: float(v) for g, v in zip(("t_air", "co2", "nh3"), ne.mean(axis=0), strict=True)},
        "band_95": [float(chi2.ppf(0.025, n) / n), float(chi2.ppf(0.975, n) / n)],
        "n_nees": n,
        "meta": {"days": days, "seed": seed, "controller": "rbc", "start": str(cfg.scenario.start)},
    }
