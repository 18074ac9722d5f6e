"""The register map as data and its pure codec: byte-exact words and frames for every data
type (through pymodbus's own framers, with split and garbled input), round trips, and map
validation errors that name the file, the row and the field."""

from __future__ import annotations

import json
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flocktwin.field.registers import (
    NODATA_RAW,
    RAW_RANGE,
    ROW_KEYS,
    CodecError,
    MapError,
    Point,
    decode,
    encode,
    from_bytes,
    load_map,
    parse_map,
    to_bytes,
)


def pt(type_: str, scale: float = 1.0, order: str | None = None, table: str = "input", **kw) -> Point:
    width2 = type_ in ("int32", "uint32", "float32")
    return Point(
        name=kw.pop("name", "p"),
        table=table,
        address=kw.pop("address", 0),
        type=type_,
        word_order=order if width2 else None,
        scale=scale,
        unit="-",
        access=kw.pop("access", "r"),
        group=kw.pop("group", "status"),
        description="test point",
        **kw,
    )


# ------------------------------------------------------------------------------ codec

# (type, scale, word order, value, words): hand-computed
EXACT = [
    ("int16", 0.1, None, 21.5, (0x00D7,)),  # 215
    ("int16", 0.1, None, -12.3, (0xFF85,)),  # -123, two's complement
    ("int16", 0.1, None, math.nan, (0x8000,)),  # no data
    ("uint16", 0.1, None, 65.4, (0x028E,)),  # 654
    ("uint16", 1.0, None, 10000.0, (0x2710,)),
    ("uint16", 1.0, None, math.nan, (0xFFFF,)),
    ("int32", 0.01, "big", -1.5, (0xFFFF, 0xFF6A)),  # -150
    ("int32", 0.01, "little", -1.5, (0xFF6A, 0xFFFF)),
    ("int32", 1.0, "big", math.nan, (0x8000, 0x0000)),
    ("uint32", 0.1, "big", 86400.0, (0x000D, 0x2F00)),  # 864000
    ("uint32", 0.1, "little", 86400.0, (0x2F00, 0x000D)),
    ("uint32", 0.1, "big", math.nan, (0xFFFF, 0xFFFF)),
    ("float32", 1.0, "big", 144.0, (0x4310, 0x0000)),
    ("float32", 1.0, "little", 436.0, (0x0000, 0x43DA)),
    ("float32", 1.0, "big", 1.5, (0x3FC0, 0x0000)),
    ("float32", 1.0, "big", math.nan, (0x7FC0, 0x0000)),
]


@pytest.mark.parametrize(("type_", "scale", "order", "value", "words"), EXACT)
def test_encode_decode_exact_words(type_, scale, order, value, words):
    p = pt(type_, scale, order)
    assert encode(p, value) == words
    back = decode(p, words)
    assert (math.isnan(back) and math.isnan(value)) or back == value
    assert to_bytes(words) == b"".join(w.to_bytes(2, "big") for w in words)
    assert from_bytes(to_bytes(words)) == words


def test_bool_and_errors():
    b = pt("bool", table="discrete")
    assert encode(b, True) == (1,) and encode(b, 0) == (0,) and decode(b, (1,)) == 1.0
    with pytest.raises(CodecError, match="0 or 1"):
        encode(b, 2)
    i16 = pt("int16", 0.1, name="temp_1")
    with pytest.raises(CodecError, match=r"temp_1: 3300.0 - does not fit int16 at scale 0.1 \(raw 33000"):
        encode(i16, 3300.0)
    with pytest.raises(CodecError, match="not finite"):
        encode(i16, math.inf)
    with pytest.raises(CodecError, match="not a number"):
        encode(i16, "warm")  # type: ignore[arg-type]
    with pytest.raises(CodecError, match="takes 1 word"):
        decode(i16, (1, 2))
    with pytest.raises(CodecError, match="16-bit register word"):
        decode(i16, (70000,))
    with pytest.raises(CodecError, match="not whole 16-bit registers"):
        from_bytes(b"\x00\x01\x02")
    f = pt("float32", 1.0, "big")
    assert math.isnan(decode(f, (0x7F80, 0x0000)))  # +inf on the wire is no data, never a number
    with pytest.raises(CodecError, match="overflows"):
        encode(f, 1e39)


def test_codec_agrees_with_pymodbus_conversions():
    """pymodbus's client conversions are an independent oracle for scale-1 points."""
    from pymodbus.client.mixin import ModbusClientMixin as M

    cases = [
        ("int16", M.DATATYPE.INT16, -1234),
        ("uint16", M.DATATYPE.UINT16, 54321),
        ("int32", M.DATATYPE.INT32, -123456789),
        ("uint32", M.DATATYPE.UINT32, 3_000_000_000),
        ("float32", M.DATATYPE.FLOAT32, 21.375),
    ]
    for type_, dt, v in cases:
        for order in ("big", "little"):
            p = pt(type_, 1.0, order)
            regs = M.convert_to_registers(v, dt, word_order=order)
            assert list(encode(p, v)) == regs, (type_, order)
            assert decode(p, regs) == v


@settings(max_examples=300, deadline=None)
@given(
    type_=st.sampled_from(["int16", "uint16", "int32", "uint32"]),
    scale=st.sampled_from([1.0, 0.1, 0.01, 0.5, 0.25]),
    order=st.sampled_from(["big", "little"]),
    frac=st.floats(0.0, 1.0),
)
def test_integer_round_trip_within_half_a_step(type_, scale, order, frac):
    lo, hi = RAW_RANGE[type_]
    value = (lo + frac * (hi - lo)) * scale
    p = pt(type_, scale, order)
    back = decode(p, encode(p, value))
    assert abs(back - value) <= scale / 2 * (1 + 1e-9) + 1e-9 * abs(value)
    assert encode(p, back) == encode(p, value)  # words -> value -> words is the identity


@settings(max_examples=300, deadline=None)
@given(words=st.tuples(st.integers(0, 0xFFFF), st.integers(0, 0xFFFF)), order=st.sampled_from(["big", "little"]))
def test_words_round_trip_for_every_32_bit_pattern(words, order):
    for type_ in ("int32", "uint32"):
        p = pt(type_, 1.0, order)
        v = decode(p, words)
        raw = (words[0] << 16 | words[1]) if order == "big" else (words[1] << 16 | words[0])
        nodata = NODATA_RAW[type_] & 0xFFFFFFFF
        assert math.isnan(v) == (raw == nodata)
        if not math.isnan(v):
            assert encode(p, v) == words
    f = pt("float32", 1.0, order)
    v = decode(f, words)
    raw = struct.pack(">I", (words[0] << 16 | words[1]) if order == "big" else (words[1] << 16 | words[0]))
    if math.isfinite(struct.unpack(">f", raw)[0]):
        assert encode(f, v) == words
    else:
        assert math.isnan(v)


# ------------------------------------------------------------------------------ frames


def _client_framer(kind: str = "socket"):
    from pymodbus.framer import FramerRTU, FramerSocket
    from pymodbus.pdu import DecodePDU

    return (FramerSocket if kind == "socket" else FramerRTU)(DecodePDU(False))


def _rtu_crc(data: bytes) -> bytes:
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc.to_bytes(2, "little")


@pytest.mark.parametrize(("type_", "scale", "order", "value", "words"), [c for c in EXACT if not math.isnan(c[3])])
def test_read_response_frames_byte_exact(type_, scale, order, value, words):
    """A read-input-registers response built by hand decodes, through pymodbus's socket
    framer and our codec, to the value; fed byte by byte it decodes only when complete."""
    payload = bytes([0x04, 2 * len(words)]) + to_bytes(words)
    frame = b"\x00\x07\x00\x00" + (len(payload) + 1).to_bytes(2, "big") + b"\x01" + payload
    framer = _client_framer()
    used, pdu = framer.handleFrame(frame, 1, 7)
    assert used == len(frame) and pdu is not None and pdu.function_code == 4
    assert decode(pt(type_, scale, order), pdu.registers) == pytest.approx(value, rel=1e-7)
    # split frame: every prefix is "wait for more"
    for cut in range(1, len(frame)):
        assert framer.handleFrame(frame[:cut], 1, 7) == (0, None)
    # two frames in one buffer: the first is consumed, the second stays
    used, pdu = framer.handleFrame(frame + frame, 1, 7)
    assert used == len(frame) and pdu is not None


def test_request_frames_byte_exact():
    """The requests ModbusPlant sends, as bytes on the wire."""
    from pymodbus.pdu.register_message import ReadInputRegistersRequest, WriteMultipleRegistersRequest

    m = load_map()
    framer = _client_framer()
    rq = ReadInputRegistersRequest(address=0, count=46, dev_id=1, transaction_id=1)
    assert framer.buildFrame(rq) == bytes.fromhex("0001 0000 0006 01 04 0000 002e")
    values = {"fan_sidewall": 16.7, "fan_tunnel": 0.0, "inlet": 20.0, "heater": 144.0, "pad": 0.0}
    values |= {"remote_mode": 1, "heartbeat": 258}
    words: list[int] = []
    for p in m.table("holding")[:7]:
        words += encode(p, values[p.name])
    assert words == [167, 0, 200, 0x4310, 0x0000, 0, 1, 258]
    wq = WriteMultipleRegistersRequest(address=0, registers=words, dev_id=1, transaction_id=2)
    assert framer.buildFrame(wq) == bytes.fromhex(
        "0002 0000 0017 01 10 0000 0008 10 00a7 0000 00c8 4310 0000 0000 0001 0102"
    )


def test_garbage_is_never_decoded():
    """A socket frame with a foreign protocol id, or an unknown function code, gives no
    PDU; over RTU (a barn behind an RS-485 gateway) noise after a frame is dropped with it
    and the same words come out, and a frame with a wrong CRC is dropped whole."""
    from pymodbus.exceptions import ModbusIOException

    good = bytes.fromhex("0009 0000 0005 01 04 02 00d7")
    framer = _client_framer()
    foreign = b"\x00\x09\x12\x34" + good[4:]  # protocol id 0x1234
    used, pdu = framer.handleFrame(foreign, 1, 9)
    # never decoded; pymodbus 3.16.1 left the bytes (0 used), 3.16.3 drops the frame whole
    assert pdu is None and used in (0, len(foreign))
    with pytest.raises(ModbusIOException):
        framer.handleFrame(bytes.fromhex("0009 0000 0003 01 63 00"), 1, 9)  # function 0x63
    body = bytes.fromhex("01 04 04 000d 2f00")  # barn_time 86400 s, big word order
    rtu = body + _rtu_crc(body)
    framer = _client_framer("rtu")
    barn_time = load_map().point("barn_time")
    garbled = rtu + b"\xaa\x00\x17"  # line noise after the frame
    used, pdu = framer.handleFrame(garbled, 1, 0)
    assert pdu is not None and used == len(garbled)  # the noise is consumed with the frame
    assert decode(barn_time, pdu.registers) == 86400.0
    bad = rtu[:-1] + bytes([rtu[-1] ^ 0xFF])  # CRC wrong: dropped, nothing decoded
    assert framer.handleFrame(bad, 1, 0) == (len(bad), None)


# ------------------------------------------------------------------------------ the map


def test_shipped_map_rows_and_round_trips():
    m = load_map()
    rows = m.rows()
    assert all(tuple(r) == ROW_KEYS for r in rows)
    assert json.loads(json.dumps(rows)) == rows
    names = {r["name"] for r in rows}
    for s in (*(f"temp_{i}" for i in range(1, 7)), *(f"rh_{i}" for i in range(1, 7)), "co2_1", "co2_2"):
        assert s in names
    for s in ("nh3_1", "nh3_2", "t_out", "rh_out", "static_pressure", "lights", "age_days", "pos_heater"):
        assert s in names
    for s in ("fan_sidewall", "fan_tunnel", "inlet", "heater", "pad", "remote_mode", "heartbeat"):
        assert m.point(s).table == "holding" and m.point(s).access == "rw"
    assert m.point("heartbeat_timeout").access == "r"
    assert {p.type for p in m.points} == {"bool", "int16", "uint16", "int32", "uint32", "float32"}
    assert m.spans("input") == [(0, 46)]  # one read gives barn_time and every measurement
    assert m.spans("holding", ["fan_sidewall", "fan_tunnel", "inlet", "heater", "pad", "remote_mode", "heartbeat"]) == [
        (0, 8)
    ]
    assert parse_map(m.to_csv(), "barn.csv", "csv") == m
    text = m.format()
    assert "temp_1" in text and "0..100" in text and text.splitlines()[0].startswith("flocktwin-barn register map")


def test_check_request():
    m = load_map()
    assert m.check_request("input", 0, 46, write=False) is None
    assert "not in the map" in m.check_request("input", 40, 10, write=False)
    assert "whole points" in m.check_request("holding", 4, 1, write=True)  # the heater's low word
    assert "read-only" in m.check_request("holding", 8, 1, write=True)
    assert "not in the map" in m.check_request("holding", 9, 1, write=True)


BASE = """name = "t"
version = 1
[[point]]
name = "temp_1"
table = "input"
address = 0
type = "int16"
scale = 0.1
unit = "°C"
access = "r"
group = "measurement"
min = -40
max = 125
description = "x"
"""


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda s: s.replace('description = "x"', 'description = "x"\ncolour = "red"'),
            "point 1 (temp_1): colour: Extra",
        ),
        (lambda s: s.replace('type = "int16"', 'type = "int12"'), "point 1 (temp_1): type: Input should be"),
        (lambda s: s.replace('type = "int16"', 'type = "float32"'), "word_order is required for float32"),
        (lambda s: s.replace('type = "int16"', 'type = "int16"\nword_order = "big"'), "word_order applies to 32-bit"),
        (lambda s: s.replace('access = "r"', 'access = "rw"'), "the input table is read-only"),
        (lambda s: s.replace('table = "input"', 'table = "coil"'), "coils and discrete inputs are 'bool'"),
        (lambda s: s.replace("max = 125", "max = 5000"), "max: temp_1: 5000.0 °C does not fit int16"),
        (lambda s: s.replace("min = -40", "min = 130"), "min 130.0 must be below max 125.0"),
        (lambda s: s.replace("address = 0", "address = 70000"), "address: Input should be less than or equal"),
        (lambda s: s + s[s.index("[[point]]") :], "point 2 (temp_1): the name is already used by point 1"),
        (
            lambda s: s + s[s.index("[[point]]") :].replace('name = "temp_1"', 'name = "temp_2"'),
            "point 2 (temp_2): input address 0 is already used by temp_1",
        ),
        (lambda s: s.replace("[[point]]", "[[pont]]"), "map: pont: Extra inputs"),
        (lambda s: s.replace('name = "temp_1"', 'name = "Temp 1"'), "name: String should match pattern"),
        (lambda s: s + "[", "not valid TOML"),
    ],
)
def test_bad_toml_maps_name_the_row(edit, message):
    with pytest.raises(MapError) as exc:
        parse_map(edit(BASE), "mine.toml", "toml")
    assert str(exc.value).startswith("mine.toml: ") and message in str(exc.value)


def test_bad_files_and_csv(tmp_path):
    with pytest.raises(MapError, match="register map not found"):
        load_map(tmp_path / "none.toml")
    (tmp_path / "m.json").write_text("{}")
    with pytest.raises(MapError, match=r"\.toml or \.csv"):
        load_map(tmp_path / "m.json")
    lines = load_map().to_csv().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("temp_1,"))
    lines[k] = lines[k].replace(",int16,", ",int17,")
    (tmp_path / "m.csv").write_text("\n".join(lines))
    with pytest.raises(MapError, match=rf"m.csv: line {k + 1} \(temp_1\): type: Input should be"):
        load_map(tmp_path / "m.csv")
    (tmp_path / "m2.csv").write_text("name,table,colour\nx,input,red\n")
    with pytest.raises(MapError, match=r"line 1: unknown column\(s\) \['colour'\]"):
        load_map(tmp_path / "m2.csv")
    good = tmp_path / "good.csv"
    good.write_text(load_map().to_csv())
    assert load_map(good) == load_map()


def test_docs_show_the_shipped_map():
    """docs/field.md carries the map as load_map().markdown() prints it."""
    from pathlib import Path

    doc = Path(__file__).resolve().parents[1] / "docs" / "field.md"
    assert load_map().markdown() in doc.read_text("utf-8")
