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
