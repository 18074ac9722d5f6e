"""Cost of the learned residual at the edge (``flocktwin bench hybrid``): inference and
the exact Jacobians per call, timed inside compiled loops (no Python call overhead),
against the physics model alone; and the numpy inference per row."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from flocktwin._jit import njit
from flocktwin.twin import layout as T
from flocktwin.twin.model import f_into, jacobian_x, jacobians
from flocktwin.twin.residual import kernel as K
from flocktwin.twin.residual.network import ResidualNet, feature_rows


@njit(cache=True)
def _loop_residual_f(x, u, w, p, n):
    dx = np.zeros(T.NX)
    for _ in range(n):
        K.residual_add_f(x, u, w, p, dx)
    return dx[0]


@njit(cache=True)
def _loop_residual_all(x, u, w, p, n):
    dx = np.zeros(T.NX)
    A = np.zeros((T.NX, T.NX))
    B = np.zeros((T.NX, T.NU))
    E = np.zeros((T.NX, T.NW))
    for _ in range(n):
        K.residual_add_f(x, u, w, p, dx)
        K.residual_add_jacobians(x, u, w, p, A, B, E)
    return dx[0] + A[0, 0] + B[0, 0] + E[0, 0]


@njit(cache=True)
def _loop_ekf_model(x, u, w, p, n):
    """The EKF's model calls per 1-Hz step: f_into and jacobian_x."""
    dx = np.zeros(T.NX)
    A = np.zeros((T.NX, T.NX))
    for _ in range(n):
        f_into(0.0, x, u, w, p, dx)
        jacobian_x(x, u, w, p, A)
    return dx[0] + A[0, 0]


@njit(cache=True)
def _loop_jacobians(x, u, w, p, n):
    s = 0.0
    for _ in range(n):
        A, _, _ = jacobians(0.0, x, u, w, p)
        s += A[0, 0]
    return s


def generic_net(heater_kw: float, seed: int = 0) -> ResidualNet:
    """A network with PyTorch-scale random weights whose units switch at the benchmark point
    (about half active: the cost of a trained network)."""
    rng = np.random.default_rng(seed)
    return ResidualNet(
        W1=rng.normal(0, 1 / np.sqrt(K.N_IN), (K.N_H, K.N_IN)),
        b1=rng.normal(0, 0.3, K.N_H),
        W2=rng.normal(0, 1 / np.sqrt(K.N_H), (K.N_H, K.N_H)),
        b2=rng.normal(0, 0.3, K.N_H),
        W3=rng.normal(0, 1 / np.sqrt(K.N_H), (K.N_OUT, K.N_H)),
        b3=rng.normal(0, 0.1, K.N_OUT),
        mu=np.zeros(K.N_IN),
        sd=np.ones(K.N_IN) * 50.0,
        lo=np.full(K.N_IN, -3.0),
        hi=np.full(K.N_IN, 3.0),
        out_scale=np.ones(K.N_OUT) * 0.1,
        heater_kw=heater_kw,
    )


def _best_us(fn, args, n: int, repeats: int) -> float:
    fn(*args, 10)  # compile / warm
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(*args, n)
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def bench_hybrid(p: np.ndarray, net: ResidualNet | None = None, calls: int = 20000, repeats: int = 5) -> dict:
    """Microseconds per call, best of ``repeats`` compiled loops of ``calls`` (one core):
    the residual's inference alone (its share of ``f``), inference plus the exact A, B, E
    contributions (``residual_add_f`` and ``residual_add_jacobians``: the issue's figure,
    goal <= 20 us), the EKF's per-step model calls (f_into + jacobian_x)
    and ``jacobians`` for the hybrid and the physics model, and numpy inference per row."""
    heater_kw = 436.0
    net = net or generic_net(heater_kw)
    ph = net.attach(p, context=np.array([0.3, -1.0, 60.0, 0.5, 1.0]))
    x = np.array([24.0, 16.0, 2500.0, 15.0, 9.0, 1.2, 1.0, 1.0, 0.5, 1.0, 5.0])
    u = np.array([0.4, 0.2, 0.5, 120.0, 0.0])
    w = np.array([6.0, 4.5, 3.5, 350.0, 21.3, 1.0])
    phi = feature_rows(x[None], u[None], w[None], net.heater_kw, net.tod0, ph[T.NP + K.O_CTX : T.NP + K.O_CTX + 5])
    a1 = net.W1 @ net.standardise(phi[0]) + net.b1
    rows = np.repeat(phi, 4096, axis=0)
    net.forward(rows)
    t0 = time.perf_counter()
    for _ in range(repeats):
        net.forward(rows)
    numpy_row = (time.perf_counter() - t0) / (repeats * rows.shape[0]) * 1e6
    t0 = time.perf_counter()
    for _ in range(200):
        net.forward(phi)
    numpy_call = (time.perf_counter() - t0) / 200 * 1e6
    args_h = (x, u, w, ph)
    args_p = (x, u, w, np.ascontiguousarray(p[: T.NP]))
    res = {
        "residual_inference_us": _best_us(_loop_residual_f, args_h, calls, repeats),
        "residual_inference_and_jacobians_us": _best_us(_loop_residual_all, args_h, calls, repeats),
        "ekf_model_calls_hybrid_us": _best_us(_loop_ekf_model, args_h, calls, repeats),
        "ekf_model_calls_physics_us": _best_us(_loop_ekf_model, args_p, calls, repeats),
        "jacobians_hybrid_us": _best_us(_loop_jacobians, args_h, calls, repeats),
        "jacobians_physics_us": _best_us(_loop_jacobians, args_p, calls, repeats),
        "numpy_inference_per_row_batched_us": numpy_row,
        "numpy_inference_one_row_us": numpy_call,
        "active_first_layer_units": int(np.sum(a1 > 0)),
        "goal_us": 20.0,
    }
    res["goal_met"] = bool(res["residual_inference_and_jacobians_us"] <= 20.0)
    return res


def bench_hybrid_from(model: Path | None = None, calls: int = 20000, preset: str = "default") -> dict:
    """:func:`bench_hybrid` on the preset's blueprint parameters for a trained network file
    (``.npz``, e.g. from ``flocktwin hybrid``) or the generic network."""
    from flocktwin.config import load_preset
    from flocktwin.twin.params import nominal_params

    p = nominal_params(load_preset(preset).design_view())
    net = ResidualNet.load(model) if model is not None else None
    out = bench_hybrid(p, net, calls)
    out["model"] = str(model) if model is not None else "generic (random weights, seed 0)"
    return out
