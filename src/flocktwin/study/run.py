"""The study as one library call: ``run_study`` runs phase 3 with the phase-2 bandwidth row,
writes ``study.json``, ``bandwidth.json``, ``report.md`` and the plots, and returns the
typed result with the lines ``flocktwin study`` prints. A notebook, the cloud service or a
fleet runner calls this, not the CLI."""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass
from pathlib import Path

from flocktwin.config.control import ControlConfig
from flocktwin.config.models import HouseConfig
from flocktwin.study.phase3 import BALANCE_TERMS, CONTROLLERS, SEASONS, run_phase3
from flocktwin.study.results import StudyResult


@dataclass(frozen=True)
class StudyOutput:
    """A finished study: the result, the files written, the printed summary."""

    result: StudyResult
    paths: dict[str, Path]
    lines: list[str]


def diagnostic_lines(study: dict[str, object]) -> list[str]:
    """The solver, heater-capacity and weekly-heat lines of a study.json."""
    lines = []
    for season, e in study.get("mpc", {}).items():  # type: ignore[union-attr]
        m = e.get("mpc", {})
        if m:
            lines.append(
                f"mpc {season}: solves {m['solves']:.0f}, softened {m['softened_solves']:.0f}, slack used"
                f" {m['slack_used_solves']:.0f}, solve median {m['solve_ms_median']:.2f} ms,"
                f" p99 {m['solve_ms_p99']:.2f} ms"
            )
    for ctl in CONTROLLERS:
        for season, e in study.get(ctl, {}).items():  # type: ignore[union-attr]
            dg = e.get("diagnostics", {})
            if dg:
                hours = 0.01 * e["mean"]["time_below_tnz_pct"] * 24.0 * e["mean"]["simulated_days"]
                lines.append(
                    f"{ctl} {season}, heaters at >= 95 % of capacity: NH3 over its limit"
                    f" {dg['nh3_hours_heater_at_capacity']:.1f} h (of {e['mean']['nh3_hours_over_20ppm']:.1f} h),"
                    f" birds below the TNZ {dg['below_tnz_hours_heater_at_capacity']:.1f} h (of {hours:.1f} h)"
                )
                weeks = [v for k, v in sorted(dg.items()) if k.startswith("heat_kwh_week_")]
                if weeks:
                    lines.append(f"{ctl} {season}, heat by week kWh: " + " / ".join(f"{v:,.0f}" for v in weeks))
                for term in BALANCE_TERMS:
                    per = [v for k, v in sorted(dg.items()) if k.startswith("balance_kwh_week_") and k.endswith(term)]
                    if per:
                        mwh = " / ".join(f"{v / 1e3:+.1f}" for v in per)
                        lines.append(f"{ctl} {season}, {term} by week MWh: {mwh}")
    for name, per in study.get("comparisons", {}).items():  # type: ignore[union-attr]
        for season, c in per.items():
            lines.append(
                f"{name} {season}: energy x{c['energy_total_kwh_ratio']:.2f}, cost x{c['energy_cost_usd_ratio']:.2f},"
                f" NH3 h {c['nh3_hours_over_20ppm_difference']:+.1f},"
                f" CO2 h {c['co2_hours_over_3000ppm_difference']:+.1f},"
                f" TNZ {c['time_in_tnz_pct_difference']:+.1f} points"
            )
    return lines


def run_study(
    cfg: HouseConfig,
    out: Path,
    *,
    seeds: tuple[int, ...] = (1, 2, 3, 4, 5),
    days: float = 42.0,
    seasons: dict[str, dt.date] | None = None,
    controllers: tuple[str, ...] = CONTROLLERS,
    modes: tuple[str, ...] = ("drawn", "exact"),
    control: ControlConfig | None = None,
    bandwidth_days: float = 7.0,
    outage_h: float = 24.0,
    workers: int = 2,
    executor: Executor | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> StudyOutput:
    """Phase 3 (``run_phase3``) plus the phase-2 row (``run_bandwidth``), written to ``out``."""
    from flocktwin.study.bandwidth import run_bandwidth
    from flocktwin.study.report import text_lines, write_report

    def prog(stage: str) -> Callable[[float], None] | None:
        return (lambda f: progress(stage, f)) if progress is not None else None

    result = run_phase3(
        cfg,
        seeds=seeds,
        days=days,
        seasons=seasons or SEASONS,
        controllers=controllers,
        out=out,
        workers=workers,
        progress=prog("phase 3: closed loop"),
        control=control,
        modes=modes,
        executor=executor,
    )
    bw = run_bandwidth(cfg, days=bandwidth_days, seed=1, outage_h=outage_h, progress=prog("phase 2 row"))
    result = result.with_bandwidth(bw)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bandwidth.json").write_text(json.dumps(bw, indent=2))
    data = result.to_json()
    paths = write_report(data, out)
    paths["bandwidth"] = out / "bandwidth.json"
    lines = text_lines(data) + diagnostic_lines(data)
    sc = bw["scenarios"]
    lines.append(
        f"bandwidth (phase 2, {bandwidth_days:g} d): naive streaming {sc['naive_streaming']['mb_per_day']:,.0f}"
        f" MB/day -> edge-first {sc['edge_first']['mb_per_day']:,.2f} MB/day, {sc['edge_first']['records_lost']}"
        " lost; reference design 5,400 -> 180 MB/day"
    )
    lines.append("wrote " + ", ".join(str(p) for p in paths.values()))
    return StudyOutput(result=result, paths=paths, lines=lines)
