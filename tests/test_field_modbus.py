"""The edge's ModbusPlant: its contract from the map and the blueprint, commands always
within the equipment limits, a barn driven over TCP by the RBC, and a barn that stops
answering or dies: NaN measurements and health events, never an exception and never an old
value presented as a new sample."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from flocktwin.config import load_preset
from flocktwin.control import controller_context, load_controller
from flocktwin.field.barn import Barn, BarnConfig
from flocktwin.field.modbus import ModbusPlant, ModbusPlantConfig, ModbusPlantError, build_spec
from flocktwin.field.registers import decode, encode, load_map, parse_map
from flocktwin.interface import Plant
from flocktwin.testbed.house import make_house
from test_field_support import BarnProcess, edge_loop

MAP = load_map()
DESIGN = load_preset("default").design_view()


def _cfg(days: float = 1.0):
    return load_preset("default", {"scenario": {"days": days}})


def test_spec_from_map_and_blueprint():
    spec = build_spec(MAP, DESIGN)
    cap = DESIGN.equipment.heaters.capacity_kw
    assert cap == 436.0 and MAP.point("heater").max == 1000.0
    assert spec.input("heater").max == cap  # the blueprint's rating, not the map's register limit
    assert [s.name for s in spec.inputs] == ["fan_sidewall", "fan_tunnel", "inlet", "heater", "pad"]
    house = {s.name: s for s in make_house(_cfg()).spec.measurements}
    assert [s.name for s in spec.measurements] == list(house)  # the map carries the whole contract
    for s in spec.measurements:
        h = house[s.name]
        assert s.unit == h.unit
        assert (s.min, s.max) == ((h.min, h.max) if s.name != "pos_heater" else (0.0, 1000.0)), s.name
    csv = MAP.to_csv()
    row = "pad,holding,5,uint16,,0.1,%,rw,command,0.0,100.0"
    assert row in csv
    narrow = parse_map(csv.replace(row, row.replace(",100.0", ",80.0")), "x.csv", "csv")
    assert build_spec(narrow, DESIGN).input("pad").max == 80.0  # a narrower map range wins
    no_hb = "\n".join(ln for ln in MAP.to_csv().splitlines() if not ln.startswith("heartbeat,"))
    with pytest.raises(ModbusPlantError, match="writable holding register 'heartbeat'"):
        ModbusPlant(DESIGN, ModbusPlantConfig(port=1), regmap=parse_map(no_hb, "x.csv", "csv"))


def test_plant_drives_barn_with_the_rbc_and_never_exceeds_the_equipment():
    """The RBC (a 60-s control interval, longer than the barn's 45-s watchdog, so the plant
    must keep the heartbeat within its intervals) drives the barn over TCP for half a barn
    hour: the barn applies exactly the
    (quantised) commands, the plant's samples carry the barn clock, and a request for more
    heat than the heaters have is clipped and counted at the edge, never sent."""
    speed = 600.0
    # the co-simulation guard (30 s, under the 45-s watchdog) holds the barn clock for at most
    # 1 s of wall time when this process stalls (a loaded machine: 45 barn s are 75 ms here
    # at 600x, and a stall that long made the barn fall back); a plant that did not keep the
    # heartbeat within its 60-s intervals would still let it run past the watchdog
    guarded = BarnConfig(port=0, speed=speed, heartbeat_timeout_s=45, max_lead_s=30.0)
    with Barn(_cfg(), guarded).start() as barn:
        plant = ModbusPlant(DESIGN, ModbusPlantConfig(port=barn.address[1], speed=speed))
        assert isinstance(plant, Plant)
        rbc = load_controller("rbc")
        rbc.reset(controller_context(plant.spec, DESIGN))
        st = edge_loop(plant, rbc, until_s=plant.t + 1800.0, interval_s=60.0)
        assert st.nan_rows == 0 and st.steps >= 28
        assert [t.new for t in barn.status().transitions] == ["remote"]  # never a fallback
        assert barn.status().mode == "remote"
        y = plant.advance({"heater": 5000.0, "fan_sidewall": 12.34}, 10.0)
        assert plant.clip_count == 1 and plant.clip_events[-1].applied == 436.0
        y = plant.advance({}, 10.0)
        applied = barn.status().applied
        assert applied["heater"] == 436.0 and applied["fan_sidewall"] == 12.3  # 0.1 % steps
        assert barn.status().refused == {}
        assert np.all(np.diff(y.t) > 0) and y.t[-1] == plant.t
        barn.pause()
        # a held barn clock gives no fresh sample: the interval ends in NaN, marked stale
        y = plant.advance({}, 10.0)
        assert np.isnan(y.values[-1]).all() and set(plant.quality().values()) == {"stale"}
        assert [e.kind for e in plant.drain_events()].count("stale") == 1
        from pymodbus.client import ModbusTcpClient

        c = ModbusTcpClient("127.0.0.1", port=barn.address[1], timeout=2, retries=0)
        c.connect()
        words = c.read_input_registers(0, count=46, device_id=1).registers
        c.close()
        latest = barn._on_loop(barn.core.latest)
        snap = MAP.decode_span("input", 0, words)
        for name in plant.spec.measurements:
            p = MAP.point(name.name)
            assert snap[p.name] == decode(p, encode(p, latest[p.name])), p.name  # the image is the house, rounded


def test_stopped_then_killed_barn_gives_nan_and_events_never_an_exception():
    """A barn process stopped (SIGSTOP: requests time out) and resumed, then killed
    (SIGKILL: connection refused): every interval without an answer ends in NaN, a
    comm_lost and a comm_restored event are raised once each, t keeps advancing, and no
    advance raises or takes much longer than its interval plus one timeout."""
    speed = 600.0
    barn = BarnProcess(days=1.0, speed=speed)
    try:
        plant = ModbusPlant(DESIGN, ModbusPlantConfig(port=barn.port, speed=speed, timeout_s=0.3, reconnect_s=0.2))
        for _ in range(20):
            y = plant.advance({"heater": 100.0}, 10.0)
        assert not np.isnan(y.values[-1]).any() and plant.delivered
        barn.signal(signal.SIGSTOP)
        walls = []
        for _ in range(3):
            t0, w0 = plant.t, time.monotonic()
            y = plant.advance({"heater": 100.0}, 10.0)
            walls.append(time.monotonic() - w0)
            assert np.isnan(y.values[-1]).all() and plant.t == pytest.approx(t0 + 10.0)
        assert max(walls) < 2 * 10.0 / speed + 2 * 0.3 + 0.5
        assert set(plant.quality().values()) == {"comm"}
        barn.signal(signal.SIGCONT)
        for _ in range(60):
            y = plant.advance({"heater": 100.0}, 10.0)
            if not np.isnan(y.values[-1]).all():
                break
        assert not np.isnan(y.values[-1]).any() and set(plant.quality().values()) == {"good"}
        kinds = [e.kind for e in plant.events()]
        assert kinds.count("comm_lost") == 1 and kinds.count("comm_restored") == 1
        barn.kill()
        for _ in range(5):
            t0 = plant.t
            y = plant.advance({"heater": 100.0}, 10.0)
            assert np.isnan(y.values).all() and plant.t == pytest.approx(t0 + 10.0)
            assert not plant.delivered  # the gateway counts such a step as not executed
        lost = [e for e in plant.events() if e.kind == "comm_lost"]
        assert len(lost) == 2 and "127.0.0.1" in lost[-1].detail
        assert plant.event_count == len(plant.events())
    finally:
        barn.kill()


def test_client_never_imports_the_testbed():
    code = "import sys, flocktwin.field.modbus; print(sorted(m for m in sys.modules if m.startswith('flocktwin.')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    mods = eval(out)  # a printed list of module names
    assert not [m for m in mods if m.startswith(("flocktwin.testbed", "flocktwin.field.barn", "flocktwin.control"))]
    assert "flocktwin.field.modbus" in mods


def test_unreachable_barn_at_construction():
    plant = ModbusPlant(DESIGN, ModbusPlantConfig(port=9, timeout_s=0.2, reconnect_s=0.0, speed=1000.0))
    y = plant.advance({"fan_sidewall": 20.0}, 10.0)
    assert math.isnan(y.latest()["temp_1"]) and plant.t == 10.0
    assert [e.kind for e in plant.events()] == ["comm_lost"]


def test_first_write_is_bumpless():
    """At connection the plant takes the barn's applied outputs (its ``out_*`` registers) as
    the command of every input not commanded yet: the first write (remote mode, heartbeat)
    leaves the barn's fans and heat where its curve had them, instead of at the minimum."""
    with Barn(_cfg(), BarnConfig(port=0, speed=60.0)).start() as barn:
        # about 60 barn seconds: the curve heats (144 kW) and its side-wall fans sit in the off
        # phase of their 5-min timer (50-300 s), so no curve step changes an output below
        time.sleep(1.0)
        plant = ModbusPlant(DESIGN, ModbusPlantConfig(port=barn.address[1], speed=60.0))
        before = barn.status().applied
        assert before["heater"] > 0  # January, placement day: the curve heats
        for n, v in plant.commands.items():
            p = MAP.point(n)
            assert v == decode(p, encode(p, before[n])), n  # the barn's output, rounded to its register
        y = plant.advance({}, 1.0)
        assert barn.status().mode == "remote"
        assert barn.status().applied == plant.commands  # what the barn applied in local mode
        assert not np.isnan(y.values[-1]).any()
