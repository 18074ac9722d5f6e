"""Published management tables that the controllers, the edge and the twin look up.

These are what a farm manager reads off the breeder's and integrator's guides, not the
testbed's physics: the testbed keeps its own copy in ``testbed/physics/birds.py`` so that
truth and twin share no code.

- Ross 308 whole-house brooding target air temperature (Ross Broiler Handbook 2018).
- Ross 308 as-hatched weekly body weight (Aviagen performance objectives 2022).
- Aviagen (2018) minimum ventilation per bird by body weight.
- SKOV chill factors by age (relative wind-chill sensitivity).
"""

from __future__ import annotations

import numpy as np

TARGET_DAYS = np.array([0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 70], dtype=float)
TARGET_C = np.array([30, 28, 27, 26, 25, 24, 23, 22, 21, 20, 20], dtype=float)
WEIGHT_DAYS = np.arange(0, 57, 7, dtype=float)
WEIGHT_KG = np.array([0.044, 0.213, 0.533, 1.012, 1.616, 2.296, 2.998, 3.681, 4.318])
MINVENT_KG = np.array([0.05, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0])
MINVENT_M3_H = np.array([0.080, 0.514, 0.864, 1.171, 1.453, 1.72, 1.969, 2.444])
CHILL_DAYS = np.array([0, 7, 14, 21, 28, 35, 42, 49, 70], dtype=float)
CHILL_FACTOR = np.array([8.0, 7.0, 6.0, 4.5, 3.5, 3.3, 3.0, 2.5, 2.5])


def target_temperature(age_d: float) -> float:
    """Ross target air temperature for the flock age. [°C]"""
    return float(np.interp(age_d, TARGET_DAYS, TARGET_C))


def expected_weight(age_d: float) -> float:
    """Ross expected body weight, linear between weekly objectives. [kg]"""
    return float(np.interp(age_d, WEIGHT_DAYS, WEIGHT_KG))


def minimum_ventilation(weight_kg: float) -> float:
    """Aviagen minimum ventilation rate per bird. [m³/h]"""
    return float(np.interp(weight_kg, MINVENT_KG, MINVENT_M3_H))


def chill_factor(age_d: float) -> float:
    """SKOV chill factor for the flock age. [-]"""
    return float(np.interp(age_d, CHILL_DAYS, CHILL_FACTOR))


CHILL_SLOPE_PER_FACTOR = 2.0 / 3.0  # the SKOV factor scaled to 2 K/(m/s) at six weeks [K/(m/s)]


def chill_slope(age_d):
    """Felt-temperature drop per m/s of air speed: the SKOV factor times
    ``CHILL_SLOPE_PER_FACTOR`` (works on arrays). [K/(m/s)]"""
    return CHILL_SLOPE_PER_FACTOR * np.interp(age_d, CHILL_DAYS, CHILL_FACTOR)


def welfare_band(welfare, age_d: float) -> tuple[float, float]:
    """The admissible air-temperature band of a ``WelfareConfig`` for the flock age: the
    Ross target minus/plus its margins, or the fixed band preset. [°C]"""
    if welfare.tnz_mode == "fixed":
        return float(welfare.fixed_band_c[0]), float(welfare.fixed_band_c[1])
    t = target_temperature(age_d)
    return t - welfare.tnz_below_k, t + welfare.tnz_above_k
