"""Calibration of the twin: recursive least squares online, batch least squares at
commissioning.

Batch: prediction-error minimisation over many short segments (multiple shooting).
Each segment starts from measured air temperature, gases and humidity, with the
unmeasured structure temperature placed between air and outdoors by a fitted fraction;
the twin is simulated with the measured inputs and weather and compared with the
measured group means. Parameters are fitted in log space with scipy's trust-region
least squares.

RLS: the textbook exponentially weighted recursive least squares (Ljung 1999, eq. 11.61),
as pure functions plus a thin class; used online for the ventilation effectiveness from
the CO2 tracer balance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from flocktwin.twin import layout as T
from flocktwin.twin.model import h_batch, simulate
from flocktwin.twin.observe import humidity_ratio_g_kg
from flocktwin.twin.params import ross_weight_table

# parameters the batch fit may adjust, by index in the twin parameter vector
FIT_PARAMS = {
    "c_air": T.P_CA,
    "c_struct": T.P_CW,
    "g_out": T.P_GOS,
    "g_struct_air": T.P_GSA,
    "g_floor": T.P_GF,
    "vent_eff": T.P_VENT_EFF,
    "heater_eff": T.P_HEAT_EFF,
    "latent": T.P_LAT,
}
# extra fitted quantities that are not model parameters
EXTRA = ("tw_fraction", "met_multiplier", "nh3_factor")


# ----------------------------------------------------------------------------- RLS
def rls_update(
    theta: np.ndarray, P: np.ndarray, phi: np.ndarray, y: float, lam: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """One RLS step with forgetting factor ``lam``: returns (theta, P)."""
    Pphi = P @ phi
    k = Pphi / (lam + phi @ Pphi)
    theta = theta + k * (y - phi @ theta)
    P = (P - np.outer(k, Pphi)) / lam
    return theta, P


@dataclass
class RLS:
    """Thin stateful wrapper around :func:`rls_update`."""

    theta: np.ndarray
    P: np.ndarray
    lam: float = 1.0
    n: int = 0

    @classmethod
    def start(cls, n_params: int, p0: float = 1e6, lam: float = 1.0) -> RLS:
        return cls(theta=np.zeros(n_params), P=np.eye(n_params) * p0, lam=lam)

    def update(self, phi: np.ndarray, y: float) -> None:
        if not (np.all(np.isfinite(phi)) and np.isfinite(y)):
            return  # a missing sample carries no information
        self.theta, self.P = rls_update(self.theta, self.P, phi, y, self.lam)
        self.n += 1


def co2_regression(
    c: np.ndarray, c_out: float, q_nominal: np.ndarray, g_heater: np.ndarray, volume: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Regressors for the CO2 tracer balance, V dc/dt = e_v Q_nom (c_out - c) + 1e6 G:

    y_k = V (c[k+1] - c[k]) / dt - 1e6 G_heater[k] = phi_k . [e_v, G_birds]
    with phi_k = [Q_nom[k] (c_out - c[k]), 1e6]. Returns (Phi, y)."""
    y = volume * np.diff(c) / dt - 1e6 * g_heater[:-1]
    Phi = np.column_stack([q_nominal[:-1] * (c_out - c[:-1]), np.full(len(y), 1e6)])
    return Phi, y


# ----------------------------------------------------------------------------- batch
@dataclass(frozen=True)
class Segment:
    """A stretch of 1-min data: inputs U (n, NU), disturbances W (n, NW), measured group
    means Y (n+1, 4) (NaN allowed), all at step ``dt``."""

    U: np.ndarray
    W: np.ndarray
    Y: np.ndarray
    dt: float = 60.0


@dataclass
class CalibrationResult:
    p: np.ndarray
    extra: dict[str, float]
    cost: float
    rmse: dict[str, float] = field(default_factory=dict)
    nfev: int = 0


def segment_start(seg: Segment, p: np.ndarray, tw_fraction: float, met: float, nh3_g_s: float) -> np.ndarray:
    """Initial twin state from the segment's first measured means."""
    y0 = seg.Y[0]
    w0 = seg.W[0]
    x = np.zeros(T.NX)
    x[T.X_TA] = y0[T.Y_T]
    x[T.X_TW] = y0[T.Y_T] - tw_fraction * (y0[T.Y_T] - w0[T.W_TOUT])
    x[T.X_CO2] = y0[T.Y_CO2]
    x[T.X_NH3] = y0[T.Y_NH3]
    x[T.X_W] = float(humidity_ratio_g_kg(np.array(y0[T.Y_T]), np.array(y0[T.Y_RH]), p[T.P_PATM]))
    x[T.X_M] = float(np.interp(w0[T.W_AGE], np.arange(71.0), ross_weight_table()))
    x[T.X_MET] = met
    x[T.X_UA] = 1.0
    x[T.X_VE] = 1.0
    x[T.X_GN] = nh3_g_s
    return x


def nominal_nh3_g_s(age_d: float, birds: float, factor: float = 1.0) -> float:
    """Wheeler et al. (2006): 0.031 g NH3 per bird per day, per day of age. [g/s]"""
    return factor * 0.031 * max(age_d, 0.5) * birds / 86400.0


def predict_segment(seg: Segment, p: np.ndarray, extra: dict[str, float]) -> np.ndarray:
    """Simulated group outputs (n+1, 4) for a segment."""
    age0 = float(seg.W[0, T.W_AGE])
    x0 = segment_start(
        seg, p, extra["tw_fraction"], extra["met_multiplier"], nominal_nh3_g_s(age0, p[T.P_BIRDS], extra["nh3_factor"])
    )
    X = simulate(x0, np.ascontiguousarray(seg.U), np.ascontiguousarray(seg.W), p, seg.dt)
    return h_batch(X, p)


_SCALE = np.array([1.0, 5.0, 150.0, 2.0])  # residual weights: K, % RH, ppm CO2, ppm NH3


def fit(
    segments: list[Segment],
    p0: np.ndarray,
    names: tuple[str, ...] = tuple(FIT_PARAMS),
    extras: tuple[str, ...] = EXTRA,
    bounds_factor: float = 5.0,
    max_nfev: int = 60,
) -> CalibrationResult:
    """Batch least squares of the named parameters (log scale, within p0/f..p0*f)."""
    idx = [FIT_PARAMS[n] for n in names]
    x_nom = np.concatenate([np.log(p0[idx]), np.log([0.5, 1.0, 1.0][: len(extras)])])
    lo = x_nom - np.log(bounds_factor)
    hi = x_nom + np.log(bounds_factor)

    def unpack(z: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
        p = p0.copy()
        p[idx] = np.exp(z[: len(idx)])
        ex = {"tw_fraction": 0.5, "met_multiplier": 1.0, "nh3_factor": 1.0}
        for j, n in enumerate(extras):
            ex[n] = float(np.exp(z[len(idx) + j]))
        return p, ex

    def residuals(z: np.ndarray) -> np.ndarray:
        p, ex = unpack(z)
        out = []
        for s in segments:
            r = (predict_segment(s, p, ex)[1:] - s.Y[1:]) / _SCALE
            out.append(np.nan_to_num(r, nan=0.0).ravel())
        return np.concatenate(out)

    sol = least_squares(residuals, x_nom, bounds=(lo, hi), x_scale=1.0, max_nfev=max_nfev, method="trf")
    p, ex = unpack(sol.x)
    res = residuals(sol.x).reshape(-1, 4) * _SCALE
    rmse = {n: float(np.sqrt(np.mean(res[:, g] ** 2))) for g, n in enumerate(("t", "rh", "co2", "nh3"))}
    return CalibrationResult(p=p, extra=ex, cost=float(sol.cost), rmse=rmse, nfev=int(sol.nfev))
