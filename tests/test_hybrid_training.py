"""Training the hybrid twin's residual (study/hybrid.py, PyTorch): the torch replica of the
hybrid dynamics against the compiled twin (the independent reference: twin.model.f with
the residual block, and its RK4), the physics penalty term by term, and a tiny training
run that must learn a known model error. Small on purpose: the measurement is
``flocktwin hybrid``."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from flocktwin.config import load_preset  # noqa: E402
from flocktwin.study import hybrid as Hy  # noqa: E402
from flocktwin.twin import layout as T  # noqa: E402
from flocktwin.twin.model import f, simulate  # noqa: E402
from flocktwin.twin.params import nominal_params  # noqa: E402
from flocktwin.twin.residual import ResidualNet, feature_rows  # noqa: E402
from flocktwin.twin.residual import kernel as K  # noqa: E402

HEATER_KW = 436.0
CTX = np.array([0.4, -2.0, 90.0, 0.8, 1.0])


@pytest.fixture(scope="module")
def p():
    return nominal_params(load_preset("default").design_view())


def _state(rng):
    x = np.array([22.0, 14.0, 2200.0, 12.0, 8.0, 1.5, 1.1, 0.9, 0.5, 0.95, 6.0])
    x *= 1 + 0.05 * rng.standard_normal(T.NX)
    u = np.array([0.3, 0.2, 0.4, 150.0, 0.0]) * rng.uniform(0.5, 1.5, T.NU)
    w = np.array([4.0, 4.0, 2.5, 300.0, 18.3, 1.0]) * rng.uniform(0.8, 1.2, T.NW)
    return x, u, w


def _net(rng, x, u, w, clip):
    """A generic network (weights of PyTorch's init scale, biases so that units switch)."""
    phi = feature_rows(x[None], u[None], w[None], HEATER_KW, 0.0, CTX)[0]
    return ResidualNet(
        W1=rng.normal(0, 1 / np.sqrt(K.N_IN), (K.N_H, K.N_IN)),
        b1=rng.normal(0, 0.3, K.N_H),
        W2=rng.normal(0, 1 / np.sqrt(K.N_H), (K.N_H, K.N_H)),
        b2=rng.normal(0, 0.3, K.N_H),
        W3=rng.normal(0, 1 / np.sqrt(K.N_H), (K.N_OUT, K.N_H)),
        b3=rng.normal(0, 0.1, K.N_OUT),
        mu=phi * rng.uniform(0.9, 1.1, K.N_IN),
        sd=np.maximum(np.abs(phi), 1.0) * 0.3,
        lo=np.full(K.N_IN, -0.8),
        hi=np.full(K.N_IN, 0.8),
        out_scale=Hy.OUT_SCALE.copy(),
        heater_kw=HEATER_KW,
        clip=clip,
    )


def _twin(p, net):
    module = Hy.build_module(p, net, seed=0)
    return Hy.TorchTwin(module, net.mu, net.sd, net.lo, net.hi, net.out_scale, HEATER_KW, 0.0, net.clip)


@pytest.mark.parametrize("clip", [False, True])
def test_torch_replica_equals_the_compiled_hybrid_model(p, clip):
    """The torch dynamics the loss differentiates are the compiled model the edge runs:
    derivative and a 30-min RK4 rollout, residual included. Tolerance 1e-9 relative: the
    same float64 arithmetic in another order (rounding only)."""
    rng = np.random.default_rng(4)
    x, u, w = _state(rng)
    net = _net(rng, x, u, w, clip)
    ph = net.attach(p, context=CTX)
    tt = _twin(p, net)
    phys = [T.X_TA, T.X_TW, T.X_CO2, T.X_NH3, T.X_W]
    # the residual must contribute and (clip) some features must be clipped, or this tests less
    assert np.abs(f(0.0, x, u, w, ph) - f(0.0, x, u, w, p))[phys].max() > 1e-6
    U = np.tile(u, (30, 1)) * rng.uniform(0.8, 1.2, (30, T.NU))
    Wd = np.tile(w, (30, 1)) * rng.uniform(0.95, 1.05, (30, T.NW))
    x0 = torch.as_tensor(x[None])
    with torch.no_grad():
        terms, pre = tt.step_terms(x0, torch.as_tensor(U[None]), torch.as_tensor(Wd[None]), torch.as_tensor(CTX[None]))
        d, _ = tt.deriv(x0[:, phys], {k: v[:, 0] for k, v in terms.items()}, pre[:, 0])
        _, Xs, Z = tt.rollout(x0, torch.as_tensor(U[None]), torch.as_tensor(Wd[None]), torch.as_tensor(CTX[None]))
    ref = f(0.0, x, U[0], Wd[0], ph)[phys]
    np.testing.assert_allclose(d.numpy()[0], ref, rtol=1e-9, atol=1e-15)
    X = simulate(x, U, Wd, ph, 60.0)
    np.testing.assert_allclose(Xs.numpy()[0], X[1:, phys], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(Z.numpy()[0, 0], K.residual_channels(x, U[0], Wd[0], ph), rtol=1e-9, atol=1e-15)


def test_physics_penalty_terms(p):
    """Each penalty is zero inside its physical range and grows outside it (the definitions
    of docs/twin.md, 'The physics-penalised loss'): hand-set channels and states."""
    rng = np.random.default_rng(0)
    x, _, w = _state(rng)
    net = ResidualNet.zeros(HEATER_KW, Hy.OUT_SCALE)
    tt = _twin(p, net)
    B, H = 2, 3
    Z = torch.zeros((B, H, K.N_OUT), dtype=torch.float64)
    Xs = torch.as_tensor(np.tile(x[[T.X_TA, T.X_TW, T.X_CO2, T.X_NH3, T.X_W]], (B, H, 1)))
    Yp = tt.outputs(Xs)
    x0 = torch.as_tensor(np.tile(x, (B, 1)))
    W = torch.as_tensor(np.tile(w, (B, H, 1)))
    zero = Hy.physics_penalty(tt, Yp, Xs, Z, x0, W)
    assert all(float(v) == 0.0 for v in zero.values()), zero
    Z2 = Z.clone()
    Z2[..., K.C_CO2] = Hy.OUT_SCALE[K.C_CO2]  # a free CO2 source of one scale unit
    Z2[..., K.C_HEAT] = Hy.BOUNDS["heat"][1] + 1.0  # 1 W/m³ beyond the bound
    pen = Hy.physics_penalty(tt, Yp, Xs, Z2, x0, W)
    assert float(pen["cigr"]) == pytest.approx(1.0)  # exact: (1 unit)² averaged
    span = Hy.BOUNDS["heat"][1] - Hy.BOUNDS["heat"][0]
    assert float(pen["bounds"]) == pytest.approx((1.0 / span) ** 2, rel=1e-12)
    Xs2 = Xs.clone()
    Xs2[..., 3] = -0.5  # negative NH3 of 0.5 ppm on every step
    pen = Hy.physics_penalty(tt, Yp, Xs2, Z, x0, W)
    assert float(pen["states"]) == pytest.approx(1.0, rel=1e-12)


def test_training_learns_a_known_model_error(p):
    """Data from the twin's own model with an extra 1.5 W/m³ of heat (a brooder the blueprint
    lacks) and 25 % more CO2-free air exchange than the physics assumes: a few epochs on
    32 twenty-minute windows must cut the validation loss by more than half (the zero-initialised
    residual starts at the physics' loss; measured in development: a cut of ~90 %)."""
    rng = np.random.default_rng(1)
    p_true = p.copy()
    n, H = 32, 20
    x0s = np.zeros((n, T.NX))
    Us = np.zeros((n, H, T.NU))
    Ws = np.zeros((n, H, T.NW))
    Ys = np.zeros((n, H, T.NYG))
    net_true = ResidualNet.zeros(HEATER_KW, Hy.OUT_SCALE)
    net_true.b3[K.C_HEAT] = 1.5  # W/m³ (channel scale 1)
    net_true.b3[K.C_VENT] = 2.5  # x 0.1: +25 % air exchange
    ph_true = net_true.attach(p_true)
    for i in range(n):
        x, u, w = _state(rng)
        x0s[i] = x
        Us[i] = u * rng.uniform(0.7, 1.3, (H, T.NU))
        Ws[i] = w
        X = simulate(x, Us[i], Ws[i], ph_true, 60.0)
        from flocktwin.twin.model import h_batch

        Ys[i] = h_batch(X[1:], ph_true)
    win = Hy.Windows(x0s, Us, Ws, Ys, np.zeros((n, K.N_CTX)), np.arange(n), {"horizon": H})
    res = Hy.train_residual(win, p, HEATER_KW, epochs=12, patience=12, lr=3e-3, seed=0, context_dropout=0.0)
    v0 = res.history[0]["val"]
    vb = res.net.meta["val_loss"]
    assert vb < 0.5 * v0, (v0, vb)
    # the exported numpy network is the trained one: the compiled hybrid reproduces it
    x, u, w = x0s[-1], Us[-1, 0], Ws[-1, 0]
    phi = feature_rows(x[None], u[None], w[None], HEATER_KW, 0.0, np.zeros(K.N_CTX))[0]
    np.testing.assert_allclose(K.residual_channels(x, u, w, res.net.attach(p)), res.net.forward(phi), rtol=1e-10)


def test_validation_split_takes_whole_days():
    """One day in five is validation (days 4, 9, ...), whole days only, so no validation
    window shares a day with a training window; a record shorter than five days falls back
    to the last fifth in time."""
    n = 10 * 24  # hourly windows over ten days
    win = Hy.Windows(
        np.zeros((n, T.NX)),
        np.zeros((n, 1, T.NU)),
        np.zeros((n, 1, T.NW)),
        np.zeros((n, 1, T.NYG)),
        np.zeros((n, K.N_CTX)),
        np.arange(n) * 60,
        {},
    )
    tr, va = Hy.validation_split(win)
    days_va = set((win.origin[va] // 1440).tolist())
    assert days_va == {4, 9}
    assert not days_va & set((win.origin[tr] // 1440).tolist())
    assert len(tr) + len(va) == n
    short = win.subset(np.arange(48))
    tr, va = Hy.validation_split(short)
    assert len(va) == round(0.2 * 48) and va.min() > tr.max()
