"""Helpers of the edge-over-Modbus tests (no tests here): ``flocktwin barn`` and
``flocktwin edge`` as processes, and a controller that asks for more than the equipment
has (loaded by module path, as a user's plug-in is)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from flocktwin.control import Controller

TESTS = Path(__file__).resolve().parent

#: what ``OverLimitController`` asks for, and what the edge may command: the default
#: blueprint's 436 kW of heat (the register map allows 1000 kW), 0-100 % for the rest
OVER_LIMIT = {"heater": 10_000.0, "fan_sidewall": 150.0, "pad": -3.0, "inlet": 33.3, "fan_tunnel": 0.0}
CLIPPED = {"heater": 436.0, "fan_sidewall": 100.0, "pad": 0.0, "inlet": 33.3, "fan_tunnel": 0.0}


class OverLimitController(Controller):
    """Every step: heat far above the installed capacity, fans above 100 %, pads below 0."""

    control_interval_s = 10.0

    def step(self, t_s, y):
        return dict(OVER_LIMIT)


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "flocktwin.cli", *args]


def env() -> dict[str, str]:
    """The test folder on the path (the plug-in controller), no colour, no buffering."""
    path = os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, "PYTHONUNBUFFERED": "1", "NO_COLOR": "1", "COLUMNS": "400"}


class BarnCli:
    """``flocktwin barn --listen 127.0.0.1:0`` (a free port, read from its first line)."""

    def __init__(self, speed: float, hours: float) -> None:
        self.proc = subprocess.Popen(
            cli("barn", "--listen", "127.0.0.1:0", "--speed", f"{speed:g}", "--hours", f"{hours:g}"),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env(),
        )
        line = self.proc.stdout.readline()  # type: ignore[union-attr]
        if "Modbus TCP on" not in line:
            self.proc.kill()
            raise RuntimeError(f"the barn did not start: {line!r} {self.proc.stderr.read()[-3000:]}")  # type: ignore[union-attr]
        self.port = int(line.split("Modbus TCP on", 1)[1].split(",")[0].rsplit(":", 1)[1])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.communicate(timeout=10)


def free_port() -> int:
    """A TCP port nobody listens on (bound, then released)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
