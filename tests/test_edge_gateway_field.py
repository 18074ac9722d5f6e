"""EdgeGateway with a field plant (``plant_paced``): the plant keeps its own time, as a barn
over Modbus does; its health events go into the outbox, capped per hour. On a SimClock with
the fake transport of tests/test_edge_gateway.py, so every figure is exact."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from flocktwin.clock import SimClock
from flocktwin.edge.gateway import EdgeGateway, GatewayConfig
from flocktwin.edge.outbox import Outbox
from flocktwin.edge.protocol import Event, decode
from flocktwin.interface import Measurements
from test_edge_gateway import DESIGN, MEAS, FakeTransport, TimerPlant


@dataclass(frozen=True)
class Ev:
    t_s: float
    kind: str
    name: str
    detail: str


class BarnLike(TimerPlant):
    """A plant that ends an advance at its first sample at or past the target, like
    ModbusPlant; every ``late_every``-th advance the barn clock runs ``late_s`` past it (an
    edge that was slow to poll). ``events_per_advance`` health events per advance."""

    def __init__(self, late_every: int = 0, late_s: float = 0.0, events_per_advance: int = 0) -> None:
        super().__init__()
        self.late_every, self.late_s, self.events_per_advance = late_every, late_s, events_per_advance
        self.dts: list[float] = []
        self._pending: list[Ev] = []
        self.dead: tuple[float, float] = (0.0, 0.0)  # plant time span in which no write is answered [s]
        self.delivered = True

    def advance(self, u: Mapping[str, float], dt: float) -> Measurements:
        self.dts.append(dt)
        self.delivered = not self.dead[0] <= self.t < self.dead[1]
        extra = self.late_s if self.late_every and len(self.dts) % self.late_every == 0 else 0.0
        y = super().advance(u, dt + extra)
        self._pending += [Ev(self.t, "sensor_fault", "temp_1", "no_data")] * self.events_per_advance
        return Measurements(names=MEAS, t=y.t, values=y.values)

    def drain_events(self) -> list[Ev]:
        out, self._pending = self._pending, []
        return out


class Every10:
    control_interval_s = 10.0

    def step(self, t_s, y):
        return {"heater": 10.0}


def _gw(tmp_path, plant, **cfg):
    clock = SimClock(start=1.7e9)
    tr = FakeTransport(clock, history_up=False)
    ob = Outbox(tmp_path / "edge.db")
    config = GatewayConfig(**({"service_s": 1.0, "drain_s": 0.0} | cfg))
    return EdgeGateway(plant, Every10(), ob, tr, clock, "farm-a", DESIGN, config, plant_paced=True), ob


def test_self_paced_plant_runs_on_its_grid_and_counts_missed_slots(tmp_path):
    # every 5th advance ends 25 s late: the clock passes two more 10-s slots, which are
    # missed (counted, not run late); the next step ends on the grid again
    plant = BarnLike(late_every=5, late_s=25.0)
    gw, ob = _gw(tmp_path, plant)
    st = gw.run(hours=0.5, speed=1.0)
    n = 180  # 1800 s of 10-s slots
    cont = gw.steps.continuity()
    assert cont["scheduled"] == n
    assert st.steps_missed + st.control_steps == n
    assert st.steps_missed > 0 and cont["executed"] == st.control_steps
    # the steps after the first (start at t = 1 s) end on the 10-s grid from t0
    t0 = 1.0
    ends = np.cumsum([t0, *[d + (25.0 if (i + 1) % 5 == 0 else 0.0) for i, d in enumerate(plant.dts[1:])]])
    on_grid = [(e - t0) % 10.0 for i, e in enumerate(ends[1:]) if (i + 1) % 5 != 0]
    assert max(on_grid) < 1e-9
    assert plant.t >= t0 + 1800.0  # the last advance may end late too (its slots left: missed)
    ob.close()


def test_field_events_are_capped_per_hour_and_counted(tmp_path):
    plant = BarnLike(events_per_advance=2)
    gw, ob = _gw(tmp_path, plant, field_events_per_hour=50)
    gw.run(hours=1.0, speed=1.0)
    recs = [decode(r.frame) for r in ob.pending(limit=100_000)]
    ev = [m for m in recs if isinstance(m, Event)]
    field = [m for m in ev if m.code == "FIELD_SENSOR_FAULT"]
    assert len(field) == 50 and field[0].priority == 2 and field[0].detail["name"] == "temp_1"
    sup = [m for m in ev if m.code == "FIELD_EVENTS_SUPPRESSED"]
    # 360 steps of 10 s, 2 events each, plus the start's advance: 722, 50 sent
    assert len(sup) == 1 and sup[0].detail["counts"] == {"sensor_fault": 722 - 50}
    assert gw.stats.field_events == 50 and gw.stats.field_events_suppressed == 672
    ob.close()


def test_undelivered_commands_are_not_continuity(tmp_path):
    """A barn that takes no write for 10 minutes (a lost link): the controller still runs,
    but those 60 steps did not control anything, and continuity says so."""
    plant = BarnLike()
    plant.dead = (600.0, 1200.0)
    gw, ob = _gw(tmp_path, plant)
    st = gw.run(hours=0.5, speed=1.0)
    assert st.control_steps == 180 and st.commands_undelivered == 60
    assert gw.steps.continuity()["executed"] == 120
    ob.close()
