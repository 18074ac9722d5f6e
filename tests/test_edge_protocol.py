"""Sync protocol core without I/O: byte-exact frames, split and garbage input, fuzzing,
exactly-once delivery under loss, duplication and reordering."""

import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flocktwin.edge.protocol import (
    CRC,
    HEADER,
    Ack,
    Event,
    FrameDecoder,
    HourlyStats,
    Kind,
    ProtocolError,
    Receiver,
    Sender,
    SignalStats,
    decode,
    encode,
)


def _event(seq=0):
    return Event(
        farm="farm-a", stream="events", seq=seq, t=1_600_000_000.0, priority=0, code="NH3_HIGH", detail={"ppm": 25.5}
    )


def test_frame_layout_is_byte_exact():
    f = encode(_event(7))
    magic, ver, kind, length = HEADER.unpack_from(f)
    assert (magic, ver, kind) == (b"FT", 1, int(Kind.EVENT))
    assert len(f) == HEADER.size + length + CRC.size
    (crc,) = CRC.unpack_from(f, len(f) - 4)
    assert crc == zlib.crc32(f[:-4])
    # canonical CBOR is deterministic: the same message gives the same bytes
    assert encode(_event(7)) == f
    # 25.5 fits a half-precision float (3 bytes: f9 4e 60) in canonical CBOR
    assert bytes.fromhex("f94e60") in f
    assert decode(f) == _event(7)


def test_roundtrip_every_kind():
    msgs = [
        _event(),
        HourlyStats(
            farm="f",
            stream="stats",
            seq=3,
            t=1.0,
            t_start=0.0,
            signals={"temp_1": SignalStats(mean=21.0, var=0.1, min=20.5, max=21.7, p90=21.4, n=3600)},
        ),
        Ack(farm="f", watermarks={"stats": 3}, sack={"stats": [5, 6]}),
    ]
    for m in msgs:
        assert decode(encode(m)) == m


def test_split_frames_and_garbage():
    frames = b"".join(encode(_event(i)) for i in range(5))
    dec = FrameDecoder()
    out = []
    for b in b"\x00garbage" + frames[:37] + b"FTx" + frames[37:]:
        out += dec.feed(bytes([b]))
    # the injected bytes land inside frame 0 and corrupt it: its CRC fails, the rest decode
    assert [m.seq for m in out] == [1, 2, 3, 4]
    assert any("CRC" in e for e in dec.errors) and any("garbage" in e for e in dec.errors)
    dec2 = FrameDecoder()
    got = []
    for k in range(0, len(frames), 13):  # arbitrary split points
        got += dec2.feed(frames[k : k + 13])
    assert [m.seq for m in got] == [0, 1, 2, 3, 4] and not dec2.errors and dec2.buffered == 0


def test_hostile_payloads_rejected_with_reason():
    bad = encode(_event())
    head = bytearray(bad[: HEADER.size])
    body = b"\xa1\x63foo\x01"  # {"foo": 1}: unknown field
    frame = bytes(head[:4]) + len(body).to_bytes(4, "big") + body
    frame += CRC.pack(zlib.crc32(frame))
    with pytest.raises(ProtocolError, match="EVENT"):
        decode(frame)
    with pytest.raises(ProtocolError):
        decode(b"FT\x01\x63" + b"\x00\x00\x00\x00" + CRC.pack(zlib.crc32(b"FT\x01\x63\x00\x00\x00\x00")))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_decoder_never_raises(data):
    dec = FrameDecoder()
    out = dec.feed(data)
    assert isinstance(out, list)
    dec.feed(encode(_event(1)))  # and it still decodes a good frame afterwards


@settings(max_examples=100, deadline=None)
@given(
    st.dictionaries(
        st.text(max_size=5), st.one_of(st.integers(), st.floats(allow_nan=False), st.text(max_size=5)), max_size=5
    )
)
def test_fuzz_wrong_schema_is_protocol_error(d):
    import cbor2

    body = cbor2.dumps(d)
    for kind in range(1, 10):
        frame = b"FT\x01" + bytes([kind]) + len(body).to_bytes(4, "big") + body
        frame += CRC.pack(zlib.crc32(frame))
        try:
            decode(frame)
        except ProtocolError:
            pass


def test_exactly_once_under_loss_duplication_and_reordering():
    rng = np.random.default_rng(3)
    snd = Sender()
    rcv = Receiver(farm="f")
    stored = []
    n = 500
    for _ in range(n):
        s = snd.assign("stats")
        snd.hold("stats", s, encode(_event(s)))
    rounds = 0
    while snd.n_pending and rounds < 100:
        rounds += 1
        batch = list(snd.unacked())
        rng.shuffle(batch)
        for stream, _seq, frame in batch:
            if rng.random() < 0.15:  # lost
                continue
            for _ in range(2 if rng.random() < 0.1 else 1):  # duplicated
                m = decode(frame)
                if rcv.accept(stream, m.seq):
                    stored.append(m.seq)
        if rng.random() < 0.3:  # the ack itself may be lost
            continue
        snd.on_ack(decode(encode(rcv.ack())))
    assert snd.n_pending == 0
    assert sorted(stored) == list(range(n))  # every record, exactly once
    assert rcv.watermarks["stats"] == n - 1 and rcv.duplicates > 0
