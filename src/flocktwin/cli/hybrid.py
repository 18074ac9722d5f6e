"""``flocktwin hybrid``: the hybrid twin's learned residual trained and measured (issue 14)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from flocktwin.cli._app import _config, _progress, app, console


@app.command()
def hybrid(
    out: Annotated[Path, typer.Option(help="Output folder for hybrid.json and the trained networks.")] = Path(
        "runs/hybrid"
    ),
    preset: Annotated[str, typer.Option(help="Preset.")] = "default",
    config: Annotated[Path | None, typer.Option(help="TOML file.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of flock A (B uses seed+1, the July flock seed+2).")] = 1,
    calib_hours: Annotated[float, typer.Option(help="Hours of flock A (calibration and training).")] = 1000.0,
    test_hours: Annotated[float, typer.Option(help="Unseen hours of flock B.")] = 500.0,
    epochs: Annotated[int, typer.Option(help="Most training epochs (early stopping on validation).")] = 100,
    max_windows: Annotated[int, typer.Option(help="Most one-hour training windows, spread over flock A.")] = 160,
    ablation: Annotated[bool, typer.Option(help="Also train without the physics penalty; test on July.")] = True,
    quick: Annotated[bool, typer.Option(help="Short version: 240 h training, 96 h test, July days 5-7.")] = False,
) -> None:
    """The hybrid twin: residual trained on flock A of a drawn as-built house; 1-h/6-h accuracy
    on flock B's unseen hours per variant, and the physics penalty's ablation on a hot July week."""
    from flocktwin.study.hybrid_eval import headline_rows, run_hybrid, write_hybrid

    cfg = _config(preset, config, {})
    july = (21.0, 28.0)
    if quick:
        calib_hours, test_hours, july = 240.0, 96.0, (5.0, 7.0)
    if calib_hours > cfg.flock.cycle_days * 24 or test_hours > cfg.flock.cycle_days * 24:
        console.print(f"[red]error:[/red] training and test windows must fit in a {cfg.flock.cycle_days}-day flock")
        raise typer.Exit(2)
    with _progress() as prog:
        task = prog.add_task("hybrid twin", total=1.0)

        def cb(stage: str, frac: float) -> None:
            prog.update(task, description=stage, completed=frac)

        report, nets = run_hybrid(
            cfg,
            calib_hours=calib_hours,
            test_hours=test_hours,
            july_days=july,
            seed=seed,
            epochs=epochs,
            ablation=ablation,
            max_windows=max_windows,
            progress=cb,
        )
        prog.update(task, completed=1.0)
    paths = write_hybrid(report, nets, out)
    sections = [("unseen", f"flock B, unseen {test_hours:g} h")]
    if "july" in report:
        sections.append(("july", f"July days {july[0]:g}-{july[1]:g}, trained on winter"))
    for section, title in sections:
        t = Table(title=f"Hybrid twin, {title} (seed {seed}, actual weather; RMSE, NH3 MAPE)")
        t.add_column("variant", no_wrap=True)
        for c in ("T 1h K", "T 6h K", "RH 1h %", "NH3 1h %", "CO2 1h ppm"):
            t.add_column(c, justify="right")
        for name, *vals in headline_rows(report, section):
            t.add_row(name, *(f"{v:.3g}" for v in vals))
        console.print(t)
    for name, tr in report["training"].items():
        console.print(
            f"{name}: {tr['windows']} windows, best epoch {tr['best_epoch']} of {tr['epochs_run']}, "
            f"validation loss {tr['val_loss_start']:.3g} -> {tr['val_loss_best']:.3g}, {tr['seconds']:.0f} s"
        )
    console.print(f"wrote {', '.join(str(p) for p in paths)}")


@app.command()
def transfer(
    out: Annotated[Path, typer.Option(help="Output folder for transfer.json, transfer.png and the networks.")] = Path(
        "runs/transfer"
    ),
    seed: Annotated[int, typer.Option(help="House seed of both houses; flock seeds seed..seed+3.")] = 1,
    source: Annotated[str, typer.Option(help="Preset of house A (calibrated and trained).")] = "default",
    target: Annotated[str, typer.Option(help="Preset of house B (the new facility).")] = "curtain",
    calib_hours: Annotated[float, typer.Option(help="Hours of A's first flock (calibration and training).")] = 1000.0,
    test_hours: Annotated[float, typer.Option(help="Unseen hours of each house's second flock.")] = 500.0,
    days: Annotated[str, typer.Option(help="Days of B's first flock to fine-tune on, comma-separated.")] = "0,1,3,7",
    epochs: Annotated[int, typer.Option(help="Most training epochs (early stopping on validation).")] = 100,
    max_windows: Annotated[int, typer.Option(help="Most one-hour training windows per training run.")] = 160,
    quick: Annotated[bool, typer.Option(help="Short version: 240 h training, 96 h tests.")] = False,
) -> None:
    """Transfer across facilities: the Domain Transfer Score (1 - RMSE_transfer / RMSE_baseline)
    and the retention ratio (accuracy on B / accuracy on A) of the twin calibrated and
    residual-trained on house A, applied to house B, then fine-tuned on B's first days."""
    from flocktwin.study.transfer import headline_rows, run_transfer, write_transfer

    cfg_a = _config(source, None, {})
    cfg_b = _config(target, None, {})
    try:
        finetune = [float(d) for d in days.split(",") if d.strip()]
    except ValueError:
        console.print(f"[red]error:[/red] --days: expected comma-separated numbers, got {days!r}")
        raise typer.Exit(2) from None
    if quick:
        calib_hours, test_hours = 240.0, 96.0
    longest = max(finetune, default=0.0) * 24.0
    for name, hours, cfg in (
        ("--calib-hours", calib_hours, cfg_a),
        ("--test-hours", test_hours, cfg_a),
        ("--test-hours", test_hours, cfg_b),
        ("--days", longest, cfg_b),
    ):
        if not 0 <= hours <= cfg.flock.cycle_days * 24:
            console.print(f"[red]error:[/red] {name}: {hours:g} h does not fit in a {cfg.flock.cycle_days}-day flock")
            raise typer.Exit(2)
    if calib_hours < 7 or test_hours < 8:
        console.print("[red]error:[/red] --calib-hours must be at least 7 h and --test-hours 8 h (6-h predictions)")
        raise typer.Exit(2)
    with _progress() as prog:
        task = prog.add_task("transfer", total=1.0)

        def cb(stage: str, frac: float) -> None:
            prog.update(task, description=stage, completed=frac)

        report, nets = run_transfer(
            cfg_a,
            cfg_b,
            seed=seed,
            calib_hours=calib_hours,
            test_hours=test_hours,
            finetune_days=finetune,
            epochs=epochs,
            max_windows=max_windows,
            progress=cb,
        )
        prog.update(task, completed=1.0)
    paths = write_transfer(report, nets, out)
    t = Table(title=f"Transfer {source} -> {target} (seed {seed}; RMSE on each house's unseen flock)")
    for c in (
        "variable",
        "horizon",
        "RMSE A",
        "RMSE B blueprint",
        "RMSE B transfer",
        "DTS",
        "retention",
        "retention 1 d",
    ):
        t.add_column(c, justify="right")
    for v, h, *vals in headline_rows(report):
        t.add_row(v, h, *(f"{x:.3g}" for x in vals))
    console.print(t)
    console.print(f"wrote {', '.join(str(p) for p in paths[:2])} and {len(paths) - 2} networks")
