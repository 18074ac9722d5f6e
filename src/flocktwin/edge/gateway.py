"""The edge gateway process loop (``flocktwin edge``).

Until the field-protocol issue lands, the gateway drives an in-process testbed house on an
accelerated clock: every control interval the local controller acts (it never waits for
the cloud), every simulated hour the 1-Hz stream becomes edge records in the durable
outbox, and the MQTT link flushes whatever the cloud has not acknowledged. Stopping or
killing the process loses nothing that was committed to the outbox.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flocktwin.config.models import HouseConfig
from flocktwin.control import load_controller
from flocktwin.control.base import controller_context
from flocktwin.edge.mqtt import EdgeMqtt
from flocktwin.edge.outbox import Outbox
from flocktwin.edge.protocol import encode
from flocktwin.edge.records import hour_records
from flocktwin.testbed.house import make_house

log = logging.getLogger(__name__)


@dataclass
class GatewayStats:
    hours: int = 0
    records: int = 0
    control_steps: int = 0
    flushed: int = 0


def run_gateway(
    cfg: HouseConfig,
    farm: str,
    outbox_path: Path,
    host: str,
    port: int,
    hours: float,
    speed: float,
    controller: str = "curve",
    username: str | None = None,
    password: str | None = None,
    drain_s: float = 10.0,
    on_hour: Callable[[GatewayStats], None] | None = None,
) -> GatewayStats:
    """Run the gateway for ``hours`` simulated hours at ``speed`` x real time."""
    house = make_house(cfg)
    ctl = load_controller(controller)
    ctl.reset(controller_context(house))
    interval = float(getattr(ctl, "control_interval_s", 60.0))
    names = [s.name for s in house.spec.measurements if s.name not in ("lights", "age_days")]
    idx = np.array([i for i, s in enumerate(house.spec.measurements) if s.name in names])
    ob = Outbox(outbox_path)
    link = EdgeMqtt(ob, farm, host=host, port=port, username=username, password=password)
    st = GatewayStats()
    state: dict = {}
    y = house.advance({}, 1.0)
    wall0 = time.monotonic()
    epoch = time.time()
    try:
        for _ in range(int(hours)):
            rows, ts = [], []
            for _ in range(int(3600 / interval)):
                u = ctl.step(house.t, y.latest())
                st.control_steps += 1
                y = house.advance(u, interval)
                rows.append(y.values[:, idx])
                ts.append(y.t)
            t = np.concatenate(ts)
            for stream, prio, kind, build in hour_records(farm, names, t, np.vstack(rows), epoch, state):
                ob.put(stream, prio, int(kind), time.time(), lambda s, b=build: encode(b(s)))
                st.records += 1
            st.hours += 1
            st.flushed += link.flush()
            if on_hour is not None:
                on_hour(st)
            # hold the accelerated clock
            target = wall0 + st.hours * 3600.0 / speed
            while time.monotonic() < target:
                st.flushed += link.flush()
                time.sleep(min(0.2, max(target - time.monotonic(), 0.0)))
        t_end = time.monotonic() + drain_s
        while ob.count() and time.monotonic() < t_end:
            st.flushed += link.flush()
            time.sleep(0.2)
    finally:
        link.close()
        ob.close()
    return st
