"""Broiler bioenergetics, growth targets, thermal comfort.

Heat production: CIGR (2002), *Heat and moisture production at animal and house
levels*, 4th report of Working Group on Climatization of Animal Houses (Pedersen &
Sällvik eds.), via Aarnink (2018), CIGR Journal 20(1).

Two versions of the CIGR sensible-heat formula for broilers on litter circulate:

    A:  phi_s = 0.61 * [1000 + 20 (20 - t)] - 0.228 t**2      (per hpu)
    B:  phi_s = 0.61 * [1000 + 20 (20 - t) - 0.228 t**2]

We use A. It follows the pattern CIGR uses for every species, a*[1000 + k(20-t)] - f(t),
with the quadratic outside the bracket, and it is physically consistent: its sensible
heat falls to zero at t = 40.0 °C, just below broiler body temperature (~41 °C), where
dry heat loss must vanish. B keeps positive sensible loss up to 46 °C, above body
temperature, which is impossible for dry heat transfer.
"""

from __future__ import annotations

import numpy as np

from flocktwin._jit import njit

# Ross 308 as-hatched performance objectives (Aviagen 2022), body weight [g] at days
# 0, 7, ..., 56.
ROSS_WEEK_DAYS = np.arange(0, 57, 7, dtype=np.float64)
ROSS_WEEK_WEIGHT_G = np.array([44, 213, 533, 1012, 1616, 2296, 2998, 3681, 4318], dtype=np.float64)
# Daily feed intake [g/bird/d] on days 1..56 (same source).
ROSS_DAILY_INTAKE_G = np.array(
    [
        12,
        16,
        20,
        24,
        27,
        31,
        35,
        39,
        44,
        48,
        52,
        57,
        62,
        67,
        72,
        77,
        83,
        88,
        94,
        100,
        105,
        111,
        117,
        122,
        128,
        134,
        139,
        145,
        150,
        156,
        161,
        166,
        171,
        176,
        180,
        185,
        189,
        193,
        197,
        201,
        204,
        207,
        211,
        213,
        216,
        219,
        221,
        223,
        225,
        227,
        229,
        230,
        231,
        233,
        233,
        234,
    ],
    dtype=np.float64,
)
# Ross Broiler Handbook (2018), whole-house brooding at 60-70 % RH: target air temperature.
ROSS_TARGET_DAYS = np.array([0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 70], dtype=np.float64)
ROSS_TARGET_C = np.array([30, 28, 27, 26, 25, 24, 23, 22, 21, 20, 20], dtype=np.float64)
# Aviagen Ross pocket guide / Broiler Management Handbook (2018), Mitchell/SRUC formula: the
# dry-bulb temperature that gives the target (apparent equivalent) temperature at each RH,
# by body weight. Rows: body weight [g]; columns: RH [%]; values [°C].
RH_TARGET_WEIGHT_G = np.array([44, 100, 180, 290, 425, 590, 790, 1015, 1260, 1530], dtype=np.float64)
RH_TARGET_RH_PCT = np.array([40.0, 50.0, 60.0, 70.0])
RH_TARGET_C = np.array(
    [
        [36.0, 33.2, 30.8, 29.2],
        [33.7, 31.2, 28.9, 27.3],
        [32.5, 29.9, 27.7, 26.0],
        [31.3, 28.6, 26.7, 25.0],
        [30.2, 27.8, 25.7, 24.0],
        [29.0, 26.8, 24.8, 23.0],
        [27.7, 25.5, 23.6, 21.9],
        [26.9, 24.7, 22.7, 21.3],
        [25.7, 23.5, 21.7, 20.2],
        [24.8, 22.7, 20.7, 19.3],
    ]
)
# SKOV chill factors by age (relative wind-chill sensitivity), days and factor.
CHILL_DAYS = np.array([0, 7, 14, 21, 28, 35, 42, 49, 70], dtype=np.float64)
CHILL_FACTOR = np.array([8.0, 7.0, 6.0, 4.5, 3.5, 3.3, 3.0, 2.5, 2.5], dtype=np.float64)

# CO2 per heat-production unit (1 hpu = 1 kW total heat), Pedersen et al. (2008) Table 6.
CO2_ANIMAL_M3_H_HPU = 0.165
CO2_HOUSE_SMALL_M3_H_HPU = 0.170  # birds < 0.5 kg, incl. manure
CO2_HOUSE_LARGE_M3_H_HPU = 0.180  # birds >= 0.5 kg, incl. manure


def ross_daily_weight_table(max_day: int = 70) -> np.ndarray:
    """Daily body weight [g] for days 0..max_day by monotone cubic interpolation of the weekly
    objectives (PCHIP on log weight, linear extrapolation of daily gain past day 56)."""
    from scipy.interpolate import PchipInterpolator

    f = PchipInterpolator(ROSS_WEEK_DAYS, np.log(ROSS_WEEK_WEIGHT_G))
    days = np.arange(0, max_day + 1, dtype=np.float64)
    inside = days <= 56
    w = np.empty_like(days)
    w[inside] = np.exp(f(days[inside]))
    gain56 = np.exp(f(56.0)) - np.exp(f(55.0))
    w[~inside] = np.exp(f(56.0)) + gain56 * (days[~inside] - 56.0)
    return w


def ross_daily_intake_table(max_day: int = 70) -> np.ndarray:
    """Feed intake [g/bird/d] for days 0..max_day (day 0 takes day 1's value; flat after 56)."""
    out = np.empty(max_day + 1)
    for d in range(max_day + 1):
        out[d] = ROSS_DAILY_INTAKE_G[min(max(d, 1), 56) - 1]
    return out


@njit(cache=True)
def cigr_total_per_hpu(t_c):
    """Total heat per heat-production unit at temperature t_c (1000 at 20 °C). [W/hpu]"""
    t = np.minimum(np.maximum(t_c, -10.0), 40.0)
    return 1000.0 + 20.0 * (20.0 - t)


@njit(cache=True)
def cigr_sensible_per_hpu(t_c):
    """House-level sensible heat per hpu, broilers on litter (CIGR form A), >= 0. [W/hpu]"""
    t = np.minimum(np.maximum(t_c, -10.0), 45.0)
    return np.maximum(0.61 * (1000.0 + 20.0 * (20.0 - t)) - 0.228 * t * t, 0.0)


@njit(cache=True)
def cigr_sensible_fraction(t_c):
    """House-level sensible share of the total heat, CIGR form A at t_c. [-]"""
    return cigr_sensible_per_hpu(t_c) / cigr_total_per_hpu(t_c)


@njit(cache=True)
def comfort_referenced_temperature(t_c, target_c):
    """Air temperature relative to the flock's comfort temperature, on the grown bird's scale. [°C]

    CIGR's sensible/latent split falls with temperature because birds above their
    thermoneutral zone shed heat by panting; the split was fitted on growing birds whose
    comfort lies near 20 °C. The thermoneutral zone moves down by ~10 K over the first weeks
    (critical temperature 35 °C in weeks 1-2, 30 °C in weeks 3-6, 25 °C in weeks 7-8 for
    broilers in calorimeters, scilit record "heat production ... Tetra B" [V, abstract];
    Cobb 500: CT = 22.46 + 13.37 exp(-0.4906 BW) [V, abstract]); Ross places chicks at
    30 °C, finishing birds at 20 °C. A chick at 30 °C is thermoneutral, not heat-stressed:
    its split is read at t - (target - 20 °C). The total heat keeps the actual temperature:
    the first law (Ross intake minus the energy retained in gain) bounds the week-1 total,
    and CIGR's value already lies near the top of that bound (tests/test_fidelity.py).

    t_c: air temperature. [°C]; target_c: the age's comfort (Ross target) temperature. [°C]
    """
    return t_c - (target_c - ROSS_TARGET_C[-1])


@njit(cache=True)
def hpu_per_bird(mass_kg):
    """Heat-production units per bird: 10.62 m**0.75 W at 20 °C over 1000 W. [hpu]"""
    return 10.62 * mass_kg**0.75 / 1000.0


@njit(cache=True)
def cigr_total_heat(mass_kg, t_c):
    """Total heat production per bird, CIGR (2002) with the poultry temperature correction.

    mass_kg: live weight. [kg]; t_c: air temperature (correction clipped to -10..40 °C). [°C]
    returns: total heat. [W/bird]
    """
    return hpu_per_bird(mass_kg) * cigr_total_per_hpu(t_c)


@njit(cache=True)
def cigr_sensible_heat_house(mass_kg, t_c):
    """Sensible heat, broilers on litter at house level (CIGR form A, see module doc).

    mass_kg: live weight. [kg]; t_c: air temperature. [°C]
    returns: sensible heat, >= 0. [W/bird]
    """
    return hpu_per_bird(mass_kg) * cigr_sensible_per_hpu(t_c)


@njit(cache=True)
def ross_target_temperature(age_d):
    """Ross 308 target air temperature for whole-house brooding. [°C]"""
    return np.interp(age_d, ROSS_TARGET_DAYS, ROSS_TARGET_C)


def humidity_adjusted_target(body_mass_g, rh_pct):
    """Ross's humidity-adjusted target dry-bulb temperature (:data:`RH_TARGET_C`), bilinear
    in body weight and RH; outside the table (40-70 % RH, 44-1530 g) its edge applies. [°C]

    body_mass_g: mean body weight [g]; rh_pct: relative humidity at bird level [%]; arrays
    broadcast."""
    m = np.clip(np.asarray(body_mass_g, dtype=float), RH_TARGET_WEIGHT_G[0], RH_TARGET_WEIGHT_G[-1])
    rh = np.clip(np.asarray(rh_pct, dtype=float), RH_TARGET_RH_PCT[0], RH_TARGET_RH_PCT[-1])
    i = np.clip(np.searchsorted(RH_TARGET_WEIGHT_G, m, side="right") - 1, 0, RH_TARGET_WEIGHT_G.size - 2)
    j = np.clip(np.searchsorted(RH_TARGET_RH_PCT, rh, side="right") - 1, 0, RH_TARGET_RH_PCT.size - 2)
    a = (m - RH_TARGET_WEIGHT_G[i]) / (RH_TARGET_WEIGHT_G[i + 1] - RH_TARGET_WEIGHT_G[i])
    b = (rh - RH_TARGET_RH_PCT[j]) / (RH_TARGET_RH_PCT[j + 1] - RH_TARGET_RH_PCT[j])
    T = RH_TARGET_C
    return (1 - a) * ((1 - b) * T[i, j] + b * T[i, j + 1]) + a * ((1 - b) * T[i + 1, j] + b * T[i + 1, j + 1])


@njit(cache=True)
def chill_slope(age_d):
    """Wind-chill slope for the flock age (see :func:`wind_chill`). [K/(m/s)]"""
    return 2.0 * np.interp(age_d, CHILL_DAYS, CHILL_FACTOR) / 3.0


@njit(cache=True)
def wind_chill_from_slope(slope, air_speed_m_s, t_c):
    """Wind chill given the age slope. [K]"""
    v = np.minimum(np.maximum(air_speed_m_s - 0.2, 0.0), 3.8)
    fade = np.minimum(np.maximum((38.0 - t_c) / 6.0, 0.0), 1.0)
    return slope * v * fade


@njit(cache=True)
def wind_chill(age_d, air_speed_m_s, t_c):
    """Cooling effect of air speed felt by the birds.

    Slope 2.0 K per m/s above 0.2 m/s for 6-week birds, so that 2.54 m/s at 32 °C feels
    ~4.7 K cooler (Aviagen: 5.6-6.7 K); scaled by age with SKOV chill factors (young birds
    feel more); fades linearly between 32 and 38 °C where air is no longer cooler than skin.

    age_d: flock age. [d]; air_speed_m_s: at bird level. [m/s]; t_c: air temperature. [°C]
    returns: chill. [K]
    """
    return wind_chill_from_slope(chill_slope(age_d), air_speed_m_s, t_c)


@njit(cache=True)
def thi_tao_xin(t_db, t_wb):
    """Temperature-humidity index for broilers, Tao & Xin (2003): 0.85 tdb + 0.15 twb. [°C]"""
    return 0.85 * t_db + 0.15 * t_wb


@njit(cache=True)
def co2_production(total_heat_w, mass_kg):
    """CO2 production from total heat, Pedersen et al. (2008).

    total_heat_w: total heat of the birds. [W]; mass_kg: bird weight. [kg]
    returns: (animal CO2, manure CO2). [m³/s]
    """
    hpu = total_heat_w / 1000.0
    house = CO2_HOUSE_LARGE_M3_H_HPU if mass_kg >= 0.5 else CO2_HOUSE_SMALL_M3_H_HPU
    animal = CO2_ANIMAL_M3_H_HPU * hpu / 3600.0
    manure = (house - CO2_ANIMAL_M3_H_HPU) * hpu / 3600.0
    return animal, manure
