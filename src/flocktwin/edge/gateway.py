"""The edge gateway (``flocktwin edge``): local control, live data and store-and-forward.

``EdgeGateway`` is given everything it works with: a plant behind the benchmark contract
(the in-process testbed house, or a field-protocol client), a controller, the durable
outbox, a transport to the cloud (MQTT, or the simulated link in memory) and a clock
(the machine's, or a simulated one). It depends on nothing else, so the message handling
and the flush policy run in unit tests on a fake transport and a ``SimClock``.

Per control interval the local controller acts; it never waits for the cloud, and a
controller that fails holds its last command (a missed step, counted). Per live interval
(60 s) the interval means of every signal go out as Sparkplug B NDATA by exception
(``edge/live.py``), after an NBIRTH with current values on every live session and on a
Rebirth NCMD. Per hour the 1-Hz stream becomes edge records in the outbox; the history
leaves behind the live data at a capped rate, only what the offloading policy sends now
(welfare records always; the rest within the daily budget or off-peak), and an
unacknowledged record is re-sent with exponential back-off (``edge/retry.py``).

Cloud messages are handled between control steps, in the gateway's thread:

- a ``SetpointPlan`` is checked against the equipment and welfare limits; a refused one
  goes back as an ``OVERRIDE_REJECTED`` event with the reason, an accepted override holds
  its input values (clamped again) for its duration, an accepted temperature plan becomes
  the MPC's reference;
- a ``HardSyncRequest`` is answered with a full snapshot of the edge twin (or of the
  latest measurements when the controller has no twin);
- a ``ParameterUpdate`` offering a residual version goes to ``edge/model_update.py``,
  which activates it only if it beats the active model on the last hours' data (events
  ``RESIDUAL_*``); named physics parameters are acknowledged and not applied.

The controller runs on the plant clock's grid: step k advances the plant to
``t0 + (k+1) * interval``, not "interval after the last ``t``" (a field plant ends an
``advance`` at its first sample at or past the target, so chained intervals would stretch).
An in-process plant is paced by the gateway on its clock (``speed``); a field plant
(``plant_paced``: the Modbus client of a barn that keeps its own time) paces itself, and a
slot its clock has passed before the step could run counts as missed, and so does a step
whose command the plant could not deliver (``delivered`` false: the barn did not answer
the write). A plant that reports
health events (``drain_events()``: a lost link, a sensor fault, a barn alarm) has them put
into the outbox as ``FIELD_*`` events, at most ``field_events_per_hour`` of them an hour
(the rest are counted in one ``FIELD_EVENTS_SUPPRESSED`` event at the hour's close).

A local HMI server (``hmi``: the OPC UA server of ``edge/opcua.py``) is given a
:class:`GatewayView` after each step and may bring the same messages as the cloud
(override plans, hard-sync requests), handled by the same guarded code.

Control continuity is measured, not assumed: every scheduled step is logged with whether
it ran within its slot on the clock, so a gateway that stalls on its link shows it.
Stopping or killing the process loses nothing that was committed to the outbox.
"""

from __future__ import annotations

import logging
import math
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from flocktwin.config.design import HouseDesign
from flocktwin.control.base import controller_context
from flocktwin.control.plan import Plan
from flocktwin.edge.live import LiveReporter
from flocktwin.edge.model_update import ModelUpdater
from flocktwin.edge.outbox import Outbox
from flocktwin.edge.policy import (
    TEMPERATURE_KEY,
    LinkState,
    Offload,
    check_override,
    offload_decision,
    rejection_event,
)
from flocktwin.edge.protocol import (
    Ack,
    Event,
    HardSyncRequest,
    Kind,
    ParameterUpdate,
    SetpointPlan,
    Snapshot,
    encode,
)
from flocktwin.edge.records import accuracy, hour_records
from flocktwin.edge.retry import RetrySchedule
from flocktwin.edge.sparkplug import BdSeqStore, SparkplugError, SparkplugNode
from flocktwin.edge.transport import LiveHooks, LiveSessionUp, NodeCommand, Transport
from flocktwin.interface import Clock, Measurements, Plant, WeatherService, validate_inputs
from flocktwin.twin.layout import STATE_NAMES

log = logging.getLogger(__name__)

NOT_SENT = ("lights", "age_days")  # measurements that are not telemetry


class GatewayConfig(BaseModel):
    """The gateway's link policy and timing. Wall seconds are the clock's."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    group: str = Field("flocktwin", description="Sparkplug group id.")
    history_per_s: float = Field(200.0, gt=0, description="History records per wall second at most. [1/s]")
    daily_budget_bytes: float = Field(18e6, ge=0, description="History bytes per simulated day. [B]")
    off_peak_hours: tuple[int, int] = Field((0, 6), description="Off-peak window, hours of the day. [h]")
    bandwidth_bps: float = Field(1e6, gt=0, description="Link bandwidth assumed by the policy. [bit/s]")
    loss: float = Field(0.1, ge=0, lt=1, description="Link loss assumed by the policy. [-]")
    live_interval_s: float = Field(60.0, gt=0, description="Averaging interval of the live data. [s]")
    retry_initial_s: float = Field(10.0, gt=0, description="Wall wait before a first re-send. [s]")
    retry_max_s: float = Field(300.0, gt=0, description="Longest wall wait between re-sends. [s]")
    service_s: float = Field(0.05, gt=0, description="Wall time between link services while waiting. [s]")
    drain_s: float = Field(10.0, ge=0, description="Wall time to empty the outbox after the run. [s]")
    field_events_per_hour: int = Field(120, ge=0, description="Plant health events put into the outbox per hour.")
    hmi_period_s: float = Field(0.5, ge=0, description="Wall time between two views given to the HMI. [s]")


@dataclass
class GatewayStats:
    hours: float = 0.0  # simulated hours closed into records [h]
    records: int = 0
    control_steps: int = 0  # steps whose controller returned a valid command
    control_steps_failed: int = 0  # the controller raised or returned an invalid command
    flushed: int = 0  # history publishes, first sends and re-sends
    resends: int = 0
    live_published: int = 0  # NDATA
    births: int = 0
    rebirths: int = 0  # births asked for by an NCMD
    overrides_accepted: int = 0
    overrides_rejected: int = 0
    snapshots: int = 0
    field_events: int = 0  # plant health events put into the outbox
    field_events_suppressed: int = 0  # over the hourly cap: counted, not sent one by one
    steps_missed: int = 0  # slots a self-paced plant's clock passed before the step could run
    commands_undelivered: int = 0  # steps whose command the field plant could not write
    reasons: list[str] = field(default_factory=list)


#: plant health event kinds (``flocktwin.field.modbus.HealthEvent.kind``) and their
#: outbox priority: the link and the barn's own alarms always go at once (0-1)
FIELD_PRIORITY = {
    "comm_lost": 1,
    "comm_restored": 1,
    "barn_mode": 1,
    "alarm": 1,
    "alarm_cleared": 2,
    "sensor_fault": 2,
    "sensor_restored": 3,
    "stale": 2,
    "modbus_exception": 3,
    "clock_behind": 3,
}


@dataclass(frozen=True)
class GatewayView:
    """What a local HMI sees of the gateway after a step (plain values, safe to hand to
    another thread)."""

    farm: str
    t_s: float  # plant time [s]
    time: float  # the same instant, seconds since the epoch [s]
    age_days: float  # flock age [d]
    values: dict[str, float]  # latest measurement of each signal (NaN: none) [signal units]
    quality: dict[str, str]  # good, no_data, out_of_range, comm, stale (from the plant), or missing
    commands: dict[str, float]  # last command of each input, after an override [input units]
    twin: dict[str, float]  # the edge twin's state; empty without a twin [state units]
    controller: str
    interval_s: float  # control interval [s]
    control_steps: int
    control_steps_failed: int
    continuity_pct: float  # [%]
    override: dict[str, float]  # the active override's values; empty when none
    override_until_s: float  # plant time its hold ends; NaN when none [s]
    outbox_records: int
    history_up: bool  # the cloud link takes history now
    field_events: int


class Hmi(Protocol):
    """A local operator interface beside the cloud link (the OPC UA server)."""

    def publish(self, view: GatewayView) -> None:
        """The gateway's state after a step; must not block."""
        ...

    def poll(self) -> list[object]:
        """Messages from operators (``SetpointPlan``, ``HardSyncRequest``) since the last call."""
        ...


class StepLog:
    """Every scheduled control step: its start on the clock (``now()``) and whether it
    ran within its slot with a valid command."""

    def __init__(self) -> None:
        self.t = array("d")
        self.ok = array("b")

    def add(self, t: float, ok: bool) -> None:
        self.t.append(t)
        self.ok.append(1 if ok else 0)

    def continuity(self, start: float = -math.inf, end: float = math.inf) -> dict[str, float]:
        """Steps executed in their slot ÷ steps scheduled, for slots starting in
        [start, end). [%]"""
        t = np.frombuffer(self.t, dtype=float) if len(self.t) else np.zeros(0)
        ok = np.frombuffer(self.ok, dtype=np.int8) if len(self.ok) else np.zeros(0, np.int8)
        m = (t >= start) & (t < end)
        n = int(m.sum())
        done = int(ok[m].sum())
        return {"scheduled": n, "executed": done, "pct": 100.0 * done / n if n else math.nan}


@dataclass
class _Override:
    plan: SetpointPlan
    t0: float
    t_end: float

    def values_at(self, t_s: float) -> dict[str, float]:
        k = int(max(t_s - self.t0, 0.0) // self.plan.step_s)
        out = {}
        for key, vals in self.plan.setpoints.items():
            if key != TEMPERATURE_KEY and vals:
                out[key] = float(vals[min(k, len(vals) - 1)])
        return out


def _edge_prediction(ctl: object, spec: object, x_prev: np.ndarray, values: np.ndarray) -> dict[str, float]:
    """The edge twin's 1-h-ahead prediction from last hour's snapshot with the hour's 1-min
    inputs (what the cloud, with only hourly means, tries to reproduce). [state units]"""
    from flocktwin.twin.model import simulate

    names = [s.name for s in spec.measurements]  # type: ignore[attr-defined]
    n = values.shape[0] // 60 * 60
    U, W, _ = ctl.obs.arrays(names, values[:n], np.zeros(n))  # type: ignore[attr-defined]
    Um = U.reshape(-1, 60, U.shape[1]).mean(axis=1)
    Wm = W.reshape(-1, 60, W.shape[1]).mean(axis=1)
    x = simulate(x_prev, np.ascontiguousarray(Um), np.ascontiguousarray(Wm), ctl.p, 60.0)[-1]  # type: ignore[attr-defined]
    return {f"pred_{STATE_NAMES[i]}": float(x[i]) for i in range(5)}


class EdgeGateway:
    """The gateway of one farm (see the module docstring).

    plant: the house behind the contract; controller: not yet reset (the gateway resets
    it with the plant's contract, ``design`` and ``weather``); outbox: the durable outbox,
    owned by the caller; transport: started by ``start`` and closed by ``close``; clock:
    every time the gateway reads or waits on; design: the house's blueprint.
    ``on_samples`` sees every block of samples (studies); ``bdseq`` defaults to a file
    beside the outbox. ``plant_paced``: the plant keeps its own time (a barn over Modbus),
    so the gateway waits on it rather than on ``clock``; ``hmi``: a local operator server.
    """

    def __init__(
        self,
        plant: Plant,
        controller: object,
        outbox: Outbox,
        transport: Transport,
        clock: Clock,
        farm: str,
        design: HouseDesign,
        config: GatewayConfig | None = None,
        weather: WeatherService | None = None,
        on_samples: Callable[[Measurements], None] | None = None,
        bdseq: BdSeqStore | None = None,
        plant_paced: bool = False,
        hmi: Hmi | None = None,
    ) -> None:
        self.plant, self.ctl, self.outbox, self.transport, self.clock = plant, controller, outbox, transport, clock
        self.farm, self.design, self.weather = farm, design, weather
        self.cfg = config or GatewayConfig()
        self.on_samples = on_samples
        self.plant_paced, self.hmi = plant_paced, hmi
        self.interval = float(getattr(controller, "control_interval_s", 60.0))
        self.names = [s.name for s in plant.spec.measurements if s.name not in NOT_SENT]
        self._idx = np.array([i for i, s in enumerate(plant.spec.measurements) if s.name not in NOT_SENT])
        self._limits = {s.name: (s.min, s.max) for s in plant.spec.inputs}
        self.node = SparkplugNode(self.cfg.group, farm, bdseq or BdSeqStore.beside(outbox.path))
        self.live = LiveReporter(self.names, {n: 0.5 * accuracy(n) for n in self.names}, self.cfg.live_interval_s)
        self.retry = RetrySchedule(self.cfg.retry_initial_s, self.cfg.retry_max_s)
        self.stats = GatewayStats()
        self.steps = StepLog()
        self.started = False
        self._y: Measurements | None = None
        self._rows: list[np.ndarray] = []
        self._full: list[np.ndarray] = []
        self._ts: list[np.ndarray] = []
        self._rec_state: dict = {}
        self._twin_prev: np.ndarray | None = None
        self._override: _Override | None = None
        self._born = 0  # the live session our last birth went to
        self._dirty = True  # records may be pending that were never sent
        self._hour_bytes = 0.0
        self._day = 0
        self._sent_at_day_start = 0
        self._failures_logged = 0
        self.epoch = 0.0  # record times are epoch + plant seconds; set by start() [s]
        self._hour_t0 = 0.0
        self._wall0 = self._last_flush = 0.0
        self._tokens = 0.0  # history publishes the bucket allows now
        self._cmd: dict[str, float] = {}  # last command of each input
        self._field_hour = 0  # field events put into the outbox this hour
        self._field_suppressed: dict[str, int] = {}
        self._maint_sent = 0  # controller maintenance events already in the outbox
        self._hmi_next = -math.inf
        all_names = [s.name for s in plant.spec.measurements]
        self.models = ModelUpdater(controller, all_names, weather, self._event, lambda: self.epoch + self.plant.t)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Reset the controller, take the first samples (a birth certificate must carry
        current values), then let the transport connect."""
        reset = getattr(self.ctl, "reset", None)
        if reset is not None:
            reset(controller_context(self.plant.spec, self.design, self.weather))
        self.epoch = self.clock.now() - self.plant.t  # record times: epoch + plant seconds [s]
        self._take(self.plant.advance({}, 1.0))
        self._hour_t0 = self.plant.t
        self.transport.start(LiveHooks(will=self.node.connect, ncmd_topic=self.node.ncmd_topic))
        self._wall0 = self.clock.monotonic()
        self._last_flush = self._wall0
        self.started = True

    def run(self, hours: float, speed: float) -> GatewayStats:
        """Run ``hours`` simulated hours at ``speed`` x the clock, then drain the outbox
        for up to ``drain_s``. A last partial hour is closed into records too. [h]"""
        if speed <= 0:
            raise ValueError(f"speed must be positive, got {speed}")
        n = math.floor(hours * 3600.0 / self.interval + 1e-9)
        if n < 1:
            raise ValueError(
                f"{hours:g} h is shorter than one control interval ({self.interval:g} s of this controller)"
            )
        if not self.started:
            self.start()
        slot = self.interval / speed
        base = self.clock.monotonic()
        t0 = self.plant.t
        t_end = t0 + n * self.interval
        k = 0  # the slot [t0 + k interval, t0 + (k+1) interval) of plant time due next
        while k < n and self.plant.t < t_end - 1e-6:
            if self.plant_paced:
                self.service()
                # slots the plant's own clock passed while the last step ran were missed
                passed = min(math.floor((self.plant.t - t0) / self.interval + 1e-9), n - 1)
                while k < passed:
                    self.steps.add(self.clock.now(), False)
                    self.stats.steps_missed += 1
                    k += 1
            else:
                self._wait_until(base + k * slot)
            t_start, now = self.clock.monotonic(), self.clock.now()
            ok = self.control_step(min(t0 + (k + 1) * self.interval, t_end) - self.plant.t)
            in_slot = self.plant_paced or t_start < base + (k + 1) * slot
            # a field plant says whether the barn took the command (a dead link: it did not)
            delivered = bool(getattr(self.plant, "delivered", True))
            self.stats.commands_undelivered += int(not delivered)
            self.steps.add(now, ok and in_slot and delivered)
            k += 1
        while k < n:  # a self-paced plant's clock ran past the end: the slots left were missed
            self.steps.add(self.clock.now(), False)
            self.stats.steps_missed += 1
            k += 1
        if not self.plant_paced:
            self._wait_until(base + n * slot)
        if self._ts:
            self.close_hour()
        if self.hmi is not None:
            self.hmi.publish(self.view())
        self.drain(self.cfg.drain_s)
        return self.stats

    def drain(self, max_s: float) -> None:
        """Service the link until the outbox is empty or ``max_s`` wall seconds passed. [s]"""
        t0 = self.clock.monotonic()
        down_since: float | None = None
        while True:
            self.service()
            now = self.clock.monotonic()
            if not self.outbox.count() or now >= t0 + max_s:
                return
            # no broker, or one that refuses us: waiting longer changes nothing
            if self.transport.history_up() or self.transport.problem() is None:
                down_since = None
            elif down_since is None:
                down_since = now
            elif now - down_since >= 2.0:
                return
            self.clock.sleep(self.cfg.service_s)

    def close(self) -> None:
        """NDEATH first (if this node was born), then disconnect. The outbox stays open."""
        death = self.node.death(self._now_ms()) if self._born else None
        self.transport.close(death)

    def pending_reason(self) -> str | None:
        """Why records are still in the outbox, or None when it is empty."""
        left = self.outbox.count()
        if not left:
            return None
        why = self.transport.problem()
        if why is None:
            ever = getattr(self.transport, "ever_connected", lambda: True)()
            why = (
                "no cloud acknowledged them in time (is `flocktwin cloud` running on this broker?)"
                if ever
                else "the broker was never reached"
            )
        return f"{left} records stay in the outbox {self.outbox.path}: {why}; they are sent on the next start"

    # ------------------------------------------------------------------ the loop
    def _wait_until(self, target: float) -> None:
        """Service the link until the clock reaches ``target`` (monotonic). [s]"""
        while True:
            self.service()
            now = self.clock.monotonic()
            if now >= target:
                return
            self.clock.sleep(min(self.cfg.service_s, target - now))

    def service(self) -> None:
        """Everything the link and the HMI brought, then the history flush."""
        for msg in self.transport.poll():
            self.on_message(msg)
        if self.hmi is not None:
            for msg in self.hmi.poll():
                self.on_message(msg)
        self.flush()

    def control_step(self, dt: float | None = None) -> bool:
        """One control interval: the controller's command (names it leaves out, and every
        name when it fails, keep their last command), a cloud override on top, the plant
        advanced by ``dt`` (default: the controller's interval); the samples go to the
        hour's records and the live data, the plant's health events to the outbox. Returns
        whether the controller gave a valid command. [s]"""
        assert self._y is not None, "start() first"
        if dt is None or abs(dt - self.interval) < 1e-6:
            dt = self.interval
        dt = max(dt, 1e-3)
        t = self.plant.t
        try:
            u = dict(self.ctl.step(t, self._y.latest()))  # type: ignore[attr-defined]
            validate_inputs(self.plant.spec, u)
            ok = True
        except Exception as exc:  # a failing controller must not stop the barn: hold the command
            u, ok = {}, False
            self.stats.control_steps_failed += 1
            if self._failures_logged < 10:
                self._failures_logged += 1
                log.error(
                    "edge %s: controller failed at t=%.0f s (%s: %s); command held",
                    self.farm,
                    t,
                    type(exc).__name__,
                    exc,
                )
        u.update(self._override_values(t))
        self._cmd.update(u)
        self._take(self.plant.advance(u, dt))
        self._field_events()
        self.stats.control_steps += int(ok)
        self._publish_live()
        if self.plant.t - self._hour_t0 >= 3600.0 - 1e-6:
            self.close_hour()
        if self.hmi is not None and self.clock.monotonic() >= self._hmi_next:
            self._hmi_next = self.clock.monotonic() + self.cfg.hmi_period_s
            self.hmi.publish(self.view())
        return ok

    def _override_values(self, t: float) -> dict[str, float]:
        o = self._override
        if o is None:
            return {}
        if t >= o.t_end:
            self._override = None
            return {}
        out = {}
        for k, v in o.values_at(t).items():
            lo, hi = self._limits[k]
            out[k] = min(max(v, lo), hi)  # checked already; clamped again regardless
        return out

    def _take(self, y: Measurements) -> None:
        self._y = y
        observe = getattr(self.ctl, "observe", None)
        if observe is not None:
            observe(y)
        if self.on_samples is not None:
            self.on_samples(y)
        v = y.values[:, self._idx]
        self._rows.append(v)
        self._full.append(y.values)
        self._ts.append(y.t)
        self.live.add(y.t, v)

    def _field_events(self) -> None:
        """The plant's health events since the last step become ``FIELD_*`` events."""
        drain = getattr(self.plant, "drain_events", None)
        if drain is None:
            return
        for ev in drain():
            kind = str(ev.kind)
            if self._field_hour >= self.cfg.field_events_per_hour:
                self._field_suppressed[kind] = self._field_suppressed.get(kind, 0) + 1
                self.stats.field_events_suppressed += 1
                continue
            self._field_hour += 1
            self.stats.field_events += 1
            te = self.epoch + float(ev.t_s)
            prio = FIELD_PRIORITY.get(kind, 3)
            detail = {"kind": kind, "name": str(ev.name), "detail": str(ev.detail), "t_plant_s": float(ev.t_s)}
            code = f"FIELD_{kind.upper()}"[:64]
            self._put(
                "events",
                prio,
                Kind.EVENT,
                lambda s, c=code, p=prio, d=detail, te=te: Event(
                    farm=self.farm, stream="events", seq=s, t=te, priority=p, code=c, detail=d
                ),
            )
            log.info("edge %s: field %s %s %s", self.farm, kind, ev.name, ev.detail)

    def view(self) -> GatewayView:
        """The gateway's state now (see :class:`GatewayView`)."""
        latest = self._y.latest() if self._y is not None and self._y.values.shape[0] else {}
        quality_fn = getattr(self.plant, "quality", None)
        quality = dict(quality_fn()) if quality_fn is not None else {}
        for k, v in latest.items():
            quality.setdefault(k, "good" if math.isfinite(v) else "no_data")
        commands = getattr(self.plant, "commands", None)
        cmds = dict(commands) if isinstance(commands, dict) else dict(self._cmd)
        twin: dict[str, float] = {}
        snap = getattr(self.ctl, "twin_snapshot", None)
        if snap is not None and getattr(self.ctl, "ekf", None) is not None:
            twin = {n: float(x) for n, x in zip(STATE_NAMES, snap(), strict=False)}
        o = self._override
        t = self.plant.t
        return GatewayView(
            farm=self.farm,
            t_s=t,
            time=self.epoch + t,
            age_days=t / 86400.0,
            values=latest,
            quality=quality,
            commands=cmds,
            twin=twin,
            controller=type(self.ctl).__name__,
            interval_s=self.interval,
            control_steps=self.stats.control_steps,
            control_steps_failed=self.stats.control_steps_failed,
            continuity_pct=float(self.steps.continuity()["pct"]) if len(self.steps.t) else math.nan,
            override=o.values_at(t) if o is not None and t < o.t_end else {},
            override_until_s=o.t_end if o is not None and t < o.t_end else math.nan,
            outbox_records=self.outbox.count(),
            history_up=bool(self.transport.history_up()),
            field_events=self.stats.field_events,
        )

    # ------------------------------------------------------------------ records
    def _put(self, stream: str, priority: int, kind: Kind, build: Callable[[int], object]) -> None:
        self.outbox.put(stream, priority, int(kind), self.clock.now(), lambda s: encode(build(s)))  # type: ignore[arg-type]
        self.stats.records += 1
        self._dirty = True

    def close_hour(self) -> None:
        """The samples since the last close become records: statistics, histories, welfare
        events, a snapshot and, for a twin-based controller over a full hour, the twin's."""
        t = np.concatenate(self._ts)
        v, full = np.vstack(self._rows), np.vstack(self._full)
        self._rows, self._full, self._ts = [], [], []
        span = self.plant.t - self._hour_t0
        put_before = self.outbox.bytes_put
        for stream, prio, kind, build in hour_records(self.farm, self.names, t, v, self.epoch, self._rec_state):
            self._put(stream, prio, kind, build)
        if getattr(self.ctl, "ekf", None) is not None and span >= 3600.0 - self.interval:
            self._twin_record(float(t[-1]), full)
        self.models.on_hour(t, full)
        maint = getattr(self.ctl, "maintenance_events", ())  # the controller's own findings (gas rule)
        for e in maint[self._maint_sent :]:
            self._event(e.code, 3, {"channels": list(e.channels), "difference": e.difference, "t_s": e.t_s})
        self._maint_sent = len(maint)
        if self._field_suppressed:
            sup = dict(self._field_suppressed)
            self._event("FIELD_EVENTS_SUPPRESSED", 2, {"counts": sup, "cap_per_hour": self.cfg.field_events_per_hour})
            self._field_suppressed = {}
        self._field_hour = 0
        self.stats.hours += span / 3600.0
        log.info("edge %s: %.2f h, %d records so far", self.farm, self.stats.hours, self.stats.records)
        self._hour_t0 = self.plant.t
        self._hour_bytes = float(self.outbox.bytes_put - put_before)
        if int(self.plant.t // 86400) != self._day:
            self._day, self._sent_at_day_start = int(self.plant.t // 86400), self.transport.history_bytes

    def _twin_record(self, t_last: float, full: np.ndarray) -> None:
        """Soft sync: the edge twin's state, with its own 1-h prediction from the last one."""
        x_now = self.ctl.twin_snapshot()  # type: ignore[attr-defined]
        diag = {} if self._twin_prev is None else _edge_prediction(self.ctl, self.plant.spec, self._twin_prev, full)
        xs = {n: float(x) for n, x in zip(STATE_NAMES, x_now, strict=True)}
        xs["age_days"] = self.plant.t / 86400.0
        th = self.epoch + t_last
        self._put(
            "twin",
            6,
            Kind.SNAPSHOT,
            lambda s: Snapshot(farm=self.farm, stream="twin", seq=s, t=th, state=xs, diagnostics=diag),
        )
        self._twin_prev = x_now

    def _event(self, code: str, priority: int, detail: dict) -> None:
        t = self.epoch + self.plant.t
        self._put(
            "events",
            priority,
            Kind.EVENT,
            lambda s: Event(farm=self.farm, stream="events", seq=s, t=t, priority=priority, code=code, detail=detail),
        )

    # ------------------------------------------------------------------ history flush
    def flush(self) -> int:
        """History behind the live data: a token bucket (``history_per_s``, holding at
        most one second's or one service interval's worth), the offload policy, and no
        record again before its back-off allows. Returns the publishes."""
        now = self.clock.monotonic()
        cap = self.cfg.history_per_s * max(1.0, self.cfg.service_s)
        self._tokens = min(cap, self._tokens + self.cfg.history_per_s * (now - self._last_flush))
        self._last_flush = now
        budget = int(self._tokens)
        if budget <= 0 or not self.transport.history_up():
            return 0
        nxt = self.retry.next_due()
        if not self._dirty and (nxt is None or now < nxt):
            return 0  # nothing new and nothing due: spare the outbox query
        hour = (self.plant.t / 3600.0) % 24.0
        off_peak = self.cfg.off_peak_hours[0] <= hour < self.cfg.off_peak_hours[1]
        ls = LinkState(up=True, bandwidth_bps=self.cfg.bandwidth_bps, loss=self.cfg.loss)
        # the offload policy judges one hour of history as a batch, sized by what the last
        # hour put into the outbox; over the day's budget only welfare records go now
        left = self.cfg.daily_budget_bytes - (self.transport.history_bytes - self._sent_at_day_start)
        now_ok = offload_decision(5, max(int(self._hour_bytes), 1), ls, left, off_peak) is Offload.NOW
        max_priority = 9 if now_ok else 1
        limit = budget + len(self.retry)
        recs = self.outbox.pending(limit=limit, max_priority=max_priority)
        n, complete = 0, True
        for r in recs:
            key = (r.stream, r.seq)
            if not self.retry.due(key, now):
                continue
            if n >= budget or not self.transport.publish_record(r):
                complete = False
                break
            self.stats.resends += int(self.retry.attempts(key) > 0)
            self.retry.sent(key, now)
            n += 1
        if complete and len(recs) < limit and max_priority == 9:
            self._dirty = False  # every pending record is now waiting for its ack
            self.retry.forget_except({(r.stream, r.seq) for r in recs})
        self.stats.flushed += n
        self._tokens -= n
        return n

    # ------------------------------------------------------------------ messages
    def on_message(self, msg: object) -> None:
        """One message from the transport (see ``Transport.poll``)."""
        if isinstance(msg, Ack):
            self.outbox.on_ack(msg)
            self.retry.on_ack(msg, self.clock.monotonic())
        elif isinstance(msg, LiveSessionUp):
            self._birth(msg.session)
        elif isinstance(msg, NodeCommand):
            self._node_command(msg.payload)
        elif isinstance(msg, SetpointPlan):
            self._plan(msg)
        elif isinstance(msg, HardSyncRequest):
            self._hard_sync(msg)
        elif isinstance(msg, ParameterUpdate):
            self.models.on_update(msg)
        else:
            log.warning("edge %s: ignored %s from the transport", self.farm, type(msg).__name__)

    def _now_ms(self) -> int:
        return int(self.clock.now() * 1000)

    def _value_ms(self, t_plant: float) -> int:
        return int((self.epoch + t_plant) * 1000)

    def _birth(self, session: int) -> None:
        values, t = self.live.current()
        if self.transport.live_session() != session:
            return  # that session is gone already; the next one brings its own birth
        if self.transport.publish_live(self.node.birth(values, self._now_ms(), self._value_ms(t))):
            self._born = session
            self.stats.births += 1

    def _node_command(self, payload: bytes) -> None:
        try:
            rebirth = SparkplugNode.is_rebirth(payload)
        except SparkplugError as exc:
            log.warning("edge %s: unreadable NCMD ignored: %s", self.farm, exc)
            return
        if rebirth and self.transport.live_session():
            self.stats.rebirths += 1
            self._birth(self.transport.live_session())
        elif not rebirth:
            log.info("edge %s: NCMD without a rebirth request ignored", self.farm)

    def _publish_live(self) -> None:
        changes = self.live.changes()
        session = self.transport.live_session()
        if not changes or not session or session != self._born:
            return  # while down nothing is queued: the next birth carries current values
        for t_end, values in changes:
            msg = self.node.data(values, self._now_ms(), self._value_ms(t_end))
            self.stats.live_published += int(self.transport.publish_live(msg))

    def _plan(self, msg: SetpointPlan) -> None:
        t = self.plant.t
        dec = check_override(msg, self.plant.spec, self.design.welfare, t / 86400.0, self.farm)
        if not dec.accepted:
            self.stats.overrides_rejected += 1
            self.stats.reasons.append(dec.reason)
            log.warning("edge %s: refused plan %s: %s", self.farm, msg.plan_id, dec.reason)
            te = self.epoch + t
            self._put("events", 1, Kind.EVENT, lambda s: rejection_event(dec, msg, s, te))
            return
        self.stats.overrides_accepted += 1
        n = max((len(v) for v in msg.setpoints.values()), default=0)
        if msg.override:
            self._override = _Override(msg, t0=t, t_end=t + n * msg.step_s)
        temps = msg.setpoints.get(TEMPERATURE_KEY)
        receive = getattr(self.ctl, "receive_plan", None)
        if temps and receive is not None:
            receive(Plan(issued_s=t, t0_s=t, dt_s=msg.step_s, reference_c=np.asarray(temps, float)))
        self._event("OVERRIDE_ACCEPTED", 2, {"plan_id": msg.plan_id, "override": msg.override})

    def _hard_sync(self, msg: HardSyncRequest) -> None:
        snap_fn = getattr(self.ctl, "twin_snapshot", None)
        if snap_fn is not None:
            snap = {n: float(v) for n, v in zip(STATE_NAMES, snap_fn(), strict=True)}
        else:
            latest = self._y.latest() if self._y is not None else {}
            snap = {k: v for k, v in latest.items() if math.isfinite(v) and k not in NOT_SENT}
        snap["age_days"] = self.plant.t / 86400.0
        diag = {"outbox_records": float(self.outbox.count()), "request": float(len(msg.request_id))}
        t = self.epoch + self.plant.t
        self._put(
            "snapshots",
            2,
            Kind.SNAPSHOT,
            lambda s: Snapshot(farm=self.farm, stream="snapshots", seq=s, t=t, state=snap, diagnostics=diag),
        )
        self.stats.snapshots += 1
