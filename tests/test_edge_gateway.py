"""EdgeGateway without a broker: a fake transport that records what the gateway publishes
and lets the test deliver messages, a SimClock, and a small plant whose signals the test
knows exactly (an on/off fan on a 5-min timer, a slow temperature ramp).

The references are stated per test: Sparkplug 3.0 normative statements (tck-id-...) for
the node's behaviour, the issue's figures for the flush (publishes per record)."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import pytest

from flocktwin.clock import SimClock
from flocktwin.config import load_preset
from flocktwin.edge.gateway import EdgeGateway, GatewayConfig
from flocktwin.edge.outbox import Outbox
from flocktwin.edge.protocol import Ack, HardSyncRequest, ParameterUpdate, SetpointPlan, decode
from flocktwin.edge.sparkplug import BOOLEAN, INT64, REBIRTH, BdSeqStore, Metric, decode_payload, encode_payload
from flocktwin.edge.transport import LiveHooks, LiveSessionUp, NodeCommand
from flocktwin.interface import InterfaceSpec, Measurements, Signal

DESIGN = load_preset("default").design_view()
INPUTS = ("fan_sidewall", "fan_tunnel", "inlet", "heater", "pad")
MEAS = ("temp_1", "co2_1", "pos_fan_sidewall", "t_out", "lights", "age_days")


class TimerPlant:
    """1-Hz samples: temp_1 ramps 0.01 K/min from 20 °C, the side-wall fan runs the first
    50 s of every 300 s (duty 16.7 %), CO2 at 1,500 ppm, t_out 5 °C."""

    spec = InterfaceSpec(
        inputs=tuple(Signal(n, "%", 0.0, 436.0 if n == "heater" else 100.0, n) for n in INPUTS),
        measurements=tuple(Signal(n, "-", -1e9, 1e9, n) for n in MEAS),
    )

    def __init__(self) -> None:
        self._t = 0.0
        self.commands: list[dict[str, float]] = []

    @property
    def t(self) -> float:
        return self._t

    def advance(self, u: Mapping[str, float], dt: float) -> Measurements:
        self.commands.append(dict(u))
        ts = self._t + np.arange(1, round(dt) + 1, dtype=float)
        self._t = float(ts[-1])
        fan = np.where(((ts - 1.0) % 300.0) < 50.0, 100.0, 0.0)
        v = np.column_stack(
            [20.0 + ts / 6000.0, np.full_like(ts, 1500.0), fan, np.full_like(ts, 5.0), ts * 0, ts / 86400.0]
        )
        return Measurements(names=MEAS, t=ts, values=v)


class Hold:
    """A controller that always asks for the same thing, every 60 s."""

    control_interval_s = 60.0

    def __init__(self, fail_every: int = 0) -> None:
        self.n = 0
        self.fail_every = fail_every

    def step(self, t_s: float, y: Mapping[str, float]) -> dict[str, float]:
        self.n += 1
        if self.fail_every and self.n % self.fail_every == 0:
            raise RuntimeError("solver failed")
        return {"heater": 10.0, "inlet": 20.0}


class FakeTransport:
    """Records publishes; the test decides when sessions come up and what arrives."""

    def __init__(self, clock: SimClock, history_up: bool = True) -> None:
        self.clock = clock
        self.up = history_up
        self.session = 0
        self.records: list = []
        self.live: list[tuple[str, bytes, int, bool]] = []
        self.inbox: list = []
        self.wills: list[bytes] = []
        self.closed_with = "not closed"
        self.hooks: LiveHooks | None = None
        self.bytes = 0
        self.block_s = 0.0  # a link that blocks the caller on every publish (what must never stall control)

    @property
    def history_bytes(self) -> int:
        return self.bytes

    def start(self, live: LiveHooks) -> None:
        self.hooks = live

    def connect_live(self) -> None:
        """A new live session: CONNECT with a fresh will, then the session is announced."""
        assert self.hooks is not None
        self.wills.append(self.hooks.will(int(self.clock.now() * 1000))[1])
        self.session += 1
        self.inbox.append(LiveSessionUp(self.session))

    def history_up(self) -> bool:
        return self.up

    def live_session(self) -> int:
        return self.session

    def publish_record(self, rec) -> bool:
        if not self.up:
            return False
        self.clock.sleep(self.block_s)
        self.records.append(rec)
        self.bytes += len(rec.frame)
        return True

    def publish_live(self, msg) -> bool:
        if not self.session:
            return False
        self.live.append(msg)
        return True

    def poll(self) -> list:
        out, self.inbox = self.inbox, []
        return out

    def problem(self) -> str | None:
        return None if self.up else "down"

    def close(self, death, timeout_s: float = 2.0) -> None:
        self.closed_with = death
        self.session = 0


def _gateway(tmp_path, controller=None, history_up=True, **cfg):
    clock = SimClock(start=1.7e9)
    tr = FakeTransport(clock, history_up)
    ob = Outbox(tmp_path / "edge.db")
    config = GatewayConfig(**({"service_s": 1.0, "drain_s": 0.0} | cfg))
    gw = EdgeGateway(TimerPlant(), controller or Hold(), ob, tr, clock, "farm-a", DESIGN, config)
    return gw, tr, clock, ob


def _sub(tmp_path, name):
    d = tmp_path / name
    d.mkdir()
    return d


def _kinds(tr):
    return [m[0].split("/")[2] for m in tr.live]


def _bd(payload: bytes) -> int:
    return next(m.value for m in decode_payload(payload)[2] if m.name == "bdSeq")


# ----------------------------------------------------------------------------- Sparkplug
def test_birth_carries_current_values_and_the_wills_bdseq(tmp_path):
    gw, tr, clock, _ = _gateway(tmp_path)
    gw.start()
    tr.connect_live()
    gw.service()
    assert _kinds(tr) == ["NBIRTH"]
    topic, payload, qos, retain = tr.live[0]
    ts, seq, ms = decode_payload(payload)
    # tck-id-topics-nbirth-mqtt, -seq-num, -bdseq-matching, -rebirth-metric, -metrics
    assert topic == "spBv1.0/flocktwin/NBIRTH/farm-a" and qos == 0 and not retain and seq == 0
    by = {m.name: m for m in ms}
    assert by["bdSeq"].value == _bd(tr.wills[0]) == 0 and by["bdSeq"].datatype == INT64
    assert by[REBIRTH].value is False and by[REBIRTH].datatype == BOOLEAN and by[REBIRTH].alias is None
    # the plant's first sample (t = 1 s), not 0.0: 20 °C + 1/6000 K, 1,500 ppm, fan on, 5 °C
    assert by["temp_1"].value == pytest.approx(20.0 + 1 / 6000, abs=1e-12)
    assert by["co2_1"].value == 1500.0 and by["pos_fan_sidewall"].value == 100.0 and by["t_out"].value == 5.0
    assert {"lights", "age_days"}.isdisjoint(by)  # not telemetry
    # tck-id-payloads-name-birth-data-requirement: every metric has a timestamp
    assert all(m.timestamp is not None for m in ms) and ts == int(clock.now() * 1000)
    assert len({m.alias for m in ms if m.alias is not None}) == 4  # tck-id-payloads-alias-uniqueness


def test_bdseq_advances_per_session_and_persists_across_restarts(tmp_path):
    # tck-id-topics-nbirth-bdseq-increment: starts at 0, +1 on every new CONNECT, mod 256
    gw, tr, _clock, ob = _gateway(tmp_path)
    gw.start()
    tr.connect_live()
    gw.service()
    tr.session = 0  # the connection drops; the client reconnects with a new will
    tr.connect_live()
    gw.service()
    births = [p for t, p, *_ in tr.live if "/NBIRTH/" in t]
    assert [_bd(w) for w in tr.wills] == [0, 1] and [_bd(b) for b in births] == [0, 1]
    gw.close()
    assert _bd(tr.closed_with[1]) == 1  # the node's own NDEATH: this session's bdSeq
    ob.close()
    # a new process on the same outbox continues the sequence (the file beside the outbox)
    gw2, tr2, _, ob2 = _gateway(tmp_path)
    gw2.start()
    tr2.connect_live()
    gw2.service()
    assert _bd(tr2.wills[0]) == 2 and _bd(tr2.live[0][1]) == 2
    ob2.close()
    store = BdSeqStore(tmp_path / "x.bdseq")
    store.save(255)
    from flocktwin.edge.sparkplug import SparkplugNode

    assert _bd(SparkplugNode("g", "n", store).connect(0)[1]) == 0  # wraps after 255


def test_rebirth_ncmd_gets_a_birth_with_the_same_bdseq(tmp_path):
    gw, tr, _clock, _ = _gateway(tmp_path)
    gw.start()
    tr.connect_live()
    gw.run(0.1, speed=60.0)  # 6 steps: some NDATA
    n_before = len(tr.live)
    assert _kinds(tr)[0] == "NBIRTH" and "NDATA" in _kinds(tr)
    tr.inbox.append(NodeCommand(encode_payload([Metric(REBIRTH, True, BOOLEAN, timestamp=1)], 1, None)))
    tr.inbox.append(NodeCommand(encode_payload([Metric(REBIRTH, False, BOOLEAN, timestamp=1)], 1, None)))
    tr.inbox.append(NodeCommand(b"\xff\xff"))  # garbage: logged, ignored
    gw.service()
    new = tr.live[n_before:]
    assert [t.split("/")[2] for t, *_ in new] == ["NBIRTH"] and gw.stats.rebirths == 1
    _, seq, ms = decode_payload(new[0][1])
    # tck-id-operational-behavior-data-commands-rebirth-action-3: the same bdSeq, seq 0
    assert seq == 0 and next(m.value for m in ms if m.name == "bdSeq") == _bd(tr.wills[-1]) == 0
    gw.run(0.2, speed=60.0)
    seqs = [decode_payload(p)[1] for t, p, *_ in tr.live[n_before + 1 :]]
    assert len(seqs) >= 2 and seqs == list(range(1, len(seqs) + 1))  # tck-id-topics-ndata-seq-num


def test_no_data_before_the_birth_of_a_new_session_and_ndeath_on_close(tmp_path):
    gw, tr, _clock, _ = _gateway(tmp_path)
    gw.start()
    gw.run(0.05, speed=60.0)
    assert tr.live == []  # no session yet: nothing, not even queued
    tr.session = 7  # a session the gateway was not told about yet (its announcement is pending)
    for _ in range(3):
        gw.control_step()
    assert tr.live == []  # tck-id-principles-birth-certificates-order: no NDATA before its NBIRTH
    tr.inbox.append(LiveSessionUp(7))
    gw.service()
    gw.control_step()
    assert _kinds(tr)[0] == "NBIRTH"
    gw.close()
    # tck-id-operational-behavior-edge-node-intentional-disconnect-ndeath
    t, p, qos, retain = tr.closed_with
    assert t == "spBv1.0/flocktwin/NDEATH/farm-a" and qos == 1 and not retain
    _, seq, ms = decode_payload(p)
    assert seq is None and [m.name for m in ms] == ["bdSeq"]  # tck-id-topics-ndeath-payload, -seq


def test_live_data_reports_the_duty_cycle_that_minute_samples_alias(tmp_path):
    """The fan runs 50 s of every 300 s: a sample at each full minute always sees it off
    (the NDATA of the old gateway: 0 % for a 16.7 % duty). The host's value, rebuilt from
    the NDATA of 1-min means sent by exception, averages to the duty exactly (integer
    seconds, no tolerance needed)."""
    gw, tr, _clock, _ = _gateway(tmp_path)
    gw.start()
    tr.connect_live()
    gw.run(1.0, speed=60.0)
    birth = decode_payload(tr.live[0][1])[2]
    alias = next(m.alias for m in birth if m.name == "pos_fan_sidewall")
    types = {m.alias: m.datatype for m in birth if m.alias}
    host = {}
    for _t, p, *_ in tr.live[1:]:
        for m in decode_payload(p, types)[2]:
            assert m.name is None and m.datatype is None  # tck-id-payloads-alias-data-cmd-requirement
            assert m.timestamp is not None
            if m.alias == alias:
                host[m.timestamp] = m.value
    # the host holds the last reported value: rebuild the minute series over the hour
    start = gw._value_ms(60.0)
    series, last = [], next(m.value for m in birth if m.name == "pos_fan_sidewall")
    for k in range(60):
        last = host.get(start + k * 60_000, last)
        series.append(last)
    assert np.mean(series) == pytest.approx(100.0 * 50 / 300, abs=1e-9)
    minute_samples = TimerPlant().advance({}, 3600.0).column("pos_fan_sidewall")[59::60]
    assert minute_samples.max() == 0.0  # what the old once-a-minute sample reported


# ----------------------------------------------------------------------------- history flush
def _records(tr):
    return [(r.stream, r.seq) for r in tr.records]


def test_unacknowledged_records_back_off_and_probe(tmp_path):
    """No ack ever comes: the old flush re-sent every record every 50 ms (the issue: 1.7-3x
    publishes per record). Now each waits 10 s, then a single probe goes per 10 s."""
    gw, tr, clock, ob = _gateway(tmp_path, retry_initial_s=10.0, retry_max_s=80.0)
    gw.start()
    gw.run(1.0, speed=3600.0)  # one hour in one clock second: 6 records (stats, 4 histories, snapshot)
    n = gw.stats.records
    assert n == 6 and len(tr.records) == n
    for _ in range(100):  # 100 s without an ack
        clock.sleep(1.0)
        gw.service()
    probes = len(tr.records) - n
    assert 1 <= probes <= 10, probes  # one per 10 s at most
    # an ack covering all but hist/co2_1 (seq 0) arrives: that record was lost; it goes at
    # once (after its back-off), the rest are forgotten
    ack = Ack(farm="farm-a", watermarks={s: q for s, q in _records(tr) if s != "hist/co2_1"})
    tr.inbox.append(ack)
    before = len(tr.records)
    for _ in range(200):
        clock.sleep(1.0)
        gw.service()
    again = _records(tr)[before:]
    assert set(again) == {("hist/co2_1", 0)}
    assert ob.count() == 1


def test_token_bucket_and_the_daily_budget(tmp_path):
    # 6 records at the hour, 2 publishes per clock second allowed (a bucket of one second)
    gw, tr, clock, _ob = _gateway(tmp_path, history_per_s=2.0)
    gw.run(1.0, speed=3600.0)
    counts = [len(tr.records)]
    for _ in range(3):
        clock.sleep(1.0)
        gw.service()
        counts.append(len(tr.records))
    assert counts == [2, 4, 6, 6]
    # a spent daily budget: only welfare records (priority <= 1) go; a refused plan is one
    gw2, tr2, _, _ = _gateway(_sub(tmp_path, "b"), daily_budget_bytes=0.0)
    gw2.start()
    tr2.inbox.append(SetpointPlan(farm="farm-a", plan_id="p", t_start=0, step_s=60, setpoints={"heater": [1e6]}))
    gw2.run(1.0, speed=3600.0)
    for _ in range(5):
        gw2.clock.sleep(1.0)
        gw2.service()
    assert [r.priority for r in tr2.records] == [1]
    assert gw2.outbox.count() == 7


# ----------------------------------------------------------------------------- messages
def test_plans_hard_sync_and_parameter_updates(tmp_path):
    gw, tr, _clock, ob = _gateway(tmp_path)
    gw.start()
    tr.inbox += [
        SetpointPlan(farm="farm-a", plan_id="bad", t_start=0, step_s=60, setpoints={"heater": [9999.0]}, override=True),
        SetpointPlan(farm="farm-a", plan_id="cold", t_start=0, step_s=60, setpoints={"t_air_setpoint_c": [5.0]}),
        SetpointPlan(
            farm="farm-a", plan_id="ok", t_start=0, step_s=60, setpoints={"fan_tunnel": [50.0] * 3}, override=True
        ),
        HardSyncRequest(farm="farm-a", request_id="r-1"),
        ParameterUpdate(farm="farm-a", update_id="u-1", parameters={"x": 1.0}),
    ]
    gw.run(0.1, speed=3600.0)
    assert gw.stats.overrides_rejected == 2 and gw.stats.overrides_accepted == 1 and gw.stats.snapshots == 1
    assert "equipment range" in gw.stats.reasons[0] and "welfare band" in gw.stats.reasons[1]
    # the accepted override holds fan_tunnel at 50 % for its 3 minutes, on top of the controller
    cmds = gw.plant.commands  # type: ignore[attr-defined]
    assert [c.get("fan_tunnel") for c in cmds[1:5]] == [50.0, 50.0, 50.0, None]
    assert all(c["heater"] == 10.0 for c in cmds[1:])
    bodies = [decode(r.frame) for r in ob.pending(limit=100)]
    codes = [b.code for b in bodies if hasattr(b, "code")]
    assert codes.count("OVERRIDE_REJECTED") == 2 and "OVERRIDE_ACCEPTED" in codes
    assert "PARAMETER_UPDATE_NOT_APPLIED" in codes
    snap = next(b for b in bodies if getattr(b, "stream", "") == "snapshots")
    assert snap.state["temp_1"] == pytest.approx(20.0 + 1 / 6000, abs=1e-9) and "lights" not in snap.state


# ----------------------------------------------------------------------------- continuity
def test_control_continuity_is_measured_and_can_fail(tmp_path):
    """Continuity is executed-in-slot ÷ scheduled from the gateway's own step log. Over a
    link that blocks the caller 90 s per publish (what the gateway must never do), the
    steps during the hour after the records go out miss their slots; the normal link keeps
    100 %. A controller that fails every 4th step scores 75 %."""
    gw, *_ = _gateway(tmp_path)
    gw.run(2.0, speed=1.0)
    assert gw.steps.continuity() == {"scheduled": 120, "executed": 120, "pct": 100.0}

    gw, tr, *_ = _gateway(_sub(tmp_path, "blocking"))
    tr.block_s = 90.0
    gw.run(2.0, speed=1.0)
    c = gw.steps.continuity()
    assert c["scheduled"] == 120 and c["pct"] < 90.0, c

    gw, *_ = _gateway(_sub(tmp_path, "failing"), Hold(fail_every=4))
    gw.run(1.0, speed=1.0)
    assert gw.steps.continuity()["pct"] == 75.0 and gw.stats.control_steps_failed == 15
    held = [c for c in gw.plant.commands[1:] if not c]  # type: ignore[attr-defined]
    assert len(held) == 15  # a failed step sends nothing: the plant keeps the last command


def test_half_an_hour_runs_and_less_than_a_step_is_refused(tmp_path):
    gw, _tr, _clock, _ob = _gateway(tmp_path)
    st = gw.run(0.5, speed=3600.0)
    assert st.control_steps == 30 and st.hours == pytest.approx(0.5) and st.records == 6
    gw2, *_ = _gateway(_sub(tmp_path, "b"))
    with pytest.raises(ValueError, match="shorter than one control interval"):
        gw2.run(0.01, speed=3600.0)
    assert math.isnan(gw2.steps.continuity()["pct"])


def test_the_controllers_maintenance_events_reach_the_outbox_once(tmp_path):
    from flocktwin.control.gas_guard import GuardEvent

    class Flags(Hold):
        """Hold, with a maintenance finding (as the MPC's gas rule records one) at 10 min."""

        def __init__(self) -> None:
            super().__init__()
            self.maintenance_events: list[GuardEvent] = []

        def step(self, t_s, y):
            if t_s >= 600 and not self.maintenance_events:
                self.maintenance_events = [GuardEvent(600.0, "GAS_SENSORS_DISAGREE", ("nh3_1", "nh3_2"), 6.1)]
            return super().step(t_s, y)

    gw, _tr, _clock, ob = _gateway(tmp_path, controller=Flags())
    gw.start()
    gw.run(2.0, speed=3600.0)  # two hour closes: the event goes out at the first, not again
    bodies = [decode(r.frame) for r in ob.pending(limit=1000)]
    found = [b for b in bodies if getattr(b, "code", "") == "GAS_SENSORS_DISAGREE"]
    assert len(found) == 1 and found[0].detail["channels"] == ["nh3_1", "nh3_2"]
    assert found[0].detail["difference"] == pytest.approx(6.1)
