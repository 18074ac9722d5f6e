"""The ``flocktwin`` command line: the shared app, console and option helpers."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from flocktwin.config import ConfigError, HouseConfig, load_config, load_preset

app = typer.Typer(add_completion=False, help="flocktwin: broiler-house digital twin and testbed.", no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks that print the figures the issues ask for.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
field_app = typer.Typer(help="Layer 1: the field protocols (Modbus TCP register map).", no_args_is_help=True)
app.add_typer(field_app, name="field")
console = Console()
log = logging.getLogger("flocktwin")


def _config(preset: str, config: Path | None, overrides: dict[str, Any]) -> HouseConfig:
    try:
        cfg = load_config(config, overrides) if config is not None else load_preset(preset, overrides)
    except ConfigError as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from exc
    src = cfg.weather.source
    from flocktwin.testbed.weather import PVLIB_TMY

    named = (*PVLIB_TMY, "synthetic")
    if src not in named and not Path(src).is_file():
        console.print(
            f"[red]error:[/red] weather.source: no weather file at {src!r} (or use {', '.join(map(repr, named))})"
        )
        raise typer.Exit(2)
    return cfg


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>5.1f} %"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )


def _control(path: Path | None):
    """The MPC/planner/tariff configuration from ``--control FILE`` (defaults without it)."""
    if path is None:
        return None
    from flocktwin.config.control import load_control_config

    try:
        return load_control_config(path)
    except ConfigError as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from exc


# the broker options the edge and the cloud share
BrokerOpt = Annotated[
    str, typer.Option(help="MQTT broker HOST:PORT, or mqtts://HOST:PORT for TLS (its certificate verified).")
]
CaFileOpt = Annotated[
    Path | None,
    typer.Option(help="CA certificate (PEM) that signed the mqtts:// broker's; default: the system's trust store."),
]

CONTROL_HELP = "TOML with [mpc], [planner], [tariff] tables for the MPC (see docs/mpc.md)."


def _emit(res: dict, json_out: bool, title: str) -> None:
    """A benchmark's result as JSON (``--json``) or as a table."""
    if json_out:
        typer.echo(json.dumps(res, indent=2))
    else:
        console.print(_kpi_table(title, res))


def _kpi_table(title: str, kpis: dict[str, float], keys: list[str] | None = None) -> Table:
    t = Table(title=title)
    t.add_column("KPI")
    t.add_column("value", justify="right")
    for k in keys or list(kpis):
        v = kpis[k]
        if isinstance(v, bool) or not isinstance(v, int | float):
            t.add_row(k, str(v))
        else:
            t.add_row(k, f"{v:,.2f}" if abs(v) < 1e6 else f"{v:,.0f}")
    return t


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log at INFO level.")] = False,
) -> None:
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )


def _hostport(broker: str) -> tuple[str, int]:
    host, _, port = broker.rpartition(":")
    if not host or not port.isdigit():
        console.print(f"[red]error:[/red] --broker {broker!r} must be HOST:PORT")
        raise typer.Exit(2)
    return host, int(port)


def _stop_on_sigterm() -> None:
    """A service manager's SIGTERM ends the edge or cloud like Ctrl-C does: through the
    normal shutdown (NDEATH, disconnect, outbox closed), not mid-write."""
    import signal

    def _raise(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _raise)
