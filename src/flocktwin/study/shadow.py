"""Phase 1 of the study: the twin in shadow mode while the reference RBC runs the house.

Flock A (placement on the scenario's start date) provides ``calib_hours`` of routine
1-min data for the batch calibration. Flock B, placed after a 14-day turnaround, is
unseen: over its first ``test_hours`` the twin predicts air temperature, RH, CO2 and NH3
1 h and 6 h ahead from every hour, given the actual inputs and either the actual weather
or a forecast with realistic error. Three variants:

- ``physics_only``: nominal blueprint parameters, started from the measured means;
- ``calibrated``: batch-calibrated parameters, started the same way;
- ``calibrated_ekf``: calibrated parameters, started from the 1-Hz EKF's full estimate,
  its augmented multipliers (metabolic heat, envelope UA, ventilation) and NH3 emission
  included;
- ``calibrated_ekf_state``: the EKF's physical state and NH3 emission with the
  calibrated multipliers (a diagnostic of what the augmented states contribute).

Scored against the true house-mean values (scoring code only).
"""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from flocktwin.config.models import HouseConfig
from flocktwin.control import load_controller
from flocktwin.control.base import controller_context
from flocktwin.testbed.house import make_house
from flocktwin.testbed.weather_service import weather_service_for
from flocktwin.twin import layout as T
from flocktwin.twin.calibration import Segment, fit, nominal_nh3_g_s, segment_start
from flocktwin.twin.ekf import EKF
from flocktwin.twin.model import h_batch, simulate
from flocktwin.twin.observe import Observer, start_ekf
from flocktwin.twin.params import nominal_params, param_dict

log = logging.getLogger(__name__)

VARIABLES = ("t_air", "rh", "co2", "nh3")
HORIZONS_MIN = {"1h": 60, "6h": 360}
REFERENCE = {
    "t_air_rmse_c": {"physics_only": 1.8, "hybrid": 0.4},
    "nh3_mape_pct": {"physics_only": 24.0, "hybrid": 6.0},
}


@dataclass
class FlockRecord:
    """1-min data of one flock: u, w, measured group means, truth house means, EKF states."""

    U: np.ndarray
    W: np.ndarray
    Y: np.ndarray
    truth: np.ndarray
    X_ekf: np.ndarray | None


@dataclass
class Stream:
    """The routine 1-min stream of one flock and what it was recorded with: inputs U,
    disturbances W, measured group means Y (what the edge has), EKF states per parameter
    set (name -> (n, NX)), the truth house means T, RH, CO2, NH3 (scoring only), the
    blueprint's nominal parameters and the observer."""

    U: np.ndarray
    W: np.ndarray
    Y: np.ndarray
    X: dict[str, np.ndarray]
    truth: np.ndarray
    p_nom: np.ndarray
    obs: Observer


def record_stream(
    cfg: HouseConfig,
    hours: float,
    seed: int,
    ekf_params: dict[str, np.ndarray] | None = None,
    progress: Callable[[float], None] | None = None,
    on_minute: Callable[[int, np.ndarray, np.ndarray, np.ndarray], None] | None = None,
) -> Stream:
    """Run the reference RBC for ``hours`` on a fresh flock and record the stream, with one
    1-Hz EKF per entry of ``ekf_params`` (the arrays are used as given, so ``on_minute`` may
    update them). ``on_minute(k, U, W, Y)`` runs after minute k is recorded."""
    ekf_params = ekf_params or {}
    house = make_house(cfg, seed)
    ctl = load_controller("rbc")
    ctl.reset(controller_context(house.spec, house.design))
    names = [s.name for s in house.spec.measurements]
    # the twin gets what a farm gets: the blueprint and the weather service's nowcast
    ws = weather_service_for(house, seed)
    obs = Observer.for_design(house.design, names, ws.pressure_pa)
    n_min = int(hours * 60)
    U = np.zeros((n_min, T.NU))
    W = np.zeros((n_min, T.NW))
    Y = np.zeros((n_min, T.NYG))
    X = {k: np.zeros((n_min, T.NX)) for k in ekf_params}
    ekfs: dict[str, EKF] = {}
    y = house.advance({}, 1.0)
    for k in range(n_min):
        u = ctl.step(house.t, y.latest())
        y = house.advance(u, 60.0)
        Uk, Wk, Yk = obs.arrays(names, y.values, ws.irradiance(y.t))
        U[k], W[k] = Uk.mean(axis=0), Wk.mean(axis=0)
        for g in range(T.NYG):
            Y[k, g] = np.nanmean(Yk[:, obs.groups == g])
        for name, p in ekf_params.items():
            if name not in ekfs:
                ekfs[name] = start_ekf(obs, Yk, Wk, p, cfg.flock.birds_placed)
            ekfs[name].run(Uk, Wk, Yk)
            X[name][k] = ekfs[name].state
        if on_minute is not None:
            on_minute(k, U, W, Y)
        if progress is not None and k % 600 == 0:
            progress(k / n_min)
    logdf = house.oracle().log()
    nz = cfg.geometry.n_zones
    tr = np.column_stack(
        [
            logdf[[f"{b}_z{z + 1}" for z in range(nz)]].mean(axis=1).to_numpy()
            for b in ("t_air_c", "rh_pct", "co2_ppm", "nh3_ppm")
        ]
    )
    # row k of U/W/Y covers minute k; truth row k is the mean over the same minute
    p_nom = nominal_params(house.design, ws.annual_mean_c, ws.pressure_pa)
    return Stream(U, W, Y, X, tr[:n_min], p_nom, obs)


def record_flock(
    cfg: HouseConfig, hours: float, seed: int, p_ekf: np.ndarray | None, progress: Callable[[float], None] | None
) -> tuple[FlockRecord, np.ndarray, Observer]:
    """:func:`record_stream` with at most one EKF (on ``p_ekf``)."""
    st = record_stream(cfg, hours, seed, {"ekf": p_ekf} if p_ekf is not None else None, progress)
    rec = FlockRecord(U=st.U, W=st.W, Y=st.Y, truth=st.truth, X_ekf=st.X.get("ekf"))
    return rec, st.p_nom, st.obs


# the batch calibration's free parameters and extras (docs/twin.md, "Calibration")
FIT_NAMES = ("c_air", "c_struct", "g_out", "g_struct_air", "g_floor", "vent_eff", "latent")
FIT_EXTRAS = ("tw_fraction", "met_multiplier", "nh3_factor")


def batch_calibrate(U: np.ndarray, W: np.ndarray, Y: np.ndarray, p_nom: np.ndarray):
    """The batch calibration on consecutive 6-h segments of a recorded 1-min stream: the
    :func:`~flocktwin.twin.calibration.fit` result and the number of segments."""
    L = 360
    segs = [
        Segment(U=U[s : s + L], W=W[s : s + L], Y=Y[s : s + L + 1], dt=60.0) for s in range(0, U.shape[0] - L - 1, L)
    ]
    return fit(segs, p_nom, names=FIT_NAMES, extras=FIT_EXTRAS, bounds_factor=10.0, max_nfev=80), len(segs)


def _forecast_weather(W: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Add forecast error growing with lead time: outdoor temperature AR(1) with SD
    0.5 K at 1 h and ~1.5 K at 6 h, relative humidity ±5 %, irradiance ±30 %."""
    Wf = W.copy()
    n = W.shape[0]
    e = np.zeros(n)
    for k in range(1, n):
        e[k] = 0.995 * e[k - 1] + rng.normal(0.0, 0.065)
    lead = np.arange(n) / 60.0
    Wf[:, T.W_TOUT] = W[:, T.W_TOUT] + e + rng.normal(0.0, 0.3)
    Wf[:, T.W_TWB] = W[:, T.W_TWB] + 0.7 * e
    Wf[:, T.W_WOUT] = W[:, T.W_WOUT] * (1.0 + rng.normal(0.0, 0.05) * np.minimum(lead / 6.0, 1.0))
    Wf[:, T.W_GHI] = np.clip(W[:, T.W_GHI] * (1.0 + rng.normal(0.0, 0.3)), 0.0, None)
    return Wf


def _metrics(pred: np.ndarray, truth: np.ndarray) -> dict[str, dict[str, float]]:
    out = {}
    for g, name in enumerate(VARIABLES):
        err = pred[:, g] - truth[:, g]
        ok = np.isfinite(err)
        rmse = float(np.sqrt(np.mean(err[ok] ** 2)))
        # MAPE only where the truth is away from zero (NH3 > 1 ppm): percentages of ~0 are noise
        m = ok & (np.abs(truth[:, g]) > (1.0 if name == "nh3" else 0.1))
        mape = float(100.0 * np.mean(np.abs(err[m] / truth[m, g]))) if m.any() else float("nan")
        out[name] = {"rmse": rmse, "mape_pct": mape, "bias": float(np.mean(err[ok])), "n": int(ok.sum())}
    return out


def run_shadow(
    cfg: HouseConfig,
    calib_hours: float = 1000.0,
    test_hours: float = 500.0,
    seed: int = 1,
    turnaround_days: int = 14,
    progress: Callable[[str, float], None] | None = None,
) -> dict:
    """Phase 1: returns the accuracy report (the content of ``accuracy.json``)."""

    def prog(stage: str) -> Callable[[float], None] | None:
        return (lambda f: progress(stage, f)) if progress is not None else None

    # flocks A and B live in one house: one house seed, two flock seeds
    house = cfg.asbuilt.model_copy(
        update={"house_seed": seed if cfg.asbuilt.house_seed is None else cfg.asbuilt.house_seed}
    )
    cfg = cfg.model_copy(update={"asbuilt": house})
    cfg_a = cfg.model_copy(update={"scenario": cfg.scenario.model_copy(update={"seed": seed})})
    rec_a, p_nom, _ = record_flock(cfg_a, calib_hours, seed, None, prog("flock A (calibration data)"))
    cal, n_segs = batch_calibrate(rec_a.U, rec_a.W, rec_a.Y, p_nom)
    p_cal = cal.p.copy()
    start_b = cfg.scenario.start + dt.timedelta(days=cfg.flock.cycle_days + turnaround_days)
    cfg_b = cfg.model_copy(update={"scenario": cfg.scenario.model_copy(update={"start": start_b, "seed": seed + 1})})
    p_cal_ekf = p_cal.copy()
    rec_b, p_nom_b, _ = record_flock(cfg_b, test_hours, seed + 1, p_cal_ekf, prog("flock B (unseen, EKF)"))
    # the two flocks share the house; the site constants (ground, pressure) come from B's weather
    for i in (T.P_TG, T.P_PATM, T.P_RHO, T.P_RHOCP):
        p_nom[i] = p_nom_b[i]
        p_cal[i] = p_nom_b[i]
    rng = np.random.default_rng(seed + 1000)
    H = max(HORIZONS_MIN.values())
    origins = range(60, rec_b.U.shape[0] - H, 60)
    preds: dict[tuple[str, str, str], list[np.ndarray]] = {}
    truths: dict[str, list[np.ndarray]] = {k: [] for k in HORIZONS_MIN}
    birds = cfg.flock.birds_placed
    for o in origins:
        seg = Segment(U=rec_b.U[o : o + H], W=rec_b.W[o : o + H], Y=rec_b.Y[o : o + H + 1], dt=60.0)
        Wf = _forecast_weather(seg.W, rng)
        age = float(seg.W[0, T.W_AGE])
        x_phys = segment_start(seg, p_nom, 0.5, 1.0, nominal_nh3_g_s(age, birds))
        x_cal = segment_start(
            seg,
            p_cal,
            cal.extra["tw_fraction"],
            cal.extra["met_multiplier"],
            nominal_nh3_g_s(age, birds, cal.extra["nh3_factor"]),
        )
        assert rec_b.X_ekf is not None
        x_ekf = rec_b.X_ekf[o - 1].copy()
        # the EKF's multipliers track slowly and partly unobservably (CO2 production vs
        # removal); the _state variant keeps its physical state and NH3 emission but the
        # calibrated multipliers, to show what the multipliers contribute
        x_ekf_state = x_ekf.copy()
        x_ekf_state[T.X_MET] = cal.extra["met_multiplier"]
        x_ekf_state[T.X_UA] = 1.0
        x_ekf_state[T.X_VE] = 1.0
        for variant, x0, p in (
            ("physics_only", x_phys, p_nom),
            ("calibrated", x_cal, p_cal),
            ("calibrated_ekf", x_ekf, p_cal),
            ("calibrated_ekf_state", x_ekf_state, p_cal),
        ):
            for wname, Wuse in (("actual_weather", seg.W), ("forecast_weather", Wf)):
                Y = h_batch(simulate(x0, np.ascontiguousarray(seg.U), np.ascontiguousarray(Wuse), p, 60.0), p)
                for hname, hm in HORIZONS_MIN.items():
                    preds.setdefault((variant, wname, hname), []).append(Y[hm])
        for hname, hm in HORIZONS_MIN.items():
            # the state after hm steps is the end of minute o+hm-1; compare with that minute's truth
            truths[hname].append(rec_b.truth[o + hm - 1])
    report: dict = {"variants": {}, "reference_design": REFERENCE}
    for (variant, wname, hname), vals in preds.items():
        m = _metrics(np.array(vals), np.array(truths[hname]))
        report["variants"].setdefault(variant, {}).setdefault(wname, {})[hname] = m
    X = rec_b.X_ekf
    report["ekf"] = {
        "state_mean": {n: float(np.mean(X[:, i])) for i, n in enumerate(T.STATE_NAMES)},
        "theta_met_mean": float(np.mean(X[:, T.X_MET])),
        "theta_ua_mean": float(np.mean(X[:, T.X_UA])),
        "nh3_emission_g_s_mean": float(np.mean(X[:, T.X_GN])),
        "state_rmse_vs_truth": {
            n: float(np.sqrt(np.nanmean((h_batch(X, p_cal)[:, g] - rec_b.truth[:, g]) ** 2)))
            for g, n in enumerate(VARIABLES)
        },
    }
    report["calibration"] = {
        "parameters": {k: v for k, v in param_dict(p_cal).items()},
        "nominal": {k: v for k, v in param_dict(p_nom).items()},
        "extra": cal.extra,
        "fit_rmse": cal.rmse,
        "segments": n_segs,
        "nfev": cal.nfev,
    }
    report["meta"] = {
        "seed": seed,
        "calib_hours": calib_hours,
        "test_hours": test_hours,
        "flock_a_start": str(cfg.scenario.start),
        "flock_b_start": str(start_b),
        "controller": "rbc",
        "origins": len(list(origins)),
        "weather": cfg.weather.source,
    }
    return report


def accuracy_rows(report: dict) -> list[tuple[str, str, str, float, float, float, float]]:
    """(variant, weather, variable, rmse 1 h, rmse 6 h, mape 1 h, mape 6 h) rows."""
    rows = []
    for variant, by_w in report["variants"].items():
        for wname, by_h in by_w.items():
            for v in VARIABLES:
                rows.append(
                    (
                        variant,
                        wname,
                        v,
                        by_h["1h"][v]["rmse"],
                        by_h["6h"][v]["rmse"],
                        by_h["1h"][v]["mape_pct"],
                        by_h["6h"][v]["mape_pct"],
                    )
                )
    return rows


def run_shadow_modes(cfg: HouseConfig, modes: tuple[str, ...] = ("drawn", "exact"), **kw) -> dict:
    """:func:`run_shadow` per as-built mode: the first mode's report at the top level (the
    content of ``accuracy.json``), every further mode under its name, and the price of
    mismatch (first minus second mode) of the 1-h and 6-h RMSE per variant and variable."""
    reports = {}
    for m in modes:
        c = cfg.model_copy(update={"asbuilt": cfg.asbuilt.model_copy(update={"mode": m})})
        reports[m] = run_shadow(c, **kw)
    out = dict(reports[modes[0]])
    out["meta"] = {**out["meta"], "mode": modes[0], "modes": list(modes)}
    for m in modes[1:]:
        out[m] = reports[m]
    if len(modes) > 1:
        a, b = reports[modes[0]]["variants"], reports[modes[1]]["variants"]
        out["price_of_mismatch"] = {
            variant: {
                h: {
                    v: a[variant]["actual_weather"][h][v]["rmse"] - b[variant]["actual_weather"][h][v]["rmse"]
                    for v in VARIABLES
                }
                for h in HORIZONS_MIN
            }
            for variant in a
        }
    return out


def side_by_side_rows(report: dict) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the 1-h/6-h RMSE (actual weather) per variant and variable, for
    every as-built mode in ``report``, and the 1-h NH3 MAPE."""
    modes = report["meta"].get("modes", [report["meta"].get("mode", "drawn")])
    reps = {modes[0]: report, **{m: report[m] for m in modes[1:]}}
    header = ["variant / variable"]
    for m in modes:
        header += [f"{m} 1h", f"{m} 6h"]
    rows = []
    for variant in report["variants"]:
        for v in VARIABLES:
            cells = [f"{variant} {v}"]
            for m in modes:
                by_h = reps[m]["variants"][variant]["actual_weather"]
                cells += [f"{by_h['1h'][v]['rmse']:.3g}", f"{by_h['6h'][v]['rmse']:.3g}"]
            rows.append(cells)
        cells = [f"{variant} nh3 MAPE %"]
        for m in modes:
            by_h = reps[m]["variants"][variant]["actual_weather"]
            cells += [f"{by_h['1h']['nh3']['mape_pct']:.3g}", f"{by_h['6h']['nh3']['mape_pct']:.3g}"]
        rows.append(cells)
    return header, rows
