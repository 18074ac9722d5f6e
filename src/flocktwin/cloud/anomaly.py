"""Anomaly detection on the cloud's data: sudden NH3 rises, unexpected mortality, activity drops.

Each detector compares a farm's series with **the flock's own recent baseline**, not with a
fixed limit (the limits are the rules' job, ``rules.py``):

- **NH3 rise** (``NH3_RISE``): the house's hourly NH3 (mean over its sensors) against the
  trend of the ``ref_h`` hours that end ``guard_h`` before the hour judged: a robust least
  squares fit of level, slope and a 24-h harmonic (the diurnal swing of ventilation and
  litter temperature), extrapolated. The residual over the reference's robust spread
  (1.4826 MAD, at least ``floor``) feeds a one-sided CUSUM (allowance ``k``, decision
  interval ``h``, in spreads): an alarm when the rise has outrun the flock's expected
  trend for a few hours and the hour itself is ``z_min`` spreads out (sudden, not the
  slow day-to-day wander); cleared when the CUSUM has stayed at zero for ``clear_h`` hours.
  An alarm's hours (from its onset) stay out of later references, so that a rise and its
  repair do not bend the trend into a false alarm, for at most ``max_h`` hours (then the
  new level is the flock's baseline).
- **Activity drop** (``ACTIVITY_DROP``): the edge sends no camera activity feature
  (its hourly records carry the climate sensors and actuator positions), so activity is
  read from the birds' CO2 production, which follows their heat production (CIGR 2002:
  CO2 per heat-producing unit): the hourly CO2 mass balance, ventilation flow (the fans'
  datasheet capacity times their positions, plus leakage) times the rise over outdoors,
  plus the change of the house's CO2 store. It goes through the same CUSUM, downwards,
  with the heaters' hourly output as one more term of the reference fit (their combustion
  CO2 is in the balance too); the spread's floor is 8 % of the predicted production. A
  fan derate moves it too (the flow is the fans' rating): ``maintenance.fan_derate``
  reads the fans from the static pressure.
- **Mortality** (``MORTALITY_ANOMALY``): the daily sheet's dead and culled birds against the
  median of the ``ref_d`` days before; a robust z-score (spread: 1.4826 MAD, at least the
  Poisson SD of the median) above ``z`` for one day, or a CUSUM of the daily excess for
  a sustained rise, either only when the excess is at least ``min_fraction`` of the birds
  alive (a handful of birds in a large flock is not news).

The functions are pure over arrays (times in seconds on the records' clock);
:class:`AnomalyDetector` holds a farm's detectors; ``rules.analytics_hour`` runs them at every
hour's end and raises their alerts (``rules.raise_alert``: one active alert per code and
farm, raised and cleared at the records' own times), and ``rules.mortality_anomaly`` runs
the mortality detector when a day is recorded. The
thresholds were chosen on testbed seeds 1-3; docs/cloud.md has the figures on others
(``flocktwin bench anomaly``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from flocktwin.config.design import HouseDesign

DAY_S = 86400.0


@dataclass(frozen=True)
class CusumConfig:
    """A CUSUM on residuals against a moving trend-and-diurnal reference."""

    ref_h: int = 48  # reference length [h]
    guard_h: int = 6  # hours between the reference and the hour judged [h]
    k: float = 1.0  # allowance [spreads]
    h: float = 6.0  # decision interval [spreads]
    floor: float = 0.5  # least spread [signal units]
    clear_h: int = 6  # CUSUM at zero this long clears an alarm [h]
    max_h: int = 48  # an alarm's hours stay out of the reference this long at most [h]
    direction: int = 1  # +1 rises, -1 drops
    relative: bool = False  # the floor is a share of the predicted value [-]
    z_min: float = 0.0  # the hour that raises must itself be this far out [spreads]


# chosen on testbed seeds 1-3 (a clean house, an NH3 leak and an activity drop each, 4 days
# from day 10): the floor is half the NH3 sensors' accuracy [ppm]
NH3_RISE = CusumConfig(k=0.5, floor=0.75, z_min=4.5)
ACTIVITY_DROP = CusumConfig(h=8.0, floor=0.08, direction=-1, relative=True)  # 8 % of the predicted production


@dataclass(frozen=True)
class Episode:
    """One alarm: raised at ``t_raise``, the change estimated to have begun at ``t_onset``
    (the CUSUM's last zero before the alarm), cleared at ``t_clear`` (None: still on)."""

    t_raise: float
    t_onset: float
    t_clear: float | None
    peak_z: float  # the largest residual in spreads during the episode [-]
    change: float  # the residual at the alarm [signal units]


def _design_matrix(x: np.ndarray, exog: np.ndarray | None = None) -> np.ndarray:
    w = 2.0 * np.pi * x / 24.0
    cols = [np.ones_like(x), x, np.sin(w), np.cos(w)]
    if exog is not None:
        cols += [exog[:, j] for j in range(exog.shape[1])]
    return np.column_stack(cols)


def _median(a: np.ndarray) -> float:
    """The median of a small 1-D array (np.median's overhead dominates at this size)."""
    b = np.sort(a)
    n = b.size
    return float(b[n // 2]) if n % 2 else 0.5 * float(b[n // 2 - 1] + b[n // 2])


def _spread(res: np.ndarray) -> float:
    """1.4826 MAD: the SD of normal residuals, robust to outliers."""
    return 1.4826 * _median(np.abs(res - _median(res)))


def _fit(A: np.ndarray, y: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.solve(A.T @ A, A.T @ y)
    except np.linalg.LinAlgError:  # a degenerate reference (a constant regressor)
        return np.linalg.lstsq(A, y, rcond=None)[0]


def trend_reference(x: np.ndarray, v: np.ndarray, exog: np.ndarray | None = None) -> tuple[np.ndarray, float] | None:
    """A robust fit of level, slope, a 24-h harmonic (and the columns of ``exog``, known
    causes such as the heaters' output) to (hours ``x``, values ``v``): the coefficients and
    the residuals' robust spread (1.4826 MAD); refits without the points beyond 3 spreads
    (an earlier episode in the reference). None with too few points."""
    ok = np.isfinite(v)
    if exog is not None:
        ok &= np.all(np.isfinite(exog), axis=1)
    if ok.sum() < 12:
        return None
    A, y = _design_matrix(x[ok], None if exog is None else exog[ok]), v[ok]
    coef = _fit(A, y)
    for _ in range(2):
        res = y - A @ coef
        keep = np.abs(res) <= 3.0 * max(_spread(res), 1e-12)
        if keep.sum() < 12 or keep.all():
            break
        coef = _fit(A[keep], y[keep])
    return coef, _spread(y - A @ coef)


def cusum_episodes(
    t: np.ndarray, v: np.ndarray, cfg: CusumConfig, exog: np.ndarray | None = None
) -> tuple[list[Episode], np.ndarray, np.ndarray]:
    """Alarms of a one-sided CUSUM on an hourly series (``t`` [s] ascending, ``v`` NaN where
    missing; ``exog`` [hours, m] regressors of the reference) against its moving reference
    (see the module docstring). Returns the episodes, the residuals in spreads and the CUSUM
    per hour (NaN before a reference exists)."""
    n = t.size
    x = (t - (t[0] if n else 0.0)) / 3600.0
    z = np.full(n, np.nan)
    S = np.full(n, np.nan)
    dev = np.full(n, np.nan)
    excluded = np.zeros(n, dtype=bool)  # an alarm's hours: not the flock's baseline
    s, t_zero, since_zero = 0.0, None, 0
    out: list[Episode] = []
    cur: dict[str, Any] | None = None
    for i in range(n):
        lo, hi = np.searchsorted(x, x[i] - cfg.guard_h - cfg.ref_h), np.searchsorted(x, x[i] - cfg.guard_h)
        ex = None if exog is None else exog[lo:hi]
        vr = np.where(excluded[lo:hi], np.nan, v[lo:hi])
        ref = trend_reference(x[lo:hi], vr, ex) if hi - lo >= cfg.ref_h // 2 else None
        if ref is None or not math.isfinite(v[i]) or (exog is not None and not np.all(np.isfinite(exog[i]))):
            continue
        coef, spread = ref
        pred = float((_design_matrix(x[i : i + 1], None if exog is None else exog[i : i + 1]) @ coef)[0])
        sd = max(spread, cfg.floor * abs(pred) if cfg.relative else cfg.floor)
        dev[i] = v[i] - pred
        z[i] = cfg.direction * dev[i] / sd
        s = max(0.0, s + z[i] - cfg.k)
        if cur is not None:
            s = min(s, 2.0 * cfg.h)  # bounded, so that an alarm clears soon after its cause
            cur["peak"] = max(cur["peak"], z[i])
            excluded[i] = t[i] - cur["t"] <= 3600.0 * cfg.max_h and z[i] > cfg.k
        S[i] = s
        if s == 0.0:
            t_zero = float(t[i])
            since_zero += 1
        else:
            since_zero = 0
        if cur is None and s > cfg.h and z[i] >= cfg.z_min:
            cur = {"t": float(t[i]), "onset": t_zero if t_zero is not None else float(t[i]), "peak": z[i],
                   "change": float(dev[i])}  # fmt: skip
            excluded[np.searchsorted(t, cur["onset"], side="right") : i + 1] = True
        elif cur is not None and since_zero >= cfg.clear_h:
            out.append(Episode(cur["t"], cur["onset"], float(t[i]), float(cur["peak"]), cur["change"]))
            cur = None
    if cur is not None:
        out.append(Episode(cur["t"], cur["onset"], None, float(cur["peak"]), cur["change"]))
    return out, z, S


# ----------------------------------------------------------------------------- series from the records
def group_mean(stats: list[dict[str, Any]], prefix: str) -> tuple[np.ndarray, np.ndarray]:
    """(hour end times [s], the mean over a sensor group's hourly means; NaN without data)."""
    t = np.array([float(r["t"]) for r in stats])
    v = np.full(t.size, np.nan)
    for k, r in enumerate(stats):
        vs = [float(s["mean"]) for n, s in r["signals"].items() if n.startswith(prefix) and n != "rh_out"
              and s.get("mean") is not None and math.isfinite(float(s["mean"]))]  # fmt: skip
        if vs:
            v[k] = float(np.mean(vs))
    return t, v


def _mean(r: dict[str, Any], name: str) -> float:
    s = r["signals"].get(name)
    if s is None or s.get("mean") is None:
        return math.nan
    return float(s["mean"])


def co2_production(stats: list[dict[str, Any]], p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The house's CO2 production per hour from the hourly statistics: (hour end times [s],
    production [m³/s], the heaters' mean output [kW]; NaN where a term is missing). The
    ventilation flow is the fans' rated capacity at their positions plus the twin's
    leakage; the hour's change of the CO2 store (house volume x the change of the hourly
    means) is added, as the hourly mean is not a steady state. ``p`` is the twin's nominal
    parameter vector for the farm's blueprint. The heaters' combustion CO2 is left in (how
    much of it enters the house depends on the heaters: the detector fits it)."""
    from flocktwin.twin import layout as T

    t = np.array([float(r["t"]) for r in stats])
    _, co2 = group_mean(stats, "co2_")
    out = np.full(t.size, np.nan)
    heat = np.full(t.size, np.nan)
    for k, r in enumerate(stats):
        sw, tu, ht = (_mean(r, f"pos_{n}") for n in ("fan_sidewall", "fan_tunnel", "heater"))
        if not all(math.isfinite(x) for x in (sw, tu, co2[k])):
            continue
        q = p[T.P_QSW] * sw / 100.0 + p[T.P_QTU] * tu / 100.0 + p[T.P_QLEAK]  # [m³/s]
        store = 0.0
        if k > 0 and math.isfinite(co2[k - 1]) and t[k] - t[k - 1] > 0:
            store = p[T.P_V] * (co2[k] - co2[k - 1]) / (t[k] - t[k - 1])
        out[k] = (q * (co2[k] - p[T.P_CO2_OUT]) + store) * 1e-6
        heat[k] = ht if math.isfinite(ht) else 0.0
    return t, out, heat


def nh3_rise(stats: list[dict[str, Any]], cfg: CusumConfig = NH3_RISE) -> list[Episode]:
    """NH3 rises faster than the flock's expected trend (see the module docstring)."""
    t, v = group_mean(stats, "nh3_")
    return cusum_episodes(t, v, cfg)[0] if t.size else []


def activity_drop(stats: list[dict[str, Any]], p: np.ndarray, cfg: CusumConfig = ACTIVITY_DROP) -> list[Episode]:
    """Drops of the birds' CO2 production against their own trend (see the module docstring)."""
    t, g, heat = co2_production(stats, p)
    if not t.size:
        return []
    return cusum_episodes(t, g, cfg, heat[:, None])[0]


# ----------------------------------------------------------------------------- mortality
@dataclass(frozen=True)
class MortalityConfig:
    ref_d: int = 7  # days of baseline before the day judged [d]
    z: float = 5.0  # robust z-score of one day [-]
    k: float = 1.0  # CUSUM allowance [spreads]
    h: float = 8.0  # CUSUM decision interval [spreads]
    min_fraction: float = 0.001  # the day's excess at least this share of the birds alive (the rule's 0.1 %) [-]


@dataclass(frozen=True)
class MortalityFinding:
    day: int  # the day of age judged (the alarm is at its end)
    dead: int
    baseline: float  # the median of the reference days [birds]
    z: float
    how: str  # "day" (one day's z-score) or "cusum" (a sustained rise)
    alive: int


def mortality_anomalies(
    daily: list[dict[str, Any]], birds_placed: int, cfg: MortalityConfig = MortalityConfig()
) -> list[MortalityFinding]:
    """Days whose dead and culled birds are beyond the flock's own recent baseline (see the
    module docstring); one finding per day, the CUSUM reset after each."""
    by = {int(d["day"]): int(d.get("mortality", 0) or 0) + int(d.get("culls", 0) or 0) for d in daily}
    if not by:
        return []
    out = []
    alive = int(birds_placed)
    s = 0.0
    for day in range(0, max(by) + 1):
        dead = by.get(day)
        if dead is None:
            continue
        before = [by[d] for d in range(day - cfg.ref_d, day) if d in by]
        if len(before) >= 3:
            med = float(np.median(before))
            mad = 1.4826 * float(np.median(np.abs(np.array(before) - med)))
            spread = max(mad, math.sqrt(max(med, 1.0)))
            z = (dead - med) / spread
            s = max(0.0, s + z - cfg.k)
            big = dead - med >= cfg.min_fraction * alive
            how = "day" if z > cfg.z else "cusum" if s > cfg.h else None
            if how is not None and big:
                out.append(MortalityFinding(day, dead, med, float(z), how, alive))
                s = 0.0
        alive -= dead
    return out


# ----------------------------------------------------------------------------- over the store
@dataclass
class AnomalyDetector:
    """A farm's climate detectors (thin: the work is in the functions above)."""

    design: HouseDesign
    nh3: CusumConfig = NH3_RISE
    activity: CusumConfig = ACTIVITY_DROP

    def climate(self, stats: list[dict[str, Any]]) -> dict[str, list[Episode]]:
        from flocktwin.twin.params import nominal_params

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return {
                "NH3_RISE": nh3_rise(stats, self.nh3),
                "ACTIVITY_DROP": activity_drop(stats, nominal_params(self.design), self.activity),
            }


TITLES = {
    "NH3_RISE": ("major", "NH3 rising faster than the flock's trend"),
    # minor: its precision on the testbed is low (docs/cloud.md), a prompt to look, not an alarm
    "ACTIVITY_DROP": ("minor", "bird activity (CO2 production) below the flock's trend"),
}
