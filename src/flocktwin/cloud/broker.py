"""An embedded MQTT broker (amqtt, in-process) for a first run without Mosquitto.

Production and CI use Mosquitto; this default lets `flocktwin cloud --embedded-broker`
and the MQTT tests run on a machine that has no broker installed.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time

log = logging.getLogger(__name__)


class EmbeddedBroker:
    """amqtt broker on 127.0.0.1:``port`` in a background thread; ``kill()`` stops it."""

    def __init__(self, port: int, host: str = "127.0.0.1", start_timeout_s: float = 15.0) -> None:
        self.port = port
        self.host = host
        t_end = time.monotonic() + start_timeout_s
        while True:
            try:
                self._start()
                return
            except OSError as exc:  # the port may still be held by a broker that just stopped
                if time.monotonic() > t_end:
                    raise RuntimeError(f"embedded broker could not bind {host}:{port}: {exc}") from exc
                time.sleep(0.25)

    def _start(self) -> None:
        from amqtt.broker import Broker

        self._loop = asyncio.new_event_loop()
        cfg = {"listeners": {"default": {"type": "tcp", "bind": f"{self.host}:{self.port}"}}}
        # build the broker (and import its plugins) in the calling thread: CPython 3.11.7 can
        # fail with "AST constructor recursion depth mismatch" when two threads compile at once
        self._broker = Broker(cfg, loop=self._loop)
        started = threading.Event()
        errors: list[BaseException] = []

        def run() -> None:
            asyncio.set_event_loop(self._loop)
            try:
                self._loop.run_until_complete(self._broker.start())
            except BaseException as exc:  # reported to the caller below
                errors.append(exc)
                started.set()
                return
            started.set()
            self._loop.run_forever()

        self._thread = threading.Thread(target=run, daemon=True, name="embedded-mqtt")
        self._thread.start()
        started.wait(10)
        if errors:
            self._loop.close()
            raise OSError(f"embedded broker failed to start: {errors[0]}")
        # Broker.start() returns once its listeners are bound; no probe connection needed
        # (a bare TCP probe makes amqtt log an error)

    def kill(self) -> None:
        if self._broker is not None and self._loop.is_running():
            fut = asyncio.run_coroutine_threadsafe(self._broker.shutdown(), self._loop)
            try:
                fut.result(12)  # amqtt waits up to 5 s for its broadcast loop
            except Exception as exc:  # shutting down anyway; a stuck session must not block the caller
                log.warning("embedded broker did not shut down cleanly: %r", exc)
            self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)

    def wait(self) -> None:
        self._thread.join(5)
