"""The cloud process (``flocktwin cloud``): the ingester and the HTTP application."""

from __future__ import annotations

import secrets
from pathlib import Path
from typing import Annotated

import typer

from flocktwin.cli._app import _config, _stop_on_sigterm, app, console

DEFAULT_LISTEN = "127.0.0.1:8080"


def admin_password(given: str | None) -> tuple[str, bool]:
    """The admin password: the one given, or a new random one (True: generated)."""
    if given:
        return given, False
    return secrets.token_urlsafe(12), True


def start_service(settings, admin_pw: str | None, listen_given: bool, default_design=None):  # type: ignore[no-untyped-def]
    """A started ``CloudService`` (store checked and migrated, HTTP listening, ingester
    connecting), or exit 2 with one line. Without ``listen_given`` a taken default port
    falls back to a free one (the line printed names it)."""
    from flocktwin.cloud.service import CloudService, ServiceError

    svc = CloudService(settings, default_design=default_design)
    try:
        svc.open()
        pw, generated = admin_password(admin_pw)
        created = svc.ensure_admin(pw, reset=admin_pw is not None)
        try:
            svc.start()
        except ServiceError as exc:
            if listen_given or "is taken" not in str(exc):
                raise
            host, _ = settings.listen_hostport
            svc.settings = settings.model_copy(update={"listen": f"{host}:0"})
            svc.start()
    except (ServiceError, ValueError) as exc:
        svc.stop()
        console.print(f"[red]error:[/red] {exc}", soft_wrap=True)
        raise typer.Exit(2) from exc
    console.print(
        f"cloud: dashboard at {svc.url}/ , API at {svc.url}/api/v1 (OpenAPI at {svc.url}/docs)", soft_wrap=True
    )
    if created and generated:
        console.print(f"cloud: created user 'admin' with the generated password: {pw}", soft_wrap=True, highlight=False)
    return svc


@app.command()
def cloud(
    broker: Annotated[str, typer.Option(help="MQTT broker HOST:PORT.")] = "127.0.0.1:1883",
    store: Annotated[str, typer.Option(help="SQLite path or postgresql://… URL.")] = "flocktwin-cloud.db",
    listen: Annotated[
        str | None, typer.Option(help=f"HTTP HOST:PORT of the API and dashboard [default: {DEFAULT_LISTEN}].")
    ] = None,
    duration: Annotated[float, typer.Option(help="Seconds to run (0 = until interrupted).")] = 0.0,
    username: Annotated[str | None, typer.Option(help="Broker username (the ACL's 'cloud').")] = None,
    password: Annotated[str | None, typer.Option(help="Broker password.", envvar="FLOCKTWIN_MQTT_PASSWORD")] = None,
    admin_password_opt: Annotated[
        str | None,
        typer.Option(
            "--admin-password",
            help="Password of the user 'admin' (created, or reset to it); without it a new store gets a generated"
            " one, printed once.",
            envvar="FLOCKTWIN_ADMIN_PASSWORD",
        ),
    ] = None,
    embedded_broker: Annotated[bool, typer.Option(help="Start an in-process MQTT broker (amqtt) at --broker.")] = False,
    design: Annotated[str, typer.Option(help="Preset of the farms' house design (the cloud twin's blueprint).")] = (
        "default"
    ),
    client_id: Annotated[
        str | None,
        typer.Option(help="MQTT client id, kept with a persistent session; default: unique per process."),
    ] = None,
    config: Annotated[
        Path | None, typer.Option(help="TOML settings file ([cloud] table; unknown keys are errors).")
    ] = None,
) -> None:
    """The cloud service: stores every farm's records exactly once and acknowledges them,
    keeps a soft-synced cloud twin per farm, raises the alerts, and serves the API
    (/api/v1, OpenAPI at /docs) and the dashboard over HTTP.

    Exit codes:
    0 a clean run;
    1 the store failed during the run, or no broker was reached;
    2 a store that cannot be opened, bad settings, a taken --listen or --embedded-broker port."""
    import time

    from flocktwin.cloud.settings import SettingsError, load_settings

    try:
        settings = load_settings(
            config,
            {
                "store": store,
                "broker": broker,
                "listen": listen if listen is not None else (None if config else DEFAULT_LISTEN),
                "mqtt_username": username,
                "mqtt_password": password,
                "client_id": client_id,
                "design": design,
            },
        )
    except SettingsError as exc:
        console.print(f"[red]error:[/red] {exc}", soft_wrap=True)
        raise typer.Exit(2) from exc
    house_design = _config(settings.design, None, {}).design_view()
    host, port = settings.broker_hostport  # type: ignore[misc]
    emb = None
    if embedded_broker:
        from flocktwin.cloud.broker import EmbeddedBroker, PortInUseError

        try:
            emb = EmbeddedBroker(port, host)
        except PortInUseError as exc:
            console.print(
                f"[red]error:[/red] port {port} on {host} is taken (another MQTT broker, such as an apt Mosquitto?);"
                f" choose another with --broker {host}:PORT, or use that broker without --embedded-broker",
                soft_wrap=True,
            )
            raise typer.Exit(2) from exc
    try:
        svc = start_service(settings, admin_password_opt, listen is not None, house_design)
    except typer.Exit:
        if emb is not None:
            emb.kill()
        raise
    _stop_on_sigterm()
    t0 = time.monotonic()
    try:
        while duration <= 0 or time.monotonic() - t0 < duration:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        svc.stop()
        if emb is not None:
            emb.kill()
    c = svc.mqtt
    console.print(
        f"cloud: {c.ingested} records stored, {c.rejected} payloads rejected, {c.store_failures} store failures",
        soft_wrap=True,
    )
    for farm in sorted(svc.synced_farms()):
        se, me = svc.sync_summary(farm)
        if se:
            console.print(
                f"soft-sync error {farm} (cloud twin 1 h open loop vs the next edge estimate): "
                + ", ".join(f"{k} {v['mean_pct']:.1f} % (n={v['n']})" for k, v in me.items()),
                soft_wrap=True,
            )
            console.print(
                f"  of which input averaging {farm}: " + ", ".join(f"{k} {v['mean_pct']:.2f} %" for k, v in se.items()),
                soft_wrap=True,
            )
    if c.store_failures:
        console.print(
            f"[red]cloud:[/red] the store failed {c.store_failures} times; the edges re-send those records",
            soft_wrap=True,
        )
        raise typer.Exit(1)
    if not c.status.ever_connected:
        console.print(f"[red]cloud:[/red] never connected: {c.status.problem or 'no broker answered'}", soft_wrap=True)
        raise typer.Exit(1)
