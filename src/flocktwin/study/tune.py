"""Tuning the welfare-matched baseline: ``curve_aq``'s CO2/NH3 thresholds on a grid.

The cheapest setting (energy cost over the seeds) whose NH3 and CO2 hours over their limits
are at most ``margin_h`` above the MPC's and whose time in the TNZ is at most ``margin_pct``
points below it, on the winter placement over ``seeds``: the commercial controller set up
as well as its own rules allow to give the MPC's welfare. ``flocktwin tune --out DIR``
writes the grid and the choice (``tune.json``); the chosen setting is frozen as
``CurveAQController``'s defaults and the grid is in docs/mpc.md.
"""

from __future__ import annotations

import datetime as dt
import itertools
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor

import numpy as np

from flocktwin.config.models import HouseConfig

CO2_GRID_PPM = (2000.0, 2250.0, 2500.0, 2750.0)
NH3_GRID_PPM = (8.0, 11.0, 14.0, 17.0)
KEYS = ("time_in_tnz_pct", "nh3_hours_over_20ppm", "co2_hours_over_3000ppm", "energy_cost_usd", "energy_heat_kwh")


def _run(cfg_json: str, controller: str, seed: int, co2: float | None, nh3: float | None) -> dict[str, float]:
    from flocktwin.control import load_controller
    from flocktwin.control.curve_aq import CurveAQController
    from flocktwin.study.closed_loop import run_closed_loop

    cfg = HouseConfig.model_validate_json(cfg_json)
    if controller == "curve_aq":
        assert co2 is not None and nh3 is not None
        ctl = CurveAQController(co2_threshold_ppm=co2, nh3_threshold_ppm=nh3)
    else:
        ctl = load_controller(controller)
    res = run_closed_loop(cfg, ctl, seed=seed, planner=controller == "mpc")
    return {k: res.kpis[k] for k in KEYS}


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.mean([r[k] for r in rows])) for k in KEYS}


def choose(grid: list[dict], margin_h: float = 2.0) -> tuple[dict | None, str]:
    """The frozen setting: the cheapest point that matches the MPC's welfare (rule "match");
    when none does, the point nearest to it, welfare first (rule "closest_welfare"): among
    the points within ``margin_h`` of the grid's fewest NH3 hours, the highest TNZ, then the
    lowest cost."""
    if not grid:
        return None, "none"
    matching = [g for g in grid if g["matches_mpc"]]
    if matching:
        return min(matching, key=lambda g: g["energy_cost_usd"]), "match"
    least = min(g["nh3_hours_over_20ppm"] for g in grid)
    near = [g for g in grid if g["nh3_hours_over_20ppm"] <= least + margin_h]
    return max(near, key=lambda g: (g["time_in_tnz_pct"], -g["energy_cost_usd"])), "closest_welfare"


def tune_curve_aq(
    cfg: HouseConfig,
    seeds: tuple[int, ...] = (1, 2, 3),
    start: dt.date = dt.date(2021, 1, 10),
    days: float = 42.0,
    co2_grid: tuple[float, ...] = CO2_GRID_PPM,
    nh3_grid: tuple[float, ...] = NH3_GRID_PPM,
    margin_h: float = 2.0,
    margin_pct: float = 1.0,
    executor: Executor | None = None,
    progress: Callable[[float], None] | None = None,
) -> dict:
    """The MPC's welfare on ``seeds`` and every grid point's, the matching points and the
    cheapest of them (``choice``; None if no point matches)."""
    sc = cfg.scenario.model_copy(update={"start": start, "days": days})
    cfg_json = cfg.model_copy(update={"scenario": sc}).model_dump_json()
    jobs = [("mpc", s, None, None) for s in seeds]
    jobs += [("curve_aq", s, c, n) for c, n in itertools.product(co2_grid, nh3_grid) for s in seeds]
    own = executor is None
    ex = executor or ProcessPoolExecutor(max_workers=2)
    try:
        futs = [ex.submit(_run, cfg_json, *j) for j in jobs]
        out = []
        for i, f in enumerate(futs):
            out.append(f.result())
            if progress is not None:
                progress((i + 1) / len(futs))
    finally:
        if own:
            ex.shutdown()
    results = dict(zip(jobs, out, strict=True))
    mpc = _mean([results[("mpc", s, None, None)] for s in seeds])
    grid = []
    for c, n in itertools.product(co2_grid, nh3_grid):
        m = _mean([results[("curve_aq", s, c, n)] for s in seeds])
        ok = (
            m["nh3_hours_over_20ppm"] <= mpc["nh3_hours_over_20ppm"] + margin_h
            and m["co2_hours_over_3000ppm"] <= mpc["co2_hours_over_3000ppm"] + margin_h
            and m["time_in_tnz_pct"] >= mpc["time_in_tnz_pct"] - margin_pct
        )
        grid.append({"co2_threshold_ppm": c, "nh3_threshold_ppm": n, "matches_mpc": ok, **m})
    choice, rule = choose(grid, margin_h)
    return {
        "mpc": mpc,
        "grid": grid,
        "choice": choice,
        "choice_rule": rule,
        "meta": {
            "seeds": list(seeds),
            "start": str(start),
            "days": days,
            "margin_h": margin_h,
            "margin_pct": margin_pct,
            "as_built": cfg.asbuilt.mode,
        },
    }
