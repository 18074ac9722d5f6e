"""The welfare-energy Pareto front (issue 13): the MPC's NH3 limit swept with its back-offs
held, against ``curve_aq``'s NH3 threshold swept over its grid, on the winter placement.

Every point is the mean over the seeds of paired runs (same house, weather and seeds for
both controllers). Scoring is unchanged: hours over 20 ppm NH3 and 3,000 ppm CO2 at bird
level, whatever limit the controller aimed at. ``flocktwin study --pareto --out DIR``
writes ``pareto.json`` and ``pareto.png``.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from flocktwin.config.models import HouseConfig
from flocktwin.control.curve_aq import CO2_THRESHOLD_PPM

MPC_NH3_LIMITS_PPM = (12.0, 14.0, 16.0, 18.0, 20.0, 25.0)
AQ_NH3_THRESHOLDS_PPM = (8.0, 11.0, 14.0, 17.0)  # the tuning grid (study/tune.py)
KEYS = (
    "energy_total_kwh",
    "energy_heat_kwh",
    "energy_cost_usd",
    "nh3_hours_over_20ppm",
    "nh3_dose_ppm_h",
    "co2_hours_over_3000ppm",
    "time_in_tnz_pct",
)


@dataclass
class ParetoPoint:
    """One setting's KPIs: ``mean`` over the seeds and ``per_seed`` rows (keys of :data:`KEYS`;
    kWh, $, h, ppm·h, %)."""

    controller: str
    setting_ppm: float  # the MPC's NH3 limit or curve_aq's NH3 threshold [ppm]
    mean: dict[str, float]
    per_seed: list[dict[str, float]] = field(default_factory=list)


@dataclass
class ParetoResult:
    points: list[ParetoPoint]
    seeds: list[int]
    start: str
    days: float
    aq_co2_threshold_ppm: float
    dominance: dict[str, float | None]

    def to_json(self) -> dict:
        return asdict(self)


def _run(cfg_json: str, controller: str, seed: int, setting: float, aq_co2: float) -> dict[str, float]:
    from flocktwin.config.control import ControlConfig
    from flocktwin.control import load_controller
    from flocktwin.control.curve_aq import CurveAQController
    from flocktwin.study.closed_loop import run_closed_loop

    cfg = HouseConfig.model_validate_json(cfg_json)
    if controller == "mpc":
        base = ControlConfig()
        ctl = load_controller(
            "mpc", base.model_copy(update={"mpc": base.mpc.model_copy(update={"nh3_limit_ppm": setting})})
        )
    else:
        ctl = CurveAQController(co2_threshold_ppm=aq_co2, nh3_threshold_ppm=setting)
    res = run_closed_loop(cfg, ctl, seed=seed, planner=controller == "mpc")
    return {k: float(res.kpis[k]) for k in KEYS}


def energy_at_matched_welfare(
    front: list[ParetoPoint], welfare_h: float, key: str = "nh3_hours_over_20ppm"
) -> float | None:
    """Energy of ``front`` interpolated (linear in the welfare hours, over the lower convex
    envelope of its points) at ``welfare_h``; None outside the front's range. [kWh]"""
    pts = sorted((p.mean[key], p.mean["energy_total_kwh"]) for p in front)
    # keep the non-dominated points: energy must fall as welfare hours rise
    nd: list[tuple[float, float]] = []
    for h, e in pts:
        if not nd or e < nd[-1][1]:
            nd.append((h, e))
    if not nd or welfare_h < nd[0][0] or welfare_h > nd[-1][0]:
        return None
    hs, es = zip(*nd, strict=True)
    return float(np.interp(welfare_h, hs, es))


def dominance(points: list[ParetoPoint]) -> dict[str, float | None]:
    """Per ``curve_aq`` point, the MPC front's energy at the same NH3 hours over the point's
    energy (``mpc_over_aq_<threshold>``: < 1 means the MPC is cheaper at matched welfare)."""
    mpc = [p for p in points if p.controller == "mpc"]
    out: dict[str, float | None] = {}
    for p in points:
        if p.controller != "curve_aq":
            continue
        e = energy_at_matched_welfare(mpc, p.mean["nh3_hours_over_20ppm"])
        out[f"mpc_over_aq_{p.setting_ppm:g}"] = None if e is None else e / p.mean["energy_total_kwh"]
    return out


def pareto_sweep(
    cfg: HouseConfig,
    seeds: tuple[int, ...] = (1, 2, 3),
    start: dt.date = dt.date(2021, 1, 10),
    days: float = 42.0,
    mpc_limits: tuple[float, ...] = MPC_NH3_LIMITS_PPM,
    aq_thresholds: tuple[float, ...] = AQ_NH3_THRESHOLDS_PPM,
    aq_co2_threshold_ppm: float = CO2_THRESHOLD_PPM,
    executor: Executor | None = None,
    progress: Callable[[float], None] | None = None,
) -> ParetoResult:
    """Run the sweep (paired runs per seed) and return its points and dominance ratios."""
    sc = cfg.scenario.model_copy(update={"start": start, "days": days})
    cfg_json = cfg.model_copy(update={"scenario": sc}).model_dump_json()
    jobs = [("mpc", s, v) for v in mpc_limits for s in seeds]
    jobs += [("curve_aq", s, v) for v in aq_thresholds for s in seeds]
    own = executor is None
    ex = executor or ProcessPoolExecutor(max_workers=2)
    try:
        futs = [ex.submit(_run, cfg_json, c, s, v, aq_co2_threshold_ppm) for c, s, v in jobs]
        rows = []
        for i, f in enumerate(futs):
            rows.append(f.result())
            if progress is not None:
                progress((i + 1) / len(futs))
    finally:
        if own:
            ex.shutdown()
    by_job = dict(zip(jobs, rows, strict=True))
    points = []
    for ctl, settings in (("mpc", mpc_limits), ("curve_aq", aq_thresholds)):
        for v in settings:
            per = [by_job[(ctl, s, v)] for s in seeds]
            mean = {k: float(np.mean([r[k] for r in per])) for k in KEYS}
            points.append(ParetoPoint(ctl, float(v), mean, per))
    return ParetoResult(points, list(seeds), str(start), days, aq_co2_threshold_ppm, dominance(points))


def plot_pareto(result: ParetoResult, path: Path) -> Path:
    """Energy against NH3 hours, NH3 dose and CO2 hours, one series per controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_keys = (
        ("nh3_hours_over_20ppm", "NH3 > 20 ppm [h]"),
        ("nh3_dose_ppm_h", "NH3 dose > 20 ppm [ppm h]"),
        ("co2_hours_over_3000ppm", "CO2 > 3000 ppm [h]"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharey=True)
    for ax, (key, label) in zip(axes, axes_keys, strict=True):
        for ctl, marker in (("mpc", "o-"), ("curve_aq", "s--")):
            pts = sorted(
                (p.mean[key], p.mean["energy_total_kwh"] / 1000.0, p.setting_ppm)
                for p in result.points
                if p.controller == ctl
            )
            if not pts:
                continue
            x, y, _ = zip(*pts, strict=True)
            ax.plot(x, y, marker, label=ctl)
            for xi, yi, si in pts:
                ax.annotate(f"{si:g}", (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("heat + electricity [MWh]")
    axes[0].legend()
    fig.suptitle(f"winter from {result.start}, seeds {result.seeds}: labels are the NH3 setting [ppm]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summary_lines(result: ParetoResult) -> list[str]:
    """The front as text: one line per point (means over the seeds), then the dominance ratios."""
    head = ("controller", "NH3 set", "MWh", "$", "NH3 h", "dose", "CO2 h", "TNZ %")
    lines = [f"{head[0]:<10} " + " ".join(f"{h:>7}" for h in head[1:])]
    for p in result.points:
        m = p.mean
        lines.append(
            f"{p.controller:<10} {p.setting_ppm:>7g} {m['energy_total_kwh'] / 1000:>7.1f} {m['energy_cost_usd']:>7.0f}"
            f" {m['nh3_hours_over_20ppm']:>7.1f} {m['nh3_dose_ppm_h']:>7.1f} {m['co2_hours_over_3000ppm']:>7.1f}"
            f" {m['time_in_tnz_pct']:>7.1f}"
        )
    for k, v in result.dominance.items():
        lines.append(f"{k}: " + ("outside the MPC front's range" if v is None else f"{v:.3f}"))
    return lines


def run_pareto(cfg: HouseConfig, out: Path, **kwargs) -> tuple[ParetoResult, dict[str, Path]]:
    """:func:`pareto_sweep` written to ``out``: ``pareto.json`` and ``pareto.png``."""
    import json

    result = pareto_sweep(cfg, **kwargs)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "pareto.json", "plot": out / "pareto.png"}
    paths["json"].write_text(json.dumps(result.to_json(), indent=2))
    plot_pareto(result, paths["plot"])
    return result, paths
