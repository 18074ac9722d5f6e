"""Edge–cloud sync protocol core, without I/O (pymodbus style).

Wire format of one frame (big-endian)::

    magic  'FT' (2)  | version (1) | kind (1) | length (4) | payload (CBOR) | CRC-32 (4)

The payload is a CBOR map validated against a pydantic schema per message kind; unknown
fields are rejected. ``FrameDecoder`` is an incremental parser: it accepts bytes in any
split, resynchronises on the magic after garbage, and reports every bad frame as a
``ProtocolError`` event without raising. Records travel on named streams with sequence
numbers; ``Receiver`` keeps an application-level acknowledgement watermark (a broker's
PUBACK only proves the broker got a message) plus selective acks, and drops duplicates,
so replays change nothing; ``Sender`` keeps every record until the cloud acknowledges
it. The same code runs over the simulated link and over MQTT.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Literal

import cbor2
from pydantic import BaseModel, ConfigDict, Field, ValidationError

MAGIC = b"FT"
VERSION = 1
HEADER = struct.Struct(">2sBBI")
CRC = struct.Struct(">I")
MAX_PAYLOAD = 4 * 1024 * 1024


class ProtocolError(ValueError):
    """A frame or payload that cannot be accepted; the message says why."""


class Kind(IntEnum):
    HOURLY_STATS = 1
    HISTORY = 2
    EVENT = 3
    SNAPSHOT = 4
    SETPOINT_PLAN = 5
    PARAMETER_UPDATE = 6
    HARD_SYNC_REQUEST = 7
    ACK = 8


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Envelope(_Msg):
    """Reliable-record header shared by edge-to-cloud records."""

    farm: str = Field(min_length=1, max_length=64)
    stream: str = Field(min_length=1, max_length=64)
    seq: int = Field(ge=0)
    t: float = Field(description="Record time, seconds since the epoch. [s]")


class SignalStats(_Msg):
    mean: float
    var: float = Field(ge=0)
    min: float
    max: float
    p90: float
    n: int = Field(ge=0)


class HourlyStats(Envelope):
    t_start: float
    signals: dict[str, SignalStats]


class History(Envelope):
    """Swinging-door compressed history of one signal: archived (t, value) points."""

    signal: str
    error_bound: float = Field(gt=0)
    t: float
    points_t: list[float]
    points_v: list[float]


class Event(Envelope):
    priority: int = Field(ge=0, le=9, description="0 = welfare-critical ... 9 = informational")
    code: str = Field(max_length=64)
    detail: dict[str, Any] = Field(default_factory=dict)


class Snapshot(Envelope):
    state: dict[str, float]
    diagnostics: dict[str, float] = Field(default_factory=dict)


class SetpointPlan(_Msg):
    farm: str
    plan_id: str
    t_start: float
    step_s: float = Field(gt=0)
    setpoints: dict[str, list[float]]
    override: bool = False


class ParameterUpdate(_Msg):
    """Cloud to edge. ``action='offer'`` with ``version``, ``sha256`` and ``weights`` (the
    model registry's ``.npz`` file, whose SHA-256 is ``sha256``): a residual version the
    edge evaluates and activates only if it beats its active one (edge/model_update.py);
    ``action='rollback'``: return to the previous version. ``parameters`` (named physics
    parameters) are not applied by the edge."""

    farm: str
    update_id: str
    parameters: dict[str, float] = Field(default_factory=dict)
    action: Literal["offer", "rollback"] = "offer"
    version: int | None = Field(None, ge=1)
    sha256: str | None = Field(None, pattern="^[0-9a-f]{64}$")
    weights: bytes | None = Field(None, max_length=1024 * 1024)


class HardSyncRequest(_Msg):
    farm: str
    request_id: str


class Ack(_Msg):
    """Per stream: every seq <= watermark is stored; ``sack`` lists stored seqs above it."""

    farm: str
    watermarks: dict[str, int]
    sack: dict[str, list[int]] = Field(default_factory=dict)
    reason: str | None = None


SCHEMAS: dict[Kind, type[_Msg]] = {
    Kind.HOURLY_STATS: HourlyStats,
    Kind.HISTORY: History,
    Kind.EVENT: Event,
    Kind.SNAPSHOT: Snapshot,
    Kind.SETPOINT_PLAN: SetpointPlan,
    Kind.PARAMETER_UPDATE: ParameterUpdate,
    Kind.HARD_SYNC_REQUEST: HardSyncRequest,
    Kind.ACK: Ack,
}
KIND_OF = {v: k for k, v in SCHEMAS.items()}


def encode(msg: _Msg) -> bytes:
    """One frame for ``msg`` (canonical CBOR: the smallest lossless float widths)."""
    kind = KIND_OF[type(msg)]
    payload = cbor2.dumps(msg.model_dump(mode="python"), canonical=True)
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    head = HEADER.pack(MAGIC, VERSION, int(kind), len(payload))
    return head + payload + CRC.pack(zlib.crc32(head + payload))


def decode_payload(kind: int, payload: bytes) -> _Msg:
    try:
        k = Kind(kind)
    except ValueError as exc:
        raise ProtocolError(f"unknown message kind {kind}") from exc
    try:
        data = cbor2.loads(payload)
    except (cbor2.CBORDecodeError, ValueError, TypeError, OverflowError, RecursionError) as exc:
        raise ProtocolError(f"{k.name}: payload is not valid CBOR: {exc}") from exc
    if not isinstance(data, dict):
        raise ProtocolError(f"{k.name}: payload must be a map, got {type(data).__name__}")
    try:
        return SCHEMAS[k].model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        raise ProtocolError(f"{k.name}: field {loc!r}: {first['msg']}") from exc


def decode(frame: bytes) -> _Msg:
    """Decode exactly one complete frame."""
    dec = FrameDecoder()
    out = dec.feed(frame)
    if dec.errors:
        raise ProtocolError(dec.errors[0])
    if len(out) != 1 or dec.buffered:
        raise ProtocolError(f"expected one frame, got {len(out)} and {dec.buffered} stray bytes")
    return out[0]


@dataclass
class FrameDecoder:
    """Incremental frame parser; errors are collected, never raised."""

    buf: bytearray = field(default_factory=bytearray)
    errors: list[str] = field(default_factory=list)
    max_errors: int = 1000

    @property
    def buffered(self) -> int:
        return len(self.buf)

    def _error(self, msg: str) -> None:
        if len(self.errors) < self.max_errors:
            self.errors.append(msg)

    def feed(self, data: bytes) -> list[_Msg]:
        self.buf += data
        out: list[_Msg] = []
        while True:
            i = self.buf.find(MAGIC)
            if i < 0:
                # keep a trailing 'F' that may start the next magic
                keep = 1 if self.buf.endswith(MAGIC[:1]) else 0
                if len(self.buf) > keep:
                    self._error(f"discarded {len(self.buf) - keep} bytes without a frame start")
                del self.buf[: len(self.buf) - keep]
                return out
            if i > 0:
                self._error(f"discarded {i} bytes of garbage before a frame")
                del self.buf[:i]
            if len(self.buf) < HEADER.size:
                return out
            _, ver, kind, length = HEADER.unpack_from(self.buf)
            if ver != VERSION or length > MAX_PAYLOAD:
                self._error(f"bad header (version {ver}, length {length}); resynchronising")
                del self.buf[:1]
                continue
            total = HEADER.size + length + CRC.size
            if len(self.buf) < total:
                return out
            frame = bytes(self.buf[:total])
            (crc,) = CRC.unpack_from(frame, total - CRC.size)
            if zlib.crc32(frame[: total - CRC.size]) != crc:
                self._error("CRC mismatch; frame dropped, resynchronising")
                del self.buf[:1]
                continue
            del self.buf[:total]
            try:
                out.append(decode_payload(kind, frame[HEADER.size : HEADER.size + length]))
            except ProtocolError as exc:
                self._error(str(exc))


# ----------------------------------------------------------------------------- reliability
@dataclass
class Receiver:
    """Cloud side: per-stream watermark and out-of-order set; idempotent acceptance."""

    farm: str
    watermarks: dict[str, int] = field(default_factory=dict)
    above: dict[str, set[int]] = field(default_factory=dict)
    duplicates: int = 0

    def accept(self, stream: str, seq: int) -> bool:
        """True when (stream, seq) is new and must be stored; False for a duplicate."""
        wm = self.watermarks.get(stream, -1)
        held = self.above.setdefault(stream, set())
        if seq <= wm or seq in held:
            self.duplicates += 1
            return False
        held.add(seq)
        while wm + 1 in held:
            wm += 1
            held.remove(wm)
        self.watermarks[stream] = wm
        return True

    def ack(self, max_sack: int = 256) -> Ack:
        return Ack(
            farm=self.farm,
            watermarks=dict(self.watermarks),
            sack={s: sorted(v)[:max_sack] for s, v in self.above.items() if v},
        )


@dataclass
class Sender:
    """Edge side: next sequence number per stream and the records not yet acknowledged."""

    next_seq: dict[str, int] = field(default_factory=dict)
    pending: dict[str, dict[int, bytes]] = field(default_factory=dict)

    def assign(self, stream: str) -> int:
        s = self.next_seq.get(stream, 0)
        self.next_seq[stream] = s + 1
        return s

    def hold(self, stream: str, seq: int, frame: bytes) -> None:
        self.pending.setdefault(stream, {})[seq] = frame

    def on_ack(self, ack: Ack) -> int:
        """Forget acknowledged records; returns how many were released."""
        n = 0
        for stream, wm in ack.watermarks.items():
            p = self.pending.get(stream, {})
            for s in [s for s in p if s <= wm]:
                del p[s]
                n += 1
        for stream, seqs in ack.sack.items():
            p = self.pending.get(stream, {})
            for s in seqs:
                if p.pop(s, None) is not None:
                    n += 1
        return n

    def unacked(self) -> Iterable[tuple[str, int, bytes]]:
        for stream, p in self.pending.items():
            for s in sorted(p):
                yield stream, s, p[s]

    @property
    def n_pending(self) -> int:
        return sum(len(p) for p in self.pending.values())
