"""The learned residual inside the twin's state-space model: exact Jacobians of the hybrid
model against central differences, the compiled network against numpy, the physics model
unchanged without a block, the parameter block round trip and the edge's cost."""

import numpy as np
import pytest

from flocktwin.config import load_preset
from flocktwin.twin import layout as T
from flocktwin.twin.model import f, jacobians
from flocktwin.twin.params import nominal_params
from flocktwin.twin.residual import ResidualNet, feature_rows, set_context
from flocktwin.twin.residual import kernel as K


def _point(seed=0):
    rng = np.random.default_rng(seed)
    x = np.array([24.0, 15.0, 2500.0, 18.0, 9.0, 1.2, 1.05, 0.9, 0.6, 0.9, 8.0]) * (
        1 + 0.05 * rng.standard_normal(T.NX)
    )
    u = np.array([0.4, 0.3, 0.5, 120.0, 0.5])
    w = np.array([8.0, 5.0, 5.5, 400.0, 21.3, 1.1])
    return x, u, w


def random_net(seed=0, clip=False, heater_kw=436.0):
    """A network with generic weights (every unit's activation varies with every input)."""
    rng = np.random.default_rng(seed)
    x, u, w = _point(seed)
    phi = feature_rows(x[None], u[None], w[None], heater_kw, 0.0, np.array([0.3, -1.0, 80.0, 0.5, 1.0]))[0]
    sd = np.maximum(np.abs(phi), 1.0) * rng.uniform(0.5, 2.0, K.N_IN)
    return ResidualNet(
        W1=rng.normal(0, 1 / np.sqrt(K.N_IN), (K.N_H, K.N_IN)),
        b1=rng.normal(0, 0.3, K.N_H),
        W2=rng.normal(0, 1 / np.sqrt(K.N_H), (K.N_H, K.N_H)),
        b2=rng.normal(0, 0.3, K.N_H),
        W3=rng.normal(0, 1 / np.sqrt(K.N_H), (K.N_OUT, K.N_H)),
        b3=rng.normal(0, 0.1, K.N_OUT),
        mu=phi * rng.uniform(0.8, 1.2, K.N_IN),
        sd=sd,
        lo=np.full(K.N_IN, -3.0),
        hi=np.full(K.N_IN, 3.0),
        out_scale=np.array([0.2, 0.2, 2.0, 3.0, 100.0, 0.5]),
        heater_kw=heater_kw,
        tod0=0.1,
        clip=clip,
    )


@pytest.fixture(scope="module")
def p():
    return nominal_params(load_preset("default").design_view())


def test_zero_network_is_the_physics_model(p):
    x, u, w = _point()
    ph = ResidualNet.zeros(436.0).attach(p)
    assert len(ph) == K.NP_HYBRID
    np.testing.assert_array_equal(f(0.0, x, u, w, ph), f(0.0, x, u, w, p))
    for a, b in zip(jacobians(0.0, x, u, w, ph), jacobians(0.0, x, u, w, p), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hybrid_jacobians_match_finite_differences(p, seed):
    x, u, w = _point(seed)
    ph = random_net(seed).attach(p, context=np.array([0.3, -1.0, 80.0, 0.5, 1.0]))
    A, B, E = jacobians(0.0, x, u, w, ph)
    # the residual must actually contribute, or this test would only re-test the physics
    A0, B0, E0 = jacobians(0.0, x, u, w, p)
    for M, M0 in ((A, A0), (B, B0), (E, E0)):
        assert np.abs(M - M0).max() > 1e-4 * np.abs(M0).max()
    for M, v, idx in ((A, x, 0), (B, u, 1), (E, w, 2)):
        J = np.zeros_like(M)
        for j in range(len(v)):
            hstep = 1e-6 * max(abs(v[j]), 1.0)
            vp, vm = v.copy(), v.copy()
            vp[j] += hstep
            vm[j] -= hstep
            args_p = [x, u, w]
            args_m = [x, u, w]
            args_p[idx], args_m[idx] = vp, vm
            J[:, j] = (f(0.0, *args_p, ph) - f(0.0, *args_m, ph)) / (2 * hstep)
        # piecewise linear ReLU: central differences are exact unless a unit switches within
        # ±h (no unit sits that close to its kink at these generic points); 1e-5 for rounding
        scale = np.maximum(np.abs(J), 1e-12 + 1e-6 * np.abs(J).max())
        bad = np.abs(M - J) > 1e-5 * scale + 1e-13
        assert not bad.any(), (idx, np.argwhere(bad))


def test_clipped_inputs_have_zero_derivative(p):
    x, u, w = _point(0)
    net = random_net(0, clip=True)
    net.lo[:] = -0.05  # clip almost everything
    net.hi[:] = 0.05
    phi = feature_rows(x[None], u[None], w[None], net.heater_kw, net.tod0, np.zeros(K.N_CTX))[0]
    xi = (phi - net.mu) / net.sd
    Jn = net.jacobian(phi)
    outside = (xi < net.lo) | (xi > net.hi)
    assert outside.any() and (~outside).any()
    assert np.all(Jn[:, outside] == 0.0)


def test_compiled_network_equals_numpy(p):
    for seed in range(3):
        x, u, w = _point(seed)
        net = random_net(seed, clip=seed == 2)
        ctx = np.array([0.3, -1.0, 80.0, 0.5, 1.0])
        ph = net.attach(p, context=ctx)
        phi = feature_rows(x[None], u[None], w[None], net.heater_kw, net.tod0, ctx)[0]
        z_numba = K.residual_channels(x, u, w, ph)
        np.testing.assert_allclose(z_numba, net.forward(phi), rtol=1e-12, atol=1e-12)
        # and the derivative correction is the channel basis times z
        M = np.zeros((5, K.N_OUT))
        K.channel_basis(x, u, w, ph, M)
        d = f(0.0, x, u, w, ph) - f(0.0, x, u, w, p)
        np.testing.assert_allclose(d[[T.X_TA, T.X_CO2, T.X_NH3, T.X_W]], M[:4] @ z_numba, rtol=1e-10, atol=1e-14)
        assert np.all(d[[T.X_TW, T.X_M, T.X_MET, T.X_UA, T.X_GN, T.X_VE, T.X_GW]] == 0.0)


def test_block_round_trip_and_context(p, tmp_path):
    net = random_net(1, clip=True)
    ph = net.attach(p)
    back = ResidualNet.from_params(ph)
    for name in ("W1", "b1", "W2", "b2", "W3", "b3", "mu", "sd", "lo", "hi", "out_scale"):
        np.testing.assert_array_equal(getattr(back, name), getattr(net, name))
    net.save(tmp_path / "net.npz")
    again = ResidualNet.load(tmp_path / "net.npz")
    np.testing.assert_array_equal(again.attach(p), ph)
    set_context(ph, np.array([0.5, 2.0, -50.0, 1.0]))
    assert list(ph[T.NP + K.O_CTX : T.NP + K.O_CTX + K.N_CTX]) == [0.5, 2.0, -50.0, 1.0, 1.0]
    set_context(ph, None)
    assert not ph[T.NP + K.O_CTX : T.NP + K.O_CTX + K.N_CTX].any()
    with pytest.raises(ValueError, match="no residual block"):
        ResidualNet.from_params(p)


# The twin's model before the residual hook (commit f8018fe, the parent of the hybrid work).
# A deliberate change of the physics later must move this pin, with its reason.
PHYSICS_COMMIT = "f8018fe"


def _model_at_commit(tmp_path):
    """twin/model.py as it was at PHYSICS_COMMIT, imported from a copy (skips when the tests
    run outside a git checkout holding that commit, e.g. from an sdist)."""
    import importlib.util
    import shutil
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    if shutil.which("git") is None:
        pytest.skip("git is not available")
    res = subprocess.run(
        ["git", "-C", str(root), "show", f"{PHYSICS_COMMIT}:src/flocktwin/twin/model.py"],
        capture_output=True,
        text=True,
        check=False,
    )
    if res.returncode != 0:
        pytest.skip(f"commit {PHYSICS_COMMIT} is not in this checkout")
    path = tmp_path / "model_before_residual.py"
    path.write_text(res.stdout)
    spec = importlib.util.spec_from_file_location("model_before_residual", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _random_points(n, seed):
    """Generic operating points over the ranges of ``ekf.jacobian_pattern`` (cold and hot
    air, chicks to six-week birds, heaters, fans and pads anywhere in their range)."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x = np.zeros(T.NX)
        x[T.X_TA], x[T.X_TW] = rng.uniform(5.0, 38.0), rng.uniform(-10.0, 40.0)
        x[T.X_CO2], x[T.X_NH3], x[T.X_W] = rng.uniform(400, 5000), rng.uniform(0.5, 40), rng.uniform(2, 25)
        x[T.X_M], x[T.X_MET], x[T.X_UA] = rng.uniform(0.04, 3.5), rng.uniform(0.5, 2), rng.uniform(0.5, 2)
        x[T.X_GN], x[T.X_VE], x[T.X_GW] = rng.uniform(0.01, 1), rng.uniform(0.5, 2), rng.uniform(-10, 50)
        u = rng.uniform(0.0, 1.0, T.NU)
        u[T.U_HT] *= 500.0
        w = np.array([rng.uniform(-15, 38), rng.uniform(1, 20), rng.uniform(-15, 30), rng.uniform(0, 900), 0.0, 0.0])
        w[T.W_AGE], w[T.W_ACT] = rng.uniform(0, 45), rng.uniform(0.5, 1.5)
        yield x, u, w


def test_physics_model_is_bit_identical_to_before_the_residual(p, tmp_path):
    """Without a residual block (p of length NP) every model function returns exactly what
    it returned before the hybrid hook and the move of ``_bio``/``flows`` to ``twin.terms``
    (reference: the model source at PHYSICS_COMMIT, compiled here). Tolerance: none, bit
    for bit, on 50 random points, nominal and perturbed parameters. (RK4, the EKF and the
    MPC's stages call only these functions, whose sources are otherwise unchanged.)"""
    from flocktwin.twin import model as now

    old = _model_at_commit(tmp_path)
    rng = np.random.default_rng(7)
    p2 = p.copy()
    p2[: T.P_TABLE] *= rng.uniform(0.7, 1.4, T.P_TABLE)  # a calibrated-like parameter set
    assert p.shape == (T.NP,)
    for pp in (p, p2):
        for x, u, w in _random_points(25, 3):
            np.testing.assert_array_equal(now.f(0.0, x, u, w, pp), old.f(0.0, x, u, w, pp))
            for a, b in zip(now.jacobians(0.0, x, u, w, pp), old.jacobians(0.0, x, u, w, pp), strict=True):
                np.testing.assert_array_equal(a, b)
            A1, A2 = np.full((T.NX, T.NX), 0.5), np.full((T.NX, T.NX), 0.5)  # written over, not zeroed
            now.jacobian_x(x, u, w, pp, A1)
            old.jacobian_x(x, u, w, pp, A2)
            np.testing.assert_array_equal(A1, A2)
