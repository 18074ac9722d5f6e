"""Residual model updates at the edge (edge/model_update.py through the gateway's hook).

Reference: a plant that *is* the twin's hybrid model with a known correction (an extra
heat source and a side-wall air-exchange error, carried by a bias-only network), sampled
at 1 Hz with seeded sensor noise. The network carrying that correction must beat the
physics on the edge's own recent data and be activated; one that reverses it must be
rejected; a hash that does not match must be refused before anything else. After
activation the gateway's EKF must predict what the hybrid model predicts (compared with an
independent ``simulate`` of the same vector), and a rollback must restore the previous
parameter vector bit for bit."""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest

from flocktwin.clock import SimClock
from flocktwin.config import load_preset
from flocktwin.control.estimator import TwinEstimator
from flocktwin.edge.gateway import EdgeGateway, GatewayConfig
from flocktwin.edge.model_update import RecentData, RecentHour
from flocktwin.edge.outbox import Outbox
from flocktwin.edge.protocol import Event, ParameterUpdate, decode
from flocktwin.interface import InterfaceSpec, Measurements, Signal
from flocktwin.twin import layout as T
from flocktwin.twin.model import f, h_batch, simulate
from flocktwin.twin.params import ross_weight_table
from flocktwin.twin.residual import ResidualNet
from flocktwin.twin.residual import kernel as K

DESIGN = load_preset("default").design_view()
HEATER_KW = DESIGN.equipment.heaters.capacity_kw
INPUTS = ("fan_sidewall", "fan_tunnel", "inlet", "heater", "pad")
SENSORS = ("temp_1", "temp_2", "rh_1", "rh_2", "co2_1", "nh3_1")
POS = tuple(f"pos_{n}" for n in INPUTS)
MEAS = SENSORS + POS + ("t_out", "rh_out", "age_days", "lights")
T_OUT, RH_OUT, AGE0 = 2.0, 80.0, 12.0


def bias_net(heat_w_m3: float, vent_rel: float) -> ResidualNet:
    """A network whose correction is constant: extra heat [W/m³] and a relative air-exchange
    error (channels heat and vent, ``kernel.CHANNELS``)."""
    net = ResidualNet.zeros(HEATER_KW)
    net.b3[K.C_HEAT] = heat_w_m3
    net.b3[K.C_VENT] = vent_rel
    return net


TRUE = bias_net(1.5, 0.3)


def npz_bytes(net: ResidualNet) -> bytes:
    """The bytes of the network's ``.npz``, as the registry stores and sends them."""
    with tempfile.TemporaryDirectory() as d:
        net.save(Path(d) / "v.npz")
        return (Path(d) / "v.npz").read_bytes()


def offer(net: ResidualNet, version: int, sha: str | None = None) -> ParameterUpdate:
    data = npz_bytes(net)
    return ParameterUpdate(
        farm="farm-a",
        update_id=f"u-{version}",
        version=version,
        sha256=sha or hashlib.sha256(data).hexdigest(),
        weights=data,
    )


class HybridPlant:
    """1-Hz samples of the twin's hybrid model with ``TRUE`` (the plant the candidate must
    learn), outdoor air held, noise 0.1 K, 1 % RH, 20 ppm CO2, 0.2 ppm NH3."""

    spec = InterfaceSpec(
        inputs=tuple(Signal(n, "%", 0.0, HEATER_KW if n == "heater" else 100.0, n) for n in INPUTS),
        measurements=tuple(Signal(n, "-", -1e9, 1e9, n) for n in MEAS),
    )

    def __init__(self, p: np.ndarray, seed: int = 5) -> None:
        self.ph = TRUE.attach(p)
        self.p = p
        # the augmented states where the blueprint EKF starts them (observe.initial_state)
        gn = 0.031 * AGE0 * DESIGN.flock.birds_placed / 86400.0
        m = float(np.interp(AGE0, np.arange(71.0), ross_weight_table()))
        self.x = np.array([22.0, 14.0, 2200.0, 6.0, 7.0, m, 1.0, 1.0, gn, 1.0, 0.0])
        self.rng = np.random.default_rng(seed)
        self._t = 0.0

    @property
    def t(self) -> float:
        return self._t

    def advance(self, u: Mapping[str, float], dt: float) -> Measurements:
        n = round(dt)
        ts = self._t + np.arange(1, n + 1, dtype=float)
        cmd = {"fan_sidewall": 20.0, "fan_tunnel": 0.0, "inlet": 30.0, "heater": 60.0, "pad": 0.0} | dict(u)
        U = np.tile(
            [cmd["fan_sidewall"] / 100, cmd["fan_tunnel"] / 100, cmd["inlet"] / 100, cmd["heater"], 0.0], (n, 1)
        )
        age = AGE0 + ts / 86400.0
        w = np.zeros((n, T.NW))
        w[:, T.W_TOUT], w[:, T.W_WOUT], w[:, T.W_TWB] = T_OUT, 3.5, 0.5
        w[:, T.W_AGE], w[:, T.W_ACT] = age, 1.0
        X = simulate(self.x, np.ascontiguousarray(U), w, self.ph, 1.0)
        self.x = X[-1]
        Y = h_batch(X[1:], self.ph)
        noise = self.rng.normal(0.0, [0.1, 0.1, 1.0, 1.0, 20.0, 0.2], (n, len(SENSORS)))
        cols = [Y[:, T.Y_T], Y[:, T.Y_T], Y[:, T.Y_RH], Y[:, T.Y_RH], Y[:, T.Y_CO2], Y[:, T.Y_NH3]]
        sens = np.column_stack(cols) + noise
        pos = np.column_stack([np.full(n, cmd[k]) for k in INPUTS])
        rest = np.column_stack([np.full(n, T_OUT), np.full(n, RH_OUT), age, np.ones(n)])
        self._t = float(ts[-1])
        return Measurements(names=MEAS, t=ts, values=np.hstack([sens, pos, rest]))


class TwinHold:
    """The twin (blueprint EKF) and a side-wall fan on a 10-min timer, every 60 s. The EKF's
    augmented multipliers are frozen at their start (no variance, no process noise): over
    a few hours from a cold start they would otherwise absorb the plant's correction in
    transients, and the comparison is meant to see the model structure."""

    control_interval_s = 60.0

    def reset(self, context) -> None:
        self.estimator = TwinEstimator(context)

    def observe(self, y: Measurements) -> None:
        if self.estimator.ekf is None:
            self._start(y)
        else:
            self.estimator.observe(y)

    def _start(self, y: Measurements) -> None:
        self.estimator.observe(Measurements(names=y.names, t=y.t[:1], values=y.values[:1]))
        ekf = self.estimator.ekf
        aug = np.arange(T.X_M, T.NX)
        ekf.P[aug, :] = ekf.P[:, aug] = 0.0
        ekf.Qd = ekf.Qd.copy()  # the default tuning's array is shared
        ekf.Qd[aug, :] = ekf.Qd[:, aug] = 0.0
        if y.t.size > 1:
            self.estimator.observe(Measurements(names=y.names, t=y.t[1:], values=y.values[1:]))

    @property
    def ekf(self):
        return self.estimator.ekf

    @property
    def obs(self):
        return self.estimator.obs

    @property
    def p(self) -> np.ndarray:
        return self.estimator.p

    def twin_snapshot(self) -> np.ndarray:
        return self.estimator.state

    def step(self, t_s: float, y: Mapping[str, float]) -> dict[str, float]:
        on = (t_s // 600) % 2 == 0
        return {"fan_sidewall": 40.0 if on else 10.0, "heater": 40.0 if on else 90.0}


class NullTransport:
    history_bytes = 0

    def start(self, live) -> None: ...
    def history_up(self) -> bool:
        return False

    def live_session(self) -> int:
        return 0

    def publish_record(self, rec) -> bool:
        return False

    def publish_live(self, msg) -> bool:
        return False

    def poll(self) -> list:
        return []

    def problem(self) -> str | None:
        return "offline"

    def close(self, death, timeout_s: float = 2.0) -> None: ...


def run_hours(gw: EdgeGateway, hours: float) -> None:
    for _ in range(round(hours * 3600 / gw.interval)):
        gw.control_step()


def events(ob: Outbox) -> list[Event]:
    """The gateway's model decisions in the outbox, oldest first."""
    evs = [m for m in (decode(r.frame) for r in ob.pending(limit=100_000)) if isinstance(m, Event)]
    return sorted((e for e in evs if e.code.startswith("RESIDUAL_")), key=lambda e: e.seq)


def offer_and_wait(gw: EdgeGateway, ob: Outbox, msg: ParameterUpdate) -> Event:
    """Offer ``msg``, check it is deferred, run the hours the edge compares on (recorded
    after the offer), and return its decision."""
    gw.on_message(msg)
    assert events(ob)[-1].code == "RESIDUAL_DEFERRED"
    run_hours(gw, gw.models.min_hours)
    return events(ob)[-1]


@pytest.fixture(scope="module")
def edge(tmp_path_factory):
    """A gateway that has run 5 h on the hybrid plant (4 closed hours of recent data after
    the first, whose start state the twin lacks); it compares offers on 4 hours."""
    from flocktwin.twin.params import nominal_params

    tmp = tmp_path_factory.mktemp("edge")
    plant = HybridPlant(nominal_params(DESIGN))
    ob = Outbox(tmp / "edge.db")
    gw = EdgeGateway(plant, TwinHold(), ob, NullTransport(), SimClock(start=1.7e9), "farm-a", DESIGN, GatewayConfig())
    gw.models.min_hours = 4
    gw.start()
    run_hours(gw, 5.0)
    return gw, ob


def test_hash_mismatch_refused_at_once(edge):
    gw, ob = edge
    p_before = gw.ctl.p.copy()
    gw.on_message(offer(TRUE, 1, sha="0" * 64))
    ev = events(ob)[-1]
    assert ev.code == "RESIDUAL_REJECTED" and "sha256" in ev.detail["reason"]
    assert gw.models.residual.active is None and np.array_equal(gw.ctl.p, p_before)
    assert len(gw.models.recent) == 4  # hours 2-5: the first hour has no start estimate


def test_worse_candidate_rejected_better_activated_and_ekf_runs_it(edge):
    gw, ob = edge
    rej = offer_and_wait(gw, ob, offer(bias_net(-1.5, -0.3), 2))  # the correction reversed
    assert rej.code == "RESIDUAL_REJECTED" and rej.detail["version"] == 2
    assert rej.detail["candidate_loss"] > rej.detail["active_loss"]
    assert rej.detail["hours_compared"] == gw.models.min_hours  # only hours recorded after the offer
    assert gw.models.residual.active is None and gw.ctl.p.shape == (T.NP,)

    act = offer_and_wait(gw, ob, offer(TRUE, 3))
    assert act.code == "RESIDUAL_ACTIVATED" and act.detail["version"] == 3 and act.detail["active_version"] == 3
    # the plant's own correction explains the data: its loss is below 30 % of the physics'
    # (sensor noise and the EKF's start states keep it above zero)
    assert act.detail["candidate_loss"] < 0.3 * act.detail["active_loss"]
    ekf = gw.ctl.estimator.ekf
    assert ekf.p is gw.ctl.p and gw.ctl.p.shape == (K.NP_HYBRID,) and K.has_residual(ekf.p)

    # the EKF's prediction step now runs the hybrid model: with no measurement (all NaN) its
    # state follows explicit Euler at 1 s (the EKF's propagation) of the hybrid model's f,
    # and differs from the physics' by the residual's effect (+1.5 W/m³, 30 % more air
    # exchange, over 10 min)
    x0 = ekf.x.copy()
    n = 600
    U = np.tile([0.2, 0.0, 0.3, 60.0, 0.0], (n, 1))
    W = np.tile([T_OUT, 3.5, 0.5, 0.0, AGE0 + 0.3, 1.0], (n, 1))
    ekf.run(U, W, np.full((n, len(gw.ctl.obs.channels)), np.nan))

    def euler(p):
        x = x0[: T.NX].copy()
        for k in range(n):
            x = x + f(0.0, x, U[k], W[k], p)
        return x

    ref, phys = euler(gw.ctl.p), euler(gw.ctl.p[: T.NP])
    # 1e-9 K: the same Euler steps of the same f (rounding only); the hybrid and physics
    # predictions differ by far more (> 0.05 K)
    assert ekf.x[T.X_TA] == pytest.approx(ref[T.X_TA], abs=1e-9)
    assert ekf.x[T.X_CO2] == pytest.approx(ref[T.X_CO2], abs=1e-7)
    assert abs(ref[T.X_TA] - phys[T.X_TA]) > 0.05
    ekf.x[:] = x0  # leave the filter as it was for the next test


def test_rollback_restores_previous_parameters_bit_exactly(edge):
    gw, ob = edge
    assert gw.models.residual.active[0] == 3
    p_phys = gw.ctl.p[: T.NP].copy()
    p_v3 = gw.ctl.p.copy()
    # a version that is no better than the active one stays out; v3 stays bit-identical
    assert offer_and_wait(gw, ob, offer(TRUE, 4)).code == "RESIDUAL_REJECTED"
    assert gw.ctl.p.tobytes() == p_v3.tobytes()
    gw.on_message(ParameterUpdate(farm="farm-a", update_id="rb-1", action="rollback"))
    ev = events(ob)[-1]
    assert ev.code == "RESIDUAL_ROLLED_BACK" and ev.detail["active_version"] is None
    assert gw.ctl.p.tobytes() == p_phys.tobytes() and gw.ctl.estimator.ekf.p is gw.ctl.p
    gw.on_message(ParameterUpdate(farm="farm-a", update_id="rb-2", action="rollback"))
    assert events(ob)[-1].code == "RESIDUAL_REJECTED"  # nothing left to roll back
    kinds = [e.kind for e in gw.models.residual.events]
    assert kinds == ["rejected", "rejected", "activated", "rejected", "rolled_back", "rejected"]


def test_rollback_to_a_previous_version_is_bit_exact():
    """Two activations, then a rollback: the vector is v1's, byte for byte (independent of
    the gateway: the registry's ActiveResidual with a stub recent-loss comparison)."""
    from flocktwin.twin.params import nominal_params
    from flocktwin.twin.registry import ActiveResidual

    p = nominal_params(DESIGN)
    a = ActiveResidual()
    a.previous, a.active = None, (1, bias_net(0.5, 0.0))
    p1 = a.params(p).copy()
    a.previous, a.active = a.active, (2, bias_net(1.0, 0.1))
    assert a.params(p).tobytes() != p1.tobytes()
    a.rollback("t")
    assert a.active[0] == 1 and a.params(p).tobytes() == p1.tobytes()


def test_recent_data_restarts_after_a_gap():
    rd = RecentData(max_hours=3)
    h = RecentHour(np.zeros(T.NX), np.zeros((60, T.NU)), np.zeros((60, T.NW)), np.zeros((60, T.NYG)), 3600.0)
    rd.add(h, 1.0)
    rd.add(RecentHour(h.x0, h.U, h.W, h.Y, 7200.0), 3601.0)
    assert len(rd) == 2
    rd.add(RecentHour(h.x0, h.U, h.W, h.Y, 14400.0), 10801.0)  # an hour missing
    assert len(rd) == 1
