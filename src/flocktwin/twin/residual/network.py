"""The residual network as plain numpy: weights, standardisation, the parameter block the
compiled model reads, a batch forward pass, and storage (``.npz``) — what the edge needs,
without the training library."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flocktwin.twin.layout import NP
from flocktwin.twin.residual import kernel as K


@dataclass
class ResidualNet:
    """A trained residual: MLP weights (W: out × in), input standardisation (mu, sd),
    the clip range of the standardised inputs (lo, hi), the channel scales, the heater
    capacity the heater feature is a fraction of, and the time-of-day offset [d]."""

    W1: np.ndarray
    b1: np.ndarray
    W2: np.ndarray
    b2: np.ndarray
    W3: np.ndarray
    b3: np.ndarray
    mu: np.ndarray
    sd: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    out_scale: np.ndarray
    heater_kw: float
    tod0: float = 0.0
    clip: bool = True
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        shapes = {
            "W1": (K.N_H, K.N_IN),
            "b1": (K.N_H,),
            "W2": (K.N_H, K.N_H),
            "b2": (K.N_H,),
            "W3": (K.N_OUT, K.N_H),
            "b3": (K.N_OUT,),
            "mu": (K.N_IN,),
            "sd": (K.N_IN,),
            "lo": (K.N_IN,),
            "hi": (K.N_IN,),
            "out_scale": (K.N_OUT,),
        }
        for name, shape in shapes.items():
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape != shape:
                raise ValueError(f"ResidualNet.{name}: shape {a.shape}, expected {shape}")
            setattr(self, name, a)
        if np.any(self.sd <= 0):
            raise ValueError("ResidualNet.sd must be positive")

    @classmethod
    def zeros(cls, heater_kw: float, out_scale: np.ndarray | None = None) -> ResidualNet:
        """A network whose correction is exactly zero (the physics model)."""
        return cls(
            W1=np.zeros((K.N_H, K.N_IN)),
            b1=np.zeros(K.N_H),
            W2=np.zeros((K.N_H, K.N_H)),
            b2=np.zeros(K.N_H),
            W3=np.zeros((K.N_OUT, K.N_H)),
            b3=np.zeros(K.N_OUT),
            mu=np.zeros(K.N_IN),
            sd=np.ones(K.N_IN),
            lo=np.full(K.N_IN, -1e9),
            hi=np.full(K.N_IN, 1e9),
            out_scale=np.ones(K.N_OUT) if out_scale is None else np.asarray(out_scale, dtype=float),
            heater_kw=heater_kw,
        )

    # ------------------------------------------------------------------ the block in p
    def block(self, context: np.ndarray | None = None) -> np.ndarray:
        """The residual block (K.BLOCK_SIZE,) that follows the physics in ``p``."""
        b = np.zeros(K.BLOCK_SIZE)
        b[K.H_MAGIC] = K.MAGIC
        b[K.H_NIN], b[K.H_NH], b[K.H_NOUT] = K.N_IN, K.N_H, K.N_OUT
        b[K.H_HEATER_KW] = self.heater_kw
        b[K.H_TOD0] = self.tod0
        b[K.H_CLIP] = 1.0 if self.clip else 0.0
        lay = K.block_layout()
        for name, arr in (
            ("mu", self.mu),
            ("sd", self.sd),
            ("lo", self.lo),
            ("hi", self.hi),
            ("out_scale", self.out_scale),
            ("W1", self.W1),
            ("b1", self.b1),
            ("W2", self.W2),
            ("b2", self.b2),
            ("W3", self.W3),
            ("b3", self.b3),
        ):
            o, n = lay[name]
            b[o : o + n] = np.ravel(arr)
        o, n = lay["context"]
        b[o : o + n] = np.zeros(n) if context is None else np.asarray(context, dtype=float)
        return b

    def attach(self, p: np.ndarray, context: np.ndarray | None = None) -> np.ndarray:
        """The hybrid parameter vector: the physics ``p[:NP]`` followed by this network."""
        return np.concatenate([np.asarray(p[:NP], dtype=float), self.block(context)])

    @classmethod
    def from_params(cls, p: np.ndarray) -> ResidualNet:
        """The network carried by a hybrid parameter vector."""
        if not K.has_residual(np.asarray(p, dtype=float)):
            raise ValueError("parameter vector carries no residual block")
        b = np.asarray(p[NP:], dtype=float)
        lay = K.block_layout()

        def part(name: str, shape: tuple[int, ...]) -> np.ndarray:
            o, n = lay[name]
            return b[o : o + n].reshape(shape).copy()

        return cls(
            W1=part("W1", (K.N_H, K.N_IN)),
            b1=part("b1", (K.N_H,)),
            W2=part("W2", (K.N_H, K.N_H)),
            b2=part("b2", (K.N_H,)),
            W3=part("W3", (K.N_OUT, K.N_H)),
            b3=part("b3", (K.N_OUT,)),
            mu=part("mu", (K.N_IN,)),
            sd=part("sd", (K.N_IN,)),
            lo=part("lo", (K.N_IN,)),
            hi=part("hi", (K.N_IN,)),
            out_scale=part("out_scale", (K.N_OUT,)),
            heater_kw=float(b[K.H_HEATER_KW]),
            tod0=float(b[K.H_TOD0]),
            clip=bool(b[K.H_CLIP] > 0.5),
        )

    # ------------------------------------------------------------------ numpy inference
    def standardise(self, phi: np.ndarray) -> np.ndarray:
        xi = (np.asarray(phi, dtype=float) - self.mu) / self.sd
        return np.clip(xi, self.lo, self.hi) if self.clip else xi

    def forward(self, phi: np.ndarray) -> np.ndarray:
        """Channels z for feature rows φ (n, N_IN) (or one row), numpy."""
        xi = self.standardise(phi)
        h1 = np.maximum(xi @ self.W1.T + self.b1, 0.0)
        h2 = np.maximum(h1 @ self.W2.T + self.b2, 0.0)
        return (h2 @ self.W3.T + self.b3) * self.out_scale

    def jacobian(self, phi: np.ndarray) -> np.ndarray:
        """dz/dφ (N_OUT, N_IN) at one feature row, numpy (the analytic MLP Jacobian)."""
        phi = np.asarray(phi, dtype=float)
        xi_raw = (phi - self.mu) / self.sd
        live = np.ones(K.N_IN)
        if self.clip:
            live = ((xi_raw >= self.lo) & (xi_raw <= self.hi)).astype(float)
        xi = self.standardise(phi)
        a1 = self.W1 @ xi + self.b1
        a2 = self.W2 @ np.maximum(a1, 0.0) + self.b2
        d1 = (a1 > 0).astype(float)
        d2 = (a2 > 0).astype(float)
        return (
            (self.out_scale[:, None] * self.W3) @ (d2[:, None] * self.W2) @ (d1[:, None] * self.W1) * (live / self.sd)
        )

    # ------------------------------------------------------------------ storage
    def save(self, path: str | Path) -> None:
        """Weights and metadata as one ``.npz`` (the model registry's artefact)."""
        arrays = {n: getattr(self, n) for n in ("W1", "b1", "W2", "b2", "W3", "b3", "mu", "sd", "lo", "hi")}
        arrays["out_scale"] = self.out_scale
        head = {"heater_kw": self.heater_kw, "tod0": self.tod0, "clip": self.clip, "meta": self.meta}
        np.savez(Path(path), header=np.array(json.dumps(head)), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> ResidualNet:
        with np.load(Path(path), allow_pickle=False) as d:
            head = json.loads(str(d["header"]))
            arrays = {k: d[k] for k in d.files if k != "header"}
        return cls(**arrays, heater_kw=head["heater_kw"], tod0=head["tod0"], clip=head["clip"], meta=head["meta"])


def set_context(p: np.ndarray, lag_errors: np.ndarray | None) -> None:
    """Write the held context into a hybrid ``p`` in place: the lagged 1-h prediction errors
    (T K, RH %, CO2 ppm, NH3 ppm) of the calibrated physics model, or None (unknown)."""
    o = NP + K.O_CTX
    if lag_errors is None or not np.all(np.isfinite(lag_errors)):
        p[o : o + K.N_CTX] = 0.0
    else:
        p[o : o + 4] = lag_errors
        p[o + 4] = 1.0


def feature_rows(
    X: np.ndarray, U: np.ndarray, W: np.ndarray, heater_kw: float, tod0: float, ctx: np.ndarray
) -> np.ndarray:
    """The raw features φ (n, N_IN) for state, input, disturbance and context rows (numpy
    twin of :func:`kernel.features`, for training)."""
    from flocktwin.twin import layout as T

    n = X.shape[0]
    phi = np.zeros((n, K.N_IN))
    phi[:, 0:5] = X[:, [T.X_TA, T.X_TW, T.X_CO2, T.X_NH3, T.X_W]]
    phi[:, 5] = W[:, T.W_TOUT]
    phi[:, 6] = W[:, T.W_WOUT]
    phi[:, 7] = W[:, T.W_GHI]
    ang = 2 * np.pi * (W[:, T.W_AGE] + tod0)
    phi[:, 8] = np.sin(ang)
    phi[:, 9] = np.cos(ang)
    phi[:, 10] = W[:, T.W_AGE]
    phi[:, 11] = W[:, T.W_ACT]
    phi[:, 12] = U[:, T.U_SW]
    phi[:, 13] = U[:, T.U_TU]
    phi[:, 14] = U[:, T.U_HT] / max(heater_kw, 1e-9)
    phi[:, 15] = U[:, T.U_PAD]
    phi[:, K.F_CTX :] = np.broadcast_to(ctx, (n, K.N_CTX)) if np.ndim(ctx) == 1 else ctx
    return phi
