"""``flocktwin aas``: the farms' Asset Administration Shells as files (export) and farms
created from AASX packages (onboard). docs/aas.md."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from flocktwin.cli._app import _config, app, console

aas_app = typer.Typer(help="Asset Administration Shells (IEC 63278): export and onboarding.", no_args_is_help=True)
app.add_typer(aas_app, name="aas")


def _fail(msg: str) -> None:
    console.print(f"[red]error:[/red] {msg}", soft_wrap=True, highlight=False)
    raise typer.Exit(2)


def open_service(store: str, create: bool = False):  # type: ignore[no-untyped-def]
    """An opened CloudService over ``store`` without broker, HTTP or cloud twin (``create``:
    a new SQLite file may be made); exit 2 with one line for a store that is not there."""
    from flocktwin.cloud.service import CloudService, ServiceError
    from flocktwin.cloud.settings import CloudSettings

    sqlite = not store.startswith(("postgresql://", "postgres://"))
    if sqlite and not create and not Path(store.removeprefix("sqlite:///")).is_file():
        _fail(f"no store at {store!r} (give --store, or --preset to export a blueprint)")
    svc = CloudService(CloudSettings(store=store, broker=None, twin_sync=False, escalation_tick_s=0))
    try:
        svc.open()
    except ServiceError as exc:
        svc.stop()
        _fail(str(exc))
    return svc


@aas_app.command("export")
def export(
    farm: Annotated[list[str], typer.Option("--farm", help="Farm id (repeat for several shells in one file).")],
    out: Annotated[Path, typer.Option(help="Output file (.aasx, .json or .xml).")],
    fmt: Annotated[
        str | None, typer.Option("--format", help="aasx, json or xml [default: from --out's suffix, else aasx].")
    ] = None,
    store: Annotated[str, typer.Option(help="The cloud's store: SQLite path or postgresql://… URL.")] = (
        "flocktwin-cloud.db"
    ),
    preset: Annotated[
        str | None, typer.Option(help="Build from this blueprint preset instead of the store (no live values).")
    ] = None,
    cloud_url: Annotated[str, typer.Option(help="The cloud's address, for the history links.")] = (
        "http://127.0.0.1:8080"
    ),
) -> None:
    """Write each farm's shell with its six submodels (Identification, Documentation,
    TechnicalData, DynamicOperationalData, HealthAndWelfare, DigitalTwinConfiguration), from
    the cloud's store (no running service needed) or from a blueprint preset.

    Exit codes: 0 written; 2 bad options, an unknown farm or store."""
    from flocktwin.cloud.aas.package import FORMATS, PackageError, export_from_design, export_from_store

    fmt = fmt or (out.suffix.lstrip(".").lower() if out.suffix.lstrip(".").lower() in FORMATS else "aasx")
    if fmt not in FORMATS:
        _fail(f"--format {fmt!r}: one of {', '.join(FORMATS)}")
    if not out.parent.is_dir():
        _fail(f"--out {str(out)!r}: no folder {str(out.parent)!r}")
    try:
        if preset is not None:
            n = export_from_design(list(farm), _config(preset, None, {}).design_view(), out, fmt, cloud_url)  # type: ignore[arg-type]
        else:
            svc = open_service(store)
            try:
                n = export_from_store(svc, list(farm), out, fmt, cloud_url)  # type: ignore[arg-type]
            finally:
                svc.stop()
    except PackageError as exc:
        _fail(str(exc))
    console.print(f"aas: {n} shell(s) written to {out} ({fmt})", soft_wrap=True, highlight=False)


@aas_app.command("onboard")
def onboard(
    package: Annotated[Path, typer.Argument(help="AASX package with a TechnicalData submodel per shell.")],
    store: Annotated[str, typer.Option(help="The cloud's store: SQLite path or postgresql://… URL.")] = (
        "flocktwin-cloud.db"
    ),
) -> None:
    """Create (or update) the farms of an AASX package in the cloud's store: each shell's
    TechnicalData becomes its farm's blueprint (the farm id: the specific asset id 'farmId'
    or the nameplate's SerialNumber). A running cloud on that store shows a new farm at once
    and a replaced blueprint from its next start; `flocktwin cloud --onboard` does both at once.

    Exit codes: 0 onboarded; 2 a package or store that cannot be read."""
    from flocktwin.cloud.aas.package import PackageError, read_aasx
    from flocktwin.cloud.aas.package import onboard as onboard_into

    try:
        read_aasx(package)  # a bad package fails before a store is made
        svc = open_service(store, create=True)
        try:
            found = onboard_into(svc, package)
        finally:
            svc.stop()
    except PackageError as exc:
        _fail(str(exc))
    for f in found:
        console.print(
            f"aas: farm {f.farm!r} ({f.name}) onboarded with the blueprint {f.design.name!r}",
            soft_wrap=True,
            highlight=False,
        )


def onboard_packages(svc: object, packages: list[Path]) -> None:
    """``flocktwin cloud --onboard``: the packages' farms into the running service ``svc``;
    a package that cannot be onboarded stops the service and exits 2 with one line."""
    from flocktwin.cloud.aas.package import PackageError
    from flocktwin.cloud.aas.package import onboard as onboard_into

    try:
        for p in packages:
            for f in onboard_into(svc, p):
                console.print(
                    f"cloud: farm {f.farm!r} onboarded from {p} (blueprint {f.design.name!r})",
                    soft_wrap=True,
                    highlight=False,
                )
    except PackageError as exc:
        svc.stop()  # type: ignore[attr-defined]
        _fail(str(exc))
