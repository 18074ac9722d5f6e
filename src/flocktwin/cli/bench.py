"""``flocktwin bench ...``: the benchmarks that print the issues' figures."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from flocktwin.cli._app import (
    CONTROL_HELP,
    _control,
    _emit,
    bench_app,
    console,
)


@bench_app.command("plant")
def bench_plant(
    days: Annotated[float, typer.Option(help="Simulated days.")] = 42.0,
    chunk_s: Annotated[float, typer.Option(help="Seconds per advance() call.")] = 3600.0,
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
) -> None:
    """Wall time and real-time factor of the plant at a 1-s step with all sensors."""
    from flocktwin.bench import bench_plant as run

    _emit(run(days=days, chunk_s=chunk_s), json_out, "plant benchmark (one core)")


@bench_app.command("ekf")
def bench_ekf(
    hours: Annotated[float, typer.Option(help="Hours of 1-Hz data to filter.")] = 24.0,
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
) -> None:
    """EKF cost per 1-Hz predict+update on one core."""
    from flocktwin.bench import bench_ekf as run

    _emit(run(hours=hours), json_out, "EKF benchmark (one core)")


@bench_app.command("mpc")
def bench_mpc(
    hours: Annotated[float, typer.Option(help="Hours of winter closed loop per horizon.")] = 24.0,
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
) -> None:
    """MPC solve time (median, p99) for N = 6, 12, 24 on one core, with a CVXPY cross-check."""
    from flocktwin.bench_control import bench_mpc as run

    res = run(hours=hours)
    if json_out:
        typer.echo(json.dumps(res, indent=2))
        return
    t = Table(title=f"MPC benchmark ({res['pinning']}, {hours:g} h winter closed loop)")
    for c in ("N", "solves", "qp median ms", "qp p99 ms", "step median ms", "step p99 ms", "softened"):
        t.add_column(c, justify="right")
    for n, r in res["horizons"].items():
        t.add_row(
            n,
            str(r["solves"]),
            f"{r['qp_ms_median']:.3f}",
            f"{r['qp_ms_p99']:.3f}",
            f"{r['step_ms_median']:.3f}",
            f"{r['step_ms_p99']:.3f}",
            f"{100 * r['softened_share']:.0f} %",
        )
    console.print(t)
    if "skipped" in res.get("cvxpy_check", {}):
        console.print(f"CVXPY cross-check skipped: {res['cvxpy_check']['skipped']}")
    elif "cvxpy_check" in res:
        c = res["cvxpy_check"]
        console.print(
            f"CVXPY (Clarabel) vs OSQP at N=12: max input difference {c['max_input_difference']:.2e} -> "
            f"{'agree' if c['agree'] else 'DISAGREE'}"
        )
    console.print(f"goal: {res['goal']}")


@bench_app.command("loop")
def bench_loop(
    days: Annotated[float, typer.Option(help="Simulated days.")] = 42.0,
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
    control: Annotated[Path | None, typer.Option(help=CONTROL_HELP)] = None,
    repeat: Annotated[int, typer.Option(min=1, help="Timed runs; the figure is the fastest (timeit's rule).")] = 3,
) -> None:
    """Wall time of the full closed loop (1-Hz plant, sensors, EKF; MPC every 5 min)."""
    from flocktwin.bench_control import bench_loop as run

    _emit(run(days=days, control=_control(control), repeat=repeat), json_out, "closed-loop benchmark")


@bench_app.command("hybrid")
def bench_hybrid(
    model: Annotated[Path | None, typer.Option(help="A trained residual (.npz from flocktwin hybrid).")] = None,
    calls: Annotated[int, typer.Option(help="Calls per timed loop (best of five).")] = 20000,
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
) -> None:
    """The hybrid twin's residual at the edge: inference and exact Jacobians per call (goal <= 20 us)."""
    from flocktwin.bench_hybrid import bench_hybrid_from as run

    _emit(run(model=model, calls=calls), json_out, "hybrid residual benchmark (one core)")
