"""Weekly retraining in the cloud (cloud/retrain.py) from what the store holds.

The store is filled by a short simulated edge run through the real ingest path: the
gateway on the testbed house (a blueprint EKF beside the reference RBC) writes its outbox,
and every record goes through ``CloudService.ingest_many`` (the ingester's store and the
service's actions). The retraining is then given only the store's engine: the testbed is
out of reach. References: the edge's own hourly statistics (computed from the raw 1-Hz
samples) for the cloud's reconstruction from door points, within the door's error bound;
the twin snapshots for the windows' start states; the registry's index for the update's
hash; SHA-256 of the bytes sent."""

from __future__ import annotations

import hashlib
import json
import sys

import numpy as np
import pytest
import sqlalchemy as sa

from flocktwin.clock import SimClock
from flocktwin.cloud import db, retrain
from flocktwin.cloud.service import CloudService
from flocktwin.cloud.settings import CloudSettings
from flocktwin.config import load_preset
from flocktwin.edge.gateway import EdgeGateway, GatewayConfig
from flocktwin.edge.outbox import Outbox
from flocktwin.edge.protocol import decode
from flocktwin.study.retrain_eval import Offline, TwinRBC
from flocktwin.testbed.house import make_house
from flocktwin.testbed.weather_service import TestbedWeatherService
from flocktwin.twin import layout as T
from flocktwin.twin.registry import ModelRegistry, net_from_bytes

HOURS = 11  # 10 windows: each hour with a twin snapshot and the next one an hour later
T0 = 1.7e9


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("retrain")
    cfg = load_preset("default")
    house = make_house(cfg)
    ws = TestbedWeatherService(house.oracle().weather(), np.random.default_rng(0))
    ob = Outbox(tmp / "edge.db")
    gw = EdgeGateway(house, TwinRBC(), ob, Offline(), SimClock(start=T0), "farm-a", house.design,
                     GatewayConfig(), weather=ws)  # fmt: skip
    gw.start()
    while gw.stats.hours < HOURS - 1e-6:
        gw.control_step()
    msgs = [decode(r.frame) for r in ob.pending(limit=1_000_000)]
    edge = {"gw": gw, "outbox": ob}  # kept for the round trip; retrain() sees the store only
    settings = CloudSettings(store=str(tmp / "cloud.db"), broker=None, escalation_tick_s=0, twin_sync=False)
    svc = CloudService(settings, clock=SimClock(start=T0 + HOURS * 3600.0), default_design=cfg.design_view())
    svc.open()
    assert svc.ingest_many(msgs) == len(msgs)
    yield svc, tmp, cfg.design_view(), edge
    svc.stop()
    ob.close()


def test_windows_come_from_the_store_and_match_the_edge_statistics(store):
    svc, _tmp, design, _edge = store
    with svc.engine.connect() as conn:
        fw = retrain.farm_windows(conn, "farm-a", design, 0.0, 2e9)
        snaps = conn.execute(
            sa.select(db.records.c.t, db.records.c.body).where(db.records.c.stream == "twin").order_by(db.records.c.t)
        ).all()
        stats = {
            round(t): json.loads(b)
            for t, b in conn.execute(
                sa.select(db.records.c.t, db.records.c.body).where(db.records.c.stream == "stats")
            ).all()
        }
    win = fw.windows
    assert fw.snapshots == len(snaps) and len(win) == len(snaps) - 1 >= 8
    # the start states are the edge twin's snapshots, exactly
    first = json.loads(snaps[0][1])["state"]
    assert win.x0[0].tolist() == [first[n] for n in T.STATE_NAMES]
    # the heater's mean over each window's hour from the door points equals the edge's own
    # hourly mean of the 1-Hz samples within the door's bound (0.5 x the 1-unit accuracy of
    # positions); the window's hour is the stats record stamped an hour after its snapshot
    for k in range(len(win)):
        t_next = round(snaps[k][0] + 3600.0)
        edge_mean = stats[t_next]["signals"]["pos_heater"]["mean"]
        assert win.U[k, :, T.U_HT].mean() == pytest.approx(edge_mean, abs=0.5)
    assert np.isfinite(win.Y).mean() > 0.99


def test_retrain_registers_a_version_and_builds_its_update(store):
    svc, tmp, _design, edge = store
    now = T0 + HOURS * 3600.0
    res = retrain.retrain(svc.engine, tmp / "registry", now, ["farm-a"], epochs=1, min_windows=8)
    (r,) = res
    assert r.version is not None and r.version.version == 1 and r.windows >= 8
    reg = ModelRegistry(tmp / "registry" / "farm-a")
    rec = reg.latest()
    assert rec == r.version and rec.data_from < rec.data_to
    assert {"val_loss", "val_loss_physics", "windows_train", "windows_val"} <= set(rec.scores)
    up = r.update
    assert up.version == 1 and up.sha256 == rec.sha256 == hashlib.sha256(up.weights).hexdigest()
    net = net_from_bytes(up.weights)
    assert np.array_equal(net.W1, reg.load(1).W1) and net.meta["source"] == "cloud store"
    # the round trip: the update reaches the edge, which decides on its own recent hours,
    # and its decision reaches the cloud store as an event
    gw = edge["gw"]
    gw.on_message(up)
    while gw.models.pending is not None:  # the edge compares on hours recorded after the offer
        gw.control_step()
    new = [m for m in (decode(r.frame) for r in edge["outbox"].pending(limit=1_000_000)) if m.stream == "events"]
    codes = [m.code for m in new if m.code.startswith("RESIDUAL_")]
    assert codes[0] == "RESIDUAL_DEFERRED" and len(codes) == 2
    (ev,) = [m for m in new if m.code in ("RESIDUAL_ACTIVATED", "RESIDUAL_REJECTED")]
    assert ev.detail["version"] == 1 and ev.detail["hours_compared"] == 6
    assert np.isfinite(ev.detail["candidate_loss"]) and np.isfinite(ev.detail["active_loss"])
    assert svc.ingest_many(new) >= 1  # the decision is new to the store
    with svc.engine.connect() as conn:
        codes = [json.loads(b)["code"] for b in conn.execute(sa.select(db.records.c.body).where(
            db.records.c.stream == "events")).scalars()]  # fmt: skip
    assert ev.code in codes
    # a second run registers version 2 over the same data
    assert (
        retrain.retrain(svc.engine, tmp / "registry", now + 1, ["farm-a"], epochs=1, min_windows=8)[0].version.version
        == 2
    )


def test_schedule_is_weekly_on_the_injected_clock(store, monkeypatch):
    _svc, tmp, _design, _edge = store
    sch = retrain.RetrainSchedule(tmp / "registry")
    newest = sch.newest_created()
    assert newest is not None
    assert not sch.due(newest + 6 * 86400.0) and sch.due(newest + 7 * 86400.0)
    assert retrain.RetrainSchedule(tmp / "empty").due(0.0)  # never trained: due at once


def test_service_hook_runs_when_due(store, monkeypatch):
    svc, tmp, _design, _edge = store
    calls = []
    monkeypatch.setattr(retrain, "retrain", lambda *a, **k: calls.append(a[2]) or [])
    svc.settings = svc.settings.model_copy(update={"model_registry": str(tmp / "hook")})
    svc._retrain = None
    assert svc.retrain_if_due() == [] and calls == [svc.clock.now()]
    assert svc.retrain_if_due() is None  # a week has not passed on the service's clock
    svc.clock.advance(7 * 86400.0)
    assert svc.retrain_if_due() == [] and len(calls) == 2


def test_unknown_farm_and_missing_torch_are_one_line(store, monkeypatch):
    svc, tmp, _design, _edge = store
    with pytest.raises(retrain.RetrainError, match=r"no edge twin snapshots .*farm-x"):
        retrain.retrain(svc.engine, tmp / "registry", T0, ["farm-x"])
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch raises ImportError
    with pytest.raises(retrain.RetrainError, match=r"needs PyTorch .*flocktwin\[hybrid\]"):
        retrain.retrain(svc.engine, tmp / "registry", T0, ["farm-a"])


def test_cli_retrain(store):
    from typer.testing import CliRunner

    from flocktwin.cli import app

    svc, tmp, _design, _edge = store
    db_path = svc.settings.store
    args = [
        "cloud",
        "retrain",
        "--store",
        db_path,
        "--registry",
        str(tmp / "cli-reg"),
        "--epochs",
        "1",
        "--min-windows",
        "8",
    ]
    res = CliRunner().invoke(app, [*args, "--farm", "farm-a"])
    assert res.exit_code == 0, res.output
    assert "retrain farm-a:" in res.output and "version 1" in res.output
    bad = CliRunner().invoke(app, [*args, "--farm", "farm-x"])
    assert bad.exit_code == 2 and bad.output.strip().count("\n") == 0 and "farm-x" in bad.output
