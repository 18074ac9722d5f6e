"""Phase 3 of the study: the 42-day closed loop under the RBC, the curve controller and the MPC.

Every controller runs the same house, weather file and seeds; a winter and a summer
placement on the scenario's weather (Greensboro by default). The MPC runs with the cloud
day-ahead planner (a plan every local midnight). KPIs are the testbed's truth-side
``kpis.json`` keys; the study reports their mean and standard deviation over seeds.
"""

from __future__ import annotations

import datetime as dt
import logging
import time
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from flocktwin.config.control import ControlConfig
from flocktwin.config.models import HouseConfig
from flocktwin.study.results import RunRow, SeasonAggregate, StudyResult
from flocktwin.testbed.kpis import KPI_KEYS

log = logging.getLogger(__name__)

CONTROLLERS = ("rbc", "curve", "curve_aq", "mpc")
SEASONS = {"winter": dt.date(2021, 1, 10), "summer": dt.date(2021, 7, 1)}
# Table II of the reference design (RBC -> hybrid MPC), per 42-day cycle
REFERENCE = {
    "time_in_tnz_pct": (82.0, 96.0),
    "nh3_hours_over_20ppm": (48.0, 5.0),
    "energy_total_kwh": (4200.0, 3570.0),
}
GOALS = {
    "time_in_tnz_pct": ">= 98",
    "nh3_hours_over_20ppm": "<= 1",
    "energy_total_kwh": "<= 0.8 x RBC and < curve",
    "actuation_travel_pct": "< RBC and < curve",
}
MODES = ("drawn", "exact")  # the as-built house drawn from its blueprint (default), or built exactly
# the KPIs whose drawn-minus-exact difference study.json reports as the price of mismatch
MISMATCH_KEYS = (
    "time_in_tnz_pct",
    "nh3_hours_over_20ppm",
    "co2_hours_over_3000ppm",
    "energy_heat_kwh",
    "electricity_kwh",
    "energy_cost_usd",
)


@dataclass(frozen=True)
class RunSpec:
    controller: str
    season: str
    start: dt.date
    seed: int
    days: float
    mode: str = "drawn"


def welfare_diagnostics(ts: pd.DataFrame, cfg: HouseConfig) -> dict[str, float]:
    """Where the NH3 hours fall (scoring side: reads the truth log).

    nh3_hours_heater_at_capacity: bird-level NH3 above the limit while the heaters deliver
    at least 95 % of their capacity; below_tnz_hours_heater_at_capacity: the bird-level
    felt temperature below the band at the same time. In those hours more air for NH3
    costs heat the house does not have, so the two welfare limits cannot both hold with
    this equipment. [h]

    heat_kwh_week_<n>: heat delivered in week n of the flock, so that energy can be
    compared where welfare does not bind (early weeks) and where it does. [kWh]"""
    dt_h = cfg.scenario.log_interval_s / 3600.0  # the truth log's step
    heat = ts["true_heat_kw"].to_numpy()
    over = ts["true_nh3_ppm"].to_numpy() > cfg.welfare.nh3_max_ppm
    at_cap = heat >= 0.95 * cfg.equipment.heaters.capacity_kw
    # the same age band as the time_below_tnz_pct KPI (the kernel scores it in either tnz_mode)
    cold = ts["true_t_bird_eff_c"].to_numpy() < ts["true_target_c"].to_numpy() - cfg.welfare.tnz_below_k
    out = {
        "nh3_hours_heater_at_capacity": float((over & at_cap).sum() * dt_h),
        "below_tnz_hours_heater_at_capacity": float((cold & at_cap).sum() * dt_h),
    }
    week = (ts["t_s"].to_numpy() // (7 * 86400.0)).astype(int)
    for n in range(int(week.max()) + 1 if week.size else 0):
        out[f"heat_kwh_week_{n + 1}"] = float(heat[week == n].sum() * dt_h)
    return out


# heat decomposition terms: closure accumulators (testbed layout B_E_*) summed per term
BALANCE_TERMS = {
    "ventilation": ("B_E_VENT",),
    "envelope": ("B_E_ROOF", "B_E_WALL", "B_E_END", "B_E_DEEP"),
    "evaporation": ("B_E_EVAP", "B_E_COND"),
    "birds": ("B_E_BIRD",),
    "heaters": ("B_E_HEAT",),
}


def heat_balance_by_week(weeks: list[np.ndarray]) -> dict[str, float]:
    """The house's energy books per flock week from the plant's closure accumulators at the
    week boundaries (scoring side): ``balance_kwh_week_<n>_<term>``, energy into the air and
    structure by ventilation air, the envelope (roof, walls, ends, ground), evaporation and
    condensation (litter, birds' latent share, pads), the birds' sensible heat and the
    heaters; negative is a loss. Their sum is the change in stored heat. [kWh]"""
    from flocktwin.testbed import layout as TL

    out: dict[str, float] = {}
    for n in range(len(weeks) - 1):
        d = weeks[n + 1] - weeks[n]
        for term, keys in BALANCE_TERMS.items():
            out[f"balance_kwh_week_{n + 1}_{term}"] = float(sum(d[getattr(TL, k)] for k in keys) / 3.6e6)
    return out


def _run_one(cfg_json: str, spec: RunSpec, out: str | None, plot: bool, control_json: str | None = None) -> RunRow:
    """One closed-loop cycle (runs in a worker process)."""
    from flocktwin.control import load_controller
    from flocktwin.control.mpc_controller import MPCController
    from flocktwin.study.closed_loop import run_closed_loop
    from flocktwin.study.outputs import plot_overview

    base = HouseConfig.model_validate_json(cfg_json)
    sc = base.scenario.model_copy(update={"start": spec.start, "days": spec.days, "seed": spec.seed})
    ab = base.asbuilt.model_copy(update={"mode": spec.mode})
    cfg = base.model_copy(update={"scenario": sc, "asbuilt": ab, "name": f"{base.name}-{spec.season}"})
    from flocktwin.config.control import ControlConfig

    control = ControlConfig.model_validate_json(control_json) if control_json and spec.controller == "mpc" else None
    ctl = load_controller(spec.controller, control)
    t0 = time.perf_counter()
    res = run_closed_loop(cfg, ctl, seed=spec.seed, planner=spec.controller == "mpc")
    wall = time.perf_counter() - t0
    mpc = None
    if isinstance(ctl, MPCController):
        mpc = {**ctl.slack_summary(), "clamp_events": float(len(ctl.clamp_events))}
        mpc["plans_refused"] = float(len(ctl.plan_rejections))
    plot_name = None
    if out is not None and plot:
        path = Path(out) / f"{spec.controller}-{spec.season}-{spec.mode}-s{spec.seed}.png"
        plot_overview(res, path)
        plot_name = path.name
    return RunRow(
        controller=spec.controller,
        season=spec.season,
        mode=spec.mode,
        seed=spec.seed,
        start=str(spec.start),
        days=spec.days,
        wall_s=wall,
        kpis=res.kpis,
        diagnostics={**welfare_diagnostics(res.timeseries(), cfg), **heat_balance_by_week(res.balance_weeks)},
        mpc=mpc,
        plot=plot_name,
    )


def run_phase3(
    cfg: HouseConfig,
    seeds: tuple[int, ...] = (1, 2, 3),
    days: float = 42.0,
    seasons: dict[str, dt.date] | None = None,
    controllers: tuple[str, ...] = CONTROLLERS,
    out: Path | None = None,
    workers: int = 2,
    progress: Callable[[float], None] | None = None,
    control: ControlConfig | None = None,
    modes: tuple[str, ...] = ("drawn",),
    executor: Executor | None = None,
) -> StudyResult:
    """Run every (controller, season, seed, as-built mode) and aggregate. Writes plots into
    ``out``. ``control`` configures the MPC; ``modes`` picks the as-built houses (``drawn``,
    ``exact`` or both; the first is the study's primary). The cycles run on ``executor`` (any
    ``concurrent.futures`` executor, e.g. Dask's ``Client.get_executor()``), else on a
    process pool of ``workers`` (in this process with ``workers=1``)."""
    seasons = seasons or SEASONS
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise ValueError(f"as-built modes must be among {MODES}, got {list(modes)}")
    specs = [
        RunSpec(c, s, d, seed, days, m)
        for m in modes
        for c in controllers
        for s, d in seasons.items()
        for seed in seeds
    ]
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    cfg_json = cfg.model_dump_json()
    rows: list[RunRow] = []
    t0 = time.perf_counter()
    first = {(sp.controller, sp.season, sp.mode): sp.seed for sp in reversed(specs)}
    control_json = control.model_dump_json() if control is not None else None
    args = [
        (cfg_json, sp, str(out) if out else None, first[(sp.controller, sp.season, sp.mode)] == sp.seed, control_json)
        for sp in specs
    ]
    if executor is None and workers <= 1:
        for i, a in enumerate(args):
            rows.append(_run_one(*a))
            if progress:
                progress((i + 1) / len(args))
    else:
        ex = executor or ProcessPoolExecutor(max_workers=workers)
        try:
            futs = [ex.submit(_run_one, *a) for a in args]
            for i, fut in enumerate(as_completed(futs)):
                rows.append(fut.result())
                if progress:
                    progress((i + 1) / len(args))
        finally:
            if executor is None:
                ex.shutdown()
    return aggregate(rows, cfg, seeds, days, seasons, time.perf_counter() - t0, modes)


COMPARISON_KEYS = ("energy_total_kwh", "energy_heat_kwh", "electricity_kwh", "energy_cost_usd", "co2e_kg")


def _per_controller(rows: list[RunRow], seasons: dict[str, dt.date]) -> dict[str, dict[str, SeasonAggregate]]:
    """{controller: {season: aggregate}} over the seeds of ``rows``."""
    out: dict[str, dict[str, SeasonAggregate]] = {}
    for ctl in sorted({r.controller for r in rows}):
        per = {}
        for season in seasons:
            rs = [r for r in rows if r.controller == ctl and r.season == season]
            if rs:
                per[season] = SeasonAggregate.of(rs)
        out[ctl] = per
    return out


def aggregate(
    rows: list[RunRow],
    cfg: HouseConfig,
    seeds: tuple[int, ...],
    days: float,
    seasons: dict[str, dt.date],
    wall_s: float,
    modes: tuple[str, ...] = ("drawn",),
) -> StudyResult:
    """The study's result: aggregates per mode, the price of mismatch (drawn minus exact,
    when both ran) and the MPC against ``curve_aq`` (ratios of means, when both ran)."""
    meta: dict[str, object] = {
        "preset": cfg.name,
        "weather": cfg.weather.source,
        "seeds": list(seeds),
        "days": days,
        "seasons": {k: str(v) for k, v in seasons.items()},
        "modes": list(modes),
        "primary_mode": modes[0],
        "wall_s": wall_s,
        "energy_note": "energy_total_kwh = heat delivered (propane, LHV) + electricity, carriers mixed;"
        " compare energy_cost_usd and co2e_kg. The reference design does not say what its 4,200 kWh counts",
    }
    by_mode = {m: _per_controller([r for r in rows if r.mode == m], seasons) for m in modes}
    price: dict[str, dict[str, dict[str, float]]] = {}
    if "drawn" in by_mode and "exact" in by_mode:
        for ctl, per in by_mode["drawn"].items():
            for season, e in per.items():
                ex = by_mode["exact"].get(ctl, {}).get(season)
                if ex is not None:
                    price.setdefault(ctl, {})[season] = {k: e.mean[k] - ex.mean[k] for k in MISMATCH_KEYS}
    comparisons: dict[str, dict[str, dict[str, float]]] = {}
    for mode, per in by_mode.items():
        if "mpc" in per and "curve_aq" in per:
            for season in seasons:
                a, b = per["mpc"].get(season), per["curve_aq"].get(season)
                if a is None or b is None:
                    continue
                c = {f"{k}_ratio": a.mean[k] / b.mean[k] if b.mean[k] else float("nan") for k in COMPARISON_KEYS}
                for k in ("nh3_hours_over_20ppm", "co2_hours_over_3000ppm", "time_in_tnz_pct"):
                    c[f"{k}_difference"] = a.mean[k] - b.mean[k]
                comparisons.setdefault(f"mpc_vs_curve_aq_{mode}", {})[season] = c
    return StudyResult(
        meta=meta,
        reference={k: {"rbc": a, "hybrid_mpc": b} for k, (a, b) in REFERENCE.items()},
        goals=GOALS,
        runs=sorted(rows, key=lambda r: (r.mode, r.controller, r.season, r.seed)),
        aggregates=by_mode,
        price_of_mismatch=price,
        comparisons=comparisons,
    )


def missing_kpis(study: dict[str, object]) -> list[str]:
    """KPI keys of kpis.json absent from any aggregate of a study.json (for tests and sanity)."""
    miss = []
    for ctl in CONTROLLERS:
        for season, entry in study.get(ctl, {}).items():  # type: ignore[union-attr]
            for k in KPI_KEYS:
                if k not in entry["mean"]:
                    miss.append(f"{ctl}/{season}/{k}")
    return miss
