"""The model-update round trip on the testbed: an edge runs, the cloud retrains from its
store, the edge decides on the hours after the offer.

``round_trip(hours)``: the gateway on the preset's testbed house (the blueprint EKF beside
the reference RBC, the testbed weather service's nowcast), every outbox record stored
through ``CloudService.ingest_many``, :func:`flocktwin.cloud.retrain.retrain` on that
store, the version's ``ParameterUpdate`` handed to the same gateway, which runs on until
it has decided. Returns the registry's scores and the edge's decision with its losses.
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from flocktwin.clock import SimClock
from flocktwin.cloud import retrain
from flocktwin.cloud.service import CloudService
from flocktwin.cloud.settings import CloudSettings
from flocktwin.config import load_preset
from flocktwin.control.estimator import TwinEstimator
from flocktwin.control.rbc import ReferenceRBC
from flocktwin.edge.gateway import EdgeGateway, GatewayConfig
from flocktwin.edge.outbox import Outbox
from flocktwin.edge.protocol import decode
from flocktwin.testbed.house import make_house
from flocktwin.testbed.weather_service import TestbedWeatherService

T0 = 1.7e9  # the edge's clock at the start [s since the epoch]


class TwinRBC:
    """The reference RBC with the blueprint EKF beside it (what soft sync sends)."""

    def __init__(self) -> None:
        self.inner = ReferenceRBC()
        self.control_interval_s = self.inner.control_interval_s

    def reset(self, context) -> None:  # type: ignore[no-untyped-def]
        self.inner.reset(context)
        self.estimator = TwinEstimator(context)

    def observe(self, y) -> None:  # type: ignore[no-untyped-def]
        self.estimator.observe(y)

    @property
    def ekf(self):  # type: ignore[no-untyped-def]
        return self.estimator.ekf

    @property
    def obs(self):  # type: ignore[no-untyped-def]
        return self.estimator.obs

    @property
    def p(self) -> np.ndarray:
        return self.estimator.p

    def twin_snapshot(self) -> np.ndarray:
        return self.estimator.state

    def step(self, t_s: float, y: Mapping[str, float]) -> dict[str, float]:
        return self.inner.step(t_s, y)


class Offline:
    """A transport that never connects: the records stay in the outbox for the study."""

    history_bytes = 0

    def start(self, live) -> None: ...  # type: ignore[no-untyped-def]
    def history_up(self) -> bool:
        return False

    def live_session(self) -> int:
        return 0

    def publish_record(self, rec) -> bool:  # type: ignore[no-untyped-def]
        return False

    def publish_live(self, msg) -> bool:  # type: ignore[no-untyped-def]
        return False

    def poll(self) -> list:
        return []

    def problem(self) -> str | None:
        return "offline"

    def close(self, death, timeout_s: float = 2.0) -> None: ...  # type: ignore[no-untyped-def]


def round_trip(hours: float = 168.0, preset: str = "default", seed: int = 0, epochs: int = 100) -> dict:
    """See the module docstring. ``hours`` of edge data before the retraining [h];
    ``seed``: the training's (the house uses the preset's scenario seed)."""
    cfg = load_preset(preset)
    house = make_house(cfg)
    ws = TestbedWeatherService(house.oracle().weather(), np.random.default_rng(0))
    with tempfile.TemporaryDirectory() as d:
        ob = Outbox(Path(d) / "edge.db")
        gw = EdgeGateway(house, TwinRBC(), ob, Offline(), SimClock(start=T0), "farm-a", house.design,
                         GatewayConfig(), weather=ws)  # fmt: skip
        gw.start()
        while gw.stats.hours < hours - 1e-6:
            gw.control_step()
        msgs = [decode(r.frame) for r in ob.pending(limit=100_000_000)]
        settings = CloudSettings(store=str(Path(d) / "cloud.db"), broker=None, escalation_tick_s=0, twin_sync=False)
        svc = CloudService(settings, clock=SimClock(start=T0 + hours * 3600.0), default_design=cfg.design_view())
        try:
            svc.open()
            svc.ingest_many(msgs)
            (res,) = retrain.retrain(svc.engine, Path(d) / "registry", T0 + hours * 3600.0, ["farm-a"],
                                     epochs=epochs, seed=seed)  # fmt: skip
        finally:
            svc.stop()
        out: dict = {"hours": hours, "preset": preset, "house_seed": cfg.scenario.seed, "seed": seed,
                     "windows": res.windows, "reason": res.reason}  # fmt: skip
        if res.update is None or res.version is None:
            ob.close()
            return out
        gw.on_message(res.update)
        while gw.models.pending is not None:
            gw.control_step()
        ev = gw.models.residual.events[-1]
        ob.close()
    return out | {
        "version": res.version.version,
        "data": [res.version.data_from, res.version.data_to],
        "scores": res.version.scores,
        "decision": ev.kind,
        "candidate_loss": ev.candidate_loss,
        "active_loss": ev.active_loss,
        "hours_compared": gw.models.min_hours,
    }
