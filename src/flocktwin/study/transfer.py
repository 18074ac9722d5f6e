"""Transfer across facilities (``flocktwin transfer``): the Domain Transfer Score of the
reference design and the retention ratio, with the fine-tuning curve.

House A is the source preset's drawn as-built house (the tunnel-ventilated default), house
B the target preset's (the curtain-sided ``curtain`` house in Miami); each preset's house
is drawn with the same house seed. As in ``flocktwin hybrid``
(:mod:`flocktwin.study.hybrid_eval`), every stream is the reference RBC's routine 1-min
record (:func:`~flocktwin.study.shadow.record_stream`: measured group means, inputs, the
weather service's nowcast); the twin sees only the blueprints and these streams, and only
the scoring reads the testbed's truth (house means).

- A1 (first flock in A, ``calib_hours``): batch calibration
  (:func:`~flocktwin.study.shadow.batch_calibrate`) and the residual network.
- A2 (next flock in A, unseen, ``test_hours``): the source accuracy, RMSE_A.
- B1 (first flock in B): the first 1, 3 and 7 days fine-tune the network.
- B2 (next flock in B, unseen, ``test_hours``): every score on B.

**Carrying A's twin to B.** A's calibration is carried as factors on A's blueprint: each
fitted parameter of B's twin is B's blueprint value times (A's fitted / A's nominal), the
fitted extras (structure fraction, metabolic and NH3 factors) as they are. The network is
carried unchanged, its heater feature read as a fraction of B's heater capacity. The
transferred twin is the hybrid without the EKF, started like the ``calibrated`` variant.

- RMSE_baseline: the facility-agnostic physics model with B's blueprint (nominal) only;
- RMSE_transfer: the transferred hybrid on B2 without retraining (0 days);
- DTS = 1 − RMSE_transfer / RMSE_baseline;
- retention = accuracy on B / accuracy on A with accuracy = 1 / RMSE, i.e. RMSE_A / RMSE_B,
  for the transfer and for each fine-tuned network.

Fine-tuning: the transferred network trained further (same loss, its standardisation kept)
on the one-hour windows of B1's first d days, the physics as transferred.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from flocktwin.config.models import HouseConfig
from flocktwin.study.hybrid import make_windows, train_residual
from flocktwin.study.hybrid_eval import HORIZONS_MIN, VARIABLES, Recorded, calibrate, record, score, train_summary
from flocktwin.twin import layout as T
from flocktwin.twin.calibration import FIT_PARAMS
from flocktwin.twin.residual import ResidualNet

log = logging.getLogger(__name__)

FINETUNE_DAYS = (0.0, 1.0, 3.0, 7.0)
SITE = (T.P_TG, T.P_PATM, T.P_RHO, T.P_RHOCP)  # site constants: from the house's own weather
GOALS = {"dts": 0.92, "retention_after_1d": 0.9}


def domain_transfer_score(rmse_transfer: float, rmse_baseline: float) -> float:
    """DTS = 1 − RMSE_transfer / RMSE_baseline (the reference design, section VII.B). [-]"""
    if not rmse_baseline > 0:
        return float("nan")
    return float(1.0 - rmse_transfer / rmse_baseline)


def retention_ratio(rmse_source: float, rmse_target: float) -> float:
    """Accuracy on the target house over accuracy on the source house, accuracy = 1 / RMSE:
    RMSE_source / RMSE_target (1 = as accurate on the new house as on the old). [-]"""
    if not rmse_target > 0:
        return float("nan")
    return float(rmse_source / rmse_target)


def transfer_parameters(p_cal_a: np.ndarray, p_nom_a: np.ndarray, p_nom_b: np.ndarray) -> np.ndarray:
    """B's twin parameters carrying A's calibration: B's blueprint values, each batch-fitted
    parameter scaled by A's fitted / nominal ratio (physics part only, length NP)."""
    p = np.array(p_nom_b[: T.NP], dtype=float)
    for i in FIT_PARAMS.values():
        if p_nom_a[i] != 0:
            p[i] = p_nom_b[i] * p_cal_a[i] / p_nom_a[i]
    return p


def _flock(cfg: HouseConfig, seed: int, flock: int, turnaround_days: int) -> HouseConfig:
    """Flock ``flock`` (0, 1, ...) of the scenario's house, its own flock seed."""
    start = cfg.scenario.start + dt.timedelta(days=flock * (cfg.flock.cycle_days + turnaround_days))
    return cfg.model_copy(update={"scenario": cfg.scenario.model_copy(update={"start": start, "seed": seed})})


def _house(cfg: HouseConfig, seed: int) -> HouseConfig:
    house = cfg.asbuilt.model_copy(
        update={"house_seed": seed if cfg.asbuilt.house_seed is None else cfg.asbuilt.house_seed}
    )
    return cfg.model_copy(update={"asbuilt": house})


def _windows(rec: Recorded, minutes: int, p: np.ndarray, extra: dict, birds: float, max_windows: int):
    """One-hour training windows of the first ``minutes`` of ``rec``, at most ``max_windows``
    spread evenly (as ``flocktwin hybrid``)."""
    n = min(minutes, rec.U.shape[0])
    stride = 60 * max(1, int(np.ceil(n / 60.0 / max_windows)))
    return make_windows(rec.U[:n], rec.W[:n], rec.Y[:n], p, extra, birds, stride=stride)


def case_name(days: float) -> str:
    """The variant name of a fine-tuning case: ``transfer`` for 0 days, else ``finetune_<d>d``."""
    return "transfer" if days == 0 else f"finetune_{days:g}d"


def summarise(score_a: dict, score_b: dict, finetune_days: Sequence[float]) -> dict[str, dict[str, dict]]:
    """Per variable and horizon: ``dts``, ``retention`` (of the transfer), RMSE per case and
    the fine-tuning curve (days, RMSE, DTS, retention), from the scores of the source
    hybrid on A2 (``score_a``) and of every variant on B2 (``score_b``)."""
    out: dict[str, dict[str, dict]] = {}
    for v in VARIABLES:
        out[v] = {}
        for h in HORIZONS_MIN:
            rmse = {
                "source_a": score_a["hybrid"][h][v]["rmse"],
                "baseline": score_b["physics_only"][h][v]["rmse"],
                "transfer_physics": score_b["calibrated"][h][v]["rmse"],
            }
            for d in finetune_days:
                rmse[case_name(d)] = score_b[case_name(d)][h][v]["rmse"]
            curve = {
                "days": [float(d) for d in finetune_days],
                "rmse": [rmse[case_name(d)] for d in finetune_days],
            }
            curve["dts"] = [domain_transfer_score(r, rmse["baseline"]) for r in curve["rmse"]]
            curve["retention"] = [retention_ratio(rmse["source_a"], r) for r in curve["rmse"]]
            out[v][h] = {
                "dts": domain_transfer_score(rmse["transfer"], rmse["baseline"]),
                "retention": retention_ratio(rmse["source_a"], rmse["transfer"]),
                "rmse": rmse,
                "finetune": curve,
            }
    return out


def run_transfer(
    cfg_a: HouseConfig,
    cfg_b: HouseConfig,
    seed: int = 1,
    calib_hours: float = 1000.0,
    test_hours: float = 500.0,
    finetune_days: Sequence[float] = FINETUNE_DAYS,
    epochs: int = 100,
    max_windows: int = 160,
    turnaround_days: int = 14,
    progress: Callable[[str, float], None] | None = None,
) -> tuple[dict, dict[str, ResidualNet]]:
    """The ``transfer.json`` report and the networks by case name (``source`` is A's)."""

    def prog(stage: str) -> Callable[[float], None] | None:
        return (lambda f: progress(stage, f)) if progress is not None else None

    finetune_days = sorted({0.0, *(float(d) for d in finetune_days)})
    cfg_a, cfg_b = _house(cfg_a, seed), _house(cfg_b, seed)
    birds_a, birds_b = cfg_a.flock.birds_placed, cfg_b.flock.birds_placed
    # house A: calibrate and train on A1, the source accuracy on the unseen A2
    rec_a1 = record(_flock(cfg_a, seed, 0, turnaround_days), calib_hours, seed, progress=prog("A1 (training)"))
    p_cal_a, extra = calibrate(rec_a1)
    win = _windows(rec_a1, rec_a1.U.shape[0], p_cal_a, extra, birds_a, max_windows)
    res = train_residual(win, p_cal_a, rec_a1.heater_kw, epochs=epochs, seed=seed)
    net_a = res.net
    nets = {"source": net_a}
    training = {"source": train_summary(res, len(win))}
    rec_a2 = record(_flock(cfg_a, seed + 1, 1, turnaround_days), test_hours, seed + 1, progress=prog("A2 (unseen)"))
    p_a2 = p_cal_a.copy()
    p_a2[list(SITE)] = rec_a2.p_nom[list(SITE)]
    score_a = score(rec_a2, rec_a2.p_nom, p_a2, extra, {"hybrid": net_a.attach(p_a2)}, birds_a, ekf=False)
    # house B: fine-tuning data B1, unseen B2
    b1_hours = max(max(finetune_days) * 24.0, 1.0 / 60.0)
    rec_b1 = record(_flock(cfg_b, seed + 2, 0, turnaround_days), b1_hours, seed + 2, progress=prog("B1 (fine-tuning)"))
    rec_b2 = record(_flock(cfg_b, seed + 3, 1, turnaround_days), test_hours, seed + 3, progress=prog("B2 (unseen)"))
    p_tr = transfer_parameters(p_cal_a, rec_a1.p_nom, rec_b2.p_nom)
    p_tr_b1 = p_tr.copy()
    p_tr_b1[list(SITE)] = rec_b1.p_nom[list(SITE)]
    net_0 = dataclasses.replace(net_a, heater_kw=rec_b2.heater_kw, meta=dict(net_a.meta))
    hybrids = {"transfer": net_0.attach(p_tr)}
    nets["transfer"] = net_0
    for d in finetune_days:
        if d == 0:
            continue
        if progress is not None:
            progress(f"fine-tuning on {d:g} d of B", 0.0)
        w = _windows(rec_b1, round(d * 1440), p_tr_b1, extra, birds_b, max_windows)
        r = train_residual(w, p_tr_b1, rec_b1.heater_kw, epochs=epochs, seed=seed, init=net_0)
        nets[case_name(d)] = r.net
        training[case_name(d)] = train_summary(r, len(w))
        hybrids[case_name(d)] = r.net.attach(p_tr)
    score_b = score(rec_b2, rec_b2.p_nom, p_tr, extra, hybrids, birds_b, ekf=False)
    by_var = summarise(score_a, score_b, finetune_days)
    d1 = min((d for d in finetune_days if d >= 1.0), default=None)
    report = {
        "variables": by_var,
        "headline": {
            v: {
                h: {
                    "dts": by_var[v][h]["dts"],
                    "retention": by_var[v][h]["retention"],
                    "retention_after_1d": (
                        by_var[v][h]["finetune"]["retention"][finetune_days.index(d1)] if d1 is not None else None
                    ),
                }
                for h in HORIZONS_MIN
            }
            for v in VARIABLES
        },
        "goals": GOALS,
        "scores": {"source_a2": score_a, "target_b2": score_b},
        "training": training,
        "calibration": {
            "extra": extra,
            "factors": {k: float(p_cal_a[i] / rec_a1.p_nom[i]) for k, i in FIT_PARAMS.items()},
        },
        "meta": {
            "seed": seed,
            "house_seed": cfg_a.asbuilt.house_seed,
            "source": _house_meta(cfg_a, turnaround_days),
            "target": _house_meta(cfg_b, turnaround_days),
            "calib_hours": calib_hours,
            "test_hours": test_hours,
            "finetune_days": finetune_days,
            "epochs_max": epochs,
            "max_windows": max_windows,
            "flock_seeds": {"A1": seed, "A2": seed + 1, "B1": seed + 2, "B2": seed + 3},
            "controller": "rbc",
            "ekf": False,
        },
    }
    return report, nets


def _house_meta(cfg: HouseConfig, turnaround_days: int) -> dict:
    eq = cfg.equipment
    return {
        "preset": cfg.name,
        "as_built": cfg.asbuilt.mode,
        "weather": cfg.weather.source,
        "first_flock_start": str(cfg.scenario.start),
        "second_flock_start": str(_flock(cfg, 0, 1, turnaround_days).scenario.start),
        "size_m": [cfg.geometry.length_m, cfg.geometry.width_m],
        "birds": cfg.flock.birds_placed,
        "sidewall_fans": eq.sidewall_fans.count,
        "tunnel_fans": eq.tunnel_fans.count,
        "pad_area_m2": eq.pads.area_m2,
        "heater_kw": eq.heaters.capacity_kw,
    }


def write_transfer(report: dict, nets: dict[str, ResidualNet], out: Path) -> list[Path]:
    """``transfer.json``, ``transfer.png`` (RMSE against fine-tuning days per variable, with
    the baseline and the source house) and one ``<case>.npz`` per network in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "transfer.json", out / "transfer.png"]
    paths[0].write_text(json.dumps(report, indent=2))
    plot_transfer(report, paths[1])
    for name, net in nets.items():
        net.save(out / f"{name}.npz")
        paths.append(out / f"{name}.npz")
    return paths


UNITS = {"t_air": "K", "rh": "% RH", "co2": "ppm", "nh3": "ppm"}


def plot_transfer(report: dict, path: Path) -> None:
    """Four panels (T, RH, CO2, NH3): RMSE on house B against days of fine-tuning, 1 h and
    6 h, with the baseline (B's blueprint) and the source accuracy (A) dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8))
    meta = report["meta"]
    for ax, v in zip(axes, VARIABLES, strict=True):
        for h, color in zip(HORIZONS_MIN, ("tab:blue", "tab:orange"), strict=False):
            r = report["variables"][v][h]
            c = r["finetune"]
            ax.plot(c["days"], c["rmse"], "o-", color=color, label=f"{h}: transferred, fine-tuned")
            ax.axhline(r["rmse"]["baseline"], color=color, ls="--", lw=1, label=f"{h}: B blueprint only")
            ax.axhline(r["rmse"]["source_a"], color=color, ls=":", lw=1, label=f"{h}: on source house A")
        ax.set_title(f"{v}  (DTS 1 h {report['variables'][v]['1h']['dts']:.2f})")
        ax.set_xlabel("days of house B's data")
        ax.set_ylabel(f"RMSE [{UNITS[v]}]")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=6, fontsize=8, frameon=False)
    fig.suptitle(
        f"Transfer {meta['source']['preset']} -> {meta['target']['preset']} (seed {meta['seed']}, unseen flock of B)",
        fontsize=10,
    )
    fig.tight_layout(rect=(0.0, 0.07, 1.0, 1.0))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def headline_rows(report: dict) -> list[tuple[str, str, float, float, float, float, float, float]]:
    """(variable, horizon, RMSE A, RMSE baseline, RMSE transfer, DTS, retention, retention
    after 1 day) rows."""
    rows = []
    for v in VARIABLES:
        for h in HORIZONS_MIN:
            r = report["variables"][v][h]
            r1 = report["headline"][v][h]["retention_after_1d"]
            rows.append(
                (
                    v,
                    h,
                    r["rmse"]["source_a"],
                    r["rmse"]["baseline"],
                    r["rmse"]["transfer"],
                    r["dts"],
                    r["retention"],
                    float("nan") if r1 is None else r1,
                )
            )
    return rows
