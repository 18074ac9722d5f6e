"""MQTT transport for the sync protocol (paho-mqtt 2.x, QoS 1, persistent sessions).

Topics: the edge publishes frames on ``flocktwin/<farm>/up``; the cloud acknowledges on
``flocktwin/<farm>/ack`` with its stored watermark, which alone lets the edge delete
records from its outbox (a PUBACK only proves the broker got the message). Both sides
keep their sessions (clean_session=False) and reconnect by themselves; control never
waits on this link.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import paho.mqtt.client as mqtt

from flocktwin.edge.outbox import Outbox
from flocktwin.edge.protocol import Ack, FrameDecoder, ProtocolError, decode, encode

log = logging.getLogger(__name__)


def up_topic(farm: str) -> str:
    return f"flocktwin/{farm}/up"


def ack_topic(farm: str) -> str:
    return f"flocktwin/{farm}/ack"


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
    ) -> None:
        self.outbox = outbox
        self.farm = farm
        self.connected = threading.Event()
        self.acks = 0
        self._lock = threading.Lock()
        self.c = _client(f"edge-{farm}", username, password)
        self.c.on_connect = self._on_connect
        self.c.on_disconnect = lambda c, u, f, rc, p: self.connected.clear()
        self.c.on_message = self._on_message
        self.c.connect_async(host, port, keepalive=5)
        self.c.loop_start()

    def _on_connect(self, c, userdata, flags, rc, props) -> None:
        if rc.is_failure:
            log.warning("edge %s: broker refused the connection: %s", self.farm, rc)
            return
        c.subscribe(ack_topic(self.farm), qos=1)
        self.connected.set()

    def _on_message(self, c, userdata, msg) -> None:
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

    def flush(self, max_records: int = 500) -> int:
        """Publish up to ``max_records`` pending records (oldest, most important first)."""
        if not self.connected.is_set():
            return 0
        with self._lock:
            recs = self.outbox.pending(limit=max_records)
        n = 0
        for r in recs:
            info = self.c.publish(up_topic(self.farm), r.frame, qos=1)
            if info.rc != mqtt.MQTT_ERR_SUCCESS:
                break
            n += 1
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
    ) -> None:
        self._factory = store_factory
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
                touched = True
            except Exception:  # a store failure must not kill the ingester; the edge resends
                log.exception("cloud: store failed for %s#%s", m.stream, m.seq)
        if touched:
            c.publish(ack_topic(farm), encode(self.store.ack_for(farm)), qos=1)

    def close(self) -> None:
        self.c.loop_stop()
        self.c.disconnect()
