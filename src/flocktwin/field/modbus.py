"""The edge's plant over Modbus TCP: :class:`ModbusPlant` implements the benchmark's
``Plant`` (``spec``, ``t``, ``advance``) against a barn controller's register map.

Per ``advance(u, dt)`` it

0. at connection, takes what the barn applies now (``out_*``, else the ``pos_*`` feedback)
   as the command of every input the edge has not commanded yet (bumpless transfer);
1. validates ``u`` against its spec and clips each command to the equipment limits (the
   blueprint's ratings intersected with the map's ranges; every clip is counted and kept
   as a :class:`~flocktwin.interface.ClipEvent`, never silent), so the edge never commands
   an actuator outside them whatever the map or the barn says;
2. writes the five commands, ``remote_mode`` = 1 and a new ``heartbeat`` value (one
   write-multiple-registers request of holding 0-7 with the shipped map), and again every
   ``heartbeat_period_s`` of plant time within a long interval (at most a third of the
   barn's ``heartbeat_timeout``, read at connection);
3. polls the input table (one read per contiguous span: the map ships one span of 46
   registers, so ``barn_time`` and every measurement come from the same request) at
   ``sample_period_s`` of plant time until the barn clock has passed ``t + dt``;
4. every ``status_period_s`` reads the discrete inputs (alarms, sensor faults) for health
   events.

Time: sample times are the barn's own clock (the ``barn_time`` register), so the edge needs
no knowledge of an accelerated barn's speed for its timestamps; ``speed`` (barn seconds per
wall second, 1 for a real barn) only paces the polls and bounds how long an ``advance`` may
wait for the barn. A map without ``barn_time`` falls back on the injected clock × ``speed``.

Quality: a sample is fresh only when ``barn_time`` advanced since the last one; a value the
barn marks as no data, one outside its point's range, and every value of a failed or stale
poll is NaN. A Modbus timeout, a lost connection or an exception response becomes NaN
measurements and a :class:`HealthEvent` (:meth:`ModbusPlant.drain_events`); ``advance``
never raises for them and never repeats an old value as a new sample.

This module never imports the testbed (only the contract, the blueprint and pymodbus).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from flocktwin.clock import SystemClock
from flocktwin.config.design import HouseDesign
from flocktwin.field.registers import CodecError, Point, RegisterMap, decode, encode, load_map
from flocktwin.interface import ClipEvent, Clock, InterfaceSpec, Measurements, Signal, validate_inputs

log = logging.getLogger(__name__)

INPUTS = ("fan_sidewall", "fan_tunnel", "inlet", "heater", "pad")
MAX_EVENTS = 10_000
MAX_CLIP_EVENTS = 10_000
EXCEPTION_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "server device failure",
    6: "server device busy",
    10: "gateway path unavailable",
    11: "gateway target device failed to respond",
}
GOOD, NO_DATA, OUT_OF_RANGE, COMM, STALE = "good", "no_data", "out_of_range", "comm", "stale"


class ModbusPlantError(ValueError):
    """A map or configuration the edge cannot run a plant on (raised at construction only)."""


class ModbusPlantConfig(BaseModel):
    """Where the barn is and how the edge polls it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    host: str = "127.0.0.1"
    port: int = Field(5020, ge=1, le=65535)
    unit_id: int | None = Field(None, ge=1, le=247, description="Modbus unit id (default: the map's).")
    timeout_s: float = Field(1.0, gt=0, le=60, description="Wall time allowed per request. [s]")
    sample_period_s: float = Field(1.0, gt=0, le=3600, description="Plant time between polls. [s]")
    speed: float = Field(1.0, gt=0, le=100_000, description="Barn seconds per wall second (1: a real barn). [-]")
    reconnect_s: float = Field(1.0, ge=0, le=600, description="Wall time between reconnect attempts. [s]")
    status_period_s: float = Field(30.0, gt=0, le=86400, description="Plant time between alarm/status reads. [s]")
    heartbeat_period_s: float = Field(
        10.0, gt=0, le=3600, description="Plant time between heartbeats; at most a third of the barn's timeout. [s]"
    )
    map_path: Path | None = Field(None, description="Register map file (default: the shipped maps/barn.toml).")


@dataclass(frozen=True)
class HealthEvent:
    """Something the edge should know about its data or its link to the barn.

    kind: comm_lost, comm_restored, modbus_exception, stale, sensor_fault, sensor_restored,
    barn_mode, alarm, alarm_cleared, clock_behind.
    """

    t_s: float  # plant time; estimated while the barn is unreachable [s]
    kind: str
    name: str  # the point concerned, or ""
    detail: str


def equipment_limits(design: HouseDesign) -> dict[str, tuple[float, float]]:
    """The blueprint's limits of each input: percent inputs 0-100 %, the heater 0 to its
    installed capacity (brooders plus forced-air heaters). [units of the inputs]"""
    cap = design.equipment.heaters.capacity_kw
    pct = (0.0, 100.0)
    return {"fan_sidewall": pct, "fan_tunnel": pct, "inlet": pct, "heater": (0.0, cap), "pad": pct}


def build_spec(regmap: RegisterMap, design: HouseDesign) -> InterfaceSpec:
    """The contract of a barn from its map and blueprint: inputs are the map's command
    points with the equipment limits intersected with the map's ranges; measurements are
    its measurement points with their ranges."""
    limits = equipment_limits(design)
    inputs = []
    missing = [n for n in INPUTS if not regmap.has(n)]
    if missing:
        raise ModbusPlantError(f"register map {regmap.name!r} has no command point for {missing}")
    for name in INPUTS:
        p = regmap.point(name)
        if p.table != "holding" or p.access != "rw":
            raise ModbusPlantError(
                f"command point {name!r} must be a writable holding register, not {p.table}/{p.access}"
            )
        lo, hi = limits[name]
        lo = max(lo, p.min) if p.min is not None else lo
        hi = min(hi, p.max) if p.max is not None else hi
        if not lo <= hi:
            raise ModbusPlantError(
                f"command point {name!r}: map range {p.min}..{p.max} misses the equipment's {limits[name]}"
            )
        inputs.append(Signal(name, p.unit, lo, hi, p.description))
    meas = []
    for p in regmap.group("measurement"):
        if p.table != "input":
            raise ModbusPlantError(f"measurement point {p.name!r} must be an input register, not {p.table}")
        lo = p.min if p.min is not None else -math.inf
        hi = p.max if p.max is not None else math.inf
        meas.append(Signal(p.name, p.unit, lo, hi, p.description))
    if not meas:
        raise ModbusPlantError(f"register map {regmap.name!r} has no measurement points")
    return InterfaceSpec(inputs=tuple(inputs), measurements=tuple(meas))


class ModbusPlant:
    """A barn controller reached over Modbus TCP, behind the benchmark contract.

    >>> plant = ModbusPlant(design, ModbusPlantConfig(host="10.0.0.5", port=502))
    >>> y = plant.advance({"heater": 120.0}, 10.0)   # NaN where the barn gave no data
    >>> plant.drain_events()                        # link and sensor health
    """

    def __init__(
        self,
        design: HouseDesign,
        config: ModbusPlantConfig | None = None,
        *,
        regmap: RegisterMap | None = None,
        clock: Clock | None = None,
        client_factory: Callable[..., Any] | None = None,
    ) -> None:
        self.config = config if config is not None else ModbusPlantConfig()
        self.map = regmap if regmap is not None else load_map(self.config.map_path)
        self.design = design
        self.spec = build_spec(self.map, design)
        self._clock: Clock = clock if clock is not None else SystemClock()
        self._unit = self.config.unit_id or self.map.unit_id
        if client_factory is None:
            from pymodbus.client import ModbusTcpClient

            client_factory = ModbusTcpClient
        self._client = client_factory(self.config.host, port=self.config.port, timeout=self.config.timeout_s, retries=0)
        self._names = tuple(s.name for s in self.spec.measurements)
        self._points = [self.map.point(n) for n in self._names]
        self._in_spans = self.map.spans("input")
        self._bit_spans = self.map.spans("discrete")
        self._has_clock = self.map.has("barn_time") and self.map.point("barn_time").table == "input"
        for n in ("remote_mode", "heartbeat"):
            if not self.map.has(n) or self.map.point(n).table != "holding" or self.map.point(n).access != "rw":
                raise ModbusPlantError(f"register map {self.map.name!r} needs a writable holding register {n!r}")
        # commands first, then remote_mode and the heartbeat: one request when they are adjacent
        self._write_spans = self.map.spans("holding", [*INPUTS, "remote_mode", "heartbeat"])
        self._next_status = -math.inf
        self._hb_period = self.config.heartbeat_period_s
        self._t_written = -math.inf  # plant time of the last command/heartbeat write [s]
        self._cmd: dict[str, float] = {s.name: s.min for s in self.spec.inputs}
        self._delivered = False
        self._hb = 0
        self._t = 0.0
        self._t0_local = self._clock.monotonic()
        self._connected = False
        self._link_ok: bool | None = None
        self._w_attempt = -math.inf
        self._quality = dict.fromkeys(self._names, COMM)
        self._bits: dict[str, bool] = {}
        self._barn_mode: float | None = None
        self._events: list[HealthEvent] = []
        self._drained = 0
        self._event_count = 0
        self._clip_events: list[ClipEvent] = []
        self._clip_count = 0
        self._stale_reported = False
        self.requests = 0
        self.failures = 0
        self._w_t: float | None = None  # wall time of the latest fresh sample [s]
        self._decoded: dict[str, float] = {}  # every input-table point of the last poll
        snap = self._poll()  # the barn's time and a first look at its data
        if snap is not None:
            self._t, self._w_t = snap[0], self._clock.monotonic()
            self._read_watchdog()
            self._adopt_outputs()

    # ------------------------------------------------------------------ the contract
    @property
    def t(self) -> float:
        """Plant time: the barn clock of the latest fresh sample, or the estimate after a
        failed or stale interval. Never decreases. [s]"""
        return self._t

    def advance(self, u: Mapping[str, float], dt: float) -> Measurements:
        """Command ``u`` (names left out keep their last command; each clipped to its
        equipment limits and counted), keep the heartbeat, and return every fresh sample of
        the next ``dt`` seconds of plant time (NaN rows where the barn gave none). [s]"""
        validate_inputs(self.spec, u)
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt={dt!r} s must be a positive number of seconds")
        self._set_commands(u)
        self._write_commands()
        t_end = self._t + float(dt)
        rows_t: list[float] = []
        rows_v: list[np.ndarray] = []
        clock, cfg = self._clock, self.config
        w_start = clock.monotonic()
        # wall time this interval may take: twice its nominal length, plus one request's
        # timeout while the link is up; its nominal length while the barn is unreachable [s]
        budget = 2.0 * dt / cfg.speed + cfg.timeout_s if self._link_ok else dt / cfg.speed
        next_due = self._t + cfg.sample_period_s
        wait = 0.0
        while True:
            # sleep until the barn should have reached the next sample (or the end), as
            # predicted from the latest fresh sample and the nominal speed
            if self._w_t is not None and self._link_ok:
                predicted = self._t + cfg.speed * (clock.monotonic() - self._w_t)
                target = min(next_due, t_end, self._t_written + self._hb_period)
                wait = max(wait, (target - predicted) / cfg.speed)
            if clock.monotonic() - w_start + max(wait, 0.0) > budget:
                break
            if wait > 0:
                clock.sleep(wait)
            est = self._t if self._w_t is None else self._t + cfg.speed * (clock.monotonic() - self._w_t)
            if self._link_ok and est - self._t_written >= self._hb_period:  # a long interval
                self._write_commands(est)
            snap = self._poll()
            wait = cfg.sample_period_s / cfg.speed  # after a stale poll: one sample period
            if snap is None:
                # no answer: no further request in this interval (each may cost a timeout);
                # keep the interval's pace, then end it with no data
                clock.sleep(max(0.0, w_start + dt / cfg.speed - clock.monotonic()))
                break
            tb, vals = snap
            if tb > self._t + 1e-9:
                rows_t.append(tb)
                rows_v.append(vals)
                self._t, self._w_t = tb, clock.monotonic()
                self._stale_reported = False
                wait = 0.0
            elif tb < self._t - 1e-6 and not self._stale_reported:
                self._event("clock_behind", "barn_time", f"barn clock {tb:.1f} s is behind the edge's {self._t:.1f} s")
                self._stale_reported = True
            if tb >= t_end - 1e-6:
                break
            next_due = max(next_due, tb) + cfg.sample_period_s
        if self._t < t_end - 1e-6:
            # the barn gave no fresh sample up to t_end: the interval ends with no data, never
            # with the last value again
            if self._link_ok and not self._stale_reported:
                self._event("stale", "barn_time", f"barn clock did not reach {t_end:.1f} s within {budget:.3f} s wall")
                self._stale_reported = True
            for n in self._names:
                self._quality[n] = STALE if self._link_ok else COMM
            rows_t.append(t_end)
            rows_v.append(np.full(len(self._names), math.nan))
            self._t = t_end
        self._read_status()
        return Measurements(names=self._names, t=np.array(rows_t), values=np.vstack(rows_v))

    # ------------------------------------------------------------------ health
    def events(self) -> tuple[HealthEvent, ...]:
        """Every health event so far (the first ``MAX_EVENTS``)."""
        return tuple(self._events)

    def drain_events(self) -> list[HealthEvent]:
        """The health events since the previous call."""
        out = self._events[self._drained :]
        self._drained = len(self._events)
        return out

    @property
    def event_count(self) -> int:
        return self._event_count

    def quality(self) -> dict[str, str]:
        """Quality of each measurement's latest value: good, no_data (the barn flags it),
        out_of_range, comm (no answer) or stale (the barn clock did not advance)."""
        return dict(self._quality)

    @property
    def clip_count(self) -> int:
        """Commands clipped to the equipment limits. [-]"""
        return self._clip_count

    @property
    def clip_events(self) -> tuple[ClipEvent, ...]:
        return tuple(self._clip_events)

    @property
    def barn_mode(self) -> str | None:
        """The barn's ``mode`` register at the last poll: local, remote or fallback."""
        if self._barn_mode is None or math.isnan(self._barn_mode):
            return None
        return {0.0: "local", 1.0: "remote", 2.0: "fallback"}.get(self._barn_mode, f"{self._barn_mode:g}")

    @property
    def delivered(self) -> bool:
        """Whether the barn took the last ``advance``'s commands (every write answered
        without an exception)."""
        return self._delivered

    @property
    def commands(self) -> dict[str, float]:
        """The commands last sent (after clipping). [units of the inputs]"""
        return dict(self._cmd)

    def close(self) -> None:
        """Close the connection (the barn falls back to its curve after its timeout)."""
        self._client.close()
        self._connected = False

    def __enter__(self) -> ModbusPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _event(self, kind: str, name: str, detail: str) -> None:
        self._event_count += 1
        if len(self._events) < MAX_EVENTS:
            self._events.append(HealthEvent(self._t, kind, name, detail))
        log.info("modbus plant t=%.0f s: %s %s %s", self._t, kind, name, detail)

    def _set_commands(self, u: Mapping[str, float]) -> None:
        for s in self.spec.inputs:
            if s.name not in u:
                continue
            req = float(u[s.name])
            val = min(max(req, s.min), s.max)
            if val != req:
                self._clip_count += 1
                if len(self._clip_events) < MAX_CLIP_EVENTS:
                    self._clip_events.append(ClipEvent(self._t, s.name, req, val))
            self._cmd[s.name] = val

    def _adopt_outputs(self) -> None:
        """Bumpless transfer: an input the edge has not commanded yet keeps what the barn
        applies now (``out_<input>``, else the ``pos_<input>`` feedback; clipped to the
        limits), so the first write, remote mode and the heartbeat, does not switch the
        barn's fans and heat to the inputs' minimum while the controller decides."""
        for s in self.spec.inputs:
            for key in (f"out_{s.name}", f"pos_{s.name}"):
                v = self._decoded.get(key, math.nan)
                if math.isfinite(v):
                    self._cmd[s.name] = min(max(v, s.min), s.max)
                    break

    def _read_watchdog(self) -> None:
        """Heartbeat at least three times per barn timeout (the ``heartbeat_timeout`` point)."""
        if not self.map.has("heartbeat_timeout") or self.map.point("heartbeat_timeout").table != "holding":
            return
        p = self.map.point("heartbeat_timeout")
        r = self._call("read heartbeat_timeout", self._client.read_holding_registers, p.address, count=p.width)
        if r is None:
            return
        timeout = decode(p, r.registers[: p.width])
        if timeout > 0 and self._hb_period > timeout / 3.0:
            self._hb_period = timeout / 3.0

    def _write_commands(self, t_est: float | None = None) -> None:
        self._t_written = self._t if t_est is None else t_est
        self._hb = (self._hb + 1) % 65535
        values = {**self._cmd, "remote_mode": 1.0, "heartbeat": float(self._hb)}
        ok = True
        for start, count in self._write_spans:
            words = self._words(start, count, values)
            r = None
            if words is not None:
                r = self._call(f"write holding {start}+{count}", self._client.write_registers, start, words)
            ok = ok and r is not None
        if t_est is None:
            self._delivered = ok

    def _words(self, start: int, count: int, values: Mapping[str, float]) -> list[int] | None:
        out: list[int] = []
        a = start
        while a < start + count:
            p = self.map.at("holding", a)
            assert p is not None  # spans cover points only
            try:
                out.extend(encode(p, values[p.name]))
            except (CodecError, KeyError) as exc:
                self._event("modbus_exception", p.name, f"not written: {exc}")
                return None
            a += p.width
        return out

    def _connect(self) -> bool:
        if self._connected:
            return True
        w = self._clock.monotonic()
        if w - self._w_attempt < self.config.reconnect_s:
            return False
        self._w_attempt = w
        try:
            self._connected = bool(self._client.connect())
        except Exception as exc:  # any failure to connect is a link failure, never a crash
            self._connected = False
            self._link_failed("connect", exc)
            return False
        if not self._connected:
            self._link_failed("connect", None)
        return self._connected

    def _link_failed(self, what: str, exc: BaseException | None) -> None:
        self.failures += 1
        if self._link_ok is not False:
            why = f"{type(exc).__name__}: {exc}" if exc is not None else "connection refused or unreachable"
            self._event("comm_lost", "", f"{what}: {why} ({self.config.host}:{self.config.port})")
        self._link_ok = False

    def _call(self, what: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """One request; None (with an event) on a lost link, a timeout or an exception response."""
        if not self._connect():
            return None
        self.requests += 1
        try:
            r = fn(*args, device_id=self._unit, **kwargs)
        except Exception as exc:  # pymodbus raises ModbusException/OSError kinds; none may escape
            self._client.close()  # resynchronise: a late answer must not be taken for the next one
            self._connected = False
            self._link_failed(what, exc)
            return None
        if self._link_ok is False:
            self._event("comm_restored", "", f"{what} answered")
        self._link_ok = True
        if r.isError():
            code = int(getattr(r, "exception_code", 0) or 0)
            self._event("modbus_exception", "", f"{what}: code {code:#04x} ({EXCEPTION_NAMES.get(code, 'unknown')})")
            return None
        return r

    def _poll(self) -> tuple[float, np.ndarray] | None:
        """Read the input spans: (sample time, values) or None when a read failed."""
        decoded: dict[str, float] = {}
        for start, count in self._in_spans:
            r = self._call(f"read input {start}+{count}", self._client.read_input_registers, start, count=count)
            if r is None or len(r.registers) < count:
                for n in self._names:
                    self._quality[n] = COMM
                return None
            decoded.update(self.map.decode_span("input", start, r.registers[:count]))
        self._decoded = decoded
        if self._has_clock:
            tb = decoded.get("barn_time", math.nan)
            if math.isnan(tb):
                self._event("modbus_exception", "barn_time", "the barn clock holds no data")
                return None
        else:
            tb = self.config.speed * (self._clock.monotonic() - self._t0_local)
        if "mode" in decoded and decoded["mode"] != self._barn_mode and not math.isnan(decoded["mode"]):
            old = self.barn_mode
            self._barn_mode = decoded["mode"]
            if old is not None or self.barn_mode != "remote":
                self._event("barn_mode", "mode", f"{old} -> {self.barn_mode}")
        vals = np.empty(len(self._names))
        for i, (n, p) in enumerate(zip(self._names, self._points, strict=True)):
            v = decoded.get(n, math.nan)
            q = GOOD
            if math.isnan(v):
                q = NO_DATA
            elif not p.in_range(v):
                q, v = OUT_OF_RANGE, math.nan
            old_q = self._quality[n]
            if q != old_q and (q != GOOD or old_q in (NO_DATA, OUT_OF_RANGE)):
                kind = "sensor_restored" if q == GOOD else "sensor_fault"
                self._event(kind, n, q if q != GOOD else f"was {old_q}")
            self._quality[n] = q
            vals[i] = v
        return tb, vals

    def _read_status(self) -> None:
        """Discrete inputs (every ``status_period_s``): the barn's alarms and status bits,
        as events on change."""
        if self._t < self._next_status:
            return
        self._next_status = self._t + self.config.status_period_s
        pts: dict[str, Point] = {p.name: p for p in self.map.table("discrete")}
        for start, count in self._bit_spans:
            r = self._call(f"read discrete {start}+{count}", self._client.read_discrete_inputs, start, count=count)
            if r is None:
                return
            for a in range(start, start + count):
                p = self.map.at("discrete", a)
                if p is None or p.name not in pts:
                    continue
                on = bool(r.bits[a - start])
                was = self._bits.get(p.name)
                self._bits[p.name] = on
                if p.group == "alarm" and on != bool(was):
                    if was is None and not on:
                        continue
                    self._event("alarm" if on else "alarm_cleared", p.name, p.description)

    @property
    def status_bits(self) -> dict[str, bool]:
        """The barn's discrete inputs at the last read (alarms, faults, status)."""
        return dict(self._bits)
