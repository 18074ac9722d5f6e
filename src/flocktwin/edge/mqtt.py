"""MQTT transport for the sync protocol and the Sparkplug live data (paho-mqtt 2.x).

Topics: the edge publishes frames on ``flocktwin/<farm>/up``; the cloud acknowledges on
``flocktwin/<farm>/ack`` with its stored watermark and sends plans, hard-sync requests
and parameter updates on ``flocktwin/<farm>/down``; live data follows Sparkplug B on
``spBv1.0/<group>/...``. The acknowledgement is the cloud's stored watermark, which alone
lets the edge delete records from its outbox (a PUBACK only proves the broker got the
message).

Two clients per edge, because the two jobs need different sessions:

- ``HistoryClient`` (client id ``edge-<farm>``): a persistent session (clean session
  false), QoS 1, so that acks and commands queued during an outage are delivered;
- ``SparkplugClient`` (client id ``spb-<group>-<node>``): a clean session, as Sparkplug
  3.0 requires, whose NDEATH will is set again before every CONNECT with the next bdSeq,
  which subscribes to its NCMD topic before it announces the session (and the birth).

Both authenticate with the farm id as the broker username (the shipped ACL keys every
farm's topics on it, ``deploy/mosquitto/flocktwin.acl``). Both reconnect by themselves;
control never waits on them.

TLS (``mqtts://HOST:8883``, :func:`parse_broker`, :func:`tls_context`): the broker's
certificate chain and host name are verified against the given CA file (or the system's
trust store without one); a failed verification is reported as such (not as "no broker"),
once per change, like a refused login.
"""

from __future__ import annotations

import logging
import os
import socket
import ssl
import threading
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import paho.mqtt.client as mqtt

from flocktwin.clock import SystemClock
from flocktwin.edge.outbox import Outbox, PendingRecord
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
from flocktwin.edge.retry import RetrySchedule
from flocktwin.edge.transport import LiveHooks, LiveSessionUp, NodeCommand, Publish
from flocktwin.interface import Clock

log = logging.getLogger(__name__)


def up_topic(farm: str) -> str:
    return f"flocktwin/{farm}/up"


def ack_topic(farm: str) -> str:
    return f"flocktwin/{farm}/ack"


def down_topic(farm: str) -> str:
    return f"flocktwin/{farm}/down"


DOWN_KINDS = (SetpointPlan, HardSyncRequest, ParameterUpdate)


@dataclass(frozen=True)
class BrokerAddress:
    """Where the broker listens, and whether the connection is TLS."""

    host: str
    port: int
    tls: bool = False

    def __str__(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"


def parse_broker(value: str) -> BrokerAddress:
    """``HOST:PORT``, ``mqtt://HOST[:PORT]`` (port 1883) or ``mqtts://HOST[:PORT]`` (TLS,
    port 8883) -> :class:`BrokerAddress`; raises ValueError saying what is wrong."""
    scheme, sep, rest = value.partition("://")
    if not sep:
        scheme, rest = "", value
    elif scheme not in ("mqtt", "mqtts"):
        raise ValueError(f"broker {value!r}: use HOST:PORT, mqtt://HOST:PORT or mqtts://HOST:PORT")
    rest = rest.rstrip("/")
    if rest.endswith("]") or ":" not in rest:  # no port: [::1] or a bare host
        host, port = rest, ""
    else:
        host, _, port = rest.rpartition(":")
    if not port:
        if not scheme:
            raise ValueError(f"broker {value!r} must be HOST:PORT (or mqtts://HOST:PORT for TLS)")
        port = "8883" if scheme == "mqtts" else "1883"
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"broker {value!r}: the port must be a number in 1-65535 and the host given")
    return BrokerAddress(host.strip("[]"), int(port), scheme == "mqtts")


class TlsError(ValueError):
    """A CA, certificate or key file that cannot be used; the message names it."""


class _RecordingSocket(ssl.SSLSocket):
    """Keeps the reason of a failed handshake on its context: paho's connect-fail callback
    is given no exception, and "no broker answers" would hide a refused certificate."""

    def do_handshake(self, block: bool = False) -> None:
        failures = self.context.failures  # type: ignore[attr-defined]
        try:
            super().do_handshake(block)
        except OSError as exc:  # SSLError, or a plain MQTT port that never answers the hello
            failures[threading.get_ident()] = exc  # each paho client has its own network thread
            raise
        failures.pop(threading.get_ident(), None)


class _RecordingContext(ssl.SSLContext):
    sslsocket_class = _RecordingSocket
    ca_file: str | None = None
    failures: dict[int, OSError]


def tls_context(
    ca_file: str | None = None, cert_file: str | None = None, key_file: str | None = None
) -> ssl.SSLContext:
    """A client TLS context (TLS >= 1.2) that verifies the broker's certificate and host
    name against ``ca_file`` (PEM; the system's trust store when None), optionally with a
    client certificate. Raises :class:`TlsError` naming an unusable file."""
    ctx = _RecordingContext(ssl.PROTOCOL_TLS_CLIENT)  # CERT_REQUIRED and check_hostname
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.ca_file, ctx.failures = ca_file, {}
    try:
        if ca_file is None:
            ctx.load_default_certs()
        else:
            ctx.load_verify_locations(cafile=ca_file)
    except FileNotFoundError as exc:
        raise TlsError(f"no CA file {ca_file!r}") from exc
    except (ssl.SSLError, OSError) as exc:
        raise TlsError(f"the CA file {ca_file!r} holds no PEM certificate ({exc.strerror or exc})") from exc
    if cert_file is not None:
        try:
            ctx.load_cert_chain(cert_file, key_file)
        except FileNotFoundError as exc:
            raise TlsError(f"no client certificate or key file ({cert_file!r}, {key_file!r})") from exc
        except (ssl.SSLError, OSError) as exc:
            raise TlsError(f"the client certificate {cert_file!r} or its key cannot be used ({exc})") from exc
    return ctx


def _connect_problem(host: str, port: int, tls: ssl.SSLContext | None) -> str:
    """Why a connection attempt failed, as far as the client can tell."""
    failure = getattr(tls, "failures", {}).get(threading.get_ident())  # paho calls this in its thread
    if failure is None:
        return f"no MQTT broker answers at {host}:{port}"
    if isinstance(failure, ssl.SSLCertVerificationError):
        ca = getattr(tls, "ca_file", None)
        by = f"the CA file {ca}" if ca else "the system's trust store"
        return (
            f"the broker at {host}:{port} failed TLS verification against {by}:"
            f" {failure.verify_message or failure.reason} (is it the CA that signed the broker's certificate,"
            f" and does the certificate name {host}?)"
        )
    if isinstance(failure, ssl.SSLError):
        return f"the TLS handshake with {host}:{port} failed: {failure.reason or failure} (is it a TLS listener?)"
    why = f"{type(failure).__name__}: {failure}"
    return f"the broker at {host}:{port} completed no TLS handshake ({why}): is it a TLS listener?"


def _client(
    client_id: str,
    username: str | None,
    password: str | None,
    clean: bool,
    tls: ssl.SSLContext | None = None,
) -> mqtt.Client:
    c = mqtt.Client(
        mqtt.CallbackAPIVersion.VERSION2,
        client_id=client_id,
        clean_session=clean,
        protocol=mqtt.MQTTv311,
        reconnect_on_failure=True,
    )
    if username is not None:
        c.username_pw_set(username, password)
    if tls is not None:
        c.tls_set_context(tls)
        c.tls_insecure_set(False)  # the host name is checked (by the context, PROTOCOL_TLS_CLIENT)
        failures = getattr(tls, "failures", None)
        if failures is not None:  # each attempt starts clean: a broker down now is not a bad certificate
            c.on_pre_connect = lambda client, userdata: failures.pop(threading.get_ident(), None)
    c.reconnect_delay_set(min_delay=0.1, max_delay=2.0)
    c.max_inflight_messages_set(100)
    c.max_queued_messages_set(0)
    return c


class _Status:
    """Why a client is not connected, logged once per change (a refused login would
    otherwise log every reconnect attempt)."""

    def __init__(self, who: str, where: str) -> None:
        self.who, self.where = who, where
        self.problem: str | None = None
        self.ever_connected = False

    def set(self, problem: str | None) -> None:
        if problem is not None and problem != self.problem:
            log.warning("%s: %s", self.who, problem)
        self.problem = problem


class HistoryClient:
    """The reliable history session: publishes outbox records, receives acks and commands.

    With ``outbox`` given, acks are applied to it in the network thread (standalone use,
    with ``flush``); without, they are queued in ``inbox`` for the gateway beside the
    cloud's commands.
    """

    def __init__(
        self,
        farm: str,
        host: str = "127.0.0.1",
        port: int = 1883,
        username: str | None = None,
        password: str | None = None,
        outbox: Outbox | None = None,
        clock: Clock | None = None,
        start: bool = True,
        tls: ssl.SSLContext | None = None,
    ) -> None:
        self.outbox = outbox
        self.farm = farm
        self.host, self.port = host, port
        self.connected = threading.Event()
        self.acks = 0
        self.bytes_sent = 0  # frame bytes handed to the broker (history, not live data)
        self.rejected_down = 0
        self.inbox: deque = deque(maxlen=10_000)  # cloud -> edge messages for the control loop
        self.status = _Status(f"edge {farm} history", f"{host}:{port}")
        self._retry = RetrySchedule(initial_s=5.0, max_s=60.0)
        self._clock = clock or SystemClock()
        self._lock = threading.Lock()
        self.c = _client(f"edge-{farm}", username, password, clean=False, tls=tls)
        self.c.on_connect = self._on_connect
        self.c.on_connect_fail = lambda c, u: self.status.set(_connect_problem(host, port, tls))
        self.c.on_disconnect = self._on_disconnect
        self.c.on_message = self._on_message
        if start:
            self.start()

    def start(self) -> None:
        self.c.connect_async(self.host, self.port, keepalive=5)
        self.c.loop_start()

    def _on_connect(self, c, userdata, flags, rc, props) -> None:
        if rc.is_failure:
            self.status.set(f"the broker at {self.host}:{self.port} refused the connection: {rc}")
            return
        c.subscribe([(ack_topic(self.farm), 1), (down_topic(self.farm), 1)])
        self.status.set(None)
        self.status.ever_connected = True
        self.connected.set()

    def _on_disconnect(self, c, userdata, flags, rc, props) -> None:
        self.connected.clear()

    def publish(self, frame: bytes) -> bool:
        """One frame at QoS 1; False if the session is down or paho refused it."""
        if not self.connected.is_set():
            return False
        if self.c.publish(up_topic(self.farm), frame, qos=1).rc != mqtt.MQTT_ERR_SUCCESS:
            return False
        self.bytes_sent += len(frame)
        return True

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
        self.acks += 1
        if self.outbox is None:
            self.inbox.append(ack)
            return
        with self._lock:
            self.outbox.on_ack(ack)
            self._retry.on_ack(ack, self._clock.monotonic())

    def flush(self, max_records: int = 500, max_priority: int = 9) -> int:
        """Standalone use: publish up to ``max_records`` pending records of priority <=
        ``max_priority`` that are not waiting for a re-send. Returns the count."""
        if self.outbox is None:
            raise RuntimeError("flush needs the outbox; the gateway publishes records itself")
        if not self.connected.is_set() or max_records <= 0:
            return 0
        now = self._clock.monotonic()
        with self._lock:
            recs = self.outbox.pending(limit=max_records + len(self._retry), max_priority=max_priority)
        n = 0
        for r in recs:
            if n >= max_records:
                break
            if not self._retry.due((r.stream, r.seq), now):
                continue
            if not self.publish(r.frame):
                break
            with self._lock:
                self._retry.sent((r.stream, r.seq), now)
            n += 1
        return n

    def close(self) -> None:
        self.c.disconnect()
        self.c.loop_stop()


class SparkplugClient:
    """The live session: clean session, the NDEATH will renewed before every CONNECT."""

    def __init__(
        self,
        group: str,
        node: str,
        hooks: LiveHooks,
        host: str = "127.0.0.1",
        port: int = 1883,
        username: str | None = None,
        password: str | None = None,
        keepalive_s: int = 5,
        clock: Clock | None = None,
        tls: ssl.SSLContext | None = None,
    ) -> None:
        self.hooks = hooks
        self._clock = clock or SystemClock()
        self.host, self.port = host, port
        self.session = 0  # the live session's number, 0 while it is down
        self._next_session = 0
        self._ncmd_mid: int | None = None
        self.inbox: deque = deque(maxlen=1000)
        self.status = _Status(f"edge {node} Sparkplug", f"{host}:{port}")
        self.c = _client(f"spb-{group}-{node}", username, password, clean=True, tls=tls)
        # the will must change with every CONNECT (bdSeq + 1), and only a CONNECT that is
        # really sent may use up a number: the socket-open hook runs after the TCP
        # connection is made and right before paho sends CONNECT
        self.c.on_socket_open = self._on_socket_open
        self.c.on_connect = self._on_connect
        self.c.on_connect_fail = lambda c, u: self.status.set(_connect_problem(host, port, tls))
        self.c.on_subscribe = self._on_subscribe
        self.c.on_disconnect = self._on_disconnect
        self.c.on_message = self._on_message
        self.c.connect_async(host, port, keepalive=keepalive_s)
        self.c.loop_start()

    def _on_socket_open(self, c, userdata, sock) -> None:
        t, payload, qos, retain = self.hooks.will(int(self._clock.now() * 1000))
        c.will_set(t, payload, qos=qos, retain=retain)

    def _on_connect(self, c, userdata, flags, rc, props) -> None:
        if rc.is_failure:
            self.status.set(f"the broker at {self.host}:{self.port} refused the connection: {rc}")
            return
        self.status.set(None)
        self.status.ever_connected = True
        _, self._ncmd_mid = c.subscribe(self.hooks.ncmd_topic, qos=1)

    def _on_subscribe(self, c, userdata, mid, reason_codes, props) -> None:
        # announce the session only once the broker has the NCMD subscription: a birth
        # must never precede it (a rebirth request could be missed)
        if mid == self._ncmd_mid and not any(r.is_failure for r in reason_codes):
            self._next_session += 1
            self.session = self._next_session
            self.inbox.append(LiveSessionUp(self.session))
        elif mid == self._ncmd_mid:
            self.status.set(f"the broker refused the subscription to {self.hooks.ncmd_topic}")

    def _on_disconnect(self, c, userdata, flags, rc, props) -> None:
        self.session = 0

    def _on_message(self, c, userdata, msg) -> None:
        if msg.topic == self.hooks.ncmd_topic:
            self.inbox.append(NodeCommand(bytes(msg.payload)))

    def publish(self, msg: Publish) -> bool:
        if not self.session:
            return False
        t, payload, qos, retain = msg
        return self.c.publish(t, payload, qos=qos, retain=retain).rc == mqtt.MQTT_ERR_SUCCESS

    def close(self, death: Publish | None, timeout_s: float = 2.0) -> None:
        """NDEATH first (a DISCONNECT makes the broker drop the will), then DISCONNECT."""
        if death is not None and self.session:
            t, payload, qos, retain = death
            info = self.c.publish(t, payload, qos=qos, retain=retain)
            try:
                info.wait_for_publish(timeout_s)
            except (RuntimeError, ValueError) as exc:  # the connection dropped meanwhile
                log.warning("sparkplug: NDEATH not confirmed before disconnect: %s", exc)
        self.c.disconnect()
        self.c.loop_stop()


class MqttTransport:
    """:class:`flocktwin.edge.transport.Transport` over MQTT: a history client and, once
    started, a Sparkplug client."""

    def __init__(
        self,
        farm: str,
        host: str = "127.0.0.1",
        port: int = 1883,
        username: str | None = None,
        password: str | None = None,
        group: str = "flocktwin",
        clock: Clock | None = None,
        tls: ssl.SSLContext | None = None,
    ) -> None:
        self.farm, self.group = farm, group
        self._clock = clock or SystemClock()
        self._args = (host, port, username, password)
        self._tls = tls
        self.history = HistoryClient(farm, host, port, username, password, outbox=None, start=False, tls=tls)
        self.live: SparkplugClient | None = None

    @property
    def history_bytes(self) -> int:
        return self.history.bytes_sent

    def start(self, live: LiveHooks) -> None:
        host, port, user, pw = self._args
        self.history.start()
        self.live = SparkplugClient(self.group, self.farm, live, host, port, user, pw, clock=self._clock, tls=self._tls)

    def history_up(self) -> bool:
        return self.history.connected.is_set()

    def live_session(self) -> int:
        return 0 if self.live is None else self.live.session

    def publish_record(self, rec: PendingRecord) -> bool:
        return self.history.publish(rec.frame)

    def publish_live(self, msg: Publish) -> bool:
        return self.live is not None and self.live.publish(msg)

    def poll(self) -> list[object]:
        out: list[object] = []
        for q in (self.history.inbox, self.live.inbox if self.live else None):
            while q:
                out.append(q.popleft())
        return out

    def problem(self) -> str | None:
        return self.history.status.problem or (self.live.status.problem if self.live else None)

    def ever_connected(self) -> bool:
        return self.history.status.ever_connected

    def close(self, death: Publish | None, timeout_s: float = 2.0) -> None:
        if self.live is not None:
            self.live.close(death, timeout_s)
        self.history.close()


def cloud_client_id() -> str:
    """A client id no other cloud process shares: two clouds on one broker with one fixed
    id would take each other's session over in turn, silently."""
    return f"flocktwin-cloud-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


class CloudMqtt:
    """Cloud side: ingests frames idempotently and publishes acks.

    ``client_id`` None picks a unique id with a clean session (a restarted cloud misses
    nothing: the edge re-sends what was not acknowledged); a fixed id keeps a persistent
    session across restarts, and must then be unique per cloud process.
    """

    def __init__(
        self,
        store_factory: Callable[[], object],
        host: str = "127.0.0.1",
        port: int = 1883,
        username: str | None = None,
        password: str | None = None,
        client_id: str | None = None,
        farms: str = "+",
        on_record: Callable[[object], None] | None = None,
        tls: ssl.SSLContext | None = None,
    ) -> None:
        self._factory = store_factory
        self._on_record = on_record  # e.g. the soft-sync cloud twin; sees each new record once
        self._store = None
        self.rejected = 0
        self.ingested = 0
        self.store_failures = 0
        self.disconnects = 0
        self.client_id = client_id or cloud_client_id()
        self._closing = False
        self.status = _Status(f"cloud {self.client_id}", f"{host}:{port}")
        self._farms = farms
        self.c = _client(self.client_id, username, password, clean=client_id is None, tls=tls)
        self.c.on_connect = self._on_connect
        self.c.on_connect_fail = lambda c, u: self.status.set(_connect_problem(host, port, tls))
        self.c.on_disconnect = self._on_disconnect
        self.c.on_message = self._on_message
        self.c.connect_async(host, port, keepalive=5)
        self.c.loop_start()

    def _on_connect(self, c, userdata, flags, rc, props) -> None:
        if rc.is_failure:
            self.status.set(f"the broker refused the connection: {rc}")
            return
        self.status.set(None)
        self.status.ever_connected = True
        c.subscribe(up_topic(self._farms), qos=1)

    def _on_disconnect(self, c, userdata, flags, rc, props) -> None:
        if self.status.ever_connected and not self._closing:
            self.disconnects += 1
            # a broker drops a session whose client id another client takes over
            log.warning("cloud %s: disconnected (%s), reconnecting", self.client_id, rc)

    @property
    def store(self):  # created in the network thread: SQLite connections are per thread
        if self._store is None:
            self._store = self._factory()
        return self._store

    def _store_failed(self, what: str) -> None:
        self.store_failures += 1
        if self.store_failures == 1:
            log.exception("cloud: store failed for %s; the edge re-sends (further failures counted)", what)
        elif self.store_failures % 1000 == 0:
            log.warning("cloud: %d store failures so far", self.store_failures)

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
                self._store_failed(f"{m.stream}#{m.seq}")
        if touched:
            try:
                c.publish(ack_topic(farm), encode(self.store.ack_for(farm)), qos=1)
            except Exception:
                self._store_failed(f"the ack of {farm}")

    def send(self, msg: SetpointPlan | HardSyncRequest | ParameterUpdate) -> None:
        """A plan, hard-sync request or parameter update to one farm's edge (QoS 1)."""
        self.c.publish(down_topic(msg.farm), encode(msg), qos=1)

    def close(self) -> None:
        self._closing = True
        self.c.disconnect()
        self.c.loop_stop()
