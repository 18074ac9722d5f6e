"""MQTT transport for the sync protocol (paho-mqtt 2.x, QoS 1, persistent sessions).

Topics: the edge publishes frames on ``flocktwin/<farm>/up``; the cloud acknowledges on
``flocktwin/<farm>/ack`` with its stored watermark and sends plans, hard-sync requests
and parameter updates on ``flocktwin/<farm>/down``; live data follows Sparkplug B on
``spBv1.0/flocktwin/...``. The acknowledgement is the cloud's stored watermark, which alone lets the edge delete
records from its outbox (a PUBACK only proves the broker got the message). Both sides
keep their sessions (clean_session=False) and reconnect by themselves; control never
waits on this link.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable

import paho.mqtt.client as mqtt

from flocktwin.edge.outbox import Outbox
from flocktwin.edge.protocol import (
    Ack,
    FrameDecoder,
    HardSyncRequest,
    ParameterUpdate,
    ProtocolError,
    SetpointPlan,
    decode,
    encode,
)

log = logging.getLogger(__name__)


def up_topic(farm: str) -> str:
    return f"flocktwin/{farm}/up"


def ack_topic(farm: str) -> str:
    return f"flocktwin/{farm}/ack"


def down_topic(farm: str) -> str:
    return f"flocktwin/{farm}/down"


DOWN_KINDS = (SetpointPlan, HardSyncRequest, ParameterUpdate)


def _client(client_id: str, username: str | None, password: str | None) -> mqtt.Client:
    c = mqtt.Client(
        mqtt.CallbackAPIVersion.VERSION2,
        client_id=client_id,
        clean_session=False,
        protocol=mqtt.MQTTv311,
        reconnect_on_failure=True,
    )
    if username is not None:
        c.username_pw_set(username, password)
    c.reconnect_delay_set(min_delay=0.1, max_delay=2.0)
    c.max_inflight_messages_set(100)
    c.max_queued_messages_set(0)
    return c


class EdgeMqtt:
    """Edge side: publishes outbox records, applies the cloud's acks to the outbox."""

    def __init__(
        self,
        outbox: Outbox,
        farm: str,
        host: str = "127.0.0.1",
        port: int = 1883,
        username: str | None = None,
        password: str | None = None,
        will: tuple[str, bytes, int, bool] | None = None,
        on_connected: Callable[[EdgeMqtt], None] | None = None,
    ) -> None:
        self.outbox = outbox
        self.farm = farm
        self.connected = threading.Event()
        self.acks = 0
        self.bytes_sent = 0  # frame bytes handed to the broker (history, not live data)
        self.rejected_down = 0
        self.inbox: deque = deque(maxlen=1000)  # cloud -> edge messages for the control loop
        self._on_connected = on_connected
        self._lock = threading.Lock()
        self.c = _client(f"edge-{farm}", username, password)
        if will is not None:
            self.c.will_set(will[0], will[1], qos=will[2], retain=will[3])
        self.c.on_connect = self._on_connect
        self.c.on_disconnect = lambda c, u, f, rc, p: self.connected.clear()
        self.c.on_message = self._on_message
        self.c.connect_async(host, port, keepalive=5)
        self.c.loop_start()

    def _on_connect(self, c, userdata, flags, rc, props) -> None:
        if rc.is_failure:
            log.warning("edge %s: broker refused the connection: %s", self.farm, rc)
            return
        c.subscribe([(ack_topic(self.farm), 1), (down_topic(self.farm), 1)])
        self.connected.set()
        if self._on_connected is not None:
            self._on_connected(self)

    def publish_live(self, topic: str, payload: bytes, qos: int = 0, retain: bool = False) -> bool:
        """Live data (Sparkplug NBIRTH/NDATA): best effort, never queued in the outbox."""
        if not self.connected.is_set():
            return False
        return self.c.publish(topic, payload, qos=qos, retain=retain).rc == mqtt.MQTT_ERR_SUCCESS

    def _on_message(self, c, userdata, msg) -> None:
        if msg.topic == down_topic(self.farm):
            try:
                m = decode(msg.payload)
            except ProtocolError as exc:
                self.rejected_down += 1
                log.warning("edge %s: rejected cloud payload: %s", self.farm, exc)
                return
            if not isinstance(m, DOWN_KINDS) or m.farm != self.farm:
                self.rejected_down += 1
                log.warning("edge %s: ignored %s on its down topic (kind or farm)", self.farm, type(m).__name__)
                return
            self.inbox.append(m)
            return
        try:
            ack = decode(msg.payload)
        except ProtocolError as exc:
            log.warning("edge %s: rejected ack payload: %s", self.farm, exc)
            return
        if not isinstance(ack, Ack) or ack.farm != self.farm:
            log.warning("edge %s: ignored a non-ack or foreign message on its ack topic", self.farm)
            return
        with self._lock:
            self.outbox.on_ack(ack)
            self.acks += 1

    def flush(self, max_records: int = 500, max_priority: int = 9) -> int:
        """Publish up to ``max_records`` pending records of priority <= ``max_priority``
        (oldest, most important first)."""
        if not self.connected.is_set() or max_records <= 0:
            return 0
        with self._lock:
            recs = self.outbox.pending(limit=max_records, max_priority=max_priority)
        n = 0
        for r in recs:
            info = self.c.publish(up_topic(self.farm), r.frame, qos=1)
            if info.rc != mqtt.MQTT_ERR_SUCCESS:
                break
            n += 1
            self.bytes_sent += len(r.frame)
        return n

    def close(self) -> None:
        self.c.loop_stop()
        self.c.disconnect()


class CloudMqtt:
    """Cloud side: ingests frames idempotently and publishes acks."""

    def __init__(
        self,
        store_factory: Callable[[], object],
        host: str = "127.0.0.1",
        port: int = 1883,
        username: str | None = None,
        password: str | None = None,
        client_id: str = "flocktwin-cloud",
        farms: str = "+",
        on_record: Callable[[object], None] | None = None,
    ) -> None:
        self._factory = store_factory
        self._on_record = on_record  # e.g. the soft-sync cloud twin; sees each new record once
        self._store = None
        self.rejected = 0
        self.ingested = 0
        self.c = _client(client_id, username, password)
        self.c.on_connect = lambda c, u, f, rc, p: c.subscribe(up_topic(farms), qos=1) if not rc.is_failure else None
        self.c.on_message = self._on_message
        self.c.connect_async(host, port, keepalive=5)
        self.c.loop_start()

    @property
    def store(self):  # created in the network thread: SQLite connections are per thread
        if self._store is None:
            self._store = self._factory()
        return self._store

    def _on_message(self, c, userdata, msg) -> None:
        farm = msg.topic.split("/")[1]
        dec = FrameDecoder()
        msgs = dec.feed(msg.payload)
        for err in dec.errors:
            self.rejected += 1
            log.warning("cloud: rejected payload on %s: %s", msg.topic, err)
        touched = False
        for m in msgs:
            if getattr(m, "farm", None) != farm or not hasattr(m, "seq"):
                self.rejected += 1
                log.warning(
                    "cloud: rejected %s on %s: farm or kind does not match the topic", type(m).__name__, msg.topic
                )
                continue
            try:
                if self.store.ingest(m):
                    self.ingested += 1
                    if self._on_record is not None:
                        try:
                            self._on_record(m)
                        except Exception:  # analytics must never stop ingestion
                            log.exception("cloud: record hook failed for %s#%s", m.stream, m.seq)
                touched = True
            except Exception:  # a store failure must not kill the ingester; the edge resends
                log.exception("cloud: store failed for %s#%s", m.stream, m.seq)
        if touched:
            c.publish(ack_topic(farm), encode(self.store.ack_for(farm)), qos=1)

    def send(self, msg: SetpointPlan | HardSyncRequest | ParameterUpdate) -> None:
        """A plan, hard-sync request or parameter update to one farm's edge (QoS 1)."""
        self.c.publish(down_topic(msg.farm), encode(msg), qos=1)

    def close(self) -> None:
        self.c.loop_stop()
        self.c.disconnect()
