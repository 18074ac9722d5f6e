"""The twin in the cloud: its estimate with an uncertainty band, and scenario analysis.

**Estimate.** A twin-based edge sends its EKF state every hour (``Snapshot`` on stream
``twin``); the cloud maps it through the twin's output map (air temperature, RH, CO2,
NH3). The band: the EKF's own standard deviation of each output when the snapshot's
diagnostics carry it (``sd_t_air``, ``sd_rh``, ``sd_co2``, ``sd_nh3``), otherwise the
empirical one, the RMS difference between the twin's outputs and the same hour's mean
over the house's sensors in the window shown (``band_source`` says which).

**Scenarios** ("what if ventilation −10 % tomorrow?"). The cloud twin (``twin.model``,
parameters from the farm's blueprint by ``nominal_params``) starts from the latest twin
snapshot (its multipliers are the EKF's calibration) or, without one, from the latest
measurements (calibration multipliers at 1, the NH3 and moisture sources at their
steady state), and runs the next ``hours`` twice on the last day's hourly inputs and
outdoor air repeated ("tomorrow like today", no sun): as they were, and with the changes
asked for. It returns both trajectories hourly and their welfare hours and energy.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from flocktwin.cloud import kpis
from flocktwin.cloud.readings import group_mean
from flocktwin.config.design import HouseDesign
from flocktwin.standards import expected_weight, welfare_band
from flocktwin.twin import layout as T
from flocktwin.twin.model import f as f_twin
from flocktwin.twin.model import h_batch, simulate
from flocktwin.twin.observe import humidity_ratio_g_kg, wet_bulb_stull

OUTPUTS = ("t_air", "rh", "co2", "nh3")
GROUPS = {"t_air": "temp_", "rh": "rh_", "co2": "co2_", "nh3": "nh3_"}


class ScenarioError(ValueError):
    """A scenario that cannot be run from what the farm has sent (422)."""


def outputs(state: dict[str, Any], p: np.ndarray) -> dict[str, float] | None:
    try:
        x = np.array([float(state[n]) for n in T.STATE_NAMES])
    except (KeyError, TypeError, ValueError):
        return None
    if not np.all(np.isfinite(x)):
        return None
    y = h_batch(x[None], p)[0]
    return {"t_air": float(y[T.Y_T]), "rh": float(y[T.Y_RH]), "co2": float(y[T.Y_CO2]), "nh3": float(y[T.Y_NH3])}


def estimate(snaps: list[dict[str, Any]], stats: list[dict[str, Any]], p: np.ndarray) -> dict[str, Any]:
    """The twin's outputs at each snapshot, with their band (see the module docstring)."""
    by_hour = {round(float(r["t"])): r for r in stats}
    t: list[float] = []
    ys: dict[str, list[float]] = {k: [] for k in OUTPUTS}
    sds: dict[str, list[float | None]] = {k: [] for k in OUTPUTS}
    resid: dict[str, list[float]] = {k: [] for k in OUTPUTS}
    for s in snaps:
        y = outputs(s["state"], p)
        if y is None:
            continue
        t.append(float(s["t"]))
        diag = s.get("diagnostics") or {}
        st = by_hour.get(round(float(s["t"])))
        sensors = {} if st is None else {k: v.get("mean") for k, v in st["signals"].items()}
        for k in OUTPUTS:
            ys[k].append(y[k])
            sd = diag.get(f"sd_{k}")
            sds[k].append(float(sd) if sd is not None and math.isfinite(float(sd)) else None)
            m = group_mean({n: (None if v is None else float(v)) for n, v in sensors.items()}, GROUPS[k])
            if m is not None:
                resid[k].append(y[k] - m)
    out: dict[str, Any] = {"t": t, "series": {}}
    for k in OUTPUTS:
        if t and all(v is not None for v in sds[k]):
            band, source = [2.0 * float(v) for v in sds[k]], "edge-ekf-2sd"  # type: ignore[arg-type]
        elif resid[k]:
            rms = float(np.sqrt(np.mean(np.square(resid[k]))))
            band, source = [rms] * len(t), "empirical-rms-vs-sensors"
        else:
            band, source = [None] * len(t), "none"
        out["series"][k] = {
            "v": ys[k],
            "lo": [None if b is None else v - b for v, b in zip(ys[k], band, strict=True)],
            "hi": [None if b is None else v + b for v, b in zip(ys[k], band, strict=True)],
            "band_source": source,
        }
    return out


# ----------------------------------------------------------------------------- scenarios
def _day_inputs(stats: list[dict[str, Any]], p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(U, W) hourly rows of the last day of statistics (outdoor air and inputs)."""
    U = np.zeros((len(stats), T.NU))
    W = np.zeros((len(stats), T.NW))
    for i, r in enumerate(stats):
        s = r["signals"]
        U[i, T.U_SW] = kpis._mean(s, "pos_fan_sidewall") / 100.0
        U[i, T.U_TU] = kpis._mean(s, "pos_fan_tunnel") / 100.0
        U[i, T.U_IN] = kpis._mean(s, "pos_inlet") / 100.0
        U[i, T.U_HT] = kpis._mean(s, "pos_heater")
        U[i, T.U_PAD] = kpis._mean(s, "pos_pad") / 100.0
        t_out = s.get("t_out", {}).get("mean")
        rh_out = s.get("rh_out", {}).get("mean")
        t_out = 10.0 if t_out is None else float(t_out)
        rh_out = 70.0 if rh_out is None else float(rh_out)
        W[i, T.W_TOUT] = t_out
        W[i, T.W_WOUT] = float(humidity_ratio_g_kg(np.array(t_out), np.array(rh_out), p[T.P_PATM]))
        W[i, T.W_TWB] = float(wet_bulb_stull(np.array(t_out), np.array(rh_out)))
        W[i, T.W_ACT] = 1.0
    return U, W


def initial_state(
    twin: dict[str, Any] | None, raw: dict[str, float | None], u0: np.ndarray, w0: np.ndarray, p: np.ndarray, age: float
) -> tuple[np.ndarray, str]:
    """The scenario's start: the latest twin snapshot, or one built from measurements."""
    if twin is not None:
        try:
            x = np.array([float(twin["state"][n]) for n in T.STATE_NAMES])
            if np.all(np.isfinite(x)):
                return x, "twin snapshot"
        except (KeyError, TypeError, ValueError):
            pass
    t_air = group_mean(raw, "temp_")
    rh = group_mean(raw, "rh_")
    co2 = group_mean(raw, "co2_")
    nh3 = group_mean(raw, "nh3_")
    if t_air is None or rh is None:
        raise ScenarioError("no twin snapshot and no temperature and humidity measurements from this farm yet")
    x = np.zeros(T.NX)
    x[T.X_TA] = x[T.X_TW] = t_air
    x[T.X_CO2] = co2 if co2 is not None else p[T.P_CO2_OUT]
    x[T.X_NH3] = nh3 if nh3 is not None else 0.0
    x[T.X_W] = float(humidity_ratio_g_kg(np.array(t_air), np.array(rh), p[T.P_PATM]))
    x[T.X_M] = expected_weight(age)
    x[T.X_MET] = x[T.X_UA] = x[T.X_VE] = 1.0
    # the NH3 and moisture sources that hold today's concentrations steady
    w = w0.copy()
    w[T.W_AGE] = age
    dx = f_twin(0.0, x, u0, w, p)
    x[T.X_GN] = max(-dx[T.X_NH3] * p[T.P_V] * p[T.P_RHO_NH3] / 1e3, 0.0)
    x[T.X_GW] = max(-dx[T.X_W] * p[T.P_V] * p[T.P_RHO], 0.0)
    return x, "measurements (nominal calibration)"


def scenario(
    design: HouseDesign,
    p: np.ndarray,
    stats: list[dict[str, Any]],
    twin: dict[str, Any] | None,
    raw: dict[str, float | None],
    age_d: float,
    t_start: float,
    hours: int,
    ventilation_pct: float = 0.0,
    heater_pct: float = 0.0,
) -> dict[str, Any]:
    """Baseline and changed runs of the cloud twin over ``hours`` (see the module docstring)."""
    if not stats:
        raise ScenarioError("no hourly statistics from this farm yet: a scenario repeats the last day's inputs")
    day = stats[-24:]
    U, W = _day_inputs(day, p)
    x0, start = initial_state(twin, raw, U[-1], W[-1], p, age_d)
    idx = np.arange(hours) % len(day)
    Uh, Wh = U[idx].copy(), W[idx].copy()
    Wh[:, T.W_AGE] = age_d + np.arange(hours) / 24.0
    runs = {}
    for name, vent, heat in (("baseline", 0.0, 0.0), ("scenario", ventilation_pct, heater_pct)):
        u = Uh.copy()
        u[:, [T.U_SW, T.U_TU]] = np.clip(u[:, [T.U_SW, T.U_TU]] * (1.0 + vent / 100.0), 0.0, 1.0)
        u[:, T.U_HT] = np.clip(u[:, T.U_HT] * (1.0 + heat / 100.0), 0.0, design.equipment.heaters.capacity_kw)
        X = simulate(x0, np.repeat(u, 60, axis=0), np.repeat(Wh, 60, axis=0), p, 60.0)[60::60]
        Y = h_batch(X, p)
        series = {k: [float(v) for v in Y[:, i]] for i, k in enumerate(OUTPUTS)}
        if not all(math.isfinite(v) for vs in series.values() for v in vs):
            raise ScenarioError("the twin diverged on these inputs; try a smaller change")
        wf = design.welfare
        bands = [welfare_band(wf, a) for a in Wh[:, T.W_AGE]]
        runs[name] = {
            **series,
            "welfare_hours": {
                "nh3": int(sum(v > wf.nh3_max_ppm for v in series["nh3"])),
                "co2": int(sum(v > wf.co2_max_ppm for v in series["co2"])),
                "rh": int(sum(v > wf.rh_max_pct for v in series["rh"])),
                "t_out_of_band": int(
                    sum(not lo <= v <= hi for v, (lo, hi) in zip(series["t_air"], bands, strict=True))
                ),
            },
            "fans_kwh": float(
                sum(
                    kpis.hour_energy(
                        {
                            "pos_fan_sidewall": {"mean": 100 * r[T.U_SW]},
                            "pos_fan_tunnel": {"mean": 100 * r[T.U_TU]},
                        },
                        1.0,
                        design,
                    )["fans_kwh"]
                    for r in u
                )
            ),
            "heat_kwh": float(u[:, T.U_HT].sum()),
        }
    return {
        "t": [t_start + 3600.0 * (k + 1) for k in range(hours)],
        "start": start,
        "assumptions": "the last day's hourly inputs and outdoor air repeated; no sun; the farm's blueprint",
        "ventilation_pct": ventilation_pct,
        "heater_pct": heater_pct,
        "runs": runs,
    }
