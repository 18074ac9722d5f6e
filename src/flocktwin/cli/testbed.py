"""The testbed behind other doors: BOPTEST REST (serve), Modbus TCP (barn), the contract."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from flocktwin.cli._app import (
    _config,
    _kpi_table,
    app,
    console,
    field_app,
)
from flocktwin.config import load_preset, preset_names


@app.command()
def serve(
    port: Annotated[int, typer.Option(help="TCP port.")] = 8000,
    host: Annotated[str, typer.Option(help="Interface to listen on.")] = "127.0.0.1",
    preset: Annotated[str, typer.Option(help="Preset of the test case.")] = "default",
    config: Annotated[Path | None, typer.Option(help="TOML file of the test case (may start with base = ...).")] = None,
) -> None:
    """Serve the testbed house as a BOPTEST-compatible test case (REST, docs/serve.md)."""
    from flocktwin.serve import serve as run

    if not 0 < port < 65536:
        console.print(f"[red]error:[/red] --port {port} is not a TCP port")
        raise typer.Exit(2)
    cfg = _config(preset, config, {})
    try:
        run(cfg, host=host, port=port)
    except OSError as exc:  # the port is taken, or the host is not ours
        console.print(f"[red]error:[/red] cannot listen on {host}:{port}: {exc}; choose another with --port")
        raise typer.Exit(2) from exc


@app.command()
def barn(
    listen: Annotated[str, typer.Option(help="HOST:PORT of the Modbus TCP server (unit id 1).")] = "127.0.0.1:5020",
    speed: Annotated[float, typer.Option(help="Simulated seconds per wall second.")] = 1.0,
    hours: Annotated[float | None, typer.Option(help="Hours to run (default: the whole scenario).")] = None,
    preset: Annotated[str, typer.Option(help="Preset of the house.")] = "default",
    config: Annotated[Path | None, typer.Option(help="TOML file of the house.")] = None,
    max_lead: Annotated[
        float | None,
        typer.Option(
            help="Co-simulation guard: in remote mode, hold the clock once it is this many barn seconds past"
            " the last heartbeat (an accelerated barn beside a busy edge; off by default, as a real barn). [s]"
        ),
    ] = None,
) -> None:
    """A barn controller as a retrofit gateway meets one: a testbed house behind a Modbus
    TCP server, running its own curve controller, taking the edge's commands only while the
    edge keeps the heartbeat (docs/field.md)."""
    from pydantic import ValidationError

    from flocktwin.field.barn import BarnConfig, BarnError, parse_listen
    from flocktwin.field.barn import serve as run

    cfg = _config(preset, config, {})
    try:
        host, port = parse_listen(listen)
        bc = BarnConfig(host=host, port=port, speed=speed, hours=hours, max_lead_s=max_lead)
        _status, kpis = run(
            cfg, bc, on_ready=lambda h, p: console.print(f"barn: Modbus TCP on {h}:{p}, unit id 1"), linger_s=0.0
        )
    except BarnError as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from exc
    except ValidationError as exc:
        opt = {"max_lead_s": "max-lead", "port": "listen"}
        bad = "; ".join(
            f"--{opt.get(str(e['loc'][0]), str(e['loc'][0])) if e['loc'] else 'barn'}: {e['msg']}" for e in exc.errors()
        )
        console.print(f"[red]error:[/red] {bad}")
        raise typer.Exit(2) from exc
    console.print(_kpi_table("barn KPIs (truth, scoring only)", kpis))


@field_app.command("map")
def field_map(
    json_out: Annotated[bool, typer.Option("--json", help="A list of rows with name, table, address, ...")] = False,
    map_file: Annotated[
        Path | None, typer.Option("--map", help="A register map (TOML or CSV) to check and print.")
    ] = None,
) -> None:
    """The barn's Modbus register map (the shipped one, or --map FILE)."""
    from flocktwin.field.registers import MapError, load_map

    try:
        m = load_map(map_file)
    except MapError as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from exc
    typer.echo(json.dumps(m.rows(), ensure_ascii=False) if json_out else m.format())


@app.command()
def presets() -> None:
    """List the shipped presets."""
    for n in preset_names():
        c = load_preset(n)
        console.print(f"{n}: heater {c.equipment.heaters.capacity_kw:g} kW, TNZ mode {c.welfare.tnz_mode}")


@app.command()
def interface(preset: str = "default", config: Path | None = None) -> None:
    """Print the benchmark contract: inputs and measurements with unit and range."""
    from flocktwin.testbed.house import interface_spec

    spec = interface_spec(_config(preset, config, {}))
    t = Table(title="flocktwin plant interface")
    for c in ("kind", "name", "unit", "min", "max", "description"):
        t.add_column(c)
    for r in spec.as_table():
        t.add_row(*(str(r[k]) for k in ("kind", "name", "unit", "min", "max", "description")))
    console.print(t)
