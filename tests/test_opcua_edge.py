"""OPC UA at the edge (``edge/opcua.py``), read by asyncua's own **client** (a separate
session over TCP, nothing shared with the server object but the wire):

- it browses House/Sensors, Actuators, Twin and Controller and finds every signal of the
  interface spec as an AnalogItemType with ``EngineeringUnits`` (UNECE codes: OPC UA Part 8,
  5.6.3; CEL = 0x43454C) and ``EURange`` = the spec's min/max (the heater's: the blueprint's
  436 kW, not the map's 1000);
- the values track the gateway: after each published view the client reads what the
  gateway holds (the EdgeGateway on a small in-memory plant and a fake transport, as in
  tests/test_edge_gateway.py), with the plant time as the source timestamp;
- RequestOverride goes through the cloud override's guard: an out-of-range value is refused
  with BadOutOfRange and nothing reaches the gateway; an in-range one is queued, the
  gateway applies it, and the commands the client then reads are the override;
- variables are not writable.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time

import pytest

pytest.importorskip("asyncua")

from asyncua import Client, ua

from flocktwin.clock import SimClock
from flocktwin.config import load_preset
from flocktwin.edge.gateway import EdgeGateway, GatewayConfig
from flocktwin.edge.opcua import EdgeOpcUaServer, OpcUaConfig, OpcUaError, unit_id
from flocktwin.edge.outbox import Outbox
from flocktwin.edge.protocol import SetpointPlan
from flocktwin.edge.transport import LiveHooks
from flocktwin.interface import InterfaceSpec, Measurements, Signal

DESIGN = load_preset("default").design_view()
CAP = DESIGN.equipment.heaters.capacity_kw  # 436 kW in the default blueprint
SPEC = InterfaceSpec(
    inputs=(
        Signal("fan_sidewall", "%", 0.0, 100.0, "side-wall fans"),
        Signal("fan_tunnel", "%", 0.0, 100.0, "tunnel fans"),
        Signal("inlet", "%", 0.0, 100.0, "inlets"),
        Signal("heater", "kW", 0.0, CAP, "heat"),
        Signal("pad", "%", 0.0, 100.0, "pads"),
    ),
    measurements=(
        Signal("temp_1", "°C", -40.0, 125.0, "indoor temperature"),
        Signal("co2_1", "ppm", 0.0, 10000.0, "CO2"),
        Signal("static_pressure", "Pa", 0.0, 250.0, "static pressure"),
        Signal("age_days", "d", 0.0, 70.0, "age"),
    ),
)


class RampPlant:
    """temp_1 = 20 + t/600 °C, CO2 = 1000 ppm, no static pressure sensor (NaN), the last
    commands kept (what the gateway commands is what it reads back)."""

    spec = SPEC

    def __init__(self) -> None:
        self._t = 0.0
        self.u: dict[str, float] = {}

    @property
    def t(self) -> float:
        return self._t

    def advance(self, u, dt):
        import numpy as np

        self.u.update(u)
        ts = self._t + np.arange(1, int(dt) + 1, dtype=float)
        self._t = float(ts[-1])
        vals = np.column_stack([20 + ts / 600, np.full_like(ts, 1000.0), np.full_like(ts, np.nan), ts / 86400])
        return Measurements(names=tuple(s.name for s in SPEC.measurements), t=ts, values=vals)

    def quality(self):
        return {"temp_1": "good", "co2_1": "good", "static_pressure": "no_data", "age_days": "good"}


class HoldCtl:
    control_interval_s = 10.0

    def step(self, t, y):
        return {"heater": 100.0, "fan_sidewall": 20.0}


class NullTransport:
    history_bytes = 0

    def start(self, hooks: LiveHooks) -> None: ...
    def poll(self):
        return []

    def history_up(self):
        return False

    def live_session(self):
        return 0

    def publish_record(self, r):
        return False

    def publish_live(self, m):
        return False

    def problem(self):
        return None

    def close(self, death=None): ...


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """One server and gateway for the module (an asyncua server takes ~3 s to build its
    standard address space); the tests run in file order on the same gateway."""
    tmp_path = tmp_path_factory.mktemp("opcua")
    cfg = OpcUaConfig(endpoint=f"opc.tcp://127.0.0.1:{_port()}", allow_overrides=True)
    srv = EdgeOpcUaServer(SPEC, DESIGN, "farm-a", cfg)
    srv.start()
    ob = Outbox(tmp_path / "ob.db")
    gw = EdgeGateway(
        RampPlant(),
        HoldCtl(),
        ob,
        NullTransport(),
        SimClock(),
        "farm-a",
        DESIGN,
        config=GatewayConfig(hmi_period_s=0.0),
        hmi=srv,
    )
    gw.start()
    yield gw, srv, cfg.endpoint
    srv.stop()
    ob.close()


def _wait(srv: EdgeOpcUaServer, gw: EdgeGateway) -> None:
    """Until the server thread has written the gateway's latest view (it runs beside the
    test and writes only the newest of the views published meanwhile)."""
    t_end = time.monotonic() + 15.0  # normally milliseconds; a loaded machine
    while srv.published_t_s != gw.plant.t and time.monotonic() < t_end:
        time.sleep(0.005)
    assert srv.published_t_s == gw.plant.t, f"view of t={srv.published_t_s} s written, {gw.plant.t} s expected"


async def _read_house(url: str) -> dict:
    async with Client(url, timeout=5) as c:
        idx = await c.get_namespace_index("urn:flocktwin:edge")
        house = await c.nodes.objects.get_child(f"{idx}:House")
        out: dict = {"farm": await (await house.get_child(f"{idx}:FarmId")).read_value()}
        for folder in ("Sensors", "Actuators", "Twin", "Controller"):
            f = await house.get_child(f"{idx}:{folder}")
            for node in await f.get_children():
                name = (await node.read_browse_name()).Name
                cls = await node.read_node_class()
                if cls != ua.NodeClass.Variable:
                    out[f"{folder}/{name}"] = "method"
                    continue
                dv = await node.read_data_value(raise_on_bad_status=False)
                rec = {"value": dv.Value.Value, "status": dv.StatusCode.name, "ts": dv.SourceTimestamp}
                rec["type"] = (await node.read_type_definition()).Identifier
                for prop in ("EngineeringUnits", "EURange"):
                    try:
                        rec[prop] = await (await node.get_child(f"0:{prop}")).read_value()
                    except ua.UaStatusCodeError:
                        pass
                out[f"{folder}/{name}"] = rec
        return out


async def _call(url: str, method: str, *args) -> object:
    async with Client(url, timeout=5) as c:
        idx = await c.get_namespace_index("urn:flocktwin:edge")
        ctl = await c.nodes.objects.get_child([f"{idx}:House", f"{idx}:Controller"])
        return await ctl.call_method(f"{idx}:{method}", *args)


def test_client_browses_units_ranges_and_tracks_the_gateway(served):
    gw, srv, url = served
    for _ in range(6):  # one minute of plant time
        gw.control_step()
    _wait(srv, gw)
    h = asyncio.run(_read_house(url))
    assert h["farm"] == "farm-a"
    for s in SPEC.measurements + SPEC.inputs:
        rec = h[f"{'Sensors' if s in SPEC.measurements else 'Actuators'}/{s.name}"]
        assert rec["type"] == ua.ObjectIds.AnalogItemType, s.name
        eu, rng = rec["EngineeringUnits"], rec["EURange"]
        assert eu.DisplayName.Text == s.unit and eu.NamespaceUri == "http://www.opcfoundation.org/UA/units/un/cefact"
        assert (rng.Low, rng.High) == (s.min, s.max), s.name
    assert h["Sensors/temp_1"]["EngineeringUnits"].UnitId == 0x43454C == unit_id("CEL")  # degree Celsius
    assert h["Sensors/co2_1"]["EngineeringUnits"].UnitId == unit_id("59")  # part per million
    assert h["Actuators/heater"]["EURange"].High == CAP == 436.0  # the blueprint's, not the map's 1000 kW
    # the values are the gateway's: after 1 s of start and 6 steps of 10 s, t = 61 s
    assert gw.plant.t == 61.0  # (the first test on this gateway)
    assert h["Controller/PlantTimeS"]["value"] == 61.0
    assert h["Sensors/temp_1"]["value"] == pytest.approx(20 + 61 / 600, abs=1e-12)
    assert h["Sensors/temp_1"]["status"] == "Good"
    ts = h["Sensors/temp_1"]["ts"].timestamp()
    assert ts == pytest.approx(gw.epoch + 61.0, abs=1e-3)  # the sample's plant time, not the wall's
    v = h["Sensors/static_pressure"]["value"]
    assert v is None or math.isnan(v)  # asyncua's client leaves out the value of a Bad DataValue
    assert h["Sensors/static_pressure"]["status"] == "BadSensorFailure"  # no data, never an old value
    assert h["Actuators/heater"]["value"] == 100.0 and h["Actuators/fan_sidewall"]["value"] == 20.0
    assert h["Controller/ControlSteps"]["value"] == 6 and h["Controller/Name"]["value"] == "HoldCtl"
    assert h["Controller/RequestOverride"] == "method" and h["Controller/RequestHardSync"] == "method"
    assert h["Twin/t_air_c"]["EngineeringUnits"].DisplayName.Text == "°C"
    # no twin in HoldCtl: no value yet
    assert h["Twin/t_air_c"]["status"] == "BadWaitingForInitialData"
    # and it keeps tracking
    for _ in range(30):
        gw.control_step()
    _wait(srv, gw)
    h2 = asyncio.run(_read_house(url))
    assert h2["Controller/PlantTimeS"]["value"] == 361.0
    assert h2["Sensors/temp_1"]["value"] == pytest.approx(20 + 361 / 600, abs=1e-12)
    # the history: the values written, each at its plant time (the server writes only the
    # latest of the views published while it was busy, so at least the two waited for)
    hist = asyncio.run(_history(url, "Sensors", "temp_1"))
    ts = [dv.SourceTimestamp.timestamp() - gw.epoch for dv in hist]
    assert {61.0, 361.0} <= {round(t, 3) for t in ts}
    for t, dv in zip(ts, hist, strict=True):
        assert dv.Value.Value == pytest.approx(20 + t / 600, abs=1e-6)  # the ramp at that plant time


async def _history(url: str, folder: str, name: str) -> list:
    async with Client(url, timeout=5) as c:
        idx = await c.get_namespace_index("urn:flocktwin:edge")
        node = await c.nodes.objects.get_child([f"{idx}:House", f"{idx}:{folder}", f"{idx}:{name}"])
        assert await node.read_attribute(ua.AttributeIds.Historizing)
        return [dv for dv in await node.read_raw_history() if dv.StatusCode.is_good()]


def test_override_requests_take_the_cloud_guard(served):
    gw, srv, url = served
    gw.control_step()
    _wait(srv, gw)
    # above the installed heat: refused by the server, nothing queued
    with pytest.raises(ua.UaStatusCodeError) as err:
        asyncio.run(_call(url, "RequestOverride", "heater", 999.0, 600.0))
    assert err.value.code == ua.StatusCodes.BadOutOfRange
    with pytest.raises(ua.UaStatusCodeError) as err:
        asyncio.run(_call(url, "RequestOverride", "sprinkler", 1.0, 600.0))
    assert err.value.code == ua.StatusCodes.BadInvalidArgument
    assert srv.poll() == [] and srv.requests_rejected == 2
    gw.service()
    assert gw.stats.overrides_accepted == gw.stats.overrides_rejected == 0
    # inside the range: queued, applied by the gateway over the controller's 100 kW
    plan_id = asyncio.run(_call(url, "RequestOverride", "heater", 250.0, 600.0))
    assert plan_id.startswith("opcua-")
    gw.service()
    assert gw.stats.overrides_accepted == 1
    gw.control_step()
    assert gw.plant.u["heater"] == 250.0
    _wait(srv, gw)
    h = asyncio.run(_read_house(url))
    assert h["Actuators/heater"]["value"] == 250.0 and h["Controller/OverrideActive"]["value"] is True
    assert h["Controller/LastOverrideResult"]["value"].startswith(f"queued {plan_id}")


def test_gateway_rechecks_what_the_hmi_brings(served):
    """A plan put in the server's queue past its own check (as a buggy HMI would) is still
    refused by the gateway's guard."""
    gw, srv, _ = served
    gw.control_step()
    srv._inbox.append(SetpointPlan(farm="farm-a", plan_id="x", t_start=0, step_s=60, setpoints={"pad": [150.0]}))
    gw.service()
    assert gw.stats.overrides_rejected == 1 and "equipment range" in gw.stats.reasons[-1]


def test_variables_are_read_only(served):
    gw, srv, url = served
    gw.control_step()
    _wait(srv, gw)

    async def write() -> None:
        async with Client(url, timeout=5) as c:
            idx = await c.get_namespace_index("urn:flocktwin:edge")
            node = await c.nodes.objects.get_child([f"{idx}:House", f"{idx}:Actuators", f"{idx}:heater"])
            await node.write_value(ua.DataValue(ua.Variant(300.0, ua.VariantType.Double)))

    with pytest.raises(ua.UaStatusCodeError) as err:
        asyncio.run(write())
    assert err.value.code in (ua.StatusCodes.BadNotWritable, ua.StatusCodes.BadUserAccessDenied)


def test_taken_port_and_bad_endpoint(served):
    _, _, url = served
    with pytest.raises(OpcUaError, match=r"cannot listen for OPC UA on 127\.0\.0\.1"):
        EdgeOpcUaServer(SPEC, DESIGN, "farm-b", OpcUaConfig(endpoint=url)).start()
    with pytest.raises(ValueError, match=r"opc\.tcp://HOST:PORT"):
        OpcUaConfig(endpoint="http://127.0.0.1:4840")


def test_cli_bad_opcua_endpoint_is_one_line(tmp_path):
    from typer.testing import CliRunner

    from flocktwin.cli import app

    r = CliRunner().invoke(app, ["edge", "--opcua", "opc.tcp://127.0.0.1", "--outbox", str(tmp_path / "o.db")])
    assert r.exit_code == 2, r.output
    assert "--opcua 'opc.tcp://127.0.0.1'" in r.output and "opc.tcp://HOST:PORT" in r.output
    assert len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "o.db").exists()
