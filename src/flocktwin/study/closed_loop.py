"""Run a controller against the testbed house in closed loop."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from flocktwin.config.models import HouseConfig
from flocktwin.control.base import Controller, ControllerError, controller_context
from flocktwin.testbed.house import House, make_house
from flocktwin.testbed.weather_service import weather_service_for

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    house: House
    kpis: dict[str, float]
    sensors: pd.DataFrame  # sensor readings at the log interval
    inputs: pd.DataFrame  # commanded inputs at the log interval
    wall_s: float = 0.0
    notes: list[str] = field(default_factory=list)
    # the plant's closure accumulators (layout B_*) at the start, every 7 days and the end:
    # scoring code reads them for the weekly heat decomposition
    balance_weeks: list[np.ndarray] = field(default_factory=list)

    def timeseries(self) -> pd.DataFrame:
        truth = self.house.oracle().log().set_index("t_s")
        nz = self.house.oracle().config().geometry.n_zones
        # house means (zones have equal volume) next to the bird-level values
        for block in ("t_air_c", "rh_pct", "co2_ppm", "nh3_ppm"):
            truth[f"house_{block}"] = truth[[f"{block}_z{z + 1}" for z in range(nz)]].mean(axis=1)
        truth.columns = [f"true_{c}" for c in truth.columns]
        df = truth.join(self.sensors, how="left").join(self.inputs, how="left")
        start = pd.Timestamp(self.house.design.placement_date)
        df.insert(0, "time", start + pd.to_timedelta(df.index.to_numpy(), unit="s"))
        return df.reset_index()


def run_closed_loop(
    cfg: HouseConfig,
    controller: Controller,
    seed: int | None = None,
    progress: Callable[[float], None] | None = None,
    weather_service: bool = True,
    planner: bool = False,
) -> RunResult:
    """Simulate ``cfg.scenario.days`` under ``controller``; ``progress`` gets the fraction done.

    weather_service: connect a weather service (irradiance nowcast, forecasts with error,
    seeded from ``seed``) to the controller context.
    planner: run the cloud day-ahead planner at every local midnight on the controller's
    twin snapshot and hand it the plan (controllers with ``receive_plan``).
    """
    import time

    t_wall = time.perf_counter()
    house = make_house(cfg, seed)
    s = cfg.scenario.seed if seed is None else seed
    ws = weather_service_for(house, s) if weather_service else None
    ctx = controller_context(house.spec, house.design, ws)
    controller.reset(ctx)
    observe = getattr(controller, "observe", None)
    cloud = None
    if planner:
        from flocktwin.control.planner import DayAheadPlanner

        if not hasattr(controller, "receive_plan"):
            raise ControllerError("planner=True needs a controller with receive_plan()")
        cloud = DayAheadPlanner(ctx, getattr(controller, "config", None))
    next_plan = 0.0
    interval = float(getattr(controller, "control_interval_s", cfg.scenario.control_interval_s))
    step = cfg.scenario.step_s
    interval = max(step, round(interval / step) * step)
    log_dt = cfg.scenario.log_interval_s
    total = cfg.scenario.days * 86400.0
    names = [s.name for s in house.spec.measurements]
    in_names = [s.name for s in house.spec.inputs]
    sens_rows: list[np.ndarray] = []
    sens_t: list[np.ndarray] = []
    in_rows: list[list[float]] = []
    in_t: list[float] = []
    y = house.advance({}, step)
    if observe is not None:
        observe(y)
    sens_rows.append(y.values[-1:])
    sens_t.append(y.t[-1:])
    last_u = dict.fromkeys(in_names, 0.0)
    next_log = log_dt
    next_prog = 0.0
    weeks = [house.oracle().accumulators()[1]]
    next_week = 7 * 86400.0
    last_snap = house.t
    while house.t < total - 1e-6:
        if cloud is not None and house.t >= next_plan:
            plan = cloud.plan(house.t, controller.twin_snapshot(), getattr(controller, "u_prev", None))  # type: ignore[attr-defined]
            controller.receive_plan(plan)  # type: ignore[attr-defined]
            next_plan += 86400.0
        u = controller.step(house.t, y.latest())
        if not isinstance(u, dict):
            raise ControllerError(f"controller returned {type(u).__name__}, expected dict")
        last_u.update({k: float(v) for k, v in u.items() if k in last_u})
        dt = min(interval, total - house.t)
        dt = max(step, round(dt / step) * step)
        y = house.advance(u, dt)
        if observe is not None:
            observe(y)
        # keep sensor samples that fall on the log grid
        k = np.nonzero(np.abs(np.mod(y.t + 1e-6, log_dt)) < 1e-3)[0]
        if k.size:
            sens_rows.append(y.values[k])
            sens_t.append(y.t[k])
        while next_log <= house.t + 1e-6:
            in_t.append(next_log)
            in_rows.append([last_u[n] for n in in_names])
            next_log += log_dt
        if house.t >= next_week - 1e-6:
            weeks.append(house.oracle().accumulators()[1])
            next_week += 7 * 86400.0
            last_snap = house.t
        if progress is not None and house.t >= next_prog:
            progress(min(house.t / total, 1.0))
            next_prog += total / 200.0
    sensors = pd.DataFrame(
        np.vstack(sens_rows),
        columns=[f"meas_{n}" for n in names],
        index=pd.Index(np.concatenate(sens_t), name="t_s"),
    )
    sensors = sensors[~sensors.index.duplicated(keep="last")]
    inputs = pd.DataFrame(in_rows, columns=[f"u_{n}" for n in in_names], index=pd.Index(in_t, name="t_s"))
    res = RunResult(
        house=house,
        kpis=house.oracle().kpis(),
        sensors=sensors,
        inputs=inputs,
        wall_s=time.perf_counter() - t_wall,
        balance_weeks=weeks if last_snap >= house.t - 1e-6 else [*weeks, house.oracle().accumulators()[1]],
    )
    if house.clip_count:
        res.notes.append(f"{house.clip_count} input commands were clipped to equipment limits")
    if any(math.isnan(v) for v in res.kpis.values()):
        raise RuntimeError(f"KPI computation produced NaN: {res.kpis}")
    return res
