"""Predictive maintenance on the cloud's data: sensor drift from the hourly statistics.

A house has six temperature and six humidity sensors along its tunnel axis; each reads
its place's air, which differs from the others' by a gradient that changes little from
hour to hour. So each sensor's **residual** against its peers, r_i(k) = m_i(k) -
median_{j != i} m_j(k) (hourly means), is steady for a healthy sensor and walks away for
a drifting one. From a reference window each sensor gets its
own baseline (median) and spread (1.4826 MAD about the reference's trend line); the
reference is the ``ref_h`` hours before the last ``window_h``, so it follows the slow changes
of the house's gradient. A sensor is flagged drifting at the first hour whose **offset**
(residual - baseline) is beyond ``max(min_offset, z x spread)`` with every hour of the
last ``window_h`` beyond half of it, the same way (a trend, not one odd hour). Its drift
rate is the slope of a flat-then-linear (hinge) fit over the reference and the window;
the calibration is due when the offset reaches the sensor's accuracy (at detection, as
the threshold lies above it). z = 6 and the 6-h window were chosen on testbed seeds 1-3
and 7 (``flocktwin bench drift --seed 1``); the figures in docs/cloud.md are on others.

This compares sensors with each other, not with the EKF's offset states (the edge does
not send them); groups of fewer than three sensors (CO2, NH3: two each) cannot tell which
one drifts and are not judged here.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

ACCURACY = {"temp_": 0.2, "rh_": 2.0}  # the datasheet accuracy, as the edge's histories use it
MIN_OFFSET = {"temp_": 0.3, "rh_": 3.0}  # at least this far from the baseline [unit]


@dataclass(frozen=True)
class DriftFinding:
    sensor: str
    t_detect: float  # the hour's end on the records' clock [s]
    rate_per_h: float  # the drift-rate estimate [unit/h]
    offset: float  # at detection [unit]
    threshold: float  # the offset threshold this sensor was judged by [unit]
    calibration_due_t: float  # [s]


def hourly_matrix(stats: list[dict[str, Any]], prefix: str) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(hour end times, sensor names, hourly means [hours, sensors]) of a sensor group."""
    names = sorted({k for r in stats for k in r["signals"] if k.startswith(prefix) and k != "rh_out"})
    t = np.array([float(r["t"]) for r in stats])
    m = np.full((len(stats), len(names)), np.nan)
    for k, r in enumerate(stats):
        for j, n in enumerate(names):
            s = r["signals"].get(n)
            if s is not None and s.get("mean") is not None and math.isfinite(float(s["mean"])):
                m[k, j] = float(s["mean"])
    return t, names, m


def hinge_fit(o: np.ndarray) -> tuple[float, int]:
    """The drift rate and onset of an offset series that is flat, then linear: the least
    squares fit of o(k) = c + a max(0, k - j) over the onsets j. (a [unit/step], j)"""
    n = o.size
    best = (math.inf, 0.0, 0)
    k = np.arange(n, dtype=float)
    for j in range(n - 2):
        x = np.maximum(0.0, k - j)
        A = np.column_stack([np.ones(n), x])
        coef, *_ = np.linalg.lstsq(A, o, rcond=None)
        sse = float(np.sum((A @ coef - o) ** 2))
        if sse < best[0]:
            best = (sse, float(coef[1]), j)
    return best[1], best[2]


def _first_detection(
    t: np.ndarray, raw: np.ndarray, m: np.ndarray, i: int, name: str, prefix: str, ref_h: int, window_h: int, z: float
) -> tuple[DriftFinding, int] | None:
    """Sensor ``i``'s first detection and the hour index its drift began (the hinge's onset).
    ``m`` holds the peers' values less their usual offsets (see ``sensor_drift``)."""
    others = np.delete(m, i, axis=1)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an hour without peers is NaN, as meant
        r = raw[:, i] - np.nanmedian(others, axis=1)
    for k in range(ref_h + window_h, len(t)):
        # the reference: the ref_h hours before the last window_h (it follows slow changes of the
        # house's gradient, which a fixed first-day baseline took for drift)
        lo = k - window_h - ref_h + 1
        ref = r[lo : k - window_h + 1]
        ref = ref[np.isfinite(ref)]
        seg = r[k - window_h + 1 : k + 1]
        if ref.size < ref_h // 2 or not np.all(np.isfinite(seg)):
            continue
        base = float(np.median(ref))
        # the spread about the reference's own trend line: a drift already in it would inflate a
        # spread about the median and hide itself; a diurnal swing stays in the spread
        x = np.arange(ref.size, dtype=float)
        dev = ref - np.polyval(np.polyfit(x, ref, 1), x)
        spread = 1.4826 * float(np.median(np.abs(dev - np.median(dev))))
        thr = max(MIN_OFFSET.get(prefix, 0.0), z * spread)
        o = seg - base
        # every hour of the window beyond the threshold's half, the last beyond it, one way
        if abs(o[-1]) <= thr or not (np.all(o > 0.5 * thr) or np.all(o < -0.5 * thr)):
            continue
        tail = r[lo : k + 1] - base
        rate, onset = hinge_fit(np.where(np.isfinite(tail), tail, 0.0))
        if rate == 0.0 or np.sign(rate) != np.sign(o[-1]):
            continue
        acc = ACCURACY.get(prefix, 0.0)
        due = float(t[k]) if abs(o[-1]) >= acc else float(t[k]) + 3600.0 * (acc - abs(o[-1])) / abs(rate)
        return DriftFinding(name, float(t[k]), rate, float(o[-1]), thr, due), lo + onset
    return None


def sensor_drift(
    stats: list[dict[str, Any]],
    prefix: str = "temp_",
    ref_h: int = 24,
    window_h: int = 6,
    z: float = 6.0,
) -> list[DriftFinding]:
    """Drifting sensors of a group from hourly statistics records (oldest first); one
    finding per sensor, at its first detection (see the module docstring)."""
    t, names, m = hourly_matrix(stats, prefix)
    if len(names) < 3 or len(t) <= ref_h + window_h:
        return []
    # the peers less their usual offset from the group (the tunnel's gradient, from the first
    # ref_h hours): a drifting peer then moves the others' median by about the noise, not by
    # the spacing of the gradient, which looked like the others' drift
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        g = np.nanmedian(m[:ref_h] - np.nanmedian(m[:ref_h], axis=1, keepdims=True), axis=0)
    peers = m - np.where(np.isfinite(g), g, 0.0)
    out = []
    for i, name in enumerate(names):
        c = _first_detection(t, m, peers, i, name, prefix, ref_h, window_h, z)
        if c is not None:
            out.append(c[0])
    return sorted(out, key=lambda f: f.t_detect)


# ----------------------------------------------------------------------------- fan performance
# The twin's ventilation multiplier (``theta_vent`` in the edge's hourly twin snapshot) is the
# EKF's reading of the same thing, but with the blueprint's nominal parameters it shares the CO2
# balance with the metabolic multiplier and is not identifiable on its own (it wanders 0.3-1.0
# over a clean testbed run); the static pressure is. Fans in series with the house's openings:
# the fan curve (datasheet: free-air flow, shut-off pressure, affinity laws for the trim fan)
# gives what the fans should deliver at the measured pressure, the openings (inlets as
# orifices, the tunnel curtain in series with the pads) what went through; their ratio is the
# fans' delivered share of the datasheet, theta_fan.
RHO_AIR = 1.2  # kg/m³


@dataclass(frozen=True)
class FanFinding:
    t_detect: float  # the hour's end on the records' clock [s]
    derate: float  # 1 - theta_fan now / theta_fan before [-]
    theta_before: float  # theta_fan in the reference [-]
    theta_now: float  # theta_fan over the last hold hours [-]
    twin_theta_vent: float | None  # the edge twin's ventilation multiplier at detection, if sent [-]


def fan_group_flow(frac: float, count: int, q0: float, dp_shut: float, min_speed: float, dp: float) -> float:
    """Datasheet flow of a fan group at static pressure ``dp`` [Pa]: floor(frac x count) fans
    at full speed on the linear curve Q0 (1 - dp/dp_shut), one trim fan at the remainder
    speed s (flow ~ s, pressure ~ s²; stopped below ``min_speed``). [m³/s]"""
    x = frac * count
    n_full = math.floor(x + 1e-9)
    s = x - n_full
    q = n_full * q0 * max(0.0, 1.0 - dp / dp_shut)
    if s >= min_speed and s > 0.0:
        q += s * q0 * max(0.0, 1.0 - dp / (s * s * dp_shut))
    return q


def fan_theta(stats: list[dict[str, Any]], design: Any) -> tuple[np.ndarray, np.ndarray]:
    """(hour end times [s], theta_fan per hour [-]; NaN without fans running or pressure):
    the flow through the openings at the hour's mean static pressure over the datasheet fan
    flow at the hour's mean positions. The house's leakage is not in the blueprint and is
    left out, so theta_fan reads low by the leakage's share; it is judged against itself.
    Heat-recovery ventilators in the blueprint take their share of the side-wall command
    first (``_hrv_share``)."""
    eq = design.equipment
    sw, tu, inl, pads = eq.sidewall_fans, eq.tunnel_fans, eq.inlets, eq.pads
    pad_k = pads.pressure_drop_pa / pads.design_face_velocity_m_s**2 if pads.area_m2 > 0 else 0.0
    t = np.array([float(r["t"]) for r in stats])
    th = np.full(t.size, np.nan)
    for k, r in enumerate(stats):
        g = {n: r["signals"].get(n, {}).get("mean") for n in ("static_pressure", "pos_fan_sidewall",
                                                              "pos_fan_tunnel", "pos_inlet")}  # fmt: skip
        if any(v is None or not math.isfinite(float(v)) for v in g.values()):
            continue
        dp = abs(float(g["static_pressure"]))
        fsw, ftu, fin = (float(g[n]) / 100.0 for n in ("pos_fan_sidewall", "pos_fan_tunnel", "pos_inlet"))
        fsw = _hrv_share(design, r["signals"], fsw, ftu)
        q_fan = fan_group_flow(fsw, sw.count, sw.free_air_flow_m3_s, sw.shutoff_pressure_pa, sw.min_speed, dp)
        q_fan += fan_group_flow(ftu, tu.count, tu.free_air_flow_m3_s, tu.shutoff_pressure_pa, tu.min_speed, dp)
        k_open = fin * inl.count * inl.area_each_m2 * inl.discharge_coefficient * math.sqrt(2.0 / RHO_AIR)
        a_tun = eq.tunnel_opening_m2 * min(1.0, 1.25 * ftu)
        if a_tun > 0:
            res = RHO_AIR / (2.0 * (0.6 * a_tun) ** 2) + (pad_k / pads.area_m2**2 if pads.area_m2 > 0 else 0.0)
            k_open += 1.0 / math.sqrt(res)
        if q_fan <= 0.5 or dp < 0.2 or k_open <= 0:  # fans off or too little pressure to read
            continue
        th[k] = k_open * math.sqrt(dp) / q_fan
    return t, th


def _hrv_share(design: Any, signals: dict[str, Any], fsw: float, ftu: float) -> float:
    """The side-wall share the fans themselves run: heat-recovery ventilators (balanced: no
    pressure) take the first part of the commanded flow, up to their capacity, while the
    house is heated (no tunnel, outdoors more than 1 K colder than the house's hour mean),
    as the blueprint's HRV rule says."""
    hrv, sw = design.equipment.hrv, design.equipment.sidewall_fans
    if hrv.count <= 0 or ftu > 0.0 or fsw <= 0.0:
        return fsw
    ts = [float(s["mean"]) for n, s in signals.items() if n.startswith("temp_") and s.get("mean") is not None]
    t_out = signals.get("t_out", {}).get("mean")
    if not ts or t_out is None or not float(t_out) < float(np.mean(ts)) - 1.0:
        return fsw
    q_fans = sw.count * sw.free_air_flow_m3_s
    return max(fsw - min(fsw * q_fans, hrv.count * hrv.flow_m3_s) / q_fans, 0.0)


def fan_derate(
    stats: list[dict[str, Any]],
    design: Any,
    twin: list[dict[str, Any]] | None = None,
    ref_h: int = 24,
    hold_h: int = 3,
    min_drop: float = 0.1,
) -> FanFinding | None:
    """The first hour at which theta_fan has been ``min_drop`` below its median over the
    ``ref_h`` hours before the last ``hold_h`` for all of those ``hold_h`` hours (a lasting
    loss, not a gust); the derate estimate from the medians. ``twin``: the edge's hourly twin
    snapshots (``{"t", "state"}``), whose ``theta_vent`` is reported beside it."""
    t, th = fan_theta(stats, design)
    for k in range(ref_h + hold_h, t.size):
        ref = th[k - hold_h - ref_h + 1 : k - hold_h + 1]
        ref = ref[np.isfinite(ref)]
        seg = th[k - hold_h + 1 : k + 1]
        if ref.size < ref_h // 2 or not np.all(np.isfinite(seg)):
            continue
        before = float(np.median(ref))
        if before > 0 and np.all(seg < (1.0 - min_drop) * before):
            now = float(np.median(seg))
            tv = None
            if twin:
                near = min(twin, key=lambda s: abs(float(s["t"]) - t[k]))
                v = near["state"].get("theta_vent")
                tv = None if v is None else float(v)
            return FanFinding(float(t[k]), 1.0 - now / before, before, now, tv)
    return None
