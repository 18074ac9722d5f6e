"""Sparkplug B: byte-exact payloads checked against Google's protobuf runtime built from
the Tahu schema (an independent decoder), the node state machine, and birth/death over a
real Mosquitto."""

import socket
import threading
import time

import paho.mqtt.client as mqtt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flocktwin.edge.sparkplug import (
    BOOLEAN,
    DOUBLE,
    INT64,
    Metric,
    SparkplugError,
    SparkplugNode,
    decode_payload,
    encode_payload,
)


def _reference_payload_class():
    """The Sparkplug B Payload message (subset of sparkplug_b.proto) via descriptor_pb2."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    fp = descriptor_pb2.FileDescriptorProto(name="sp_test.proto", package="org.eclipse.tahu.protobuf", syntax="proto2")
    pay = fp.message_type.add(name="Payload")
    met = pay.nested_type.add(name="Metric")
    for name, no, typ in (
        ("name", 1, F.TYPE_STRING),
        ("alias", 2, F.TYPE_UINT64),
        ("timestamp", 3, F.TYPE_UINT64),
        ("datatype", 4, F.TYPE_UINT32),
        ("is_historical", 5, F.TYPE_BOOL),
        ("long_value", 11, F.TYPE_UINT64),
        ("double_value", 13, F.TYPE_DOUBLE),
        ("boolean_value", 14, F.TYPE_BOOL),
        ("string_value", 15, F.TYPE_STRING),
    ):
        met.field.add(name=name, number=no, type=typ, label=F.LABEL_OPTIONAL)
    pay.field.add(name="timestamp", number=1, type=F.TYPE_UINT64, label=F.LABEL_OPTIONAL)
    pay.field.add(
        name="metrics",
        number=2,
        type=F.TYPE_MESSAGE,
        label=F.LABEL_REPEATED,
        type_name=".org.eclipse.tahu.protobuf.Payload.Metric",
    )
    pay.field.add(name="seq", number=3, type=F.TYPE_UINT64, label=F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("org.eclipse.tahu.protobuf.Payload"))


REF = _reference_payload_class()


def test_payload_matches_protobuf_runtime():
    ms = [
        Metric("bdSeq", 3, INT64),
        Metric("Node Control/Rebirth", False, BOOLEAN),
        Metric("temp_1", 21.25, DOUBLE, alias=1),
    ]
    ours = encode_payload(ms, 1_700_000_000_000, 0)
    ref = REF()
    ref.timestamp = 1_700_000_000_000
    ref.seq = 0
    m = ref.metrics.add(name="bdSeq", datatype=INT64, long_value=3)
    m = ref.metrics.add(name="Node Control/Rebirth", datatype=BOOLEAN, boolean_value=False)
    m = ref.metrics.add(name="temp_1", alias=1, datatype=DOUBLE, double_value=21.25)
    assert ours == ref.SerializeToString()  # byte-exact against Google's encoder
    parsed = REF.FromString(ours)
    assert parsed.metrics[2].double_value == 21.25 and parsed.seq == 0
    assert decode_payload(ref.SerializeToString()) == (1_700_000_000_000, 0, ms)
    del m


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_fuzzed_payloads_raise_only_sparkplug_error(b):
    try:
        decode_payload(b)
    except SparkplugError:
        pass


def test_node_state_machine():
    n = SparkplugNode("flocktwin", "farm-a")
    t_death, p_death, qos, retain = n.connect(0)
    assert t_death == "spBv1.0/flocktwin/NDEATH/farm-a" and qos == 1 and not retain
    assert decode_payload(p_death)[2][0].value == 0  # bdSeq 0 on the first connect
    t, p, qos, _ = n.birth({"temp_1": 20.0, "nh3_1": 5.0}, 1)
    _, seq, ms = decode_payload(p)
    assert t.endswith("/NBIRTH/farm-a") and seq == 0 and qos == 0
    assert {m.name for m in ms} >= {"bdSeq", "Node Control/Rebirth", "temp_1", "nh3_1"}
    seqs = [decode_payload(n.data({"temp_1": 20.0 + k}, k)[1])[1] for k in range(300)]
    assert seqs[:3] == [1, 2, 3] and seqs[254] == 255 and seqs[255] == 0  # wraps at 256
    with pytest.raises(SparkplugError, match="rebirth"):
        n.data({"co2_9": 1.0}, 0)
    n.connect(2)
    assert decode_payload(n.connect(3)[1])[2][0].value == 2  # bdSeq increments per connect
    assert SparkplugNode.is_rebirth(encode_payload([Metric("Node Control/Rebirth", True, BOOLEAN)], 0, None))


@pytest.mark.services
def test_birth_and_death_over_mosquitto(tmp_path):
    from test_mqtt_sync import _broker, _free_port

    port = _free_port()
    broker = _broker(port, tmp_path)
    got = []
    host = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="scada")
    host.on_message = lambda c, u, m: got.append((m.topic, m.payload))
    host.connect("127.0.0.1", port)
    host.subscribe("spBv1.0/#", qos=1)
    host.loop_start()
    node = SparkplugNode("flocktwin", "farm-a")
    c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="farm-a-spb")
    wt, wp, wq, wr = node.connect(0)
    c.will_set(wt, wp, qos=wq, retain=wr)
    connected = threading.Event()
    c.on_connect = lambda cl, u, f, rc, p: connected.set()
    c.connect("127.0.0.1", port, keepalive=2)
    c.loop_start()
    try:
        assert connected.wait(5)
        time.sleep(0.3)
        c.publish(*node.birth({"temp_1": 21.0}, 1)).wait_for_publish(5)
        c.publish(*node.data({"temp_1": 21.5}, 2)).wait_for_publish(5)
        time.sleep(0.3)
        c.loop_stop()
        c.socket().shutdown(socket.SHUT_RDWR)  # die without DISCONNECT: the broker sends the will
        t0 = time.monotonic()
        while not any(t.endswith("/NDEATH/farm-a") for t, _ in got) and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        kinds = [t.split("/")[2] for t, _ in got]
        assert kinds[:2] == ["NBIRTH", "NDATA"] and "NDEATH" in kinds
        death = next(p for t, p in got if "/NDEATH/" in t)
        birth = next(p for t, p in got if "/NBIRTH/" in t)
        bd = lambda p: next(m.value for m in decode_payload(p)[2] if m.name == "bdSeq")  # noqa: E731
        assert bd(death) == bd(birth)
    finally:
        host.loop_stop()
        broker.kill()
