"""The residual's model registry and its activation at the edge (twin/registry.py): versions
round-trip with their SHA-256, a candidate is activated only when it beats the active
model on recent data, rejected otherwise, and a rollback returns to the previous one.
Reference: data made by the twin's own model with a known extra heat source, so the
network that carries that source must win and one that doubles it must lose."""

import numpy as np
import pytest

from flocktwin.config import load_preset
from flocktwin.twin import layout as T
from flocktwin.twin.model import h_batch, simulate
from flocktwin.twin.params import nominal_params
from flocktwin.twin.registry import ActiveResidual, ModelRegistry, recent_loss
from flocktwin.twin.residual import ResidualNet
from flocktwin.twin.residual import kernel as K

HEATER_KW = 436.0


def _net(heat_w_m3):
    net = ResidualNet.zeros(HEATER_KW)
    net.b3[K.C_HEAT] = heat_w_m3  # out_scale 1: W/m³ everywhere
    return net


@pytest.fixture(scope="module")
def recent():
    """Six hours of 1-min data from the twin with +1 W/m³ of heat, and its exact states."""
    p = nominal_params(load_preset("default").design_view())
    rng = np.random.default_rng(3)
    n = 360
    U = np.tile([0.2, 0.0, 0.3, 80.0, 0.0], (n, 1)) * rng.uniform(0.6, 1.4, (n, T.NU))
    W = np.tile([2.0, 3.5, 0.5, 0.0, 10.0, 1.0], (n, 1))
    x0 = np.array([24.0, 12.0, 2000.0, 8.0, 7.0, 0.3, 1.0, 1.0, 0.2, 1.0, 5.0])
    ph = _net(1.0).attach(p)
    X = simulate(x0, U, W, ph, 60.0)
    return p, (X[:n], U, W, h_batch(X, ph))


def test_registry_round_trip_and_integrity(tmp_path):
    reg = ModelRegistry(tmp_path)
    assert reg.latest() is None
    v1 = reg.register(_net(0.5), "2021-01-10", "2021-02-20", {"val_loss": 1.9}, "2021-02-21T00:00:00Z")
    v2 = reg.register(_net(1.0), "2021-01-10", "2021-02-27", {"val_loss": 1.7}, "2021-02-28T00:00:00Z")
    assert (v1.version, v2.version) == (1, 2) and reg.latest() == v2
    assert ModelRegistry(tmp_path).versions() == [v1, v2]  # the index persists
    assert reg.load(1).b3[K.C_HEAT] == 0.5
    (tmp_path / v2.file).write_bytes((tmp_path / v1.file).read_bytes())  # tampered file
    with pytest.raises(ValueError, match="SHA-256"):
        reg.load(2)


def test_activation_only_when_better_on_recent_data(recent):
    p, rec = recent
    # the data's own correction has zero loss up to rounding; physics and a doubled source do not
    assert recent_loss(p, _net(1.0), *rec) < 1e-12
    assert recent_loss(p, None, *rec) > 1e-3
    edge = ActiveResidual()
    ev = edge.consider(2, _net(2.0), p, rec, "t1")  # doubles the error: physics stays
    assert ev.kind == "rejected" and edge.active is None
    ev = edge.consider(3, _net(1.0), p, rec, "t2")
    assert ev.kind == "activated" and edge.active[0] == 3
    assert ev.candidate_loss < ev.active_loss
    ev = edge.consider(4, _net(0.9), p, rec, "t3")  # worse than the active exact one
    assert ev.kind == "rejected" and edge.active[0] == 3
    assert edge.params(p).shape == (K.NP_HYBRID,)
    ev = edge.rollback("t4")
    assert ev.kind == "rolled_back" and edge.active is None and edge.params(p).shape == (T.NP,)
    assert [e.kind for e in edge.events] == ["rejected", "activated", "rejected", "rolled_back"]
