"""Training the hybrid twin's residual (cloud side, PyTorch; never at the edge).

PyTorch is imported only inside the functions that train (:func:`_torch`), so importing
this module costs nothing without the ``hybrid`` extra; the cloud's retraining
(``cloud/retrain.py``) and the studies (``study/hybrid.py`` re-exports these names) call it.

The residual of :mod:`flocktwin.twin.residual` is trained by *multiple shooting through
the hybrid model*: windows of the recorded 1-min stream (measured group means, inputs,
weather; never the testbed's truth) start from the calibrated model's segment start, the
hybrid model is integrated with the same RK4 at 60 s as every twin prediction, and the
loss compares its outputs with the measured means over the window. The physics is a
PyTorch replica of :func:`flocktwin.twin.model.f` for the five physical states (a test
checks it against the compiled model, residual included); the augmented states are held
over a window, as in every twin prediction.

Loss = data + physics penalty (docs/twin.md, "The physics-penalised loss"):

- data: mean over windows, steps and the four groups of ((ŷ − y) / s)², s = 0.3 K,
  2 % RH, 100 ppm CO2 and 0.5 ppm + 5 % of the measured NH3 (the issue's 1-h goals);
- CIGR: the co2 channel squared (in units of its scale): CO2 enters a broiler house from
  the birds and the heaters only, so a CO2 correction must come through the metabolic
  channel, which moves sensible heat, moisture and CO2 in CIGR's ratios;
- bounds: squared excess of each channel's implied flow over its physical bound
  (:data:`BOUNDS`), and of the total NH3 emission below zero;
- states: along the rollout, squared NH3 below 0, CO2 below the outdoor level less
  50 ppm, and RH above 100 %.

The network is exported to :class:`~flocktwin.twin.residual.ResidualNet` (numpy), which
the compiled model runs at the edge.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from flocktwin.twin import layout as T
from flocktwin.twin.calibration import Segment, nominal_nh3_g_s, segment_start
from flocktwin.twin.model import h_batch, simulate
from flocktwin.twin.residual import kernel as K
from flocktwin.twin.residual.network import ResidualNet, feature_rows

log = logging.getLogger(__name__)

DATA_SCALE = np.array([0.3, 2.0, 100.0, 0.5])  # K, % RH, ppm CO2, ppm NH3
DATA_REL = np.array([0.0, 0.0, 0.0, 0.05])  # plus 5 % of the measured NH3 (the MAPE goal)
# channel scales (the network's raw outputs are O(1)): relative, relative, W/m³,
# g/s per 1000 m³, ppm/h, relative
OUT_SCALE = np.array([0.1, 0.1, 1.0, 1.0, 50.0, 0.3])
# physical bounds of each channel's implied flow (lo, hi); docs/twin.md derives them
BOUNDS = {
    "met": (-0.3, 0.3),  # flock heat production vs CIGR: bird heat factor 0.9-1.1 and the dark factor
    "vent": (-0.5, 0.5),  # air exchange vs the calibrated fan curves: capacity 0.7-0.95, leakage 1-3 x
    "heat": (-3.0, 3.0),  # W/m³: ~30 % of envelope UA x 20 K, or the brooders' radiant share
    "moist": (-2.0, 6.0),  # g/s per 1000 m³: wet litter ~17 g/s in 5,940 m³; the CIGR latent error
}
LAMBDA = {"cigr": 1.0, "bounds": 10.0, "states": 10.0}
LAG_H = 1.0  # the context: the calibrated physics' prediction error made 1 h earlier


# ----------------------------------------------------------------------------- windows (numpy)
@dataclass
class Windows:
    """Training windows: start states x0 (n, NX), inputs U (n, H, NU), disturbances W (n, H, NW),
    measured means Y (n, H, NYG) at steps 1..H, context (n, N_CTX), origin minute (n,)."""

    x0: np.ndarray
    U: np.ndarray
    W: np.ndarray
    Y: np.ndarray
    ctx: np.ndarray
    origin: np.ndarray
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return self.x0.shape[0]

    def subset(self, idx: np.ndarray) -> Windows:
        return Windows(self.x0[idx], self.U[idx], self.W[idx], self.Y[idx], self.ctx[idx], self.origin[idx], self.meta)

    @staticmethod
    def concat(ws: list[Windows]) -> Windows:
        return Windows(
            np.concatenate([w.x0 for w in ws]),
            np.concatenate([w.U for w in ws]),
            np.concatenate([w.W for w in ws]),
            np.concatenate([w.Y for w in ws]),
            np.concatenate([w.ctx for w in ws]),
            np.concatenate([w.origin for w in ws]),
            ws[0].meta,
        )


def start_state(U: np.ndarray, W: np.ndarray, Y: np.ndarray, o: int, p: np.ndarray, extra: dict, birds: float):
    """The calibrated model's start at minute ``o`` (measured means, the fitted structure
    fraction, metabolic multiplier and NH3 factor): what the ``calibrated`` and ``hybrid``
    shadow variants start from."""
    seg = Segment(U=U[o : o + 1], W=W[o : o + 1], Y=Y[o : o + 2], dt=60.0)
    age = float(W[o, T.W_AGE])
    return segment_start(
        seg,
        p,
        extra["tw_fraction"],
        extra["met_multiplier"],
        nominal_nh3_g_s(age, birds, extra["nh3_factor"]),
    )


def lag_context(
    U: np.ndarray, W: np.ndarray, Y: np.ndarray, o: int, p: np.ndarray, extra: dict, birds: float
) -> np.ndarray:
    """The context at minute ``o``: measured minus predicted group means now, for the
    calibrated physics model's prediction made LAG_H earlier (flag 1), or zeros (flag 0)
    when there is no such history. RH, CO2 and NH3 errors where a mean is missing are 0."""
    L = int(LAG_H * 60)
    ctx = np.zeros(K.N_CTX)
    if o - L < 0:
        return ctx
    x0 = start_state(U, W, Y, o - L, p[: T.NP], extra, birds)
    X = simulate(x0, np.ascontiguousarray(U[o - L : o]), np.ascontiguousarray(W[o - L : o]), p[: T.NP], 60.0)
    e = Y[o] - h_batch(X[-1:], p[: T.NP])[0]
    if not np.all(np.isfinite(e)):
        return ctx
    ctx[:4] = e
    ctx[4] = 1.0
    return ctx


def make_windows(
    U: np.ndarray,
    W: np.ndarray,
    Y: np.ndarray,
    p: np.ndarray,
    extra: dict,
    birds: float,
    horizon: int = 60,
    stride: int = 60,
    first: int = 60,
    x_start: np.ndarray | None = None,
) -> Windows:
    """Windows of ``horizon`` minutes every ``stride`` minutes of one recorded flock.
    x_start (n_min, NX): start states per minute (e.g. an EKF's), else the calibrated start."""
    n = U.shape[0]
    origins = np.arange(first, n - horizon - 1, stride)
    x0 = np.zeros((origins.size, T.NX))
    ctx = np.zeros((origins.size, K.N_CTX))
    for i, o in enumerate(origins):
        x0[i] = start_state(U, W, Y, o, p, extra, birds) if x_start is None else x_start[o - 1]
        ctx[i] = lag_context(U, W, Y, o, p, extra, birds)
    idx = origins[:, None] + np.arange(horizon)[None, :]
    return Windows(
        x0=x0,
        U=U[idx],
        W=W[idx],
        Y=Y[idx + 1],  # the state after k+1 steps is compared with the mean of minute o+k+1
        ctx=ctx,
        origin=origins,
        meta={"horizon": horizon, "stride": stride},
    )


def standardisation(win: Windows, heater_kw: float, tod0: float = 0.0) -> tuple[np.ndarray, ...]:
    """Input mean, SD and the clip range (standardised min/max seen, widened by 10 % of the
    span) from the windows' features along the measured path."""
    n, H = win.U.shape[:2]
    Xm = np.zeros((n * H, T.NX))
    Yf = win.Y.reshape(-1, T.NYG)
    Xm[:, T.X_TA] = Yf[:, T.Y_T]
    Xm[:, T.X_TW] = np.repeat(win.x0[:, T.X_TW], H)
    Xm[:, T.X_CO2] = Yf[:, T.Y_CO2]
    Xm[:, T.X_NH3] = Yf[:, T.Y_NH3]
    Xm[:, T.X_W] = np.repeat(win.x0[:, T.X_W], H)
    phi = feature_rows(Xm, win.U.reshape(-1, T.NU), win.W.reshape(-1, T.NW), heater_kw, tod0, np.repeat(win.ctx, H, 0))
    phi = phi[np.all(np.isfinite(phi), axis=1)]
    mu = phi.mean(axis=0)
    sd = phi.std(axis=0)
    sd = np.where(sd > 1e-6, sd, 1.0)
    # the context's flag and the time of day are not standardised away
    mu[K.F_CTX + 4], sd[K.F_CTX + 4] = 0.0, 1.0
    mu[8:10], sd[8:10] = 0.0, 1.0
    z = (phi - mu) / sd
    span = z.max(axis=0) - z.min(axis=0)
    return mu, sd, z.min(axis=0) - 0.1 * span, z.max(axis=0) + 0.1 * span


# ----------------------------------------------------------------------------- torch model
def _torch():
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - the 'ml' extra
        raise ImportError("training the residual needs PyTorch: pip install 'flocktwin[hybrid]'") from exc
    torch.set_num_threads(1)
    return torch


def build_module(p: np.ndarray, net: ResidualNet | None, seed: int):
    """The hybrid model as a torch module (physics replica + MLP), initialised from ``net``
    or, without one, with PyTorch's default init and a zero last layer (the physics)."""
    torch = _torch()
    nn = torch.nn

    class Hybrid(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            torch.manual_seed(seed)
            self.l1 = nn.Linear(K.N_IN, K.N_H)
            self.l2 = nn.Linear(K.N_H, K.N_H)
            self.l3 = nn.Linear(K.N_H, K.N_OUT)
            self.double()  # before copying a network in: float32 weights would round it
            with torch.no_grad():
                if net is not None:
                    for lin, Wm, b in ((self.l1, net.W1, net.b1), (self.l2, net.W2, net.b2), (self.l3, net.W3, net.b3)):
                        lin.weight.copy_(torch.as_tensor(Wm))
                        lin.bias.copy_(torch.as_tensor(b))
                else:
                    self.l3.weight.zero_()
                    self.l3.bias.zero_()
            self.p = [float(v) for v in np.asarray(p[: T.NP], dtype=float)]

        def channels(self, xi):
            h = torch.relu(self.l1(xi))
            h = torch.relu(self.l2(h))
            return self.l3(h)

    return Hybrid()


class TorchTwin:
    """Batched hybrid dynamics in torch for the physical states (T_a, T_w, CO2, NH3, W), the
    augmented states (bird mass, θ_met, θ_ua, NH3 emission, θ_vent, moisture source) held
    over a window as in every twin prediction.

    Everything that depends only on the inputs, the weather, the held states and the context
    is computed once per window step (:meth:`step_terms`, batched over steps), so a RK4 stage
    costs only the state-dependent part: torch's per-operation overhead, not arithmetic,
    is the training cost."""

    def __init__(self, module, mu, sd, lo, hi, out_scale, heater_kw: float, tod0: float, clip: bool) -> None:
        torch = _torch()
        self.torch = torch
        self.m = module
        self.mu = torch.as_tensor(mu)
        self.sd = torch.as_tensor(sd)
        self.lo = torch.as_tensor(lo)
        self.hi = torch.as_tensor(hi)
        self.s = torch.as_tensor(out_scale)
        self.heater_kw = heater_kw
        self.tod0 = tod0
        self.clip = clip
        self.residual = True

    def step_terms(self, x0, U, W, ctx, dt: float = 60.0):
        """State-independent terms for every step: dict of (B, H) tensors, and the first
        layer's pre-activation from the non-state features (B, H, N_H). The bird mass grows
        along the Ross table as in the compiled model (its derivative is constant over a
        step, so the RK4 stages' masses are exact): ``bio``, ``bio_h``, ``bio_f`` are the
        flock's heat factor at a step's start, middle and end."""
        torch = self.torch
        p = self.m.p
        H = U.shape[1]
        m0, th, ua, gn, ve, gw = (x0[:, i][:, None] for i in (T.X_M, T.X_MET, T.X_UA, T.X_GN, T.X_VE, T.X_GW))
        ev = p[T.P_VENT_EFF] * ve
        qtu = ev * p[T.P_QTU] * U[..., T.U_TU]
        qv = ev * p[T.P_QSW] * U[..., T.U_SW] + qtu + p[T.P_QLEAK]
        age = W[..., T.W_AGE]
        nb = p[T.P_BIRDS] * torch.clamp(1.0 - p[T.P_SURV] * age, min=0.0)
        table = torch.as_tensor(p[T.P_TABLE : T.P_TABLE + T.N_TABLE], dtype=U.dtype)
        d = torch.clamp(age, 0.0, 69.0).floor().long()
        g = (table[d + 1] - table[d]) / 86400.0  # kg/s
        m = m0 + dt * (torch.cumsum(g, dim=1) - g)  # mass at each step's start
        act = W[..., T.W_ACT]

        def flock(mass):
            return th * nb * 10.62 * torch.clamp(mass, min=0.01) ** 0.75 / 1000.0 * act

        bio = flock(m)  # W per (W/hpu) of the flock
        dwb = W[..., T.W_TOUT] - W[..., T.W_TWB]
        pad = U[..., T.U_PAD] * p[T.P_PAD_ETA]
        q_heat = p[T.P_HEAT_EFF] * U[..., T.U_HT] * 1000.0
        V = p[T.P_V]
        rho = p[T.P_RHO]
        tout, wout = W[..., T.W_TOUT], W[..., T.W_WOUT]
        t = {
            "qv": qv,
            "bio": bio,
            "bio_h": flock(m + 0.5 * dt * g),
            "bio_f": flock(m + dt * g),
            "tout": tout,
            "wout": wout,
            "k_t": p[T.P_RHOCP] * (qv * tout - qtu * pad * dwb) + q_heat + p[T.P_GF] * p[T.P_TG],
            "g_t": p[T.P_RHOCP] * qv + p[T.P_GSA] + p[T.P_GF],
            "k_w": ua * p[T.P_GOS] * tout + p[T.P_SOL] * W[..., T.W_GHI],
            "g_w": ua * p[T.P_GOS] + p[T.P_GSA],
            "k_c": qv * p[T.P_CO2_OUT] + 1e6 * q_heat * p[T.P_HEAT_CO2],
            "k_n": 1e3 * gn / p[T.P_RHO_NH3],
            "k_h": qv * wout + qtu * pad * dwb * (1006.0 / 2450.0) + (q_heat * p[T.P_HEAT_H2O] * 1000.0 + gw) / rho,
            "wh": 1e3 * 0.031 * torch.clamp(age, min=0.5) * p[T.P_BIRDS] / 86400.0 / p[T.P_RHO_NH3] / V,
        }
        t = {k: v.expand_as(qv) for k, v in t.items()}
        if not self.residual:
            return t, None
        ang = 2 * np.pi * (age + self.tod0)
        other = torch.stack(
            [
                tout,
                wout,
                W[..., T.W_GHI],
                torch.sin(ang),
                torch.cos(ang),
                age,
                W[..., T.W_ACT],
                U[..., T.U_SW],
                U[..., T.U_TU],
                U[..., T.U_HT] / max(self.heater_kw, 1e-9),
                U[..., T.U_PAD],
            ],
            dim=-1,
        )
        other = torch.cat([other, ctx[:, None, :].expand(-1, H, -1)], dim=-1)
        xi = (other - self.mu[5:]) / self.sd[5:]
        if self.clip:
            xi = torch.maximum(torch.minimum(xi, self.hi[5:]), self.lo[5:])
        l1 = self.m.l1
        pre = xi @ l1.weight[:, 5:].T + l1.bias
        return t, pre

    def deriv(self, xs, t, pre, stage: str = "bio"):
        """(dxs (B, 5), z (B, N_OUT) or None) for the step terms ``t`` (dict of (B,)),
        first-layer pre-activation ``pre`` (B, N_H) and the flock term of the RK4 ``stage``
        (``bio``, ``bio_h`` or ``bio_f``)."""
        torch = self.torch
        p = self.m.p
        ta, tw, c, n, wr = xs.unbind(1)
        tot = 1000.0 + 20.0 * (20.0 - ta)
        sens = torch.clamp(0.61 * tot - 0.228 * ta * ta, min=0.0)
        bio, qv = t[stage], t["qv"]
        V = p[T.P_V]
        ca = p[T.P_CA]
        rho = p[T.P_RHO]
        kco2 = 1e6 / 1000.0 * 0.180 / 3600.0
        klat = p[T.P_LAT] / 2450.0
        d_ta = (bio * sens + t["k_t"] - t["g_t"] * ta + p[T.P_GSA] * tw) / ca
        d_tw = (t["k_w"] - t["g_w"] * tw + p[T.P_GSA] * ta) / p[T.P_CW]
        d_c = (t["k_c"] - qv * c + bio * tot * kco2) / V
        d_n = (t["k_n"] - qv * n) / V
        d_w = (t["k_h"] - qv * wr + klat * bio * (tot - sens) / rho) / V
        if pre is None:
            return torch.stack([d_ta, d_tw, d_c, d_n, d_w], dim=1), None
        xi = (xs - self.mu[:5]) / self.sd[:5]
        if self.clip:
            xi = torch.maximum(torch.minimum(xi, self.hi[:5]), self.lo[:5])
        h = torch.relu(xi @ self.m.l1.weight[:, :5].T + pre)
        h = torch.relu(self.m.l2(h))
        z = self.m.l3(h) * self.s
        zm, zv = z[:, K.C_MET], z[:, K.C_VENT]
        d_ta = d_ta + (zm * bio * sens + zv * p[T.P_RHOCP] * qv * (t["tout"] - ta) + z[:, K.C_HEAT] * V) / ca
        d_c = d_c + (zm * bio * tot * kco2 + zv * qv * (p[T.P_CO2_OUT] - c)) / V + z[:, K.C_CO2] / 3600.0
        d_n = d_n - zv * qv * n / V + z[:, K.C_NH3] * t["wh"]
        d_w = (
            d_w
            + (zm * klat * bio * (tot - sens) / rho + zv * qv * (t["wout"] - wr)) / V
            + z[:, K.C_MOIST] / (1000.0 * rho)
        )
        return torch.stack([d_ta, d_tw, d_c, d_n, d_w], dim=1), z

    def outputs(self, xs):
        torch = self.torch
        p = self.m.p
        ta = xs[..., 0]
        pw = p[T.P_PATM] * xs[..., 4] / (621.945 + xs[..., 4])
        ps = 610.94 * torch.exp(17.625 * ta / (ta + 243.04))
        return torch.stack([ta, 100.0 * pw / ps, xs[..., 2], xs[..., 3]], dim=-1)

    def rollout(self, x0, U, W, ctx, dt: float = 60.0):
        """RK4 at dt with U[:, k], W[:, k] held over step k: outputs (B, H, 4), states
        (B, H, 5) after each step, and the channels z at each step's start (B, H, N_OUT)."""
        torch = self.torch
        xs = x0[:, [T.X_TA, T.X_TW, T.X_CO2, T.X_NH3, T.X_W]]
        terms, pre = self.step_terms(x0, U, W, ctx, dt)
        H = U.shape[1]
        cols = {key: v.unbind(1) for key, v in terms.items()}
        pres = [None] * H if pre is None else pre.unbind(1)
        xs_all, zs = [], []
        for k in range(H):
            tk = {key: v[k] for key, v in cols.items()}
            pk = pres[k]
            k1, z = self.deriv(xs, tk, pk)
            k2, _ = self.deriv(xs + 0.5 * dt * k1, tk, pk, "bio_h")
            k3, _ = self.deriv(xs + 0.5 * dt * k2, tk, pk, "bio_h")
            k4, _ = self.deriv(xs + dt * k3, tk, pk, "bio_f")
            xs = xs + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            xs_all.append(xs)
            if z is not None:
                zs.append(z)
        Xs = torch.stack(xs_all, dim=1)
        Z = torch.stack(zs, dim=1) if zs else None
        return self.outputs(Xs), Xs, Z


# ----------------------------------------------------------------------------- loss and training
def physics_penalty(tt: TorchTwin, Yp, Xs, Z, x0, W):
    """The three penalty terms (cigr, bounds, states), each a mean over the batch."""
    torch = tt.torch
    p = tt.m.p
    s = tt.s
    cigr = ((Z[..., K.C_CO2] / s[K.C_CO2]) ** 2).mean()
    b = torch.zeros((), dtype=Z.dtype)
    for name, j in (("met", K.C_MET), ("vent", K.C_VENT), ("heat", K.C_HEAT), ("moist", K.C_MOIST)):
        lo, hi = BOUNDS[name]
        span = hi - lo
        b = b + ((torch.relu(Z[..., j] - hi) + torch.relu(lo - Z[..., j])) / span).pow(2).mean()
    # total NH3 emission (held state plus the channel's share of Wheeler's) stays >= 0
    wh = 0.031 * torch.clamp(W[..., T.W_AGE], min=0.5) * p[T.P_BIRDS] / 86400.0
    total = x0[:, None, T.X_GN] / wh + Z[..., K.C_NH3]
    b = b + torch.relu(-total).pow(2).mean()
    co2_floor = p[T.P_CO2_OUT] - 50.0
    st = (
        (torch.relu(-Xs[..., 3]) / 0.5).pow(2).mean()
        + (torch.relu(co2_floor - Xs[..., 2]) / 100.0).pow(2).mean()
        + (torch.relu(Yp[..., 1] - 100.0) / 2.0).pow(2).mean()
    )
    return {"cigr": cigr, "bounds": b, "states": st}


def validation_split(win: Windows, val_fraction: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) window indices: whole days, one in round(1/val_fraction) (days
    4, 9, 14, ... of the record), so the validation days span the flock's ages and no
    window shares a day with a training window; the last ``val_fraction`` of the windows
    in time when the record is shorter than that."""
    n = len(win)
    order = np.argsort(win.origin, kind="stable")
    k = max(2, round(1.0 / val_fraction))
    day = win.origin[order] // 1440
    val = (day % k) == k - 1
    if n >= 5 and val.any() and not val.all():
        return order[~val], order[val]
    n_val = max(1, round(val_fraction * n)) if n >= 5 else 0
    return order[: n - n_val], order[n - n_val :]


@dataclass
class TrainResult:
    net: ResidualNet
    history: list[dict]
    best_epoch: int
    seconds: float
    n_train: int
    n_val: int


def train_residual(
    win: Windows,
    p: np.ndarray,
    heater_kw: float,
    penalty: bool = True,
    epochs: int = 100,
    batch: int = 32,
    lr: float = 1e-3,
    weight_decay: float = 1e-3,
    patience: int = 10,
    val_fraction: float = 0.2,
    seed: int = 0,
    init: ResidualNet | None = None,
    context_dropout: float = 0.3,
    clip: bool = True,
    lambdas: dict[str, float] | None = None,
    standardise_from: ResidualNet | None = None,
) -> TrainResult:
    """Adam (L2 weight decay), batch 32, up to ``epochs`` epochs with early stopping on the
    validation days of :func:`validation_split` (its loss is the data term only).
    ``init``: fine-tune from a network (transfer); its standardisation is kept.
    ``context_dropout``: share of training windows whose context is blanked (flag 0), so
    "unknown" is a state the network has seen."""
    torch = _torch()
    lam = dict(LAMBDA if lambdas is None else lambdas)
    if not penalty:
        lam = {k: 0.0 for k in lam}
    rng = np.random.default_rng(seed)
    tr_idx, va_idx = validation_split(win, val_fraction)
    n, n_val = len(win), len(va_idx)
    ref = standardise_from or init
    if ref is not None:
        mu, sd, lo, hi = ref.mu, ref.sd, ref.lo, ref.hi
    else:
        mu, sd, lo, hi = standardisation(win.subset(tr_idx), heater_kw)
    module = build_module(p, init, seed)
    tt = TorchTwin(module, mu, sd, lo, hi, OUT_SCALE, heater_kw, 0.0, clip)
    opt = torch.optim.Adam(module.parameters(), lr=lr, weight_decay=weight_decay)
    ds = torch.as_tensor(DATA_SCALE)
    rel = torch.as_tensor(DATA_REL)

    def tensors(idx, drop: bool):
        ctx = win.ctx[idx].copy()
        if drop and context_dropout > 0:
            blank = rng.random(len(idx)) < context_dropout
            ctx[blank] = 0.0
        Y = win.Y[idx]
        return (
            torch.as_tensor(win.x0[idx]),
            torch.as_tensor(win.U[idx]),
            torch.as_tensor(win.W[idx]),
            torch.as_tensor(np.nan_to_num(Y)),
            torch.as_tensor(np.isfinite(Y).astype(float)),
            torch.as_tensor(ctx),
        )

    def data_loss(Yp, Y, mask):
        r = ((Yp - Y) / (ds + rel * Y.abs())) ** 2 * mask
        return r.sum() / mask.sum().clamp(min=1.0)

    def evaluate(idx) -> float:
        if len(idx) == 0:
            return float("nan")
        with torch.no_grad():
            x0, U, W, Y, mask, ctx = tensors(idx, drop=False)
            Yp, _, _ = tt.rollout(x0, U, W, ctx)
            return float(data_loss(Yp, Y, mask))

    t0 = time.perf_counter()
    history = []
    best = (evaluate(va_idx), -1, [t.detach().clone() for t in module.parameters()])
    history.append({"epoch": 0, "val": best[0]})
    stale = 0
    for ep in range(1, epochs + 1):
        perm = rng.permutation(tr_idx)
        tot = {"data": 0.0, "cigr": 0.0, "bounds": 0.0, "states": 0.0}
        nb = 0
        for s0 in range(0, len(perm), batch):
            idx = perm[s0 : s0 + batch]
            x0, U, W, Y, mask, ctx = tensors(idx, drop=True)
            Yp, Xs, Z = tt.rollout(x0, U, W, ctx)
            ld = data_loss(Yp, Y, mask)
            pen = physics_penalty(tt, Yp, Xs, Z, x0, W)
            loss = ld + sum(lam[k] * pen[k] for k in pen)
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot["data"] += ld.item()
            for k in pen:
                tot[k] += pen[k].item()
            nb += 1
        v = evaluate(va_idx)
        rec = {"epoch": ep, "val": v, **{k: tot[k] / max(nb, 1) for k in tot}}
        history.append(rec)
        log.info("epoch %d: %s", ep, rec)
        if n_val == 0 or v < best[0] - 1e-6:
            best = (v, ep, [t.detach().clone() for t in module.parameters()])
            stale = 0
        else:
            stale += 1
            if stale >= patience:
                break
    with torch.no_grad():
        for t, b in zip(module.parameters(), best[2], strict=True):
            t.copy_(b)
    net = export(module, mu, sd, lo, hi, heater_kw, clip)
    net.meta = {
        "best_epoch": best[1],
        "val_loss": best[0],
        "penalty": penalty,
        "lambdas": lam,
        "epochs_run": history[-1]["epoch"],
        "windows": n,
        "seed": seed,
    }
    return TrainResult(net, history, best[1], time.perf_counter() - t0, len(tr_idx), len(va_idx))


def export(module, mu, sd, lo, hi, heater_kw: float, clip: bool) -> ResidualNet:
    """The torch module's weights as the numpy :class:`ResidualNet` the edge runs."""
    g = {k: v.detach().cpu().numpy().astype(float) for k, v in module.state_dict().items() if k.startswith("l")}
    return ResidualNet(
        W1=g["l1.weight"],
        b1=g["l1.bias"],
        W2=g["l2.weight"],
        b2=g["l2.bias"],
        W3=g["l3.weight"],
        b3=g["l3.bias"],
        mu=np.asarray(mu, dtype=float),
        sd=np.asarray(sd, dtype=float),
        lo=np.asarray(lo, dtype=float),
        hi=np.asarray(hi, dtype=float),
        out_scale=OUT_SCALE.copy(),
        heater_kw=heater_kw,
        clip=clip,
    )


def export_onnx(net: ResidualNet, path) -> None:
    """The network (standardisation, clip, MLP, channel scales: φ -> z) as ONNX, to check
    with ONNX Runtime that an export matches the edge's numpy/numba inference."""
    torch = _torch()
    nn = torch.nn

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.l1 = nn.Linear(K.N_IN, K.N_H)
            self.l2 = nn.Linear(K.N_H, K.N_H)
            self.l3 = nn.Linear(K.N_H, K.N_OUT)
            for k in ("mu", "sd", "lo", "hi", "out_scale"):
                self.register_buffer(k, torch.as_tensor(getattr(net, k)))

        def forward(self, phi):
            xi = (phi - self.mu) / self.sd
            if net.clip:
                xi = torch.maximum(torch.minimum(xi, self.hi), self.lo)
            return self.l3(torch.relu(self.l2(torch.relu(self.l1(xi))))) * self.out_scale

    m = Net().double()
    with torch.no_grad():
        for lin, Wm, b in ((m.l1, net.W1, net.b1), (m.l2, net.W2, net.b2), (m.l3, net.W3, net.b3)):
            lin.weight.copy_(torch.as_tensor(Wm))
            lin.bias.copy_(torch.as_tensor(b))
    torch.onnx.export(
        m,
        (torch.zeros(1, K.N_IN, dtype=torch.float64),),
        str(path),
        input_names=["phi"],
        output_names=["z"],
        dynamic_axes={"phi": {0: "n"}, "z": {0: "n"}},
    )
