"""Extended Kalman filter for the twin at 1 Hz (filterpy style).

Pure functions ``predict`` and ``update`` (numpy, Joseph-form covariance update) define
the filter; ``run_ekf`` is the same filter compiled with numba for speed, processing one
measurement group at a time: every healthy channel of a group (six T nodes, six RH
nodes, two CO2, two NH3) is gated on its own innovation, and the accepted channels are
fused as their mean with variance R/n, which equals sequential scalar updates because
they share one output row. NaN samples are skipped per channel. A channel whose
innovations fail the gate for most of a window is flagged faulty and excluded until it
has passed the gate again for a full window.

The augmented states (metabolic multiplier, envelope UA correction, NH3 emission rate)
are random walks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from flocktwin import _jit  # noqa: F401
from flocktwin.twin.layout import NX, NYG, X_GN, X_MET, X_UA, X_VE
from flocktwin.twin.model import f_into, h_into, h_jacobian_into, jacobian_x


# ----------------------------------------------------------------------------- pure functions
def predict(
    x: np.ndarray, P: np.ndarray, fx: np.ndarray, F: np.ndarray, Q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Prediction: x = fx (the propagated state), P = F P F' + Q."""
    return fx.copy(), F @ P @ F.T + Q


def update(
    x: np.ndarray, P: np.ndarray, y: np.ndarray, hx: np.ndarray, H: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Measurement update with the Joseph form P = (I-KH) P (I-KH)' + K R K'.

    Returns (x, P, innovation, innovation covariance)."""
    nu = y - hx
    S = H @ P @ H.T + R
    K = np.linalg.solve(S.T, (P @ H.T).T).T
    x = x + K @ nu
    IKH = np.eye(P.shape[0]) - K @ H
    P = IKH @ P @ IKH.T + K @ R @ K.T
    return x, P, nu, S


# ----------------------------------------------------------------------------- compiled filter
@njit(cache=True)
def _scalar_update(x, P, nu, Hrow, r, PH, K):
    """Scalar measurement update, Joseph form (I - K h) P (I - K h)' + K r K'."""
    n = x.shape[0]
    s = r
    # output rows have one or two nonzeros: skip the zero columns
    for i in range(n):
        acc = 0.0
        for j in range(n):
            hj = Hrow[j]
            if hj != 0.0:
                acc += P[i, j] * hj
        PH[i] = acc
    for i in range(n):
        s += Hrow[i] * PH[i]
    for i in range(n):
        K[i] = PH[i] / s
        x[i] += K[i] * nu
    # with the optimal gain the Joseph form reduces to P - K s K' up to rounding; we keep
    # the full Joseph expression for robustness: P - K PH' - PH K' + K (h P h' + r) K'
    hph = s - r
    for i in range(n):  # P stays symmetric: compute the upper triangle, mirror it
        for j in range(i, n):
            v = P[i, j] - K[i] * PH[j] - PH[i] * K[j] + K[i] * K[j] * (hph + r)
            P[i, j] = v
            P[j, i] = v
    return s


@njit(cache=True)
def _propagate_cov(P, A, Qd, dt, T1, T2, n):
    """P <- F P F' + Q with F = I + A dt, without forming F: P + dt (AP + PA') + dt² A P A'.

    A is sparse (about 30 of 121 entries), so both products loop over its nonzeros only."""
    T1[:, :] = 0.0
    T2[:, :] = 0.0
    for i in range(n):
        for k in range(n):
            a = A[i, k]
            if a != 0.0:
                for j in range(n):
                    T1[i, j] += a * P[k, j]  # A P
    for j in range(n):
        for k in range(n):
            a = A[j, k]
            if a != 0.0:
                for i in range(n):
                    T2[i, j] += T1[i, k] * a  # (A P) A'
    for i in range(n):
        for j in range(i, n):
            v = P[i, j] + dt * (T1[i, j] + T1[j, i]) + dt * dt * T2[i, j] + Qd[i, j]
            P[i, j] = v
            P[j, i] = v


FLATLINE_SAMPLES = 120  # identical repeats before a channel counts as stuck


@njit(cache=True)
def _loo_residual(c, g, groups, flags, yrow, pos):
    """Residual of channel c against a smooth profile through the group's other healthy
    channels along the house axis (spatial consistency): a parabola through five or more
    others (tunnel and inlet jets make the profile curved, not straight), else a line
    through three or four; NaN if fewer than 3 others. Allocation-free (runs per channel
    per sample): normal equations on positions scaled to the house length, Cramer's rule."""
    n = 0
    s0 = s1 = s2 = s3 = s4 = 0.0
    b0 = b1 = b2 = 0.0
    for j in range(yrow.shape[0]):
        if j == c or groups[j] != g or flags[j] or np.isnan(yrow[j]):
            continue
        t = pos[j] * 0.01
        y = yrow[j]
        n += 1
        s0 += 1.0
        s1 += t
        s2 += t * t
        s3 += t * t * t
        s4 += t * t * t * t
        b0 += y
        b1 += t * y
        b2 += t * t * y
    if n < 3:
        return np.nan
    tc = pos[c] * 0.01
    if n >= 5:
        det = s0 * (s2 * s4 - s3 * s3) - s1 * (s1 * s4 - s3 * s2) + s2 * (s1 * s3 - s2 * s2)
        if abs(det) > 1e-12:
            a0 = (b0 * (s2 * s4 - s3 * s3) - s1 * (b1 * s4 - s3 * b2) + s2 * (b1 * s3 - s2 * b2)) / det
            a1 = (s0 * (b1 * s4 - s3 * b2) - b0 * (s1 * s4 - s3 * s2) + s2 * (s1 * b2 - b1 * s2)) / det
            a2 = (s0 * (s2 * b2 - b1 * s3) - s1 * (s1 * b2 - b1 * s2) + b0 * (s1 * s3 - s2 * s2)) / det
            return yrow[c] - (a0 + a1 * tc + a2 * tc * tc)
    den = s0 * s2 - s1 * s1
    a1 = (s0 * b1 - s1 * b0) / den if den > 1e-12 else 0.0
    a0 = (b0 - a1 * s1) / s0
    return yrow[c] - (a0 + a1 * tc)


@njit(cache=True)
def run_ekf(x, P, U, W, Y, groups, pos, p, Qd, R, dt, gate, window, stats, flags, rej, last, same, X_out, every):
    """Run the EKF over the samples in ``Y``.

    x, P: state and covariance (updated in place). U (N, NU), W (N, NW): inputs and
    disturbances; Y (N, n_channels) measurements (NaN = missing); groups, pos
    (n_channels,): measurement group and position along the house [m] per channel; Qd
    (NX, NX) process noise per step; R (NYG,) channel variances; gate: threshold in
    sigmas; window: samples for fault flags. stats (NYG, 3): accumulated NIS, update
    count, rejections per group. flags, rej: per-channel fault flag and moving share of
    rejections. last, same: per-channel last value and count of identical repeats (a
    live sensor's noise exceeds its resolution, so a long flat line means it is stuck).
    X_out receives the estimate and variances every ``every`` samples. Returns the number
    of rows written.

    Faults: in groups of four or more channels a channel is rejected when it departs from
    a smooth profile (parabola, or line with few channels) through the others along the
    house (zone gradients are smooth, sensor faults are not); of a disagreeing pair, the channel farther from the
    prediction is rejected; a lone channel is gated on its innovation; a flat line
    longer than FLATLINE_SAMPLES is rejected whatever its value.
    """
    n_ch = Y.shape[1]
    N = Y.shape[0]
    n = x.shape[0]
    A = np.zeros((n, n))
    T1 = np.zeros((n, n))
    T2 = np.zeros((n, n))
    fx = np.zeros(n)
    hx = np.zeros(NYG)
    H = np.zeros((NYG, n))
    PH = np.zeros(n)
    K = np.zeros(n)
    Hrow = np.zeros(n)
    cnt = np.zeros(NYG, dtype=np.int64)
    rows = 0
    for k in range(N):
        jacobian_x(x, U[k], W[k], p, A)
        f_into(0.0, x, U[k], W[k], p, fx)
        for i in range(n):
            x[i] += dt * fx[i]
        _propagate_cov(P, A, Qd, dt, T1, T2, n)
        h_into(x, p, hx)
        h_jacobian_into(x, p, H)
        yrow = Y[k]
        for g in range(NYG):
            cnt[g] = 0
        for c in range(n_ch):
            if not flags[c] and not np.isnan(yrow[c]):
                cnt[groups[c]] += 1
        for g in range(NYG):
            s = R[g]
            for i in range(n):
                hi = H[g, i]
                if hi != 0.0:
                    for j in range(n):
                        s += hi * P[i, j] * H[g, j]
            lim = gate * np.sqrt(R[g])
            other = -1
            if cnt[g] == 2:
                for c in range(n_ch):
                    if groups[c] == g and not flags[c] and not np.isnan(yrow[c]):
                        other = c if other < 0 else other
            nu_acc = 0.0
            n_acc = 0.0
            for c in range(n_ch):
                if groups[c] != g or np.isnan(yrow[c]):
                    continue
                nu = yrow[c] - hx[g]
                bad = False
                if yrow[c] == last[c]:
                    same[c] += 1
                else:
                    same[c] = 0
                    last[c] = yrow[c]
                if cnt[g] >= 4 or (flags[c] and cnt[g] >= 3):
                    r = _loo_residual(c, g, groups, flags, yrow, pos)
                    bad = (not np.isnan(r)) and abs(r) > 2.0 * lim
                elif cnt[g] == 2 or (flags[c] and cnt[g] == 1):
                    # a pair cannot outvote itself: the one farther from the prediction loses
                    mate = -1
                    for j in range(n_ch):
                        if j != c and groups[j] == g and not np.isnan(yrow[j]) and not flags[j]:
                            mate = j
                    if mate >= 0:
                        nm = yrow[mate] - hx[g]
                        bad = abs(nu - nm) > 2.0 * lim and abs(nu) > abs(nm)
                else:
                    bad = nu * nu > gate * gate * s
                if same[c] > FLATLINE_SAMPLES:
                    bad = True
                rej[c] += ((1.0 if bad else 0.0) - rej[c]) / window
                if bad:
                    stats[g, 2] += 1.0
                if rej[c] > 0.5:
                    flags[c] = True
                elif rej[c] < 0.05:
                    flags[c] = False
                if flags[c] or bad:
                    continue
                nu_acc += nu
                n_acc += 1.0
            if n_acc == 0.0:
                continue
            nu_m = nu_acc / n_acc
            r = R[g] / n_acc
            for i in range(n):
                Hrow[i] = H[g, i]
            s = _scalar_update(x, P, nu_m, Hrow, r, PH, K)
            stats[g, 0] += nu_m * nu_m / s
            stats[g, 1] += 1.0
            h_into(x, p, hx)  # later groups see the updated state
            h_jacobian_into(x, p, H)
        # keep the augmented multipliers physical (projection onto their bounds)
        x[X_MET] = min(max(x[X_MET], 0.3), 3.0)
        x[X_UA] = min(max(x[X_UA], 0.2), 5.0)
        x[X_GN] = max(x[X_GN], 0.0)
        x[X_VE] = min(max(x[X_VE], 0.3), 3.0)
        if every > 0 and (k + 1) % every == 0 and rows < X_out.shape[0]:
            for i in range(n):
                X_out[rows, i] = x[i]
                X_out[rows, n + i] = P[i, i]
            rows += 1
    return rows


@dataclass
class EKF:
    """Thin stateful wrapper: holds x, P, tuning and fault flags; see :func:`run_ekf`."""

    x: np.ndarray
    P: np.ndarray
    p: np.ndarray
    Qd: np.ndarray
    R: np.ndarray
    groups: np.ndarray
    pos: np.ndarray | None = None
    dt: float = 1.0
    gate: float = 4.0
    window: int = 300
    stats: np.ndarray = field(default_factory=lambda: np.zeros((NYG, 3)))
    flags: np.ndarray | None = None
    rej: np.ndarray | None = None
    last: np.ndarray | None = None
    same: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.groups)
        self.flags = np.zeros(n, dtype=np.bool_) if self.flags is None else self.flags
        self.rej = np.zeros(n) if self.rej is None else self.rej
        self.pos = np.arange(n, dtype=float) if self.pos is None else np.asarray(self.pos, dtype=float)
        self.last = np.full(n, np.nan) if self.last is None else self.last
        self.same = np.zeros(n, dtype=np.int64) if self.same is None else self.same

    def run(self, U: np.ndarray, W: np.ndarray, Y: np.ndarray, every: int = 0) -> np.ndarray:
        """Filter a block of samples; returns estimates (and variances) every ``every`` samples."""
        n_out = Y.shape[0] // every if every > 0 else 0
        X_out = np.zeros((max(n_out, 1), 2 * NX))
        rows = run_ekf(
            self.x,
            self.P,
            np.ascontiguousarray(U),
            np.ascontiguousarray(W),
            np.ascontiguousarray(Y),
            self.groups,
            self.pos,
            self.p,
            self.Qd,
            self.R,
            self.dt,
            self.gate,
            self.window,
            self.stats,
            self.flags,
            self.rej,
            self.last,
            self.same,
            X_out,
            every,
        )
        return X_out[:rows]

    def mean_nis(self) -> np.ndarray:
        """Time-averaged normalised innovation squared per measurement group (1 dof each)."""
        return self.stats[:, 0] / np.maximum(self.stats[:, 1], 1.0)


def default_noise(dt: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Default tuning (Qd per step, R per channel of each group, P0).

    Q reflects model error of a one-zone model of a six-zone house: air temperature
    0.01 K/s, structure 0.002 K/s, gases and humidity their sensor-scale drift per
    second, the multipliers 0.5 %/h (they are parameters, not disturbances), the NH3
    emission ~3 %/h; the bird weight and the heat residual are not estimated. R is the
    per-channel variance of a sensor about the house mean (noise, calibration offset and
    the spread of the zones it samples); the group mean enters with R/n.
    """
    from flocktwin.twin import layout as T

    q = np.zeros(NX)
    q[T.X_TA] = 0.01**2
    q[T.X_TW] = 0.002**2
    q[T.X_CO2] = 2.0**2
    q[T.X_NH3] = 0.02**2
    q[T.X_W] = 0.002**2
    q[T.X_M] = 0.0  # weight follows the expected growth curve; only theta_met x m^0.75 is observable
    q[T.X_MET] = 0.005**2 / 3600.0
    q[T.X_UA] = 0.005**2 / 3600.0
    q[T.X_GN] = 0.03**2 / 3600.0
    q[T.X_QD] = 0.0  # heat residual kept in the state for studies; inactive by default (overlaps theta_ua)
    q[T.X_VE] = 0.005**2 / 3600.0
    Qd = np.diag(q * dt)
    R = np.array([0.2**2, 1.5**2, 20.0**2, 0.5**2])
    p0 = np.zeros(NX)
    p0[T.X_TA], p0[T.X_TW], p0[T.X_CO2], p0[T.X_NH3], p0[T.X_W] = 0.5**2, 3.0**2, 200.0**2, 3.0**2, 0.5**2
    p0[T.X_M], p0[T.X_MET], p0[T.X_UA], p0[T.X_GN] = 0.0, 0.2**2, 0.3**2, 0.1**2
    p0[T.X_QD] = 0.0
    p0[T.X_VE] = 0.2**2
    return Qd, R, np.diag(p0)
