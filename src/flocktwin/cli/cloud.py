"""The cloud process (``flocktwin cloud``: the ingester and the HTTP application) and
``flocktwin demo`` (an embedded broker, the cloud and a few edges on accelerated testbed
houses in one process)."""

from __future__ import annotations

import secrets
import tempfile
import threading
import time
from pathlib import Path
from typing import Annotated

import typer

from flocktwin.cli._app import BrokerOpt, CaFileOpt, _config, _emit, _stop_on_sigterm, app, bench_app, console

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


cloud_app = typer.Typer(help="The cloud service; 'retrain' trains and registers residual versions from its store.")
app.add_typer(cloud_app, name="cloud")


@cloud_app.callback(invoke_without_command=True)
def cloud(
    ctx: typer.Context,
    broker: BrokerOpt = "127.0.0.1:1883",
    ca_file: CaFileOpt = None,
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
    onboard: Annotated[
        list[Path] | None, typer.Option(help="AASX package: create its farms, its TechnicalData their blueprint.")
    ] = None,
) -> None:
    """The cloud service: stores every farm's records exactly once and acknowledges them,
    keeps a soft-synced cloud twin per farm, raises the alerts, and serves the API
    (/api/v1, OpenAPI at /docs) and the dashboard over HTTP.

    Exit codes:
    0 a clean run;
    1 the store failed during the run, or no broker was reached;
    2 a store that cannot be opened, bad settings, a taken --listen or --embedded-broker port."""
    if ctx.invoked_subcommand is not None:
        return
    import time

    from flocktwin.cloud.settings import SettingsError, load_settings

    try:
        settings = load_settings(
            config,
            {
                "store": store,
                "broker": broker,
                "mqtt_ca_file": None if ca_file is None else str(ca_file),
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
    if embedded_broker and settings.broker_address.tls:
        console.print("[red]error:[/red] --embedded-broker has no TLS listener: give it HOST:PORT", soft_wrap=True)
        raise typer.Exit(2)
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
        if onboard:
            from flocktwin.cli.aas import onboard_packages

            onboard_packages(svc, onboard)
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


@cloud_app.command("retrain")
def cloud_retrain(
    store: Annotated[str, typer.Option(help="SQLite path or postgresql://… URL of the cloud store.")],
    farm: Annotated[list[str] | None, typer.Option(help="Farm id (repeat for several); default: every farm.")] = None,
    registry: Annotated[Path, typer.Option(help="Folder of the model registry (one sub-folder per farm).")] = Path(
        "flocktwin-models"
    ),
    days: Annotated[float, typer.Option(help="Days of records before each farm's last one. [d]")] = 7.0,
    epochs: Annotated[int, typer.Option(help="Training epochs at most (early stopping on validation days).")] = 100,
    seed: Annotated[int, typer.Option(help="Seed of the training.")] = 0,
    min_windows: Annotated[int, typer.Option(help="Fewest 1-h windows per blueprint to train on.")] = 12,
) -> None:
    """Train the residual on what the store holds (twin snapshots, door histories) and
    register a version per farm; prints each version and its validation scores. The
    running service sends it to the edge (weekly with settings.model_registry).

    Exit codes: 0 done; 2 a bad store, an unknown farm, too little data, or no PyTorch."""
    from flocktwin.cloud.retrain import RetrainError, retrain_store

    try:
        results = retrain_store(store, registry, farm, days=days, epochs=epochs, seed=seed, min_windows=min_windows)
    except RetrainError as exc:
        console.print(f"[red]error:[/red] {exc}", soft_wrap=True)
        raise typer.Exit(2) from exc
    for r in results:
        v = r.version
        what = f"version {v.version}, data {v.data_from} .. {v.data_to}, {v.scores}" if v else f"none: {r.reason}"
        console.print(f"retrain {r.farm}: {r.windows} windows; {what}", soft_wrap=True, highlight=False)
    if not any(r.version for r in results):
        raise typer.Exit(2)


# ----------------------------------------------------------------------------- demo
FARMS = ("farm-north", "farm-east", "farm-south")


class _StoppedError(Exception):
    """The demo is ending: raised by a house's next step."""


class _Stoppable:
    """A plant that stops its gateway's run at the next step once ``stop`` is set (the
    gateway has no stop of its own; its run ends between two steps, as at the end)."""

    def __init__(self, plant: object, stop: threading.Event) -> None:
        self._plant, self._stop = plant, stop

    def __getattr__(self, name: str) -> object:
        return getattr(self._plant, name)

    def advance(self, u: dict, dt: float) -> object:
        if self._stop.is_set():
            raise _StoppedError
        return self._plant.advance(u, dt)  # type: ignore[attr-defined]


@app.command()
def demo(
    listen: Annotated[str, typer.Option(help="HTTP HOST:PORT of the dashboard and API.")] = "127.0.0.1:8080",
    admin_password: Annotated[
        str | None,
        typer.Option(
            help="Password of the user 'admin'; without it one is generated and printed.",
            envvar="FLOCKTWIN_ADMIN_PASSWORD",
        ),
    ] = None,
    farms: Annotated[int, typer.Option(min=1, max=len(FARMS), help="Edges (testbed houses) to run.")] = 3,
    speed: Annotated[float, typer.Option(help="Simulated seconds per wall second of every house.")] = 360.0,
    hours: Annotated[float, typer.Option(help="Simulated hours each edge runs.")] = 24.0 * 7,
    duration: Annotated[float, typer.Option(help="Wall seconds to run (0 = until interrupted).")] = 0.0,
    store: Annotated[Path | None, typer.Option(help="SQLite store (default: a new one in a temporary folder).")] = None,
    broker_port: Annotated[int, typer.Option(help="Port of the embedded MQTT broker (0: any free one).")] = 0,
) -> None:
    """The whole chain on this machine: an embedded MQTT broker, the cloud service (API,
    dashboard, alerts) and 1-3 edge gateways, each driving an accelerated testbed house
    with its curve controller. Open the printed address and log in as 'admin'.

    Exit codes: 0 after Ctrl-C or --duration; 2 bad options or a taken port."""
    import socket

    from flocktwin.clock import SystemClock
    from flocktwin.cloud import farms as farm_db
    from flocktwin.cloud.broker import EmbeddedBroker, PortInUseError
    from flocktwin.cloud.settings import SettingsError, load_settings
    from flocktwin.control import load_controller
    from flocktwin.edge.gateway import EdgeGateway
    from flocktwin.edge.mqtt import MqttTransport
    from flocktwin.edge.outbox import Outbox
    from flocktwin.testbed.house import make_house

    if speed <= 0 or hours <= 0:
        console.print("[red]error:[/red] --speed and --hours must be positive", soft_wrap=True)
        raise typer.Exit(2)
    work = Path(tempfile.mkdtemp(prefix="flocktwin-demo-"))
    if broker_port == 0:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            broker_port = s.getsockname()[1]
    try:
        settings = load_settings(
            None,
            {"store": str(store or work / "cloud.db"), "listen": listen, "broker": f"127.0.0.1:{broker_port}",
             "design": "default"},
        )  # fmt: skip
    except SettingsError as exc:
        console.print(f"[red]error:[/red] {exc}", soft_wrap=True)
        raise typer.Exit(2) from exc
    cfg = _config("default", None, {})
    try:
        broker = EmbeddedBroker(broker_port, "127.0.0.1")
    except PortInUseError as exc:
        console.print(f"[red]error:[/red] port {broker_port} on 127.0.0.1 is taken; choose another with --broker-port",
                      soft_wrap=True)  # fmt: skip
        raise typer.Exit(2) from exc
    try:
        svc = start_service(settings, admin_password, True, cfg.design_view())
    except typer.Exit:
        broker.kill()
        raise
    import logging

    logging.getLogger("amqtt").setLevel(logging.CRITICAL)  # its per-client chatter at the edges' disconnects
    clock = SystemClock()
    stop = threading.Event()
    gateways: list[EdgeGateway] = []
    threads: list[threading.Thread] = []
    outboxes: list[Outbox] = []
    for i, farm in enumerate(FARMS[:farms]):
        house = make_house(cfg, seed=i + 1)
        svc.register_farm(farm, farm.replace("-", " ").title(), house.design)
        with svc.tx() as conn:
            farm_db.create_flock(conn, farm, clock.now(), house.design.flock.birds_placed, house.design.flock.strain,
                                 f"{farm} flock 1")  # fmt: skip
        ob = Outbox(work / f"{farm}.db")
        outboxes.append(ob)
        transport = MqttTransport(farm, "127.0.0.1", broker_port, farm, None, clock=clock)
        gw = EdgeGateway(_Stoppable(house, stop), load_controller("curve"), ob, transport, clock, farm, house.design)
        gateways.append(gw)

        def run(gw: EdgeGateway = gw) -> None:
            try:
                gw.run(hours, speed)
            except _StoppedError:
                pass
            except Exception:  # one edge failing must not end the demo; the log says why
                logging.getLogger("flocktwin.demo").exception("demo: edge %s stopped", gw.farm)

        th = threading.Thread(target=run, daemon=True, name=f"edge-{farm}")
        threads.append(th)
    for th in threads:
        th.start()
    console.print(
        f"demo: {farms} edges ({', '.join(FARMS[:farms])}) on testbed houses at {speed:g}x"
        f" (one simulated hour every {3600 / speed:.0f} s), embedded broker on 127.0.0.1:{broker_port},"
        f" store {settings.store}",
        soft_wrap=True,
    )
    console.print(f"demo: open {svc.url}/ and log in as 'admin'; Ctrl-C stops", soft_wrap=True)
    _stop_on_sigterm()
    t0 = time.monotonic()
    try:
        while duration <= 0 or time.monotonic() - t0 < duration:  # serving on after the edges' --hours
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        for gw, th in zip(gateways, threads, strict=True):
            th.join(10)
            try:
                gw.close()
            except Exception as exc:  # closing anyway
                console.print(f"demo: edge {gw.farm} did not close cleanly: {exc}", soft_wrap=True)
        svc.stop()
        broker.kill()
        for ob in outboxes:
            ob.close()
    n = svc.mqtt.ingested if svc.mqtt is not None else 0
    console.print(f"demo: {n} records stored from {farms} edges", soft_wrap=True)


# ----------------------------------------------------------------------------- bench ingest
@bench_app.command("ingest")
def bench_ingest(
    store: Annotated[str | None, typer.Option(help="postgresql://… or SQLite path (default: a new file).")] = None,
    farms: Annotated[int, typer.Option(min=1, max=1000, help="Simulated farms sending at once.")] = 10,
    hours: Annotated[int, typer.Option(min=1, max=24 * 42, help="Hours of records per farm.")] = 6,
    batch: Annotated[int, typer.Option(min=1, max=10_000, help="Records per store transaction.")] = 500,
    threads: Annotated[int, typer.Option(min=1, max=16, help="Writer threads.")] = 2,
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Records/s into the cloud store from N farms at once (the edge's own records, batched
    transactions through the service), and the API's and farm page's latency meanwhile."""
    from flocktwin.cloud import bench
    from flocktwin.cloud.service import CloudService, ServiceError
    from flocktwin.cloud.settings import SettingsError, load_settings

    work = Path(tempfile.mkdtemp(prefix="flocktwin-bench-"))
    try:
        settings = load_settings(None, {"store": store or str(work / "cloud.db"), "listen": "127.0.0.1:0",
                                        "broker": None, "escalation_tick_s": 0})  # fmt: skip
        svc = CloudService(settings, default_design=_config("default", None, {}).design_view())
        svc.open()
        svc.start()
    except (SettingsError, ServiceError) as exc:
        console.print(f"[red]error:[/red] {exc}", soft_wrap=True)
        raise typer.Exit(2) from exc
    try:
        res = bench.ingest(svc, farms, hours, batch, epoch=time.time() - hours * 3600.0, threads=threads)
    finally:
        svc.stop()
    _emit(res, json_out, "cloud ingest")


# ----------------------------------------------------------------------------- bench drift
def _drift_run(days: float, fault: dict | None, seed: int) -> list[dict]:
    """Hourly means of an accelerated testbed house under the curve controller (optionally
    with one injected sensor fault), as the edge's hourly statistics carry them."""
    import numpy as np

    from flocktwin.config import load_preset
    from flocktwin.control import load_controller
    from flocktwin.control.base import controller_context
    from flocktwin.testbed.house import make_house

    cfg = load_preset("default", {"scenario": {"days": days}, "sensors": {"faults": [fault] if fault else []}})
    house = make_house(cfg, seed)
    ctl = load_controller("curve")
    ctl.reset(controller_context(house.spec, house.design, None))
    names = [s.name for s in house.spec.measurements]
    y = house.advance({}, 1.0)
    rows = []
    while house.t < days * 86400.0 - 1e-6:
        y = house.advance(ctl.step(house.t, y.latest()), 10.0)
        rows.append(y.values)
    v = np.vstack(rows)
    stats = []
    for k in range(v.shape[0] // 3600):
        block = v[k * 3600 : (k + 1) * 3600]
        with np.errstate(all="ignore"):
            means = np.nanmean(block, axis=0)
        signals = {n: {"mean": float(x)} for n, x in zip(names, means, strict=True)}
        stats.append({"t": 3600.0 * (k + 1), "signals": signals})
    return stats


@bench_app.command("drift")
def bench_drift(
    runs: Annotated[int, typer.Option(min=1, max=50, help="Runs, each with one drifting temperature sensor.")] = 4,
    days: Annotated[float, typer.Option(min=2.0, max=42.0, help="Simulated days per run.")] = 4.0,
    seed: Annotated[int, typer.Option(help="First seed (the house, the sensor, the rate and the start).")] = 1,
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Sensor-drift detection (cloud/maintenance.py) on seeded injected drifts in the
    testbed: per run one temperature sensor (temp_2..temp_5) drifts at 0.03-0.08 K/h from
    36-60 h on; precision and recall over the sensors, detection delay, drift-rate error."""
    import numpy as np

    from flocktwin.cloud.maintenance import sensor_drift

    rng = np.random.default_rng(seed)
    tp = fp = 0
    delays, errs, per = [], [], []
    for r in range(runs):
        sensor = f"temp_{int(rng.integers(2, 6))}"
        rate = float(rng.uniform(0.03, 0.08))
        start_h = float(rng.uniform(36.0, 60.0))
        fault = {"channel": sensor, "kind": "drift", "start_h": start_h, "duration_h": 24.0 * days, "magnitude": rate}
        found = sensor_drift(_drift_run(days, fault, seed + r), "temp_")
        hit = [f for f in found if f.sensor == sensor]
        tp += bool(hit)
        fp += len(found) - len(hit)
        row = {"seed": seed + r, "sensor": sensor, "rate_k_per_h": rate, "start_h": start_h,
               "found": [f.sensor for f in found]}  # fmt: skip
        if hit:
            delays.append(hit[0].t_detect / 3600.0 - start_h)
            errs.append(abs(hit[0].rate_per_h - rate) / rate)
            row.update(delay_h=delays[-1], rate_estimate=hit[0].rate_per_h, offset_at_detection=hit[0].offset)
        per.append(row)
    res = {
        "runs": runs,
        "days": days,
        "precision": tp / (tp + fp) if tp + fp else float("nan"),
        "recall": tp / runs,
        "false_alarms": fp,
        "delay_h_median": float(np.median(delays)) if delays else float("nan"),
        "delay_h_max": float(max(delays)) if delays else float("nan"),
        "rate_error_pct_median": 100.0 * float(np.median(errs)) if errs else float("nan"),
        "rate_error_pct_max": 100.0 * float(max(errs)) if errs else float("nan"),
    }
    if json_out:
        import json

        typer.echo(json.dumps({**res, "per_run": per}, indent=2))
    else:
        _emit(res, False, "sensor drift detection")
