"""Edge records from the 1-Hz measurement stream (edge-first data reduction)."""

from __future__ import annotations

import warnings

import numpy as np

from flocktwin.edge.compression import hourly_stats, swinging_door
from flocktwin.edge.protocol import Event, History, HourlyStats, Kind, SignalStats, Snapshot

ACCURACY = {"temp": 0.2, "rh_": 2.0, "co2": 50.0, "nh3": 1.5, "t_out": 0.2, "rh_out": 2.0, "static": 1.0, "pos_": 1.0}
LIMITS = {"nh3": 20.0, "co2": 3000.0, "rh_": 90.0}


def accuracy(name: str) -> float:
    """A signal's sensor accuracy, by name prefix (1.0 where none is listed). [signal units]"""
    for k, v in ACCURACY.items():
        if name.startswith(k):
            return v
    return 1.0


def hour_records(farm: str, names: list[str], t: np.ndarray, v: np.ndarray, t0: float, state: dict) -> list:
    """Edge records of one hour of 1-Hz samples ``v`` (rows at times ``t`` [s], columns
    ``names``): hourly stats, one swinging-door history per signal, welfare events on
    threshold crossings, a snapshot. Returns (stream, priority, kind, build(seq)) tuples;
    ``state`` carries the last archived points and event states between hours."""
    out = []
    stats = {n: SignalStats(**hourly_stats(v[:, j])) for j, n in enumerate(names)}
    th = t0 + t[-1]
    out.append(
        (
            "stats",
            5,
            Kind.HOURLY_STATS,
            lambda seq, s=stats: HourlyStats(
                farm=farm, stream="stats", seq=seq, t=th, t_start=t0 + t[0] - 1.0, signals=s
            ),
        )
    )
    for j, n in enumerate(names):
        # prepend the last archived point so the cloud can join hours seamlessly
        tt, vv = t, v[:, j]
        if n in state:
            tt = np.concatenate([[state[n][0]], t])
            vv = np.concatenate([[state[n][1]], v[:, j]])
        kt, kv = swinging_door(tt, vv, error=0.5 * accuracy(n), max_gap_s=900.0)
        if kt.size:
            state[n] = (kt[-1], kv[-1])
        out.append(
            (
                f"hist/{n}",
                8,
                Kind.HISTORY,
                lambda seq, n=n, kt=kt, kv=kv: History(
                    farm=farm,
                    stream=f"hist/{n}",
                    seq=seq,
                    t=th,
                    signal=n,
                    error_bound=0.5 * accuracy(n),
                    points_t=[float(x) for x in kt],
                    points_v=[float(x) for x in kv],
                ),
            )
        )
    for prefix, lim in LIMITS.items():
        cols = [j for j, n in enumerate(names) if n.startswith(prefix) and n != "rh_out"]
        if not cols:  # a house without this kind of sensor
            continue
        m = _nanmean(v[:, cols], axis=1)  # NaN where no sensor of the kind had data
        above = m > lim
        was = state.get(f"ev/{prefix}", False)
        for k in np.nonzero(np.diff(np.concatenate([[was], above]).astype(int)))[0]:
            on = bool(above[k])
            out.append(
                (
                    "events",
                    0,
                    Kind.EVENT,
                    lambda seq, p=prefix, on=on, tk=t0 + t[k], mk=float(m[k]): Event(
                        farm=farm,
                        stream="events",
                        seq=seq,
                        t=tk,
                        priority=0,
                        code=f"{p.strip('_').upper()}_" + ("ABOVE" if on else "BELOW"),
                        detail={"value": mk},
                    ),
                )
            )
        state[f"ev/{prefix}"] = bool(above[-1])
    snap = {n: float(_nanmean(v[-60:, j])) for j, n in enumerate(names) if not n.startswith("pos_")}
    out.append(
        (
            "snapshot",
            6,
            Kind.SNAPSHOT,
            lambda seq, s=snap: Snapshot(farm=farm, stream="snapshot", seq=seq, t=th, state=s),
        )
    )
    return out


def _nanmean(a: np.ndarray, axis: int | None = None) -> np.ndarray:
    """``np.nanmean`` without its warning for all-NaN slices (a barn that gave no data for
    a while: the mean is NaN, which is what the records should say)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(a, axis=axis)
