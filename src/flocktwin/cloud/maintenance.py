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
