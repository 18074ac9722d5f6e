"""``flocktwin edge --plant modbus://HOST:PORT`` end to end: the whole edge process (the
real EdgeGateway, its controller, outbox and MQTT transport) against a ``flocktwin barn``
process over real TCP (issue 15, "the edge talks to a barn the way a retrofit gateway
does").

What crosses the link is checked through the documented register map (docs/field.md) by a
Modbus client of the test's own, independent of the edge's ``ModbusPlant``:

- the edge's commands reach the barn's holding registers, the barn applies them (its
  ``out_*`` input registers and ``mode`` = 1 remote), and the edge keeps the heartbeat;
- the barn's measurements reach the edge's records: the outbox's hourly statistics of the
  temperatures are on the map's 0.1 °C raw grid (the in-process testbed's are not);
- whatever the controller asks for, the barn receives commands within the blueprint's
  equipment limits: 436 kW of heat although the map allows 1000 (the barn refuses a whole
  write above its installed 436 kW, so an unclipped command would not arrive at all).

No MQTT broker runs: the edge exits 1 saying its records stay in the outbox, which the test
then reads. The barn runs at 600x so that a quarter of an hour of barn time takes 1.5 s.
"""

from __future__ import annotations

import asyncio
import math
import re
import subprocess
import threading
import time
from collections.abc import Callable

import pytest
from typer.testing import CliRunner

from flocktwin.cli import app
from flocktwin.edge.outbox import Outbox
from flocktwin.edge.protocol import Event, HourlyStats, decode
from flocktwin.field.registers import load_map
from test_edge_support import CLIPPED, BarnCli, cli, env, free_port

SPEED = 600.0
MAP = load_map()
runner = CliRunner()


@pytest.fixture(scope="module")
def barn():
    b = BarnCli(SPEED, hours=6.0)  # 36 s of wall time at most; stopped at the end
    yield b
    b.stop()


class Watcher:
    """Reads the barn's input, holding and discrete tables every few ms while an edge
    runs (pymodbus's own client, decoded through the shipped map)."""

    def __init__(self, port: int) -> None:
        from pymodbus.client import ModbusTcpClient

        self.client = ModbusTcpClient("127.0.0.1", port=port, timeout=1.0, retries=0)
        assert self.client.connect()
        self.samples: list[dict[str, float]] = []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        n_in = sum(p.width for p in MAP.table("input"))
        n_hold = sum(p.width for p in MAP.table("holding"))
        n_bits = len(MAP.table("discrete"))
        while not self._stop.is_set():
            hold = self.client.read_holding_registers(0, count=n_hold, device_id=MAP.unit_id)
            inp = self.client.read_input_registers(0, count=n_in, device_id=MAP.unit_id)
            bits = self.client.read_discrete_inputs(0, count=n_bits, device_id=MAP.unit_id)
            if hold.isError() or inp.isError() or bits.isError():
                continue
            s = {f"hold_{k}": v for k, v in MAP.decode_span("holding", 0, hold.registers).items()}
            s.update(MAP.decode_span("input", 0, inp.registers))
            s.update({p.name: float(bits.bits[p.address]) for p in MAP.table("discrete")})
            self.samples.append(s)
            time.sleep(0.005)

    def stop(self) -> list[dict[str, float]]:
        self._stop.set()
        self._th.join(5)
        self.client.close()
        return self.samples


def _edge(
    port: int, tmp_path, *args: str, hours: float, during: Callable[[], object] | None = None
) -> tuple[subprocess.CompletedProcess, list[dict], object]:
    """Run the edge process against the barn while the watcher reads the barn; ``during``
    is called once the edge printed its OPC UA line (with ``--opcua``), while it runs."""
    w = Watcher(port)
    cmd = cli(
        "edge",
        "--plant",
        f"modbus://127.0.0.1:{port}",
        "--hours",
        f"{hours:g}",
        "--broker",
        f"127.0.0.1:{free_port()}",  # no broker: the records stay in the outbox
        "--outbox",
        str(tmp_path / "ob.db"),
        *args,
    )
    got = None
    try:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
        lines: list[str] = []
        if during is not None:
            for line in proc.stdout:  # type: ignore[union-attr]
                lines.append(line)
                if "OPC UA on" in line:
                    got = during()
                    break
        out, err = proc.communicate(timeout=120)
    finally:
        samples = w.stop()
    return subprocess.CompletedProcess(cmd, proc.returncode, "".join(lines) + out, err), samples, got


def _summary(out: str) -> dict[str, float]:
    m = re.search(
        r"(\d+) control steps \(continuity ([\d.]+) %\), (\d+) records.*barn at ([\d.]+)x: (\d+) Modbus requests"
        r" \((\d+) failed\), (\d+) commands undelivered, (\d+) commands clipped to the equipment limits, mode (\w+)",
        out,
    )
    assert m, out
    keys = ("steps", "continuity", "records", "speed", "requests", "failed", "undelivered", "clipped", "mode")
    return {k: (v if k == "mode" else float(v)) for k, v in zip(keys, m.groups(), strict=True)}


def _records(path) -> list:
    ob = Outbox(path)
    try:
        return [decode(r.frame) for r in ob.pending(limit=100_000)]
    finally:
        ob.close()


def test_edge_curve_controller_drives_the_barn_over_modbus(barn, tmp_path):
    r, samples, _ = _edge(barn.port, tmp_path, "--controller", "curve", hours=0.25)
    out = r.stdout + r.stderr
    assert r.returncode == 1, out  # 1: no broker, the records stay in the outbox (docs/edge-cloud.md)
    assert "records stay in the outbox" in out and "Traceback" not in out, out
    s = _summary(out)
    assert s["speed"] == SPEED, out  # measured from the barn clock (2 significant digits)
    # 0.25 h of 10-s steps is 90 slots; the barn paces the edge, and a slot its clock passed
    # before the step could run is missed: 0-10 % at 600x at load averages of 3-10 here
    # (docs/field.md), so half of them at least, whatever the machine's load
    assert 45 <= s["steps"] <= 90, out
    assert s["failed"] == 0 and s["undelivered"] == 0 and s["clipped"] == 0 and s["mode"] == "remote", out

    # the barn applied the edge's commands: remote mode, the heartbeat kept, and the outputs
    # it applies are the holding registers the edge wrote
    remote = [x for x in samples if x["mode"] == 1.0 and x["remote_active"] == 1.0]
    # the watcher reads every few ms over the 1.5 s of the run (about 100 samples idle; fewer
    # on a loaded machine)
    assert len(remote) >= 5, f"{len(remote)} of {len(samples)} watcher samples in remote mode"
    assert len({x["hold_heartbeat"] for x in remote}) >= 3  # a new value per edge write
    names = ("fan_sidewall", "fan_tunnel", "inlet", "heater", "pad")
    same = [all(x[f"out_{n}"] == x[f"hold_{n}"] for n in names) for x in remote]
    # the holding table is read first: an edge write landing between the two reads is
    # applied only at the barn's next scan (about 0.6 s of barn time at 600x, longer on a
    # loaded machine), so some pairs disagree (the over-limit test below is the strict one)
    assert sum(same) >= 0.6 * len(same), f"{sum(same)} of {len(same)}"
    assert any(x["hold_heater"] > 0 for x in remote)  # January placement day: the curve heats
    for x in remote:
        assert 0.0 <= x["hold_heater"] <= 436.0 and all(0.0 <= x[f"hold_{n}"] <= 100.0 for n in names if n != "heater")

    # the barn's measurements crossed into the records
    recs = _records(tmp_path / "ob.db")
    assert len(recs) == s["records"]
    stats = [m for m in recs if isinstance(m, HourlyStats)]
    assert stats, [type(m).__name__ for m in recs]
    seen = [x["temp_1"] for x in samples if math.isfinite(x["temp_1"])]
    for st in stats:
        for n in ("temp_1", "temp_6", "t_out"):
            sig = st.signals[n]
            # integer registers of 0.1 °C: a sample is a multiple of 0.1 (float error 1e-9)
            for v in (sig.min, sig.max):
                assert abs(v * 10 - round(v * 10)) < 1e-6, (n, v)
            assert -40 <= sig.min <= sig.mean <= sig.max <= 125
    # the watcher and the edge read the same barn: its temp_1 range covers the edge's mean
    t1 = stats[0].signals["temp_1"]
    assert min(seen) - 0.5 <= t1.mean <= max(seen) + 0.5, (t1, min(seen), max(seen))
    modes = [m.detail["detail"] for m in recs if isinstance(m, Event) and m.code == "FIELD_BARN_MODE"]
    assert any(d.endswith("-> remote") for d in modes), modes


def test_edge_never_commands_outside_the_equipment_limits(barn, tmp_path):
    """A controller asking for 10,000 kW, 150 % fans and -3 % pads: the barn receives
    436 kW, 100 % and 0 %, and applies them; the edge's OPC UA server (``--opcua``) shows
    those commands, read by asyncua's client while the edge runs."""
    url = f"opc.tcp://127.0.0.1:{free_port()}"
    r, samples, opc = _edge(
        barn.port,
        tmp_path,
        "--controller",
        "test_edge_support:OverLimitController",
        "--opcua",
        url,
        hours=0.2,
        during=lambda: asyncio.run(_opcua_commands(url)),
    )
    out = r.stdout + r.stderr
    assert r.returncode == 1 and "Traceback" not in out, out
    s = _summary(out)
    # three of the five inputs are out of range at every step (the first advance carries
    # no command)
    # (0.2 h is 72 slots; at least half run, as above)
    assert s["clipped"] == 3 * s["steps"] and s["steps"] >= 36, out
    remote = [x for x in samples if x["mode"] == 1.0]
    assert remote, f"no watcher sample in remote mode of {len(samples)}"
    # constant commands: settled once the barn has applied the first (the very first write
    # is the bumpless one, the barn's own outputs), so the second half of the samples
    for x in remote[len(remote) // 2 :]:
        for n, v in CLIPPED.items():
            # 0.1-% registers; the heater is a float32 (436 is exact in float32)
            assert x[f"hold_{n}"] == pytest.approx(v, abs=1e-6), (n, x[f"hold_{n}"])
            assert x[f"out_{n}"] == pytest.approx(v, abs=1e-6), (n, x[f"out_{n}"])
    commands, heater_range, steps = opc  # type: ignore[misc]
    assert steps > 0, "the OPC UA server never saw a control step"
    assert commands == pytest.approx(CLIPPED, abs=1e-9)  # what the edge sent, after clipping
    assert heater_range == (0.0, 436.0)  # EURange: the blueprint's limits


async def _opcua_commands(url: str) -> tuple[dict[str, float], tuple[float, float], int]:
    """The commands the edge's OPC UA server shows once a step has run (within 20 s)."""
    from asyncua import Client

    t_end = time.monotonic() + 20.0
    while True:  # the server listens a moment after the line is printed
        try:
            async with Client(url, timeout=5) as c:
                idx = await c.get_namespace_index("urn:flocktwin:edge")
                house = await c.nodes.objects.get_child(f"{idx}:House")
                steps_node = await house.get_child([f"{idx}:Controller", f"{idx}:ControlSteps"])
                while await steps_node.read_value() < 2 and time.monotonic() < t_end:
                    await asyncio.sleep(0.05)
                cmds = {}
                for n in CLIPPED:
                    cmds[n] = await (await house.get_child([f"{idx}:Actuators", f"{idx}:{n}"])).read_value()
                rng = await (await house.get_child([f"{idx}:Actuators", f"{idx}:heater", "0:EURange"])).read_value()
                return cmds, (rng.Low, rng.High), int(await steps_node.read_value())
        except (OSError, TimeoutError):
            if time.monotonic() > t_end:
                raise
            await asyncio.sleep(0.1)


@pytest.mark.parametrize(
    ("plant", "says"),
    [
        ("tcp://127.0.0.1:502", "use 'testbed' or modbus://HOST:PORT"),
        ("modbus://127.0.0.1", "use modbus://HOST:PORT with a TCP port"),
        ("modbus://127.0.0.1:70000", "use modbus://HOST:PORT with a TCP port"),
    ],
)
def test_bad_plant_url_is_one_line(plant, says, tmp_path):
    r = runner.invoke(app, ["edge", "--plant", plant, "--outbox", str(tmp_path / "ob.db"), "--hours", "0.1"])
    assert r.exit_code == 2, r.output
    assert says in r.output and (r.exception is None or isinstance(r.exception, SystemExit)), r.output
    assert len(r.output.strip().splitlines()) == 1, r.output


def test_unreachable_barn_and_wrong_speed_are_one_line(barn, tmp_path):
    port = free_port()
    r = runner.invoke(app, ["edge", "--plant", f"modbus://127.0.0.1:{port}", "--outbox", str(tmp_path / "a.db")])
    assert r.exit_code == 3, r.output
    assert f"no barn clock advancing at modbus://127.0.0.1:{port}" in r.output
    assert len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "a.db").exists()  # nothing opened before the barn answered
    r = runner.invoke(
        app, ["edge", "--plant", f"modbus://127.0.0.1:{barn.port}", "--speed", "5", "--outbox", str(tmp_path / "b.db")]
    )
    assert r.exit_code == 2, r.output
    assert "runs at about" in r.output and "not --speed 5" in r.output
    assert len(r.output.strip().splitlines()) == 1, r.output
