"""Sparkplug B for the live data, without I/O: payload codec and node state machine.

Topic namespace ``spBv1.0/<group>/<NBIRTH|NDATA|NDEATH|NCMD>/<node>``. The payload is the
Sparkplug B protobuf message (Eclipse Tahu ``sparkplug_b.proto``); we encode the subset
we use by hand on the protobuf wire format (pymodbus style: pure, byte-exact tests):
Payload{timestamp=1, metrics=2, seq=3}, Metric{name=1, alias=2, timestamp=3, datatype=4,
is_historical=5, long_value=11, double_value=13, boolean_value=14, string_value=15}.

Node rules (Sparkplug 3.0): bdSeq increments on every connect and the NDEATH will carries
it; NBIRTH has seq 0 and lists every metric plus ``Node Control/Rebirth``; NDATA seq
runs 0..255 and wraps; a Rebirth NCMD makes the node send its birth again. BIRTH and
DATA go at QoS 0 without retain; the will at QoS 1. The reliable, acknowledged history
travels on the flocktwin topics beside this.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

NAMESPACE = "spBv1.0"
# Sparkplug B DataType codes
INT64, UINT64, DOUBLE, BOOLEAN, STRING = 4, 8, 10, 11, 12


class SparkplugError(ValueError):
    """A Sparkplug payload that cannot be decoded."""


def topic(group: str, kind: str, node: str) -> str:
    return f"{NAMESPACE}/{group}/{kind}/{node}"


# ----------------------------------------------------------------------------- wire format
def _varint(n: int) -> bytes:
    if n < 0:
        n &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _key(field_no: int, wire: int) -> bytes:
    return _varint((field_no << 3) | wire)


def _read_varint(b: bytes, i: int) -> tuple[int, int]:
    shift = 0
    n = 0
    while True:
        if i >= len(b):
            raise SparkplugError("truncated varint")
        c = b[i]
        i += 1
        n |= (c & 0x7F) << shift
        if not c & 0x80:
            return n, i
        shift += 7
        if shift > 63:
            raise SparkplugError("varint longer than 64 bits")


@dataclass(frozen=True)
class Metric:
    name: str | None
    value: float | int | bool | str
    datatype: int
    alias: int | None = None
    timestamp: int | None = None
    is_historical: bool = False


def _encode_metric(m: Metric) -> bytes:
    out = bytearray()
    if m.name is not None:
        nb = m.name.encode()
        out += _key(1, 2) + _varint(len(nb)) + nb
    if m.alias is not None:
        out += _key(2, 0) + _varint(m.alias)
    if m.timestamp is not None:
        out += _key(3, 0) + _varint(m.timestamp)
    out += _key(4, 0) + _varint(m.datatype)
    if m.is_historical:
        out += _key(5, 0) + b"\x01"
    if m.datatype == DOUBLE:
        out += _key(13, 1) + struct.pack("<d", float(m.value))
    elif m.datatype == BOOLEAN:
        out += _key(14, 0) + (b"\x01" if m.value else b"\x00")
    elif m.datatype in (INT64, UINT64):
        out += _key(11, 0) + _varint(int(m.value))
    elif m.datatype == STRING:
        sb = str(m.value).encode()
        out += _key(15, 2) + _varint(len(sb)) + sb
    else:
        raise SparkplugError(f"unsupported datatype {m.datatype}")
    return bytes(out)


def encode_payload(metrics: list[Metric], timestamp_ms: int, seq: int | None) -> bytes:
    out = bytearray(_key(1, 0) + _varint(timestamp_ms))
    for m in metrics:
        mb = _encode_metric(m)
        out += _key(2, 2) + _varint(len(mb)) + mb
    if seq is not None:
        out += _key(3, 0) + _varint(seq)
    return bytes(out)


def _fields(b: bytes):
    i = 0
    while i < len(b):
        key, i = _read_varint(b, i)
        no, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _read_varint(b, i)
        elif wire == 1:
            if i + 8 > len(b):
                raise SparkplugError("truncated fixed64")
            v, i = b[i : i + 8], i + 8
        elif wire == 2:
            n, i = _read_varint(b, i)
            if i + n > len(b):
                raise SparkplugError("truncated length-delimited field")
            v, i = b[i : i + n], i + n
        elif wire == 5:
            if i + 4 > len(b):
                raise SparkplugError("truncated fixed32")
            v, i = b[i : i + 4], i + 4
        else:
            raise SparkplugError(f"unsupported wire type {wire}")
        yield no, wire, v


def decode_payload(b: bytes) -> tuple[int | None, int | None, list[Metric]]:
    """Returns (timestamp_ms, seq, metrics); unknown fields are skipped as protobuf does."""
    ts = seq = None
    metrics = []
    expect = {1: 0, 2: 2, 3: 0}
    mexpect = {1: 2, 2: 0, 3: 0, 4: 0, 5: 0, 10: 0, 11: 0, 13: 1, 14: 0, 15: 2}
    for no, wire, v in _fields(b):
        if no in expect and wire != expect[no]:
            raise SparkplugError(f"payload field {no} has wire type {wire}, expected {expect[no]}")
        if no == 1:
            ts = v
        elif no == 3:
            seq = v
        elif no == 2:
            name = alias = mts = None
            dtype = 0
            hist = False
            value: float | int | bool | str = 0
            for mno, mw, mv in _fields(v):
                if mno in mexpect and mw != mexpect[mno]:
                    raise SparkplugError(f"metric field {mno} has wire type {mw}, expected {mexpect[mno]}")
                if mno == 1:
                    try:
                        name = bytes(mv).decode()
                    except UnicodeDecodeError as exc:
                        raise SparkplugError("metric name is not UTF-8") from exc
                elif mno == 2:
                    alias = mv
                elif mno == 3:
                    mts = mv
                elif mno == 4:
                    dtype = mv
                elif mno == 5:
                    hist = bool(mv)
                elif mno == 13 and mw == 1:
                    value = struct.unpack("<d", mv)[0]
                elif mno == 14:
                    value = bool(mv)
                elif mno in (10, 11):
                    value = int(mv)
                elif mno == 15:
                    try:
                        value = bytes(mv).decode()
                    except UnicodeDecodeError as exc:
                        raise SparkplugError("string value is not UTF-8") from exc
            metrics.append(
                Metric(name=name, value=value, datatype=dtype, alias=alias, timestamp=mts, is_historical=hist)
            )
    return ts, seq, metrics


# ----------------------------------------------------------------------------- node state
@dataclass
class SparkplugNode:
    """Edge-node state machine; returns (topic, payload, qos, retain) tuples to publish."""

    group: str
    node: str
    bd_seq: int = -1
    seq: int = 0
    aliases: dict[str, int] = field(default_factory=dict)

    def connect(self, now_ms: int) -> tuple[str, bytes, int, bool]:
        """Call before each CONNECT: the NDEATH will (QoS 1) with the new bdSeq."""
        self.bd_seq = (self.bd_seq + 1) % 256
        death = encode_payload([Metric("bdSeq", self.bd_seq, INT64)], now_ms, None)
        return topic(self.group, "NDEATH", self.node), death, 1, False

    def birth(self, values: dict[str, float], now_ms: int) -> tuple[str, bytes, int, bool]:
        """NBIRTH after connecting (and after a Rebirth command): every metric, seq 0."""
        self.seq = 0
        self.aliases = {n: i + 1 for i, n in enumerate(sorted(values))}
        metrics = [Metric("bdSeq", self.bd_seq, INT64), Metric("Node Control/Rebirth", False, BOOLEAN)]
        metrics += [Metric(n, float(v), DOUBLE, alias=self.aliases[n]) for n, v in sorted(values.items())]
        return topic(self.group, "NBIRTH", self.node), encode_payload(metrics, now_ms, 0), 0, False

    def data(self, values: dict[str, float], now_ms: int) -> tuple[str, bytes, int, bool]:
        """NDATA by alias; seq increments modulo 256."""
        unknown = [n for n in values if n not in self.aliases]
        if unknown:
            raise SparkplugError(f"metrics {unknown} were not in the birth certificate; rebirth first")
        self.seq = (self.seq + 1) % 256
        metrics = [Metric(None, float(v), DOUBLE, alias=self.aliases[n]) for n, v in values.items()]
        return topic(self.group, "NDATA", self.node), encode_payload(metrics, now_ms, self.seq), 0, False

    @staticmethod
    def is_rebirth(payload: bytes) -> bool:
        """True when an NCMD payload asks for a rebirth."""
        _, _, ms = decode_payload(payload)
        return any(m.name == "Node Control/Rebirth" and m.value is True for m in ms)
