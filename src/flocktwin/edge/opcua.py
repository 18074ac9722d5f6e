"""OPC UA at the edge: the gateway's house for a local HMI or SCADA (asyncua).

:class:`EdgeOpcUaServer` is the gateway's ``Hmi`` hook (``edge/gateway.py``). It runs an
asyncua server in a thread of its own with its own event loop, so the control loop never
waits on it: ``publish(view)`` only stores the latest :class:`GatewayView` and wakes the
server, which writes it into the address space; ``poll()`` hands the gateway what operators
asked for.

The address space (namespace ``urn:flocktwin:edge``, browse names in it)::

    Objects/House                     FarmId (String)
        Sensors/<signal>              every measurement of the plant's contract
        Actuators/<input>             the last command sent to each input
        Twin/<state>                  the edge twin's estimate (a twin-based controller)
        Controller/                   Name, IntervalS, ControlSteps, ControlStepsFailed,
                                      ContinuityPct, PlantTimeS, AgeDays, OutboxRecords,
                                      HistoryUp, OverrideActive, OverrideUntilS,
                                      LastOverrideResult;
                                      methods RequestOverride, RequestHardSync

Sensors and actuators are ``AnalogItemType`` variables (Double) with the ``EURange`` of the
interface spec's min/max (for the actuators: the equipment limits the edge clips to) and
``EngineeringUnits`` as ``EUInformation`` in the UNECE Rec. 20 namespace that OPC UA Part 8
names (``UnitId`` from the common code; -1 where this module knows no code). Twin states are
data variables with ``EngineeringUnits`` and no range. Every value carries the plant time of its sample as
its source timestamp (epoch + plant seconds, as the records). A measurement without a valid
sample is NaN with a Bad status (``BadSensorFailure`` no data, ``BadOutOfRange``,
``BadNoCommunication`` link lost or barn clock stopped), never the old value.

Every variable is read-only. Writes exist only as the method ``RequestOverride(Input:
String, Value: Double, DurationS: Double) -> PlanId`` and only when the configuration allows
them (``allow_overrides``; off by default: this server has no security yet). A request is
checked by the same guard as a cloud override (``edge/policy.check_override``: a known
input, a finite value inside the equipment range, a temperature setpoint inside the
welfare band) before it is queued, and again by the gateway when it takes it; a refused one
is answered ``BadOutOfRange`` (``BadInvalidArgument`` for an unknown input or a bad
duration) with the reason in ``LastOverrideResult``. ``RequestHardSync()`` queues a
``HardSyncRequest``: the gateway puts a snapshot into the outbox.

History: every sensor, actuator and twin variable is historized in memory (the last
``history_count`` values written, 3600 by default; ``HistoryRead`` with the source
timestamps, i.e. plant time).

Not here yet (issue 15): security policies and user roles, history on disk, Alarms &
Conditions.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import threading
from collections import deque
from datetime import UTC, datetime
from typing import Any
from urllib.parse import urlsplit

from pydantic import BaseModel, ConfigDict, Field, field_validator

from flocktwin.config.design import HouseDesign
from flocktwin.edge.gateway import GatewayView
from flocktwin.edge.policy import TEMPERATURE_KEY, check_override
from flocktwin.edge.protocol import HardSyncRequest, SetpointPlan
from flocktwin.interface import InterfaceSpec
from flocktwin.twin.layout import STATE_NAMES, STATE_UNITS

log = logging.getLogger(__name__)

NAMESPACE = "urn:flocktwin:edge"
UNECE_URI = "http://www.opcfoundation.org/UA/units/un/cefact"
#: unit -> (UNECE Rec. 20 common code, description); units without a code get UnitId -1
UNECE = {
    "°C": ("CEL", "degree Celsius"),
    "%": ("P1", "percent"),
    "ppm": ("59", "part per million"),
    "Pa": ("PAL", "pascal"),
    "kW": ("KWT", "kilowatt"),
    "kWh": ("KWH", "kilowatt hour"),
    "d": ("DAY", "day"),
    "s": ("SEC", "second"),
    "kg": ("KGM", "kilogram"),
    "-": ("C62", "one"),
}
#: source timestamp of a variable that has had no value yet
NO_TIME = datetime(1970, 1, 1, tzinfo=UTC)
#: the plant's quality of a measurement -> OPC UA status code name
QUALITY_STATUS = {
    "good": "Good",
    "no_data": "BadSensorFailure",
    "out_of_range": "BadOutOfRange",
    "comm": "BadNoCommunication",
    "stale": "BadNoCommunication",
}


class OpcUaError(RuntimeError):
    """The OPC UA server could not start (a taken port, a bad endpoint)."""


class OpcUaConfig(BaseModel):
    """The edge's OPC UA server."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    endpoint: str = Field("opc.tcp://127.0.0.1:4840", description="opc.tcp://HOST:PORT to listen on.")
    allow_overrides: bool = Field(False, description="Offer the RequestOverride method (no security yet).")
    override_max_s: float = Field(4 * 3600.0, gt=0, description="Longest override an operator may ask. [s]")
    start_timeout_s: float = Field(20.0, gt=0, description="Wall time allowed for the server to start. [s]")
    history_count: int = Field(
        3600, ge=0, le=1_000_000, description="Values kept in memory per sensor, actuator and twin state (0: none)."
    )

    @field_validator("endpoint")
    @classmethod
    def _endpoint(cls, v: str) -> str:
        u = urlsplit(v)
        try:
            port = u.port
        except ValueError as exc:
            raise ValueError(f"{v!r} has no valid port: use opc.tcp://HOST:PORT") from exc
        if u.scheme != "opc.tcp" or not u.hostname or port is None:
            raise ValueError(f"{v!r} is not opc.tcp://HOST:PORT (e.g. opc.tcp://127.0.0.1:4840)")
        return v

    @property
    def host_port(self) -> tuple[str, int]:
        u = urlsplit(self.endpoint)
        return str(u.hostname), int(u.port or 0)


def unit_id(code: str) -> int:
    """OPC UA Part 8's UnitId of a UNECE common code: its characters' bytes, big-endian."""
    out = 0
    for ch in code:
        out = (out << 8) | ord(ch)
    return out


def eu_information(unit: str) -> Any:
    """The ``EUInformation`` of a unit (UnitId -1 when it has no UNECE code here)."""
    from asyncua import ua

    code, desc = UNECE.get(unit, ("", unit))
    return ua.EUInformation(
        NamespaceUri=UNECE_URI,
        UnitId=unit_id(code) if code else -1,
        DisplayName=ua.LocalizedText(unit),
        Description=ua.LocalizedText(desc),
    )


class EdgeOpcUaServer:
    """The gateway's house over OPC UA (see the module docstring).

    >>> srv = EdgeOpcUaServer(plant.spec, design, "farm-1", OpcUaConfig(endpoint="opc.tcp://0.0.0.0:4840"))
    >>> srv.start()                 # raises OpcUaError when it cannot listen
    >>> gw = EdgeGateway(..., hmi=srv)
    """

    def __init__(self, spec: InterfaceSpec, design: HouseDesign, farm: str, config: OpcUaConfig | None = None) -> None:
        self.spec, self.design, self.farm = spec, design, farm
        self.config = config or OpcUaConfig()
        self._limits = {s.name: (s.min, s.max) for s in spec.inputs}
        self._lock = threading.Lock()
        self._view: GatewayView | None = None
        self._inbox: deque[object] = deque()
        self._ready = threading.Event()
        self._error: str | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._stopping = False
        self._nodes: dict[str, Any] = {}  # "Sensors/temp_1" -> node id
        self._server: Any = None
        self._seq = itertools.count(1)
        self.published = 0  # views written into the address space (the latest one each time)
        self.published_t_s = math.nan  # plant time of the last view written [s]
        self.requests_accepted = 0
        self.requests_rejected = 0

    # ------------------------------------------------------------------ Hmi
    def publish(self, view: GatewayView) -> None:
        """Keep ``view`` and wake the server (never blocks)."""
        with self._lock:
            self._view = view
        loop, wake = self._loop, self._wake
        if loop is not None and wake is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(wake.set)
            except RuntimeError:  # the loop closed in between
                pass

    def poll(self) -> list[object]:
        """Operators' requests (``SetpointPlan``, ``HardSyncRequest``) since the last call."""
        out: list[object] = []
        while self._inbox:
            out.append(self._inbox.popleft())
        return out

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the server thread; returns once it listens. Raises :class:`OpcUaError`."""
        self._check_port()
        self._thread = threading.Thread(target=self._thread_main, name="opcua", daemon=True)
        self._thread.start()
        if not self._ready.wait(self.config.start_timeout_s):
            self._stopping = True
            raise OpcUaError(
                f"the OPC UA server at {self.config.endpoint} did not start within {self.config.start_timeout_s:g} s"
            )
        if self._error is not None:
            raise OpcUaError(self._error)
        log.info("opcua: serving %s on %s", self.farm, self.config.endpoint)

    def stop(self) -> None:
        """Stop the server (its clients see the session end) and join the thread."""
        self._stopping = True
        loop, wake = self._loop, self._wake
        if loop is not None and wake is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(wake.set)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(10.0)

    def _check_port(self) -> None:
        """A taken port fails at once, before the ~3 s of building the address space."""
        import socket

        host, port = self.config.host_port
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except OSError as exc:
            raise OpcUaError(f"cannot listen for OPC UA on {host}:{port}: {exc}") from exc
        fam, _, _, _, addr = infos[0]
        with socket.socket(fam, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(addr)
            except OSError as exc:
                raise OpcUaError(
                    f"cannot listen for OPC UA on {host}:{port}: {exc.strerror or exc};"
                    " choose another with --opcua opc.tcp://HOST:PORT"
                ) from exc

    @property
    def endpoint(self) -> str:
        return self.config.endpoint

    # ------------------------------------------------------------------ the server thread
    def _thread_main(self) -> None:
        try:
            asyncio.run(self._main())
        except Exception as exc:  # anything at start-up is reported by start(), not raised here
            if not self._ready.is_set():
                self._error = f"the OPC UA server at {self.config.endpoint} failed: {type(exc).__name__}: {exc}"
                self._ready.set()
            else:
                log.exception("opcua: the server stopped on an error")

    async def _main(self) -> None:
        from asyncua import Server, ua

        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        server = Server()
        await server.init()
        server.set_endpoint(self.config.endpoint)
        server.set_server_name(f"flocktwin edge {self.farm}")
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        await server.set_application_uri(f"urn:flocktwin:edge:{self.farm}")
        idx = await server.register_namespace(NAMESPACE)
        host, port = self.config.host_port
        try:
            with _quiet_asyncua():
                await self._build(server, idx)
                await server.start()
        except OSError as exc:
            self._error = (
                f"cannot listen for OPC UA on {host}:{port}: {exc.strerror or exc};"
                " choose another with --opcua opc.tcp://HOST:PORT"
            )
            self._ready.set()
            return
        if self.config.history_count:
            hist = [server.get_node(nid) for path, nid in self._nodes.items() if not path.startswith("Controller.")]
            await server.historize_node_data_change(hist, period=None, count=self.config.history_count)
        self._server = server
        self._ready.set()
        try:
            while not self._stopping:
                await self._wake.wait()
                self._wake.clear()
                if self._stopping:
                    break
                with self._lock:
                    view = self._view
                if view is not None:
                    await self._write_view(view)
        finally:
            await server.stop()

    async def _build(self, server: Any, idx: int) -> None:
        from asyncua import ua
        from asyncua.common.instantiate_util import instantiate

        objects = server.nodes.objects
        house = await objects.add_object(ua.NodeId("House", idx), ua.QualifiedName("House", idx))
        await house.add_property(ua.NodeId("House.FarmId", idx), ua.QualifiedName("FarmId", idx), self.farm)
        analog = server.get_node(ua.NodeId(ua.ObjectIds.AnalogItemType))

        async def folder(name: str) -> Any:
            return await house.add_folder(ua.NodeId(f"House.{name}", idx), ua.QualifiedName(name, idx))

        async def analog_var(parent: Any, path: str, name: str, unit: str, rng: tuple[float, float] | None) -> None:
            nid = ua.NodeId(f"House.{path}", idx)
            qn = ua.QualifiedName(name, idx)
            if rng is None:  # no range: a plain data variable with its units
                node = await parent.add_variable(nid, qn, math.nan, ua.VariantType.Double)
            else:  # AnalogItemType with its mandatory EURange only (no empty optional ranges)
                node = (await instantiate(parent, analog, nodeid=nid, bname=qn, idx=idx, instantiate_optional=False))[0]
                dt = ua.DataValue(ua.Variant(ua.NodeId(ua.ObjectIds.Double)))
                await node.write_attribute(ua.AttributeIds.DataType, dt)
                er = await node.get_child(ua.QualifiedName("EURange", 0))
                await er.write_value(ua.Variant(ua.Range(Low=float(rng[0]), High=float(rng[1]))))
            await node.add_property(
                ua.NodeId(f"House.{path}.EngineeringUnits", idx),
                ua.QualifiedName("EngineeringUnits", 0),
                eu_information(unit),
                datatype=ua.NodeId(ua.ObjectIds.EUInformation),
            )
            none_yet = ua.StatusCode(ua.StatusCodes.BadWaitingForInitialData)
            # a source timestamp even before the first sample (the history orders by it)
            dv = ua.DataValue(ua.Variant(math.nan, ua.VariantType.Double), StatusCode=none_yet, SourceTimestamp=NO_TIME)
            await node.write_value(dv)
            self._nodes[path] = nid

        sensors = await folder("Sensors")
        for s in self.spec.measurements:
            await analog_var(sensors, f"Sensors.{s.name}", s.name, s.unit, (s.min, s.max))
        actuators = await folder("Actuators")
        for s in self.spec.inputs:
            await analog_var(actuators, f"Actuators.{s.name}", s.name, s.unit, (s.min, s.max))
        twin = await folder("Twin")
        for name, unit in zip(STATE_NAMES, STATE_UNITS, strict=True):
            await analog_var(twin, f"Twin.{name}", name, unit, None)
        ctl = await folder("Controller")
        scalars: list[tuple[str, Any, Any]] = [
            ("Name", "", ua.VariantType.String),
            ("IntervalS", 0.0, ua.VariantType.Double),
            ("ControlSteps", 0, ua.VariantType.Int64),
            ("ControlStepsFailed", 0, ua.VariantType.Int64),
            ("ContinuityPct", math.nan, ua.VariantType.Double),
            ("PlantTimeS", 0.0, ua.VariantType.Double),
            ("AgeDays", 0.0, ua.VariantType.Double),
            ("OutboxRecords", 0, ua.VariantType.Int64),
            ("HistoryUp", False, ua.VariantType.Boolean),
            ("OverrideActive", False, ua.VariantType.Boolean),
            ("OverrideUntilS", math.nan, ua.VariantType.Double),
            ("LastOverrideResult", "", ua.VariantType.String),
        ]
        for name, val, vt in scalars:
            nid = ua.NodeId(f"House.Controller.{name}", idx)
            await ctl.add_variable(nid, ua.QualifiedName(name, idx), val, vt)
            self._nodes[f"Controller.{name}"] = nid
        if self.config.allow_overrides:
            await ctl.add_method(
                ua.NodeId("House.Controller.RequestOverride", idx),
                ua.QualifiedName("RequestOverride", idx),
                self._request_override,
                [
                    _arg("Input", ua.ObjectIds.String),
                    _arg("Value", ua.ObjectIds.Double),
                    _arg("DurationS", ua.ObjectIds.Double),
                ],
                [_arg("PlanId", ua.ObjectIds.String)],
            )
        await ctl.add_method(
            ua.NodeId("House.Controller.RequestHardSync", idx),
            ua.QualifiedName("RequestHardSync", idx),
            self._request_hard_sync,
            [],
            [_arg("RequestId", ua.ObjectIds.String)],
        )

    async def _write_view(self, v: GatewayView) -> None:
        from asyncua import ua

        ts = datetime.fromtimestamp(v.time, UTC)
        srv = self._server

        async def put(path: str, value: Any, vt: Any, status: str = "Good", stamp: bool = True) -> None:
            dv = ua.DataValue(
                ua.Variant(value, vt),
                StatusCode=ua.StatusCode(getattr(ua.StatusCodes, status)),
                SourceTimestamp=ts if stamp else None,
            )
            await srv.write_attribute_value(self._nodes[path], dv)

        dbl = ua.VariantType.Double
        for s in self.spec.measurements:
            val = float(v.values.get(s.name, math.nan))
            status = "Good"
            if not math.isfinite(val):  # no valid sample: why, from the plant's quality
                status = QUALITY_STATUS.get(v.quality.get(s.name, ""), "BadNoData")
                status = "BadNoData" if status == "Good" else status
            await put(f"Sensors.{s.name}", val, dbl, status)
        for s in self.spec.inputs:
            if s.name in v.commands:
                await put(f"Actuators.{s.name}", float(v.commands[s.name]), dbl)
        for name in STATE_NAMES:
            if name in v.twin:
                await put(f"Twin.{name}", float(v.twin[name]), dbl)
        i64, st = ua.VariantType.Int64, ua.VariantType.String
        await put("Controller.Name", v.controller, st)
        await put("Controller.IntervalS", v.interval_s, dbl)
        await put("Controller.ControlSteps", v.control_steps, i64)
        await put("Controller.ControlStepsFailed", v.control_steps_failed, i64)
        await put("Controller.ContinuityPct", v.continuity_pct, dbl)
        await put("Controller.PlantTimeS", v.t_s, dbl)
        await put("Controller.AgeDays", v.age_days, dbl)
        await put("Controller.OutboxRecords", v.outbox_records, i64)
        await put("Controller.HistoryUp", v.history_up, ua.VariantType.Boolean)
        await put("Controller.OverrideActive", bool(v.override), ua.VariantType.Boolean)
        await put("Controller.OverrideUntilS", v.override_until_s, dbl)
        self.published += 1
        self.published_t_s = v.t_s

    # ------------------------------------------------------------------ methods
    async def _request_override(self, parent: Any, *args: Any) -> Any:
        """RequestOverride(Input, Value, DurationS): the cloud's guard, then queued."""
        from asyncua import ua

        vals = [a.Value if isinstance(a, ua.Variant) else a for a in args]
        if len(vals) != 3:
            return await self._refuse("BadArgumentsMissing", f"3 arguments expected, got {len(vals)}")
        name, value, duration = vals
        if not isinstance(name, str) or (name not in self._limits and name != TEMPERATURE_KEY):
            known = ", ".join([*self._limits, TEMPERATURE_KEY])
            return await self._refuse("BadInvalidArgument", f"unknown input {name!r}; inputs are {known}")
        try:
            value, duration = float(value), float(duration)
        except (TypeError, ValueError):
            return await self._refuse("BadInvalidArgument", "Value and DurationS must be numbers")
        if not (math.isfinite(duration) and 0 < duration <= self.config.override_max_s):
            return await self._refuse(
                "BadInvalidArgument", f"DurationS {duration:g} s must lie in (0, {self.config.override_max_s:g}] s"
            )
        with self._lock:
            view = self._view
        age_d, t = (view.age_days, view.time) if view is not None else (0.0, 0.0)
        plan = SetpointPlan(
            farm=self.farm,
            plan_id=f"opcua-{next(self._seq)}",
            t_start=t,
            step_s=duration,
            setpoints={name: [value]},
            override=name != TEMPERATURE_KEY,
        )
        dec = check_override(plan, self.spec, self.design.welfare, age_d, self.farm)
        if not dec.accepted:
            return await self._refuse("BadOutOfRange", dec.reason)
        self._inbox.append(plan)
        self.requests_accepted += 1
        await self._result(f"queued {plan.plan_id}: {name} = {value:g} for {duration:g} s")
        return [ua.Variant(plan.plan_id, ua.VariantType.String)]

    async def _request_hard_sync(self, parent: Any, *args: Any) -> Any:
        from asyncua import ua

        req = HardSyncRequest(farm=self.farm, request_id=f"opcua-{next(self._seq)}")
        self._inbox.append(req)
        return [ua.Variant(req.request_id, ua.VariantType.String)]

    async def _refuse(self, status: str, reason: str) -> Any:
        from asyncua import ua

        self.requests_rejected += 1
        log.warning("opcua: refused override request: %s", reason)
        await self._result(f"refused: {reason}")
        return ua.StatusCode(getattr(ua.StatusCodes, status))

    async def _result(self, text: str) -> None:
        from asyncua import ua

        await self._server.write_attribute_value(
            self._nodes["Controller.LastOverrideResult"], ua.DataValue(ua.Variant(text, ua.VariantType.String))
        )


@contextlib.contextmanager
def _quiet_asyncua() -> Any:
    """asyncua warns once per instantiated AnalogItemType about attributes its type node
    lacks (AccessLevel, Historizing: the instance gets defaults), and that NoSecurity has
    no signing policy; while building, only its errors are logged."""
    loggers = [logging.getLogger(n) for n in ("asyncua.common.copy_node_util", "asyncua.server.server")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, lv in zip(loggers, levels, strict=True):
            lg.setLevel(lv)


def _arg(name: str, datatype: int) -> Any:
    from asyncua import ua

    a = ua.Argument()
    a.Name = name
    a.DataType = ua.NodeId(datatype)
    a.ValueRank = -1
    return a
