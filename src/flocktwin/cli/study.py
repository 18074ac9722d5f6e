"""Commands of the study: simulate, shadow, commission, study, sensitivity, consistency."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from flocktwin.cli._app import (
    CONTROL_HELP,
    _config,
    _control,
    _kpi_table,
    _progress,
    app,
    console,
)
from flocktwin.config import load_preset, preset_names


@app.command()
def simulate(
    preset: Annotated[str, typer.Option(help=f"Preset: {', '.join(preset_names())}.")] = "default",
    config: Annotated[Path | None, typer.Option(help="TOML file (may start with base = '<preset>').")] = None,
    weather: Annotated[str | None, typer.Option(help="'greensboro', 'synthetic' or a TMY2/TMY3/EPW path.")] = None,
    start: Annotated[str | None, typer.Option(help="Placement date, YYYY-MM-DD.")] = None,
    days: Annotated[float | None, typer.Option(help="Simulated days.")] = None,
    controller: Annotated[str, typer.Option(help="'rbc', 'curve', 'mpc' or package.module:Class.")] = "rbc",
    seed: Annotated[int | None, typer.Option(help="Random seed (noise, weather, biology).")] = None,
    out: Annotated[
        Path | None, typer.Option(help="Output folder (default runs/<preset>-<controller>-s<seed>).")
    ] = None,
    control: Annotated[Path | None, typer.Option(help=CONTROL_HELP)] = None,
    planner: Annotated[
        bool, typer.Option(help="Run the cloud day-ahead planner at local midnight (the MPC; as flocktwin study).")
    ] = False,
) -> None:
    """Run one flock cycle in closed loop and write timeseries.parquet, kpis.json and a plot."""
    from flocktwin.control import ControllerError, load_controller
    from flocktwin.study.closed_loop import run_closed_loop
    from flocktwin.study.outputs import write_run

    ov: dict[str, Any] = {"scenario": {}}
    if weather is not None:
        ov["weather"] = {"source": weather}
    if start is not None:
        try:
            ov["scenario"]["start"] = dt.date.fromisoformat(start)
        except ValueError as exc:
            console.print(f"[red]error:[/red] --start {start!r} is not a date (YYYY-MM-DD)")
            raise typer.Exit(2) from exc
    if days is not None:
        ov["scenario"]["days"] = days
    if seed is not None:
        ov["scenario"]["seed"] = seed
    cfg = _config(preset, config, ov)
    try:
        ctl = load_controller(controller, _control(control))
    except ControllerError as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from exc
    s = cfg.scenario
    out = out or Path("runs") / f"{cfg.name}-{controller.split(':')[-1].lower()}-s{s.seed}"
    console.print(
        f"[bold]{cfg.name}[/bold]: {cfg.flock.birds_placed:,} birds, {s.days:g} d from {s.start}, "
        f"weather {cfg.weather.source}, controller {controller}, seed {s.seed}"
    )
    from flocktwin.testbed.weather import WeatherError

    try:
        with _progress() as prog:
            task = prog.add_task("simulating", total=1.0)
            res = run_closed_loop(cfg, ctl, progress=lambda f: prog.update(task, completed=f), planner=planner)
            prog.update(task, completed=1.0)
    except (WeatherError, ControllerError) as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from exc
    meta = {
        "preset": preset,
        "config": str(config) if config else None,
        "controller": controller,
        "seed": s.seed,
        "start": str(s.start),
        "days": s.days,
        "weather": cfg.weather.source,
        "wall_s": round(res.wall_s, 2),
        "notes": res.notes,
    }
    paths = write_run(res, out, meta)
    console.print(_kpi_table(f"KPIs ({controller}, seed {s.seed})", res.kpis))
    for n in res.notes:
        console.print(f"[yellow]note:[/yellow] {n}")
    console.print(f"wrote {', '.join(str(p) for p in paths.values())}  ({res.wall_s:.1f} s wall)")


@app.command()
def shadow(
    out: Annotated[Path, typer.Option(help="Output folder for accuracy.json.")] = Path("runs/shadow"),
    preset: Annotated[str, typer.Option(help="Preset.")] = "default",
    config: Annotated[Path | None, typer.Option(help="TOML file.")] = None,
    calib_hours: Annotated[float, typer.Option(help="Hours of calibration data (flock A).")] = 1000.0,
    test_hours: Annotated[float, typer.Option(help="Hours of unseen test data (flock B).")] = 500.0,
    seed: Annotated[int, typer.Option(help="Seed of flock A (flock B uses seed+1).")] = 1,
    quick: Annotated[bool, typer.Option(help="Short version: 240 h calibration, 96 h test.")] = False,
    as_built: Annotated[
        str, typer.Option("--as-built", help="'drawn' (the hidden as-built house), 'exact' or 'both'.")
    ] = "both",
) -> None:
    """Phase 1: shadow-mode accuracy of the twin (1 h and 6 h ahead) while the RBC runs the house."""
    from flocktwin.study.report import text_table, wrap_lines
    from flocktwin.study.shadow import REFERENCE, run_shadow_modes, side_by_side_rows

    cfg = _config(preset, config, {})
    modes = {"drawn": ("drawn",), "exact": ("exact",), "both": ("drawn", "exact")}.get(as_built)
    if modes is None:
        console.print(f"[red]error:[/red] --as-built must be drawn, exact or both, not {as_built!r}")
        raise typer.Exit(2)
    if quick:
        calib_hours, test_hours = 240.0, 96.0
    if calib_hours > cfg.flock.cycle_days * 24 or test_hours > cfg.flock.cycle_days * 24:
        console.print(f"[red]error:[/red] calibration and test windows must fit in a {cfg.flock.cycle_days}-day flock")
        raise typer.Exit(2)
    with _progress() as prog:
        task = prog.add_task("shadow mode", total=1.0)

        def cb(stage: str, frac: float) -> None:
            prog.update(task, description=stage, completed=frac)

        report = run_shadow_modes(cfg, modes, calib_hours=calib_hours, test_hours=test_hours, seed=seed, progress=cb)
        prog.update(task, completed=1.0)
    out.mkdir(parents=True, exist_ok=True)
    (out / "accuracy.json").write_text(json.dumps(report, indent=2))
    header, rows = side_by_side_rows(report)
    title = (
        f"Shadow mode: RMSE on the unseen {test_hours:g} h after {calib_hours:g} h of calibration, actual weather"
        f" (seed {seed}; T K, RH %, CO2 ppm, NH3 ppm; accuracy.json has the forecast-weather rows)"
    )
    lines = text_table(title, header, rows)
    ref = REFERENCE
    lines.append(
        f"reference design: T RMSE {ref['t_air_rmse_c']['physics_only']} (physics) -> "
        f"{ref['t_air_rmse_c']['hybrid']} °C (hybrid), NH3 MAPE {ref['nh3_mape_pct']['physics_only']} -> "
        f"{ref['nh3_mape_pct']['hybrid']} % (horizon not stated)"
    )
    lines.append(f"wrote {out / 'accuracy.json'}")
    for ln in wrap_lines(lines, 80):
        typer.echo(ln)


@app.command()
def commission(
    out: Annotated[Path, typer.Option(help="Output folder for commissioning.json.")] = Path("runs/commissioning"),
    preset: Annotated[str, typer.Option(help="Preset.")] = "default",
    config: Annotated[Path | None, typer.Option(help="TOML file.")] = None,
    days: Annotated[float, typer.Option(help="Days of heater/fan excitation.")] = 3.0,
    seed: Annotated[int, typer.Option(help="Seed.")] = 1,
) -> None:
    """Commissioning: fit the twin's effective parameters from an excitation run on the testbed."""
    from flocktwin.study.commissioning import run_commissioning

    res = run_commissioning(_config(preset, config, {}), days=days, seed=seed)
    out.mkdir(parents=True, exist_ok=True)
    (out / "commissioning.json").write_text(json.dumps(res, indent=2))
    t = Table(title=f"Commissioning ({days:g} d excitation, seed {seed})")
    for c in ("parameter", "nominal", "fitted", "fitted/nominal"):
        t.add_column(c, justify="left" if c == "parameter" else "right")
    for k, v in res["fitted"].items():
        t.add_row(k, f"{res['nominal'][k]:.4g}", f"{v:.4g}", f"{v / res['nominal'][k]:.3f}")
    console.print(t)
    console.print(
        f"truth (scoring only): envelope UA {res['truth_effective']['envelope_ua_w_k']:.0f} W/K, "
        f"fan flow / nominal {res['truth_effective']['vent_flow_ratio']:.3f}; fit RMSE {res['fit_rmse']}"
    )
    console.print(f"wrote {out / 'commissioning.json'}")


@app.command()
def study(
    phase: Annotated[
        int, typer.Option(help="Study phase: 1 shadow-mode accuracy, 2 bandwidth, 3 closed loop (default).")
    ] = 3,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/study"),
    preset: Annotated[str, typer.Option(help="Preset.")] = "default",
    days: Annotated[float | None, typer.Option(help="Simulated days (phase 2: 7, phase 3: 42).")] = None,
    outage_h: Annotated[float, typer.Option(help="Phase 2: outage length in the connectivity-loss scenario.")] = 24.0,
    seed: Annotated[int, typer.Option(help="Seed (phases 1 and 2; phase 3 uses --seeds).")] = 1,
    seeds: Annotated[int, typer.Option(help="Phase 3: number of seeds (1..n).")] = 5,
    workers: Annotated[int, typer.Option(help="Phase 3: parallel worker processes (one cycle each).")] = 2,
    quick: Annotated[
        bool, typer.Option(help="Short version (phase 2: 1 day, 6 h outage; phase 3: 2 days, 1 seed).")
    ] = False,
    control: Annotated[Path | None, typer.Option(help="Phase 3: " + CONTROL_HELP)] = None,
    as_built: Annotated[
        str,
        typer.Option(
            "--as-built",
            help="Phase 3: 'drawn' (the hidden as-built house), 'exact' (built to the blueprint) or 'both'.",
        ),
    ] = "both",
    pareto: Annotated[
        bool,
        typer.Option(
            help="The welfare-energy front instead: the MPC's NH3 limit over 12-25 ppm against curve_aq's"
            " NH3 threshold grid, winter, --seeds seeds (default 3 here); writes pareto.json and pareto.png."
        ),
    ] = False,
    equipment: Annotated[
        str | None,
        typer.Option(
            help="The equipped comparison instead: presets (comma-separated, e.g. vented,acidifier,hrv,package)"
            " against --preset, curve_aq and the MPC on each, winter, --seeds seeds (default 3 here);"
            " writes equipment.json."
        ),
    ] = None,
) -> None:
    """The reference design's study: by default phase 3, the 42-day closed loop of the RBC,
    the curve controller and the MPC in winter and summer, side by side with Table II."""
    if equipment is not None:
        _study_equipment(
            out, preset, equipment, 2.0 if quick else (days or 42.0), 1 if quick else min(seeds, 3), workers
        )
        return
    if pareto:
        _study_pareto(out, preset, 2.0 if quick else (days or 42.0), 1 if quick else min(seeds, 3), quick)
        return
    if phase == 1:
        shadow(
            out=out,
            preset=preset,
            config=None,
            calib_hours=1000.0,
            test_hours=500.0,
            seed=seed,
            quick=quick,
            as_built=as_built,
        )
        return
    if phase == 3:
        modes = {"drawn": ("drawn",), "exact": ("exact",), "both": ("drawn", "exact")}.get(as_built)
        if modes is None:
            console.print(f"[red]error:[/red] --as-built must be drawn, exact or both, not {as_built!r}")
            raise typer.Exit(2)
        _study_phase3(
            out,
            preset,
            2.0 if quick else (days or 42.0),
            1 if quick else seeds,
            workers,
            quick,
            _control(control),
            modes,
        )
        return
    if phase != 2:
        console.print("[red]error:[/red] --phase must be 1, 2 or 3")
        raise typer.Exit(2)
    days = days or 7.0
    from flocktwin.study.bandwidth import run_bandwidth

    cfg = _config(preset, None, {})
    if quick:
        days, outage_h = 1.0, 6.0
    with _progress() as prog:
        task = prog.add_task("phase 2: bandwidth", total=1.0)
        rep = run_bandwidth(
            cfg, days=days, seed=seed, outage_h=outage_h, progress=lambda f: prog.update(task, completed=f)
        )
        prog.update(task, completed=1.0)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bandwidth.json").write_text(json.dumps(rep, indent=2))
    t = Table(title=f"Phase 2: bandwidth over {days:g} simulated days (seed {seed}, outage {outage_h:g} h)")
    keys = ("mb_per_day", "records_sent", "records_lost", "duplicates")
    t.add_column("scenario")
    for k in keys:
        t.add_column(k, justify="right")
    for name, sc in rep["scenarios"].items():
        t.add_row(name, *(f"{sc[k]:,.3g}" if isinstance(sc[k], float) else f"{sc[k]:,}" for k in keys))
    console.print(t)
    for key, what in (
        ("sync_error", "soft-sync error, cloud twin 1 h open loop vs the next edge estimate"),
        ("input_averaging_error", "of which input averaging (same snapshot, 1-min vs hourly inputs)"),
    ):
        se = rep["soft_sync"][key]
        console.print(f"{what} (mean %): " + ", ".join(f"{k} {v['mean_pct']:.2f}" for k, v in se.items()))
    console.print("reference design goal: sync error < 5 %")
    console.print("reference design: 5,400 -> 180 MB/day; our goal <= 18 MB/day for telemetry and events")
    console.print(f"wrote {out / 'bandwidth.json'}")


def _study_equipment(out: Path, preset: str, names: str, days: float, n_seeds: int, workers: int) -> None:
    from flocktwin.study.equipment import run_equipment, summary_lines, write_equipment

    opts = [n.strip() for n in names.split(",") if n.strip()]
    if not opts:
        console.print("[red]error:[/red] --equipment: name at least one preset (e.g. package)")
        raise typer.Exit(2)
    unknown = [n for n in opts if n not in preset_names()]
    if unknown:
        console.print(
            f"[red]error:[/red] --equipment: no preset {', '.join(unknown)} (presets: {', '.join(preset_names())})"
        )
        raise typer.Exit(2)
    cfgs = {preset: _config(preset, None, {})} | {n: _config(n, None, {}) for n in opts if n != preset}
    with _progress() as prog:
        task = prog.add_task("equipment", total=1.0)
        res = run_equipment(
            cfgs,
            seeds=tuple(range(1, n_seeds + 1)),
            days=days,
            workers=workers,
            progress=lambda f: prog.update(task, completed=f),
        )
    for line in summary_lines(res):
        console.print(line, highlight=False, soft_wrap=True)
    console.print(f"wrote {write_equipment(res, out)}")


def _study_pareto(out: Path, preset: str, days: float, n_seeds: int, quick: bool) -> None:
    from flocktwin.study.pareto import run_pareto, summary_lines

    cfg = _config(preset, None, {})
    kw: dict[str, Any] = {"seeds": tuple(range(1, n_seeds + 1)), "days": days}
    if quick:
        kw.update(mpc_limits=(14.0, 20.0), aq_thresholds=(11.0, 17.0))
    with _progress() as prog:
        task = prog.add_task("pareto front", total=1.0)
        res, paths = run_pareto(cfg, out, progress=lambda f: prog.update(task, completed=f), **kw)
    for line in summary_lines(res):
        console.print(line, highlight=False, soft_wrap=True)
    console.print(f"wrote {paths['json']} and {paths['plot']}")


def _study_phase3(
    out: Path,
    preset: str,
    days: float,
    n_seeds: int,
    workers: int,
    quick: bool,
    control: object | None,
    modes: tuple[str, ...],
) -> None:
    from flocktwin.study.phase3 import CONTROLLERS
    from flocktwin.study.report import wrap_lines
    from flocktwin.study.run import run_study

    cfg = _config(preset, None, {})
    if n_seeds < 1 or workers < 1:
        console.print("[red]error:[/red] --seeds and --workers must be at least 1")
        raise typer.Exit(2)
    seeds = tuple(range(1, n_seeds + 1))
    console.print(
        f"[bold]phase 3[/bold]: {', '.join(CONTROLLERS)} x winter, summer x seeds {list(seeds)} x as-built"
        f" {list(modes)}, {days:g} d each ({workers} workers)"
    )
    bw_days, outage = (1.0, 6.0) if quick else (7.0, 24.0)
    with _progress() as prog:
        tasks: dict[str, object] = {}

        def cb(stage: str, frac: float) -> None:
            if stage not in tasks:
                tasks[stage] = prog.add_task(stage, total=1.0)
            prog.update(tasks[stage], completed=frac)  # type: ignore[arg-type]

        res = run_study(
            cfg,
            out,
            seeds=seeds,
            days=days,
            modes=modes,
            control=control,  # type: ignore[arg-type]
            bandwidth_days=bw_days,
            outage_h=outage,
            workers=workers,
            progress=cb,
        )
    for ln in wrap_lines(res.lines, 80):
        typer.echo(ln)


@app.command()
def sensitivity(
    out: Annotated[Path, typer.Option(help="Output folder for sensitivity.json.")] = Path("runs/sensitivity"),
    preset: Annotated[str, typer.Option(help="Preset.")] = "default",
    controller: Annotated[str, typer.Option(help="'rbc', 'curve' or 'mpc'.")] = "mpc",
    start: Annotated[str, typer.Option(help="Placement date, YYYY-MM-DD.")] = "2021-01-10",
    days: Annotated[float, typer.Option(help="Simulated days.")] = 42.0,
    seed: Annotated[int, typer.Option(help="Seed of the perturbed ensemble.")] = 3,
    members: Annotated[int, typer.Option(help="Perturbed members (initial temperature x (1 + k 1e-12)).")] = 5,
    seeds: Annotated[int, typer.Option(help="Seeds 1..n of the seed ensemble.")] = 5,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
) -> None:
    """The spread of a cycle's KPIs over last-bit perturbations of its initial state, beside
    their spread over seeds."""
    from flocktwin.study.report import text_table, wrap_lines
    from flocktwin.study.sensitivity import run_sensitivity

    cfg = _config(preset, None, {})
    try:
        day0 = dt.date.fromisoformat(start)
    except ValueError as exc:
        console.print(f"[red]error:[/red] --start {start!r} is not a date (YYYY-MM-DD)")
        raise typer.Exit(2) from exc
    if controller not in ("rbc", "curve", "mpc") or members < 2 or seeds < 2:
        console.print("[red]error:[/red] --controller rbc|curve|mpc, --members >= 2, --seeds >= 2")
        raise typer.Exit(2)
    with _progress() as prog:
        task = prog.add_task("sensitivity", total=1.0)
        res = run_sensitivity(
            cfg,
            controller,
            day0,
            days,
            seed,
            members,
            tuple(range(1, seeds + 1)),
            workers,
            lambda f: prog.update(task, completed=f),
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "sensitivity.json").write_text(json.dumps(res, indent=2))
    rows = []
    for k, pert in res["perturbed"].items():
        sd = res["seeds"][k]
        rows.append(
            [
                k,
                f"{pert['mean']:,.4g}",
                f"{pert['sd']:,.3g}",
                f"{pert['min']:,.4g}..{pert['max']:,.4g}",
                f"{sd['mean']:,.4g}",
                f"{sd['sd']:,.3g}",
            ]
        )
    title = (
        f"{controller}, placed {start}, {days:g} d: {members} members of seed {seed} perturbed at 1e-12"
        f" vs seeds 1..{seeds}"
    )
    header = ["KPI", "member mean", "member SD", "member range", "seed mean", "seed SD"]
    for ln in wrap_lines([*text_table(title, header, rows), f"wrote {out / 'sensitivity.json'}"], 80):
        typer.echo(ln)


@app.command()
def consistency(
    days: Annotated[float, typer.Option(help="Simulated days per run under the RBC.")] = 4.0,
    seeds: Annotated[str, typer.Option(help="Comma-separated seeds (the tuning used 1-3).")] = "4,5,6,7,8",
    json_out: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
) -> None:
    """EKF consistency on the testbed: Monte Carlo NIS per group and NEES against the truth."""
    from flocktwin.study.consistency import run_consistency

    try:
        seed_list = tuple(int(s) for s in seeds.split(","))
    except ValueError as exc:
        raise typer.BadParameter(f"--seeds must be comma-separated integers, got {seeds!r}") from exc
    res = run_consistency(load_preset("default"), days=days, seeds=seed_list)
    if json_out:
        typer.echo(json.dumps(res, indent=2))
        return
    lo, hi = res["band_95"]
    console.print(
        f"{res['runs']} runs x {res['time_points']} time points; "
        f"95 % band of a {res['runs']}-run mean {lo:.2f}-{hi:.2f}"
    )
    for key in ("nis", "nees"):
        for g, v in res[key].items():
            share = res[f"{key}_share_in_band"][g]
            verdict = "consistent" if res[f"{key}_consistent"][g] else "NOT consistent"
            console.print(f"{key.upper():4s} {g:6s} mean {v:5.2f}  in band {100 * share:5.1f} % of the time  {verdict}")


@app.command()
def tune(
    out: Annotated[Path, typer.Option(help="Output folder for tune.json.")] = Path("runs/tune"),
    preset: Annotated[str, typer.Option(help="Preset.")] = "default",
    seeds: Annotated[int, typer.Option(help="Seeds 1..n (winter placement).")] = 3,
    days: Annotated[float, typer.Option(help="Simulated days.")] = 42.0,
) -> None:
    """Tune curve_aq's CO2/NH3 thresholds to the MPC's winter welfare at the least cost."""
    from flocktwin.study.report import text_table, wrap_lines
    from flocktwin.study.tune import tune_curve_aq

    cfg = _config(preset, None, {})
    if seeds < 1:
        console.print("[red]error:[/red] --seeds must be at least 1")
        raise typer.Exit(2)
    with _progress() as prog:
        task = prog.add_task("tuning curve_aq", total=1.0)
        res = tune_curve_aq(
            cfg, seeds=tuple(range(1, seeds + 1)), days=days, progress=lambda f: prog.update(task, completed=f)
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "tune.json").write_text(json.dumps(res, indent=2))
    m = res["mpc"]
    rows = [
        [
            f"{g['co2_threshold_ppm']:.0f} / {g['nh3_threshold_ppm']:.0f}",
            f"{g['time_in_tnz_pct']:.1f}",
            f"{g['nh3_hours_over_20ppm']:.1f}",
            f"{g['co2_hours_over_3000ppm']:.1f}",
            f"{g['energy_cost_usd']:,.0f}",
            "yes" if g["matches_mpc"] else "",
        ]
        for g in res["grid"]
    ]
    rows.append(
        [
            "mpc",
            f"{m['time_in_tnz_pct']:.1f}",
            f"{m['nh3_hours_over_20ppm']:.1f}",
            f"{m['co2_hours_over_3000ppm']:.1f}",
            f"{m['energy_cost_usd']:,.0f}",
            "",
        ]
    )
    header = ["CO2 / NH3 ppm", "TNZ %", "NH3 h", "CO2 h", "cost $", "matches"]
    lines = text_table(f"curve_aq thresholds, winter, seeds 1..{seeds} (means)", header, rows)
    c = res["choice"]
    if c is None:
        lines.append("no grid point")
    else:
        why = "matches the MPC" if res["choice_rule"] == "match" else "none matches the MPC; nearest its welfare"
        lines.append(
            f"choice: CO2 {c['co2_threshold_ppm']:.0f} ppm, NH3 {c['nh3_threshold_ppm']:.0f} ppm"
            f" (${c['energy_cost_usd']:,.0f}; {why})"
        )
    lines.append(f"wrote {out / 'tune.json'}")
    for ln in wrap_lines(lines, 80):
        typer.echo(ln)
