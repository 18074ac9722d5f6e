"""The hybrid twin measured (``flocktwin hybrid``): the learned residual of
:mod:`flocktwin.twin.residual`, trained by :mod:`flocktwin.study.hybrid` on one flock of a
drawn as-built house, against the physics-only, calibrated and calibrated + EKF twins on
the next flock's unseen hours; and the ablation of the physics penalty on out-of-
distribution weather (trained on winter, tested on a hot July week).

Data as in ``flocktwin shadow`` (:mod:`flocktwin.study.shadow`): flock A (the scenario's
start, January by default) under the reference RBC gives the routine 1-min stream (measured
group means, inputs, the weather service's nowcast); the batch calibration and the
residual are fitted on it alone. Flock B (after a 14-day turnaround, same house) is
unseen: every hour the twins predict 1 h and 6 h ahead with the actual inputs and weather.
The EKF runs at 1 Hz on B's stream twice: on the calibrated model and on the hybrid model
(its context, the calibrated physics' 1-h-old prediction error, updated every hour from
the measured stream). Only the scoring reads the testbed's truth (house means).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flocktwin.config.models import HouseConfig
from flocktwin.study.hybrid import lag_context, make_windows, train_residual
from flocktwin.study.shadow import batch_calibrate, record_stream
from flocktwin.twin import layout as T
from flocktwin.twin.calibration import Segment, nominal_nh3_g_s, segment_start
from flocktwin.twin.model import h_batch, simulate
from flocktwin.twin.residual import ResidualNet, set_context

log = logging.getLogger(__name__)

VARIABLES = ("t_air", "rh", "co2", "nh3")
HORIZONS_MIN = {"1h": 60, "6h": 360}


@dataclass
class Recorded:
    """1-min stream of one flock: inputs U, disturbances W, measured group means Y (what the
    edge has), EKF state estimates per model (name -> (n, NX)), the truth house means
    (scoring only), the nominal parameters and the heater capacity [kW]."""

    U: np.ndarray
    W: np.ndarray
    Y: np.ndarray
    X_ekf: dict[str, np.ndarray]
    truth: np.ndarray
    p_nom: np.ndarray
    heater_kw: float


def record(
    cfg: HouseConfig,
    hours: float,
    seed: int,
    ekf_params: dict[str, np.ndarray] | None = None,
    context: tuple[np.ndarray, dict] | None = None,
    progress: Callable[[float], None] | None = None,
) -> Recorded:
    """:func:`~flocktwin.study.shadow.record_stream` with one 1-Hz EKF per entry of
    ``ekf_params``. ``context``: (calibrated p, its extras) to refresh the held context of
    every hybrid parameter vector each hour from the measured stream."""
    params = {k: np.array(v, dtype=float) for k, v in (ekf_params or {}).items()}
    birds = cfg.flock.birds_placed

    def refresh(k: int, U: np.ndarray, W: np.ndarray, Y: np.ndarray) -> None:
        if context is None or k % 60:
            return
        p_cal, extra = context
        ctx = lag_context(U, W, Y, k, p_cal, extra, birds)
        for p in params.values():
            if p.shape[0] > T.NP:
                set_context(p, ctx[:4] if ctx[4] > 0 else None)

    st = record_stream(cfg, hours, seed, params, progress, refresh)
    return Recorded(st.U, st.W, st.Y, st.X, st.truth, st.p_nom, float(st.obs.heater_kw))


def calibrate(rec: Recorded) -> tuple[np.ndarray, dict[str, float]]:
    """The batch calibration of ``flocktwin shadow`` on a recorded flock."""
    cal, _ = batch_calibrate(rec.U, rec.W, rec.Y, rec.p_nom)
    return cal.p.copy(), dict(cal.extra)


def metrics(pred: np.ndarray, truth: np.ndarray) -> dict[str, dict[str, float]]:
    """RMSE, bias and MAPE (truth > 1 ppm for NH3, > 0.1 otherwise) per variable."""
    out = {}
    for g, name in enumerate(VARIABLES):
        err = pred[:, g] - truth[:, g]
        ok = np.isfinite(err)
        m = ok & (np.abs(truth[:, g]) > (1.0 if name == "nh3" else 0.1))
        out[name] = {
            "rmse": float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else float("nan"),
            "mape_pct": float(100.0 * np.mean(np.abs(err[m] / truth[m, g]))) if m.any() else float("nan"),
            "bias": float(np.mean(err[ok])) if ok.any() else float("nan"),
            "n": int(ok.sum()),
        }
    return out


def score(
    rec: Recorded,
    p_nom: np.ndarray,
    p_cal: np.ndarray,
    extra: dict[str, float],
    hybrids: dict[str, np.ndarray],
    birds: float,
    first_min: int = 60,
    ekf: bool = True,
) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """Predict 1 h and 6 h ahead from every hour of ``rec`` after ``first_min`` with every
    variant; returns variant -> horizon -> variable -> metrics against the truth. Hybrid
    variants (name -> hybrid p) start where the calibrated model does (``name``) or from the
    hybrid EKF's estimate (``name_ekf``, when ``rec.X_ekf`` holds ``name``)."""
    H = max(HORIZONS_MIN.values())
    preds: dict[tuple[str, str], list[np.ndarray]] = {}
    truths: dict[str, list[np.ndarray]] = {h: [] for h in HORIZONS_MIN}
    for o in range(max(first_min, 60), rec.U.shape[0] - H, 60):
        seg = Segment(U=rec.U[o : o + H], W=rec.W[o : o + H], Y=rec.Y[o : o + H + 1], dt=60.0)
        age = float(seg.W[0, T.W_AGE])
        x_phys = segment_start(seg, p_nom, 0.5, 1.0, nominal_nh3_g_s(age, birds))
        x_cal = segment_start(
            seg, p_cal, extra["tw_fraction"], extra["met_multiplier"], nominal_nh3_g_s(age, birds, extra["nh3_factor"])
        )
        ctx = lag_context(rec.U, rec.W, rec.Y, o, p_cal, extra, birds)
        runs: list[tuple[str, np.ndarray, np.ndarray]] = [("physics_only", x_phys, p_nom), ("calibrated", x_cal, p_cal)]
        if ekf and "calibrated" in rec.X_ekf:
            runs.append(("calibrated_ekf", rec.X_ekf["calibrated"][o - 1].copy(), p_cal))
        for name, ph in hybrids.items():
            ph = ph.copy()
            set_context(ph, ctx[:4] if ctx[4] > 0 else None)
            runs.append((name, x_cal, ph))
            if ekf and name in rec.X_ekf:
                runs.append((f"{name}_ekf", rec.X_ekf[name][o - 1].copy(), ph))
        U = np.ascontiguousarray(seg.U)
        Wd = np.ascontiguousarray(seg.W)
        for name, x0, p in runs:
            Yp = h_batch(simulate(x0, U, Wd, p, 60.0), p)
            for hname, hm in HORIZONS_MIN.items():
                preds.setdefault((name, hname), []).append(Yp[hm])
        for hname, hm in HORIZONS_MIN.items():
            truths[hname].append(rec.truth[o + hm - 1])
    out: dict = {}
    for (name, hname), vals in preds.items():
        out.setdefault(name, {})[hname] = metrics(np.array(vals), np.array(truths[hname]))
    return out


def _train(
    rec: Recorded, p_cal: np.ndarray, extra: dict, birds: float, penalty: bool, seed: int, epochs: int, max_windows: int
) -> dict:
    """Train on one-hour windows spread evenly over the flock, at most ``max_windows`` (the
    cost of training is torch's per-operation overhead per window step)."""
    n_h = rec.U.shape[0] / 60.0
    stride = 60 * max(1, int(np.ceil(n_h / max_windows)))
    win = make_windows(rec.U, rec.W, rec.Y, p_cal, extra, birds, stride=stride)
    res = train_residual(win, p_cal, rec.heater_kw, penalty=penalty, epochs=epochs, seed=seed)
    log.info("trained (penalty %s): best epoch %d, %.1f s", penalty, res.best_epoch, res.seconds)
    return {"result": res, "windows": len(win)}


def train_summary(r, windows: int) -> dict:
    """The figures of one training run (a ``TrainResult``) over ``windows`` windows."""
    return {
        "windows": windows,
        "train_windows": r.n_train,
        "val_windows": r.n_val,
        "best_epoch": r.best_epoch,
        "epochs_run": r.history[-1]["epoch"],
        "val_loss_start": r.history[0]["val"],
        "val_loss_best": r.net.meta["val_loss"],
        "seconds": r.seconds,
    }


def _summary(tr: dict) -> dict:
    return train_summary(tr["result"], tr["windows"])


def run_hybrid(
    cfg: HouseConfig,
    calib_hours: float = 1000.0,
    test_hours: float = 500.0,
    july_days: tuple[float, float] = (21.0, 28.0),
    seed: int = 1,
    epochs: int = 100,
    turnaround_days: int = 14,
    ablation: bool = True,
    max_windows: int = 160,
    progress: Callable[[str, float], None] | None = None,
) -> tuple[dict, dict[str, ResidualNet]]:
    """The ``flocktwin hybrid`` report (``hybrid.json``): accuracy per variant on flock B's
    unseen hours, the training summaries, and the July ablation (days ``july_days`` of a
    flock placed on July 1, the twin and the residual from the winter flock A), and the
    trained networks by variant name."""

    def prog(stage: str) -> Callable[[float], None] | None:
        return (lambda f: progress(stage, f)) if progress is not None else None

    house = cfg.asbuilt.model_copy(
        update={"house_seed": seed if cfg.asbuilt.house_seed is None else cfg.asbuilt.house_seed}
    )
    cfg = cfg.model_copy(update={"asbuilt": house})
    birds = cfg.flock.birds_placed
    cfg_a = cfg.model_copy(update={"scenario": cfg.scenario.model_copy(update={"seed": seed})})
    rec_a = record(cfg_a, calib_hours, seed, progress=prog("flock A (training data)"))
    p_cal, extra = calibrate(rec_a)
    pen = _train(rec_a, p_cal, extra, birds, True, seed, epochs, max_windows)
    nets: dict[str, ResidualNet] = {"hybrid": pen["result"].net}
    trained = {"hybrid": _summary(pen)}
    if ablation:
        nopen = _train(rec_a, p_cal, extra, birds, False, seed, epochs, max_windows)
        nets["hybrid_no_penalty"] = nopen["result"].net
        trained["hybrid_no_penalty"] = _summary(nopen)
    start_b = cfg.scenario.start + dt.timedelta(days=cfg.flock.cycle_days + turnaround_days)
    cfg_b = cfg.model_copy(update={"scenario": cfg.scenario.model_copy(update={"start": start_b, "seed": seed + 1})})
    # site constants of B's weather (ground temperature, pressure) as in shadow mode
    probe = record(cfg_b, 1.0 / 60.0, seed + 1)
    for p in (p_cal,):
        for i in (T.P_TG, T.P_PATM, T.P_RHO, T.P_RHOCP):
            p[i] = probe.p_nom[i]
    hyb = {name: net.attach(p_cal) for name, net in nets.items()}
    rec_b = record(
        cfg_b,
        test_hours,
        seed + 1,
        ekf_params={"calibrated": p_cal, "hybrid": hyb["hybrid"]},
        context=(p_cal, extra),
        progress=prog("flock B (unseen, EKF)"),
    )
    report: dict = {
        "unseen": score(rec_b, rec_b.p_nom, p_cal, extra, hyb, birds),
        "training": trained,
        "calibration": {"extra": extra},
        "meta": {
            "seed": seed,
            "calib_hours": calib_hours,
            "test_hours": test_hours,
            "flock_a_start": str(cfg.scenario.start),
            "flock_b_start": str(start_b),
            "as_built": cfg.asbuilt.mode,
            "epochs_max": epochs,
            "max_windows": max_windows,
        },
    }
    if ablation:
        start_j = dt.date(cfg.scenario.start.year, 7, 1)
        sc_j = cfg.scenario.model_copy(update={"start": start_j, "seed": seed + 2})
        cfg_j = cfg.model_copy(update={"scenario": sc_j})
        rec_j = record(cfg_j, july_days[1] * 24.0, seed + 2, progress=prog("July flock (out of distribution)"))
        p_cal_j = p_cal.copy()
        for i in (T.P_TG, T.P_PATM, T.P_RHO, T.P_RHOCP):
            p_cal_j[i] = rec_j.p_nom[i]
        hyb_j = {name: net.attach(p_cal_j) for name, net in nets.items()}
        first = int(july_days[0] * 24 * 60)
        report["july"] = score(rec_j, rec_j.p_nom, p_cal_j, extra, hyb_j, birds, first_min=first, ekf=False)
        t_out = rec_j.W[first:, T.W_TOUT]
        report["meta"]["july"] = {
            "start": str(start_j),
            "days": list(july_days),
            "t_out_mean_c": float(np.mean(t_out)),
            "t_out_max_c": float(np.max(t_out)),
        }
    return report, nets


def write_hybrid(report: dict, nets: dict[str, ResidualNet], out: Path) -> list[Path]:
    """``hybrid.json`` and one ``<variant>.npz`` per trained network in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "hybrid.json"]
    paths[0].write_text(json.dumps(report, indent=2))
    for name, net in nets.items():
        net.save(out / f"{name}.npz")
        paths.append(out / f"{name}.npz")
    return paths


def headline_rows(report: dict, section: str = "unseen") -> list[tuple[str, float, float, float, float, float]]:
    """(variant, T RMSE 1 h, T RMSE 6 h, RH RMSE 1 h, NH3 MAPE 1 h, CO2 RMSE 1 h) rows."""
    rows = []
    for name, by_h in report[section].items():
        a, b = by_h["1h"], by_h["6h"]
        rows.append(
            (name, a["t_air"]["rmse"], b["t_air"]["rmse"], a["rh"]["rmse"], a["nh3"]["mape_pct"], a["co2"]["rmse"])
        )
    return rows
