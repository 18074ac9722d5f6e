"""The equipped comparison: the MPC and the welfare-matched ``curve_aq`` on each equipment
option and on the package, paired against the same controllers on the unequipped house.

Every option is a scenario (a preset built on the base house); both controllers run on it
with the same seeds, in winter (the study's winter placement), and the comparisons never mix
an equipped controller with an unequipped one: ``mpc_vs_curve_aq`` is within one option,
``vs_base`` is one controller on an option against itself on the base house.
``flocktwin study --equipment NAME[,NAME…] --out DIR`` writes ``equipment.json``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from flocktwin.config.models import HouseConfig
from flocktwin.study.phase3 import SEASONS

CONTROLLERS = ("curve_aq", "mpc")
KEYS = (
    "time_in_tnz_pct",
    "time_in_rh_adjusted_tnz_pct",
    "nh3_hours_over_20ppm",
    "nh3_hours_over_20ppm_any_zone",
    "co2_hours_over_3000ppm",
    "energy_heat_kwh",
    "energy_electric_kwh",
    "energy_total_kwh",
    "propane_litres",
    "energy_cost_usd",
)


def _run(cfg_json: str, controller: str, seed: int) -> dict[str, float]:
    from flocktwin.control import load_controller
    from flocktwin.study.closed_loop import run_closed_loop

    cfg = HouseConfig.model_validate_json(cfg_json)
    res = run_closed_loop(cfg, load_controller(controller), seed=seed, planner=controller == "mpc")
    return {k: float(res.kpis[k]) for k in KEYS}


@dataclass(frozen=True)
class EquipmentRun:
    """One closed-loop flock: an option, a controller, a seed, and its KPIs (units in the keys)."""

    option: str
    controller: str
    seed: int
    kpis: dict[str, float]


@dataclass
class EquipmentResult:
    """Every run, the per-option means over the seeds, and the paired comparisons."""

    days: float
    seeds: tuple[int, ...]
    options: tuple[str, ...]
    runs: list[EquipmentRun] = field(default_factory=list)

    def mean(self, option: str, controller: str) -> dict[str, float]:
        rows = [r.kpis for r in self.runs if r.option == option and r.controller == controller]
        return {k: float(np.mean([r[k] for r in rows])) for k in KEYS}

    def per_seed(self, option: str, controller: str, key: str) -> list[float]:
        rows = sorted((r for r in self.runs if r.option == option and r.controller == controller), key=lambda r: r.seed)
        return [r.kpis[key] for r in rows]

    def comparisons(self) -> dict[str, dict[str, float]]:
        """``<option>.mpc_vs_curve_aq``: energy and cost ratios per seed pair (mean, min, max)
        and welfare differences; ``<option>.<controller>_vs_base``: the same controller on the
        option against the base house (the first option)."""
        out: dict[str, dict[str, float]] = {}
        base = self.options[0]
        for opt in self.options:
            pairs = {
                f"{opt}.mpc_vs_curve_aq": (opt, "mpc", opt, "curve_aq"),
                **{f"{opt}.{c}_vs_{base}": (opt, c, base, c) for c in CONTROLLERS if opt != base},
            }
            for name, (oa, ca, ob, cb) in pairs.items():
                row: dict[str, float] = {}
                for key in ("energy_total_kwh", "energy_heat_kwh", "energy_cost_usd"):
                    r = np.array(self.per_seed(oa, ca, key)) / np.maximum(self.per_seed(ob, cb, key), 1e-9)
                    row[f"{key}_ratio"] = float(r.mean())
                    row[f"{key}_ratio_min"] = float(r.min())
                    row[f"{key}_ratio_max"] = float(r.max())
                for key in ("time_in_tnz_pct", "nh3_hours_over_20ppm", "co2_hours_over_3000ppm"):
                    d = np.array(self.per_seed(oa, ca, key)) - np.array(self.per_seed(ob, cb, key))
                    row[f"{key}_difference"] = float(d.mean())
                out[name] = row
        return out

    def to_json(self) -> dict[str, object]:
        return {
            "days": self.days,
            "seeds": list(self.seeds),
            "options": list(self.options),
            "season": "winter",
            "placement": SEASONS["winter"].isoformat(),
            "runs": [asdict(r) for r in self.runs],
            "means": {o: {c: self.mean(o, c) for c in CONTROLLERS} for o in self.options},
            "comparisons": self.comparisons(),
        }


def run_equipment(
    options: dict[str, HouseConfig],
    *,
    seeds: tuple[int, ...] = (1, 2, 3),
    days: float = 42.0,
    workers: int = 2,
    executor: Executor | None = None,
    progress: Callable[[float], None] | None = None,
) -> EquipmentResult:
    """Both controllers on every option (name -> scenario; the first is the base house), winter."""
    if not options:
        raise ValueError("run_equipment: no options given")
    jobs = []
    for name, cfg in options.items():
        c = cfg.model_copy(
            update={"scenario": cfg.scenario.model_copy(update={"start": SEASONS["winter"], "days": days})}
        )
        cj = HouseConfig.model_validate(c.model_dump()).model_dump_json()
        jobs += [(name, ctl, s, cj) for ctl in CONTROLLERS for s in seeds]
    own = executor is None
    ex = executor or ProcessPoolExecutor(max_workers=workers)
    try:
        futs = [(name, ctl, s, ex.submit(_run, cj, ctl, s)) for name, ctl, s, cj in jobs]
        res = EquipmentResult(days=days, seeds=tuple(seeds), options=tuple(options))
        for i, (name, ctl, s, fut) in enumerate(futs):
            res.runs.append(EquipmentRun(option=name, controller=ctl, seed=s, kpis=fut.result()))
            if progress is not None:
                progress((i + 1) / len(futs))
    finally:
        if own:
            ex.shutdown()
    return res


def summary_lines(res: EquipmentResult) -> list[str]:
    lines = []
    for opt in res.options:
        for ctl in CONTROLLERS:
            m = res.mean(opt, ctl)
            lines.append(
                f"{opt} {ctl}: {m['energy_total_kwh'] / 1e3:,.1f} MWh (heat {m['energy_heat_kwh'] / 1e3:,.1f}),"
                f" ${m['energy_cost_usd']:,.0f}, TNZ {m['time_in_tnz_pct']:.1f} %,"
                f" NH3 > 20 ppm {m['nh3_hours_over_20ppm']:.1f} h"
                f" (worst zone {m['nh3_hours_over_20ppm_any_zone']:.1f}),"
                f" CO2 > 3000 ppm {m['co2_hours_over_3000ppm']:.1f} h"
            )
    for name, c in res.comparisons().items():
        lines.append(
            f"{name}: energy x{c['energy_total_kwh_ratio']:.2f} ({c['energy_total_kwh_ratio_min']:.2f}-"
            f"{c['energy_total_kwh_ratio_max']:.2f}), cost x{c['energy_cost_usd_ratio']:.2f},"
            f" NH3 h {c['nh3_hours_over_20ppm_difference']:+.1f}, TNZ {c['time_in_tnz_pct_difference']:+.1f} points"
        )
    return lines


def write_equipment(res: EquipmentResult, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "equipment.json"
    path.write_text(json.dumps(res.to_json(), indent=2))
    return path
