"""``flocktwin bench anomaly``, ``bench fan`` and ``bench welfare-report``: the cloud's
analytics on seeded injected events in the testbed (``study/cloud_eval.py``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from flocktwin.cli._app import _emit, bench_app


def _out(res: dict, json_out: bool, title: str) -> None:
    if json_out:
        typer.echo(json.dumps(res, indent=2, default=str))
    else:
        _emit({k: v for k, v in res.items() if k != "per_run"}, False, title)


@bench_app.command("anomaly")
def bench_anomaly(
    runs: Annotated[int, typer.Option(min=0, max=50, help="Houses with one injected event each.")] = 6,
    clean: Annotated[int, typer.Option(min=0, max=50, help="Houses without.")] = 3,
    seed: Annotated[int, typer.Option(help="First house seed; the draws come from it too.")] = 11,
    days: Annotated[float, typer.Option(min=3.0, max=42.0, help="Days per house.")] = 4.0,
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Anomaly detection (cloud/anomaly.py) on injected NH3 leaks and activity drops in
    testbed houses and on drawn mortality spikes: recall, false alarms per farm-day, delay."""
    from flocktwin.study.cloud_eval import evaluate_anomaly

    _out(evaluate_anomaly(runs, clean, seed, days), json_out, "anomaly detection")


@bench_app.command("fan")
def bench_fan(
    runs: Annotated[int, typer.Option(min=0, max=50, help="Houses with a fan derate each.")] = 4,
    clean: Annotated[int, typer.Option(min=0, max=50, help="Houses without.")] = 2,
    seed: Annotated[int, typer.Option(help="First house seed; the draws come from it too.")] = 21,
    days: Annotated[float, typer.Option(min=2.0, max=42.0, help="Days per house.")] = 3.0,
    ekf: Annotated[bool, typer.Option("--ekf", help="Also run the edge's EKF: its theta_vent per house.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Fan performance loss (cloud/maintenance.py fan_derate) on injected derates of every
    fan's flow by 10-30 %: detection delay and the derate estimate's error."""
    from flocktwin.study.cloud_eval import evaluate_fan

    _out(evaluate_fan(runs, clean, seed, days, ekf=ekf), json_out, "fan derate detection")


@bench_app.command("welfare-report")
def bench_welfare_report(
    seed: Annotated[int, typer.Option(help="The testbed house's seed.")] = 1,
    days: Annotated[int, typer.Option(min=1, max=60, help="Days from placement.")] = 42,
    out: Annotated[Path, typer.Option(help="Folder for welfare-<seed>.html and .pdf.")] = Path("."),
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """A simulated flock's welfare report (EU 2007/43/EC), HTML and PDF, from what its edge
    would have sent."""
    from flocktwin.study.cloud_eval import simulated_flock_report

    _out(simulated_flock_report(seed, days, str(out)), json_out, "welfare report")
