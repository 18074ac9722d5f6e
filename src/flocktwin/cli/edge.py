"""The edge gateway process (``flocktwin edge``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from flocktwin.cli._app import (
    BrokerOpt,
    CaFileOpt,
    _config,
    _stop_on_sigterm,
    app,
    console,
)

PLANT_HELP = (
    "The house: 'testbed' (in-process, paced by --speed) or modbus://HOST:PORT (a barn controller, e.g."
    " `flocktwin barn`; its clock paces the edge, and --speed is measured from it when left out)."
)


def _fail(msg: str, code: int = 2) -> typer.Exit:
    console.print(f"[red]error:[/red] {msg}", soft_wrap=True)
    return typer.Exit(code)


def _parse_plant(plant: str) -> tuple[str, int] | None:
    """None for the in-process testbed, (host, port) for modbus://HOST:PORT."""
    if plant == "testbed":
        return None
    scheme, sep, rest = plant.partition("://")
    if not sep or scheme != "modbus":
        raise _fail(f"--plant {plant!r}: use 'testbed' or modbus://HOST:PORT")
    host, _, port = rest.rstrip("/").rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise _fail(f"--plant {plant!r}: use modbus://HOST:PORT with a TCP port (e.g. modbus://127.0.0.1:5020)")
    return host.strip("[]"), int(port)


def _barn_speed(host: str, port: int, timeout_s: float) -> float | None:
    """The barn's speed (barn seconds per wall second) from the changes of its
    ``barn_time`` register over at least 0.5 s of wall time (an accelerated barn scans in
    chunks), or None when it does not advance within 4.5 s of wall time."""
    import time

    from pymodbus.client import ModbusTcpClient

    from flocktwin.field.registers import decode, load_map

    regmap = load_map()
    p = regmap.point("barn_time")
    cl = ModbusTcpClient(host, port=port, timeout=timeout_s, retries=0)
    seen: list[tuple[float, float]] = []  # (wall, barn time) at each change after the first
    last: float | None = None
    try:
        if not cl.connect():
            return None
        w_end = time.monotonic() + 4.5
        while time.monotonic() < w_end and not (len(seen) >= 3 and seen[-1][0] - seen[0][0] >= 0.5):
            r = cl.read_input_registers(p.address, count=p.width, device_id=regmap.unit_id)
            if r.isError():
                return None
            tb = decode(p, r.registers[: p.width])
            if last is not None and tb != last:
                seen.append((time.monotonic(), tb))
            last = tb
            time.sleep(0.002)
    except Exception:  # a barn that answers nothing useful has no speed to measure
        return None
    finally:
        cl.close()
    if len(seen) < 2:
        return None
    (w1, t1), (w2, t2) = seen[0], seen[-1]
    return (t2 - t1) / max(w2 - w1, 1e-6)


def _modbus_plant(host: str, port: int, design: Any, speed: float | None, timeout_s: float) -> tuple[Any, float]:
    """A ModbusPlant on a reachable barn and the speed it runs at (``speed``, which must
    match the barn's, or the barn's measured speed when None), or a one-line exit."""
    try:
        from flocktwin.field.modbus import ModbusPlant, ModbusPlantConfig, ModbusPlantError
    except ImportError as exc:  # pymodbus is the 'field' extra
        raise _fail(f"--plant modbus:// needs pymodbus: pip install 'flocktwin[field]' ({exc})") from exc
    from pydantic import ValidationError

    measured = _barn_speed(host, port, timeout_s)
    if measured is None:
        raise _fail(
            f"no barn clock advancing at modbus://{host}:{port} (is `flocktwin barn --listen {host}:{port}`"
            " running, and not at the end of its hours?)",
            3,
        )
    if speed is None:
        speed = float(f"{measured:.2g}") if measured > 1.5 else 1.0
    elif not 0.5 <= measured / speed <= 2.0:
        raise _fail(
            f"the barn at modbus://{host}:{port} runs at about {measured:.3g} barn seconds per wall second,"
            f" not --speed {speed:g}: give the barn's --speed, or leave --speed out",
        )
    try:
        pc = ModbusPlantConfig(host=host, port=port, speed=speed, timeout_s=timeout_s)
    except ValidationError as exc:
        bad = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors())
        raise _fail(f"the Modbus plant: {bad}") from exc
    try:
        plant = ModbusPlant(design, pc)
    except ModbusPlantError as exc:
        raise _fail(str(exc)) from exc
    if set(plant.quality().values()) == {"comm"}:
        why = next((e.detail for e in plant.events() if e.kind == "comm_lost"), "no answer")
        plant.close()
        raise _fail(f"cannot read the barn at modbus://{host}:{port}: {why}", 3)
    return plant, speed


@app.command()
def edge(
    farm: Annotated[
        str,
        typer.Option(
            help="Farm id: the Sparkplug edge node id and the broker username (the broker's ACL keys each"
            " farm's topics on it; see docs/edge-cloud.md)."
        ),
    ] = "farm-1",
    broker: BrokerOpt = "127.0.0.1:1883",
    ca_file: CaFileOpt = None,
    outbox: Annotated[
        Path, typer.Option(help="Durable outbox (SQLite); the Sparkplug bdSeq is kept beside it.")
    ] = Path("edge-outbox.db"),
    hours: Annotated[float, typer.Option(help="Simulated hours to run (fractions too: 0.5).")] = 24.0,
    speed: Annotated[
        float | None,
        typer.Option(
            help="Simulated seconds per wall second (default 3600 for the testbed; for a barn, its own"
            " speed, measured from its clock when left out: 1 for a real barn)."
        ),
    ] = None,
    controller: Annotated[str, typer.Option(help="Local controller.")] = "curve",
    plant: Annotated[str, typer.Option(help=PLANT_HELP)] = "testbed",
    preset: Annotated[
        str, typer.Option(help="Preset of the house (the testbed, or the barn's blueprint).")
    ] = "default",
    config: Annotated[
        Path | None, typer.Option(help="TOML file of the house instead of --preset (may start with base = ...).")
    ] = None,
    plant_timeout: Annotated[float, typer.Option(help="Wall time allowed per Modbus request. [s]")] = 1.0,
    opcua: Annotated[
        str | None,
        typer.Option(help="Serve the house to a local HMI/SCADA over OPC UA at opc.tcp://HOST:PORT (docs/field.md)."),
    ] = None,
    opcua_overrides: Annotated[
        bool,
        typer.Option(
            help="Offer the OPC UA method RequestOverride (checked like cloud overrides; the server has no"
            " security yet, so only on a trusted network)."
        ),
    ] = False,
    username: Annotated[
        str | None, typer.Option(help="Broker username; defaults to the farm id and must equal it.")
    ] = None,
    password: Annotated[str | None, typer.Option(help="Broker password.", envvar="FLOCKTWIN_MQTT_PASSWORD")] = None,
) -> None:
    """The edge gateway: local control of a house (the in-process testbed, or a barn
    controller over Modbus TCP), Sparkplug B live data and store-and-forward of its records
    to the cloud; optionally an OPC UA server for a local SCADA/HMI.

    Exit codes:
    0 every record reached the cloud;
    1 records stay in the outbox (the last line says why);
    2 bad options;
    3 the barn (--plant modbus://) could not be read at start."""
    import sqlite3

    from flocktwin.clock import SystemClock
    from flocktwin.control import ControllerError, load_controller
    from flocktwin.edge.gateway import EdgeGateway
    from flocktwin.edge.mqtt import MqttTransport, TlsError, parse_broker, tls_context
    from flocktwin.edge.outbox import Outbox

    try:
        addr = parse_broker(broker)
    except ValueError as exc:
        raise _fail(f"--{exc}") from exc
    host, port = addr.host, addr.port
    if ca_file is not None and not addr.tls:
        raise _fail(f"--ca-file is for a TLS broker: give --broker mqtts://{host}:8883 (not {broker!r})")
    try:
        tls = tls_context(None if ca_file is None else str(ca_file)) if addr.tls else None
    except TlsError as exc:
        raise _fail(f"--ca-file: {exc}") from exc
    field = _parse_plant(plant)
    if username is not None and username != farm:
        raise _fail(
            f"--username {username!r} differs from --farm {farm!r}: the broker's ACL lets an edge"
            " publish only under its own farm id (deploy/mosquitto/flocktwin.acl); leave --username out"
        )
    if (speed is not None and speed <= 0) or hours <= 0:
        raise _fail("--hours and --speed must be positive")
    if not 0 < plant_timeout <= 60:
        raise _fail("--plant-timeout must lie in (0, 60] s")
    try:
        ctl = load_controller(controller)
    except ControllerError as exc:
        raise _fail(str(exc)) from exc
    interval = float(getattr(ctl, "control_interval_s", 60.0))
    if hours * 3600.0 < interval:
        raise _fail(f"--hours {hours:g} is shorter than one control step of {controller!r} ({interval:g} s)")
    cfg = _config(preset, config, {})
    opc_cfg = _opcua_config(opcua, opcua_overrides) if opcua is not None else None
    if field is None:
        from flocktwin.testbed.house import make_house

        house: Any = make_house(cfg)
        design = house.design
        speed = 3600.0 if speed is None else speed
    else:
        design = cfg.design_view()
        house, speed = _modbus_plant(field[0], field[1], design, speed, plant_timeout)
    try:
        ob = Outbox(outbox)
    except sqlite3.Error as exc:
        _close(house)
        raise _fail(f"cannot open the outbox {str(outbox)!r}: {exc}") from exc
    hmi = None
    if opc_cfg is not None:
        from flocktwin.edge.opcua import EdgeOpcUaServer, OpcUaError

        try:
            hmi = EdgeOpcUaServer(house.spec, design, farm, opc_cfg)
            hmi.start()
        except OpcUaError as exc:
            _close(house)
            ob.close()
            raise _fail(str(exc)) from exc
        console.print(f"edge {farm}: OPC UA on {opc_cfg.endpoint}", soft_wrap=True)
    clock = SystemClock()
    gw = EdgeGateway(
        house,
        ctl,
        ob,
        MqttTransport(farm, host, port, farm, password, clock=clock, tls=tls),
        clock,
        farm,
        design,
        plant_paced=field is not None,
        hmi=hmi,
    )
    _stop_on_sigterm()
    interrupted = False
    try:
        gw.run(hours, speed)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        gw.close()
        if hmi is not None:
            hmi.stop()
        _close(house)
        st, cont, why = gw.stats, gw.steps.continuity(), gw.pending_reason()
        ob.close()
    field_line = ""
    if field is not None:
        lost = set(house.quality().values()) == {"comm"}
        mode = "unreachable at the end" if lost else house.barn_mode
        field_line = (
            f"; barn at {speed:g}x: {house.requests} Modbus requests ({house.failures} failed),"
            f" {st.commands_undelivered} commands undelivered,"
            f" {house.clip_count} commands clipped to the equipment limits, mode {mode},"
            f" {st.field_events} field events ({st.field_events_suppressed} over the cap),"
            f" {st.steps_missed} slots missed"
        )
    console.print(
        f"edge {farm}: {st.hours:.2f} h, {st.control_steps} control steps (continuity {cont['pct']:.1f} %),"
        f" {st.records} records, {st.flushed} publishes ({st.resends} re-sends), {st.live_published} NDATA,"
        f" {st.births} births{field_line}" + (" (interrupted)" if interrupted else ""),
        soft_wrap=True,
    )
    if why is not None:
        console.print(f"[red]edge {farm}:[/red] {why}", soft_wrap=True)
        raise typer.Exit(1)


def _close(plant: Any) -> None:
    close = getattr(plant, "close", None)
    if close is not None:
        close()


def _opcua_config(endpoint: str, overrides: bool) -> Any:
    """The OPC UA server's settings for ``--opcua``, or a one-line exit."""
    try:
        from flocktwin.edge.opcua import OpcUaConfig
    except ImportError as exc:  # asyncua is the 'field' extra
        raise _fail(f"--opcua needs asyncua: pip install 'flocktwin[field]' ({exc})") from exc
    from pydantic import ValidationError

    try:
        return OpcUaConfig(endpoint=endpoint, allow_overrides=overrides)
    except ValidationError as exc:
        bad = "; ".join(e["msg"].removeprefix("Value error, ") for e in exc.errors())
        raise _fail(f"--opcua {endpoint!r}: {bad}") from exc
