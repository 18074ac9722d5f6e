"""The cloud service: the record store, the MQTT ingester, the cloud twins and the HTTP
application (API and dashboard) in one object.

``CloudService(settings, clock)`` opens the store and brings its schema to the newest
migration (``open``), then ``start`` connects the ingester to the broker (when
``settings.broker`` is set) and serves HTTP on ``settings.listen`` in a thread; ``stop``
ends both; ``run(duration)`` does all three for the command line. Every record the
ingester stores once (``CloudStore``: idempotent on farm, stream and seq) is handed to
``on_record``: the farm is registered if new and its last contact noted, the per-farm
cloud twin is fed (soft sync), and an edge event raises its alert and answers its plan.
What ``on_record`` writes is keyed on the record, and ``open`` replays it over the
stored events, so a service killed between storing a record and acting on it loses
nothing and duplicates nothing when it restarts.
"""

from __future__ import annotations

import errno
import logging
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.engine import Connection

from flocktwin.clock import SystemClock
from flocktwin.cloud import alerts, db, farms, plans, rules
from flocktwin.cloud.auth import Passwords, Role, audit
from flocktwin.cloud.escalation import Escalator, Mailer
from flocktwin.cloud.settings import CloudSettings
from flocktwin.cloud.store import CloudStore, StoreError, check_store
from flocktwin.cloud.twin_sync import TWIN_STREAM, CloudTwinSync
from flocktwin.config.design import HouseDesign
from flocktwin.edge.protocol import Envelope, Event, HourlyStats, Kind, SetpointPlan, Snapshot
from flocktwin.interface import Clock
from flocktwin.twin.params import nominal_params

log = logging.getLogger(__name__)

CONTACT_WRITE_S = 2.0  # a farm's last contact is written at most this often [s]


class ServiceError(RuntimeError):
    """The service cannot start as configured; the message is one line saying why."""


class CloudService:
    """See the module docstring. ``default_design``: the blueprint of farms first heard
    on the link (the settings' preset when None)."""

    def __init__(
        self, settings: CloudSettings, clock: Clock | None = None, default_design: HouseDesign | None = None
    ) -> None:
        self.settings = settings
        self.clock = clock or SystemClock()
        if default_design is None:
            from flocktwin.config import load_preset

            default_design = load_preset(settings.design).design_view()
        self.default_design = default_design
        self.passwords = Passwords(settings.argon2_time_cost, settings.argon2_memory_kib)
        self.engine = db.make_engine(settings.store)
        self.mqtt: Any = None  # CloudMqtt once started with a broker
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._designs: dict[str, HouseDesign] = {}
        self._params: dict[str, np.ndarray] = {}
        self._sync: dict[str, CloudTwinSync] = {}
        self._known: set[str] = set()
        self._contact: dict[str, float] = {}  # the cloud's clock at the last record [s]
        self._contact_written: dict[str, float] = {}
        self._lock = threading.Lock()
        self._direct: CloudStore | None = None
        self.escalator = Escalator(
            Mailer(settings.smtp_host, settings.smtp_port, settings.smtp_sender), settings.public_url
        )
        self._ticker: threading.Thread | None = None
        self._retrainer: threading.Thread | None = None
        self._retrain: Any = None  # retrain.RetrainSchedule, made on first use
        self._stopping = threading.Event()
        self.opened = False
        self.port: int | None = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Check the store, migrate it, register the farms and raise the alerts of what it
        holds (idempotent)."""
        try:
            check_store(self.settings.store)
        except StoreError as exc:
            raise ServiceError(str(exc)) from exc
        try:
            db.upgrade(self.engine)
        except Exception as exc:  # report the cause in one line, not a traceback
            raise ServiceError(f"cannot migrate the store: {type(exc).__name__}: {' '.join(str(exc).split())}") from exc
        self.catch_up()
        self.opened = True

    def catch_up(self) -> None:
        with self.tx() as conn:
            for farm in conn.execute(sa.select(db.watermarks.c.farm).distinct()).scalars():
                farms.ensure_farm(conn, farm, self.default_design, self.clock.now())
                self._known.add(farm)
            rows = conn.execute(
                sa.select(db.records.c.farm, db.records.c.body)
                .where(db.records.c.kind == int(Kind.EVENT))
                .order_by(db.records.c.t)
            )
            import json

            for farm, body in rows:
                ev = json.loads(body)
                alerts.from_event(conn, farm, ev)
                plans.from_event(conn, farm, ev)

    def start(self, http: bool = True) -> None:
        """The ingester (with a broker in the settings) and the HTTP server (``http``)."""
        if not self.opened:
            self.open()
        tls = self._broker_tls()
        if http:
            self._start_http()
        if self.settings.escalation_tick_s > 0:
            self._stopping.clear()
            self._ticker = threading.Thread(target=self._tick_loop, daemon=True, name="cloud-escalation")
            self._ticker.start()
        if self.settings.model_registry is not None:
            self._stopping.clear()
            self._retrainer = threading.Thread(target=self._retrain_loop, daemon=True, name="cloud-retrain")
            self._retrainer.start()
        if self.settings.broker is not None:
            from flocktwin.edge.mqtt import CloudMqtt

            host, port = self.settings.broker_hostport  # type: ignore[misc]
            pw = self.settings.mqtt_password
            self.mqtt = CloudMqtt(
                lambda: CloudStore(self.settings.store),
                host=host,
                port=port,
                username=self.settings.mqtt_username,
                password=None if pw is None else pw.get_secret_value(),
                client_id=self.settings.client_id,
                on_record=self.on_record,
                tls=tls,
            )

    def _broker_tls(self):  # type: ignore[no-untyped-def]
        """The TLS context for an mqtts:// broker (None for plain MQTT), or ServiceError."""
        from flocktwin.edge.mqtt import TlsError, tls_context

        addr, ca = self.settings.broker_address, self.settings.mqtt_ca_file
        if addr is None or not addr.tls:
            if ca is not None:
                raise ServiceError(
                    f"a CA file is given but the broker {self.settings.broker!r} is not mqtts://HOST:PORT"
                )
            return None
        try:
            return tls_context(ca)
        except TlsError as exc:
            raise ServiceError(str(exc)) from exc

    def _start_http(self) -> None:
        import uvicorn

        from flocktwin.cloud.app import create_app

        host, port = self.settings.listen_hostport
        sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            sock.close()
            if exc.errno == errno.EADDRINUSE:
                raise ServiceError(
                    f"HTTP port {port} on {host} is taken; choose another with --listen HOST:PORT"
                ) from exc
            raise ServiceError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from exc
        sock.listen(128)
        self._sock = sock
        self.port = sock.getsockname()[1]
        config = uvicorn.Config(
            create_app(self), log_config=None, log_level="warning", access_log=False, lifespan="off"
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [sock]}, daemon=True, name="cloud-http"
        )
        self._thread.start()
        t_end = time.monotonic() + 20.0
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > t_end:
                raise ServiceError("the HTTP server did not start")
            time.sleep(0.01)

    @property
    def url(self) -> str:
        host, _ = self.settings.listen_hostport
        shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
        return f"http://{shown}:{self.port}"

    def _tick_loop(self) -> None:
        while not self._stopping.wait(self.settings.escalation_tick_s):
            try:
                self.tick()
            except Exception:  # the loop must outlive one bad tick (a store hiccup)
                log.exception("cloud: the escalation tick failed")

    def _retrain_loop(self) -> None:
        while not self._stopping.wait(min(3600.0, 3600.0 * self.settings.retrain_every_h)):
            try:
                self.retrain_if_due()
            except Exception:  # a failed run (no torch, a store hiccup) must not end the service
                log.exception("cloud: retraining failed")

    def tick(self) -> list[tuple[int, str]]:
        """LINK_DOWN for farms silent too long, then escalation of unacknowledged alerts
        (on the service's clock); the notifications sent."""
        now = self.clock.now()
        with self.tx() as conn:
            rules.link_down(conn, now, 3600.0 * self.settings.link_alert_after_h)
            return self.escalator.tick(conn, now)

    def retrain_if_due(self) -> list | None:
        """Weekly retraining (``settings.model_registry``; ``cloud/retrain.py``) when due on
        the service's clock: a version per farm, offered to its edge when the ingester runs.
        The results (``retrain.FarmResult``), or None when not due or not configured."""
        if self.settings.model_registry is None:
            return None
        from flocktwin.cloud import retrain

        if self._retrain is None:
            every = 3600.0 * self.settings.retrain_every_h
            self._retrain = retrain.RetrainSchedule(Path(self.settings.model_registry), every)
        now = self.clock.now()
        if not self._retrain.due(now):
            return None
        self._retrain.last_run = now
        results = retrain.retrain(self.engine, self.settings.model_registry, now, default_design=self.default_design)
        for r in results:
            if r.update is not None and self.mqtt is not None:
                self.mqtt.send(r.update)
        return results

    def stop(self) -> None:
        self._stopping.set()
        if self._ticker is not None:
            self._ticker.join(5)
            self._ticker = None
        if self.mqtt is not None:
            self.mqtt.close()
        if self._server is not None:
            self._server.should_exit = True
            if self._thread is not None:
                self._thread.join(10)
            self._server = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._direct is not None:
            self._direct.close()
            self._direct = None
        self.engine.dispose()

    # ------------------------------------------------------------------ records
    def ingest(self, msg: Envelope) -> bool:
        """Store one record as the ingester does (in-process callers: tests, a study) and
        act on it; True if it was new."""
        return self.ingest_many([msg]) == 1

    def ingest_many(self, msgs: list[Envelope]) -> int:
        """Store records in one transaction, then act on the new ones (in order) in one
        more; the number that were new."""
        with self._lock:
            if self._direct is None:
                self._direct = CloudStore(self.settings.store)
            new = self._direct.ingest_many(list(msgs))
        fresh = [m for m, n in zip(msgs, new, strict=True) if n]
        if fresh:
            with self.tx() as conn:
                for m in fresh:
                    self._act(conn, m)
        return len(fresh)

    def on_record(self, msg: object) -> None:
        """Everything a newly stored record changes (see the module docstring), in one
        transaction (the MQTT ingester calls this per record)."""
        if isinstance(msg, Envelope):
            with self.tx() as conn:
                self._act(conn, msg)

    def _act(self, conn: Connection, msg: Envelope) -> None:
        farm = msg.farm
        now = self.clock.now()
        if farm not in self._known:
            farms.ensure_farm(conn, farm, self.default_design, now)
            self._known.add(farm)
        self._contact[farm] = now
        # the last contact at most every CONTACT_WRITE_S; the last record's time with every
        # hour's statistics and every event (a record of each hour carries the hour's end)
        if now - self._contact_written.get(farm, -np.inf) >= CONTACT_WRITE_S or isinstance(msg, Event | HourlyStats):
            farms.touch(conn, farm, now, msg.t)
            rules.link_up(conn, farm, now)
            self._contact_written[farm] = now
        if self.settings.twin_sync and (
            isinstance(msg, HourlyStats) or (isinstance(msg, Snapshot) and msg.stream == TWIN_STREAM)
        ):
            sync = self._sync.get(farm)
            if sync is None:
                sync = self._sync[farm] = CloudTwinSync(self.design(farm))
            sync.on_message(msg)
        if isinstance(msg, Event):
            body = msg.model_dump(mode="json")
            alerts.from_event(conn, farm, body)
            plans.from_event(conn, farm, body)
            rules.edge_sensor_event(conn, farm, body)
        elif isinstance(msg, HourlyStats):
            body = msg.model_dump(mode="json")
            rules.sensor_faults(conn, farm, self.design(farm), body)
            rules.felt_band(conn, farm, self.design(farm), body, self.age_days(conn, farm, msg.t))
        elif isinstance(msg, Snapshot) and msg.stream == "snapshot":
            # an hour's last record: its histories are in; the threshold rules run on them
            rules.evaluate_hour(conn, farm, self.design(farm), msg.t)

    # ------------------------------------------------------------------ helpers for the API
    @contextmanager
    def tx(self) -> Iterator[Connection]:
        with self.engine.begin() as conn:
            yield conn

    def design(self, farm: str) -> HouseDesign:
        d = self._designs.get(farm)
        if d is None:
            with self.engine.connect() as conn:
                d = farms.design_of(conn, farm) or self.default_design
            self._designs[farm] = d
        return d

    def params(self, farm: str) -> np.ndarray:
        p = self._params.get(farm)
        if p is None:
            p = self._params[farm] = nominal_params(self.design(farm))
        return p

    def forget_design(self, farm: str) -> None:
        self._designs.pop(farm, None)
        self._params.pop(farm, None)

    def link_state(self, farm_row: dict[str, Any]) -> str:
        """``up``, ``down`` or ``never`` from the farm's last contact on the cloud's clock."""
        last = self._contact.get(farm_row["id"], farm_row.get("last_contact"))
        if last is None:
            return "never"
        return "up" if self.clock.now() - last <= self.settings.link_down_after_s else "down"

    def last_contact(self, farm_row: dict[str, Any]) -> float | None:
        return self._contact.get(farm_row["id"], farm_row.get("last_contact"))

    def synced_farms(self) -> list[str]:
        """The farms with a cloud twin (soft sync) in this process."""
        return sorted(self._sync)

    def sync_summary(self, farm: str) -> tuple[dict, dict]:
        s = self._sync.get(farm)
        return ({}, {}) if s is None else (s.summary(farm), s.summary(farm, which="model"))

    def deliver(self, plan: SetpointPlan) -> bool:
        """Send an accepted plan to the farm's edge (QoS 1); False without an ingester."""
        if self.mqtt is None:
            return False
        self.mqtt.send(plan)
        return True

    # ------------------------------------------------------------------ users
    def create_user(
        self,
        conn: Connection,
        username: str,
        password: str,
        role: Role,
        farm_ids: list[str] | None = None,
        full_name: str = "",
        email: str = "",
    ) -> int:
        if len(password) < self.settings.min_password_length:
            raise ValueError(f"the password must have at least {self.settings.min_password_length} characters")
        res = conn.execute(
            sa.insert(db.users).values(
                username=username,
                password_hash=self.passwords.hash(password),
                role=role.value,
                full_name=full_name,
                email=email,
                created_at=self.clock.now(),
            )
        )
        uid = int(res.inserted_primary_key[0])
        for f in farm_ids or []:
            farms.grant(conn, uid, f)
        return uid

    def ensure_admin(self, password: str, username: str = "admin", reset: bool = True) -> bool:
        """The admin user with this password: created if missing (True), else its
        password reset to this one when ``reset`` (audited either way)."""
        if len(password) < self.settings.min_password_length:
            raise ValueError(f"the admin password must have at least {self.settings.min_password_length} characters")
        with self.tx() as conn:
            row = conn.execute(sa.select(db.users.c.id).where(db.users.c.username == username)).first()
            now = self.clock.now()
            if row is None:
                uid = self.create_user(conn, username, password, Role.ADMIN)
                audit(conn, now, None, "user.create", f"user/{username}", {"role": "admin", "by": "service start"},
                      username="service")  # fmt: skip
                log.info("created the admin user %r (id %d)", username, uid)
                return True
            if reset:
                conn.execute(
                    sa.update(db.users)
                    .where(db.users.c.id == row.id)
                    .values(password_hash=self.passwords.hash(password), role=Role.ADMIN.value, disabled=False)
                )
                audit(conn, now, None, "user.password_reset", f"user/{username}", {"by": "service start"},
                      username="service")  # fmt: skip
        return False

    def register_farm(
        self, farm: str, name: str | None = None, design: HouseDesign | None = None, conn: Connection | None = None
    ) -> bool:
        """A farm with its blueprint before its edge is heard; True if new."""
        farms.check_farm_id(farm)

        def go(c: Connection) -> bool:
            new = farms.ensure_farm(c, farm, design or self.default_design, self.clock.now(), name)
            if not new and design is not None:
                c.execute(
                    sa.update(db.houses)
                    .where(db.houses.c.farm_id == farm, db.houses.c.id == farms.DEFAULT_HOUSE)
                    .values(design_json=design.model_dump_json(), name=design.name)
                )
            if name is not None:
                c.execute(sa.update(db.farms).where(db.farms.c.id == farm).values(name=name))
            return new

        if conn is not None:
            new = go(conn)
        else:
            with self.tx() as c:
                new = go(c)
        self._known.add(farm)
        self.forget_design(farm)
        return new

    def age_days(self, conn: Connection, farm: str, t: float | None) -> float | None:
        """The flock's age at records' time ``t`` (now: the last record): from the flock on
        record, else from the latest twin snapshot. [d]"""
        from flocktwin.cloud import readings

        if t is None:
            t = readings.last_record_t(conn, farm)
        fl = farms.current_flock(conn, farm)
        if fl is not None and t is not None:
            return max((t - fl["placed_at"]) / 86400.0, 0.0)
        snap = readings.latest(conn, farm, TWIN_STREAM)
        if snap is not None and "age_days" in snap["state"]:
            return float(snap["state"]["age_days"])
        return None

    # ------------------------------------------------------------------ command line
    def run(self, duration_s: float = 0.0) -> None:
        """Start, serve until ``duration_s`` passed (0: until KeyboardInterrupt), stop."""
        self.start()
        t0 = time.monotonic()
        try:
            while duration_s <= 0 or time.monotonic() - t0 < duration_s:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()
