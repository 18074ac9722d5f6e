"""Edge-first data reduction: hourly statistics, deadband (exception) reporting and
swinging-door trending.

Swinging door (Bristol 1990, as in AVEVA PI "compression"): from the last archived
point keep the tightest upper and lower slopes through ±E around each new point; when
a new value falls outside the door, archive the previous point and restart. Linear
interpolation between archived points then reproduces every original sample within E.
"""

from __future__ import annotations

import numpy as np


def hourly_stats(values: np.ndarray) -> dict[str, float]:
    """mean, variance, min, max, 90th percentile and count of the finite samples."""
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"mean": float("nan"), "var": 0.0, "min": float("nan"), "max": float("nan"), "p90": float("nan"), "n": 0}
    return {
        "mean": float(v.mean()),
        "var": float(v.var()),
        "min": float(v.min()),
        "max": float(v.max()),
        "p90": float(np.percentile(v, 90)),
        "n": int(v.size),
    }


def deadband(t: np.ndarray, v: np.ndarray, dev: float, max_gap_s: float) -> np.ndarray:
    """Indices kept by exception reporting: a value is sent when it differs from the last
    sent by more than ``dev`` or ``max_gap_s`` has passed (heartbeat). NaN is skipped."""
    keep = []
    last_v = None
    last_t = -np.inf
    for i in range(len(v)):
        if not np.isfinite(v[i]):
            continue
        if last_v is None or abs(v[i] - last_v) > dev or t[i] - last_t >= max_gap_s:
            keep.append(i)
            last_v, last_t = v[i], t[i]
    return np.array(keep, dtype=np.int64)


def swinging_door(
    t: np.ndarray, v: np.ndarray, error: float, max_gap_s: float = np.inf
) -> tuple[np.ndarray, np.ndarray]:
    """Swinging-door compression with a strict bound: returns archived (times, values).

    Every finite sample lies within ``error`` of the linear interpolation through the
    archived points. When the door closes, the previous point is archived on the line
    from the last archived point with a slope inside the door (not at its raw value), which
    is what makes the bound strict; the archived value is within ``error`` of the raw one.
    NaN samples are skipped (the gap is bridged).
    """
    idx = np.nonzero(np.isfinite(v))[0]
    if idx.size == 0:
        return np.zeros(0), np.zeros(0)
    ta, va = float(t[idx[0]]), float(v[idx[0]])
    kt, kv = [ta], [va]
    up, lo = np.inf, -np.inf
    prev = None
    for i in idx[1:]:
        ti, vi = float(t[i]), float(v[i])
        dt = ti - ta
        if dt <= 0:
            continue
        new_up = min(up, (vi + error - va) / dt)
        new_lo = max(lo, (vi - error - va) / dt)
        if (new_lo > new_up or dt > max_gap_s) and prev is not None:
            tp, vp = prev
            slope = min(max((vp - va) / (tp - ta), lo), up)
            ta, va = tp, va + slope * (tp - ta)
            kt.append(ta)
            kv.append(va)
            dt = ti - ta
            up = (vi + error - va) / dt
            lo = (vi - error - va) / dt
        else:
            up, lo = new_up, new_lo
        prev = (ti, vi)
    if prev is not None:
        tp, vp = prev
        slope = min(max((vp - va) / (tp - ta), lo), up)
        kt.append(tp)
        kv.append(va + slope * (tp - ta))
    return np.array(kt), np.array(kv)


def reconstruct(t_keep: np.ndarray, v_keep: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear reconstruction of a compressed trace at times ``t``."""
    return np.interp(t, t_keep, v_keep)
