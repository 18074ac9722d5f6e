"""The learned residual inside the twin's state-space model (reference design, Eq. 5).

The hybrid model is ``f(t, x, u, w, p) = f_phys(t, x, u, w, p) + M(x, u, w, p) z(φ)``:
an MLP (2 × 64 ReLU) maps the features φ to six *physical channels* z, and the channel
basis M turns them into corrections of the derivatives of air temperature, CO2, NH3 and
humidity ratio:

===  ==========  ========================================================  ==========
 j   channel     what it moves                                             unit of z
===  ==========  ========================================================  ==========
 0   met         the flock's metabolic production (sensible heat, latent   relative
                 moisture and CO2 together, in CIGR's ratios)
 1   vent        the total air exchange Q_v (heat, CO2, NH3 and moisture   relative
                 toward their outdoor values by the same flow)
 2   heat        sensible heat into the air not from birds or ventilation  W/m³
                 (envelope, floor, sun, radiant brooders)
 3   moist       moisture into the air not from birds (litter, drinkers)   g/s per 1000 m³
 4   co2         CO2 from neither birds nor ventilation (the loss          ppm/h
                 penalises it: there is no such source in a broiler house)
 5   nh3         NH3 emission, relative to Wheeler et al. (2006)           relative
===  ==========  ========================================================  ==========

The network lives in the parameter vector: ``p[:NP]`` is the physics, ``p[NP:]`` the
residual block (:func:`block_layout`), so every function of :mod:`twin.model` (``f``,
the exact Jacobians, RK4, the EKF's ``f_into``/``jacobian_x``, the MPC's LTV stages) is
the hybrid model when ``p`` carries a block and the physics model when it does not.

Features φ (N_IN = 21): T_air, T_struct, CO2, NH3, humidity ratio (the twin's state
estimate), outdoor T, humidity ratio and GHI, sin and cos of the time of day (from the
flock age: the age is counted from local midnight of the placement day), flock age,
activity, side-wall and tunnel fan fractions, heater fraction of capacity, pad, and the
*context*: the lagged 1-h prediction errors of T, RH, CO2 and NH3 of the calibrated
physics model and a flag saying they are known. The context is held over a prediction
(like the EKF's augmented states in the MPC) and lives in the block too
(:func:`set_context`); zero with flag 0 means "not known", which the training shows the
network. Inputs are standardised and clipped to the range seen in training (a ReLU net
extrapolates linearly, and a learned correction should not grow beyond its data).
"""

from __future__ import annotations

import numpy as np

from flocktwin._jit import njit
from flocktwin.twin.layout import (
    NP,
    P_BIRDS,
    P_CA,
    P_CO2_OUT,
    P_LAT,
    P_QSW,
    P_QTU,
    P_RHO,
    P_RHO_NH3,
    P_RHOCP,
    P_SURV,
    P_V,
    P_VENT_EFF,
    U_HT,
    U_PAD,
    U_SW,
    U_TU,
    W_ACT,
    W_AGE,
    W_GHI,
    W_TOUT,
    W_WOUT,
    X_CO2,
    X_M,
    X_MET,
    X_NH3,
    X_TA,
    X_TW,
    X_VE,
    X_W,
)
from flocktwin.twin.terms import CO2_HOUSE_M3_H_HPU, LATENT_J_G, _bio, flows

N_IN = 21
N_H = 64
N_OUT = 6
N_CTX = 5
C_MET, C_VENT, C_HEAT, C_MOIST, C_CO2, C_NH3 = range(N_OUT)
CHANNELS = ("met", "vent", "heat", "moist", "co2", "nh3")
FEATURES = (
    "t_air_c",
    "t_struct_c",
    "co2_ppm",
    "nh3_ppm",
    "w_g_kg",
    "t_out_c",
    "w_out_g_kg",
    "ghi_w_m2",
    "tod_sin",
    "tod_cos",
    "age_d",
    "activity",
    "u_sidewall",
    "u_tunnel",
    "u_heater_frac",
    "u_pad",
    "lag_err_t",
    "lag_err_rh",
    "lag_err_co2",
    "lag_err_nh3",
    "lag_known",
)
F_CTX = 16  # first context feature
MAGIC = 5.0e5 + 1.0  # block version 1

# block header offsets (relative to NP)
H_MAGIC, H_NIN, H_NH, H_NOUT, H_HEATER_KW, H_TOD0, H_CLIP = range(7)
N_HEADER = 8
O_MU = N_HEADER
O_SD = O_MU + N_IN
O_LO = O_SD + N_IN
O_HI = O_LO + N_IN
O_SOUT = O_HI + N_IN
O_CTX = O_SOUT + N_OUT
O_W1 = O_CTX + N_CTX
O_B1 = O_W1 + N_H * N_IN
O_W2 = O_B1 + N_H
O_B2 = O_W2 + N_H * N_H
O_W3 = O_B2 + N_H
O_B3 = O_W3 + N_OUT * N_H
BLOCK_SIZE = O_B3 + N_OUT
NP_HYBRID = NP + BLOCK_SIZE
TWO_PI = 2.0 * np.pi


def block_layout() -> dict[str, tuple[int, int]]:
    """(offset from NP, length) of each part of the residual block."""
    return {
        "header": (0, N_HEADER),
        "mu": (O_MU, N_IN),
        "sd": (O_SD, N_IN),
        "lo": (O_LO, N_IN),
        "hi": (O_HI, N_IN),
        "out_scale": (O_SOUT, N_OUT),
        "context": (O_CTX, N_CTX),
        "W1": (O_W1, N_H * N_IN),
        "b1": (O_B1, N_H),
        "W2": (O_W2, N_H * N_H),
        "b2": (O_B2, N_H),
        "W3": (O_W3, N_OUT * N_H),
        "b3": (O_B3, N_OUT),
    }


@njit(cache=True)
def has_residual(p):
    """True when ``p`` carries a residual block."""
    return p.shape[0] >= NP_HYBRID and p[NP + H_MAGIC] == MAGIC


@njit(cache=True)
def features(x, u, w, p, phi):
    """The raw features φ (N_IN,) at (x, u, w); the context comes from the block."""
    r = NP
    phi[0] = x[X_TA]
    phi[1] = x[X_TW]
    phi[2] = x[X_CO2]
    phi[3] = x[X_NH3]
    phi[4] = x[X_W]
    phi[5] = w[W_TOUT]
    phi[6] = w[W_WOUT]
    phi[7] = w[W_GHI]
    ang = TWO_PI * (w[W_AGE] + p[r + H_TOD0])
    phi[8] = np.sin(ang)
    phi[9] = np.cos(ang)
    phi[10] = w[W_AGE]
    phi[11] = w[W_ACT]
    phi[12] = u[U_SW]
    phi[13] = u[U_TU]
    phi[14] = u[U_HT] / max(p[r + H_HEATER_KW], 1e-9)
    phi[15] = u[U_PAD]
    for j in range(N_CTX):
        phi[F_CTX + j] = p[r + O_CTX + j]


@njit(cache=True)
def mlp_forward(p, phi, xi, live, a1, h1, h2, z):
    """Standardise and clip φ into ξ (``live``: 1 where ξ is inside its range, else 0),
    run the MLP, write the scaled channels z (N_OUT,). a1, h1, h2: work arrays (N_H,)."""
    r = NP
    clip = p[r + H_CLIP] > 0.5
    for i in range(N_IN):
        v = (phi[i] - p[r + O_MU + i]) / p[r + O_SD + i]
        live[i] = 1.0
        if clip:
            lo = p[r + O_LO + i]
            hi = p[r + O_HI + i]
            if v < lo:
                v = lo
                live[i] = 0.0
            elif v > hi:
                v = hi
                live[i] = 0.0
        xi[i] = v
    for k in range(N_H):
        acc = p[r + O_B1 + k]
        base = r + O_W1 + k * N_IN
        for i in range(N_IN):
            acc += p[base + i] * xi[i]
        a1[k] = acc
        h1[k] = acc if acc > 0.0 else 0.0
    for k in range(N_H):
        h2[k] = p[r + O_B2 + k]
    for j in range(N_H):  # column sweep: inactive first-layer units cost nothing
        hj = h1[j]
        if hj != 0.0:
            for k in range(N_H):
                h2[k] += p[r + O_W2 + k * N_H + j] * hj
    for k in range(N_H):
        if h2[k] < 0.0:
            h2[k] = 0.0
    for o in range(N_OUT):
        acc = p[r + O_B3 + o]
        base = r + O_W3 + o * N_H
        for k in range(N_H):
            if h2[k] != 0.0:
                acc += p[base + k] * h2[k]
        z[o] = acc * p[r + O_SOUT + o]


@njit(cache=True)
def mlp_jacobian(p, live, h1, h2, cols, J):
    """J (N_OUT, len(cols)) = dz/dφ for the feature columns ``cols``, after
    :func:`mlp_forward` filled ``live``, h1 and h2 (ReLU derivative 1 where the unit is
    active; clipped inputs have zero derivative).

    Reverse mode over the active units (six outputs against 21 inputs):
    R = diag(s) W3 D2 W2 (N_OUT × N_H), row sweeps over the active second-layer units,
    then dz/dξ = R D1 W1 over the active first-layer units; contiguous rows, so the inner
    loops vectorise."""
    r = NP
    nc = cols.shape[0]
    R = np.zeros((N_OUT, N_H))
    for k in range(N_H):
        if h2[k] > 0.0:
            base2 = r + O_W2 + k * N_H
            for o in range(N_OUT):
                c = p[r + O_SOUT + o] * p[r + O_W3 + o * N_H + k]
                for jj in range(N_H):
                    R[o, jj] += c * p[base2 + jj]
    Jf = np.zeros((N_OUT, N_IN))
    for jj in range(N_H):
        if h1[jj] > 0.0:
            base1 = r + O_W1 + jj * N_IN
            for o in range(N_OUT):
                c = R[o, jj]
                for i in range(N_IN):
                    Jf[o, i] += c * p[base1 + i]
    for c in range(nc):
        i = cols[c]
        g = live[i] / p[r + O_SD + i]
        for o in range(N_OUT):
            J[o, c] = Jf[o, i] * g


@njit(cache=True)
def channel_basis(x, u, w, p, M):
    """M (5, N_OUT): derivative per unit of each channel, rows T_air, CO2, NH3, humidity
    ratio and (unused, zero) structure temperature, in the state units per s."""
    M[:, :] = 0.0
    V = p[P_V]
    ca = p[P_CA]
    rho = p[P_RHO]
    qv, _ = flows(x, u, p)
    nb, hpa, sens, tot, _ds, _dt = _bio(x, w, p)
    th = x[X_MET]
    # metabolic: the model's own production, moved together in CIGR's ratios
    M[0, C_MET] = th * nb * hpa * sens / ca
    M[1, C_MET] = 1e6 * th * nb * hpa * tot / 1000.0 * CO2_HOUSE_M3_H_HPU / 3600.0 / V
    M[3, C_MET] = p[P_LAT] * th * nb * hpa * (tot - sens) / LATENT_J_G / (rho * V)
    # ventilation: the same air exchange for every quantity
    M[0, C_VENT] = p[P_RHOCP] * qv * (w[W_TOUT] - x[X_TA]) / ca
    M[1, C_VENT] = qv * (p[P_CO2_OUT] - x[X_CO2]) / V
    M[2, C_VENT] = -qv * x[X_NH3] / V
    M[3, C_VENT] = qv * (w[W_WOUT] - x[X_W]) / V
    M[0, C_HEAT] = V / ca
    M[3, C_MOIST] = 1.0 / (1000.0 * rho)
    M[1, C_CO2] = 1.0 / 3600.0
    M[2, C_NH3] = 1e3 * wheeler_nh3_g_s(w[W_AGE], p) / p[P_RHO_NH3] / V


@njit(cache=True)
def wheeler_nh3_g_s(age, p):
    """Wheeler et al. (2006) house emission, 0.031 g/bird/d per day of age. [g/s]"""
    return 0.031 * max(age, 0.5) * p[P_BIRDS] / 86400.0


ROWS = np.array([X_TA, X_CO2, X_NH3, X_W], dtype=np.int64)  # states the channels move
X_COLS = np.array([X_TA, X_TW, X_CO2, X_NH3, X_W], dtype=np.int64)  # states among the features
U_COLS = np.array([12, 13, 14, 15], dtype=np.int64)  # feature columns of u
W_COLS = np.array([5, 6, 7, 8, 9, 10, 11], dtype=np.int64)  # feature columns of w
FX = np.array([0, 1, 2, 3, 4], dtype=np.int64)
ALL_COLS = np.arange(16, dtype=np.int64)  # every feature but the context


@njit(cache=True)
def residual_channels(x, u, w, p):
    """The channels z (N_OUT,) at (x, u, w) (diagnostics, the physics penalty)."""
    phi = np.empty(N_IN)
    xi = np.empty(N_IN)
    live = np.empty(N_IN)
    a1 = np.empty(N_H)
    h1 = np.empty(N_H)
    h2 = np.empty(N_H)
    z = np.empty(N_OUT)
    features(x, u, w, p, phi)
    mlp_forward(p, phi, xi, live, a1, h1, h2, z)
    return z


@njit(cache=True)
def residual_add_f(x, u, w, p, dx):
    """dx += M z(φ): the residual's derivative correction."""
    z = residual_channels(x, u, w, p)
    M = np.empty((5, N_OUT))
    channel_basis(x, u, w, p, M)
    for r in range(4):
        acc = 0.0
        for j in range(N_OUT):
            acc += M[r, j] * z[j]
        dx[ROWS[r]] += acc


@njit(cache=True)
def _basis_derivatives_x(x, u, w, p, z, A):
    """A += sum_j z_j dM[:, j]/dx (the basis depends on the state)."""
    V = p[P_V]
    ca = p[P_CA]
    rho = p[P_RHO]
    rcp = p[P_RHOCP]
    qv, _ = flows(x, u, p)
    nb, hpa, sens, tot, dsens, dtot = _bio(x, w, p)
    th = x[X_MET]
    m = max(x[X_M], 0.01)
    dhpa_dm = 0.75 * hpa / m if x[X_M] > 0.01 else 0.0
    zm = z[C_MET]
    zv = z[C_VENT]
    kc = 1e6 / 1000.0 * CO2_HOUSE_M3_H_HPU / 3600.0 / V
    kl = p[P_LAT] / LATENT_J_G / (rho * V)
    # metabolic channel: T_air, bird mass and theta_met
    A[X_TA, X_TA] += zm * th * nb * hpa * dsens / ca
    A[X_TA, X_M] += zm * th * nb * dhpa_dm * sens / ca
    A[X_TA, X_MET] += zm * nb * hpa * sens / ca
    A[X_CO2, X_TA] += zm * th * nb * hpa * dtot * kc
    A[X_CO2, X_M] += zm * th * nb * dhpa_dm * tot * kc
    A[X_CO2, X_MET] += zm * nb * hpa * tot * kc
    A[X_W, X_TA] += zm * th * nb * hpa * (dtot - dsens) * kl
    A[X_W, X_M] += zm * th * nb * dhpa_dm * (tot - sens) * kl
    A[X_W, X_MET] += zm * nb * hpa * (tot - sens) * kl
    # ventilation channel: the concentrations and the ventilation multiplier
    dqv = p[P_VENT_EFF] * (p[P_QSW] * u[U_SW] + p[P_QTU] * u[U_TU])
    A[X_TA, X_TA] += -zv * rcp * qv / ca
    A[X_CO2, X_CO2] += -zv * qv / V
    A[X_NH3, X_NH3] += -zv * qv / V
    A[X_W, X_W] += -zv * qv / V
    A[X_TA, X_VE] += zv * rcp * dqv * (w[W_TOUT] - x[X_TA]) / ca
    A[X_CO2, X_VE] += zv * dqv * (p[P_CO2_OUT] - x[X_CO2]) / V
    A[X_NH3, X_VE] += -zv * dqv * x[X_NH3] / V
    A[X_W, X_VE] += zv * dqv * (w[W_WOUT] - x[X_W]) / V


@njit(cache=True)
def _forward_and_jacobian(x, u, w, p, z, M, J):
    """One forward pass and one reverse sweep: z (N_OUT,), the basis M (5, N_OUT) and
    J (N_OUT, 16) = dz/dφ over the non-context features (state, weather, inputs)."""
    phi = np.empty(N_IN)
    xi = np.empty(N_IN)
    live = np.empty(N_IN)
    a1 = np.empty(N_H)
    h1 = np.empty(N_H)
    h2 = np.empty(N_H)
    features(x, u, w, p, phi)
    mlp_forward(p, phi, xi, live, a1, h1, h2, z)
    channel_basis(x, u, w, p, M)
    mlp_jacobian(p, live, h1, h2, ALL_COLS, J)


@njit(cache=True)
def _apply_x(x, u, w, p, z, M, J, A):
    """A += M dz/dx + sum_j z_j dM[:, j]/dx."""
    for r in range(4):
        for c in range(5):
            acc = 0.0
            for j in range(N_OUT):
                acc += M[r, j] * J[j, FX[c]]
            A[ROWS[r], X_COLS[c]] += acc
    _basis_derivatives_x(x, u, w, p, z, A)


@njit(cache=True)
def residual_add_jx(x, u, w, p, A):
    """A += d(M z)/dx, exact: the MLP's Jacobian through the state features plus the
    basis' own state dependence (the EKF's call)."""
    z = np.empty(N_OUT)
    M = np.empty((5, N_OUT))
    J = np.empty((N_OUT, ALL_COLS.shape[0]))
    _forward_and_jacobian(x, u, w, p, z, M, J)
    _apply_x(x, u, w, p, z, M, J, A)


@njit(cache=True)
def residual_add_jue(x, u, w, p, B, E):
    """B += d(M z)/du and E += d(M z)/dw, exact."""
    z = np.empty(N_OUT)
    M = np.empty((5, N_OUT))
    J = np.empty((N_OUT, ALL_COLS.shape[0]))
    _forward_and_jacobian(x, u, w, p, z, M, J)
    _apply_ue(x, u, w, p, z, M, J, B, E)


@njit(cache=True)
def residual_add_jacobians(x, u, w, p, A, B, E):
    """A, B, E += the residual's exact derivatives, one forward pass and one reverse sweep
    (the MPC's linearisation)."""
    z = np.empty(N_OUT)
    M = np.empty((5, N_OUT))
    J = np.empty((N_OUT, ALL_COLS.shape[0]))
    _forward_and_jacobian(x, u, w, p, z, M, J)
    _apply_x(x, u, w, p, z, M, J, A)
    _apply_ue(x, u, w, p, z, M, J, B, E)


@njit(cache=True)
def _apply_ue(x, u, w, p, z, M, J, B, E):
    """B += d(M z)/du, E += d(M z)/dw: the MLP through the input and weather features,
    and the basis' own dependence on u (ventilation flow) and w (outdoor values, flock)."""
    ucol = (U_SW, U_TU, U_HT, U_PAD)
    uscale = (1.0, 1.0, 1.0 / max(p[NP + H_HEATER_KW], 1e-9), 1.0)
    ang = TWO_PI * (w[W_AGE] + p[NP + H_TOD0])
    # dφ/dw for the feature columns W_COLS: T_out, w_out, GHI, sin, cos, age, activity
    wcol = (W_TOUT, W_WOUT, W_GHI, W_AGE, W_AGE, W_AGE, W_ACT)
    wscale = (1.0, 1.0, 1.0, TWO_PI * np.cos(ang), -TWO_PI * np.sin(ang), 1.0, 1.0)
    for r in range(4):
        for c in range(4):
            acc = 0.0
            for j in range(N_OUT):
                acc += M[r, j] * J[j, U_COLS[c]]
            B[ROWS[r], ucol[c]] += acc * uscale[c]
        for c in range(7):
            acc = 0.0
            for j in range(N_OUT):
                acc += M[r, j] * J[j, W_COLS[c]]
            E[ROWS[r], wcol[c]] += acc * wscale[c]
    # the basis' own dependence on u (ventilation flow) and w (outdoor values, flock, age)
    V = p[P_V]
    ca = p[P_CA]
    rho = p[P_RHO]
    zm = z[C_MET]
    zv = z[C_VENT]
    ev = p[P_VENT_EFF] * x[X_VE]
    dT = w[W_TOUT] - x[X_TA]
    dc = p[P_CO2_OUT] - x[X_CO2]
    dw = w[W_WOUT] - x[X_W]
    for k in range(2):
        uk = U_SW if k == 0 else U_TU
        dq = ev * (p[P_QSW] if k == 0 else p[P_QTU])
        B[X_TA, uk] += zv * p[P_RHOCP] * dq * dT / ca
        B[X_CO2, uk] += zv * dq * dc / V
        B[X_NH3, uk] += -zv * dq * x[X_NH3] / V
        B[X_W, uk] += zv * dq * dw / V
    qv, _ = flows(x, u, p)
    E[X_TA, W_TOUT] += zv * p[P_RHOCP] * qv / ca
    E[X_W, W_WOUT] += zv * qv / V
    nb, hpa, sens, tot, _ds, _dtt = _bio(x, w, p)
    th = x[X_MET]
    act = max(w[W_ACT], 1e-9)
    kc = 1e6 / 1000.0 * CO2_HOUSE_M3_H_HPU / 3600.0 / V
    kl = p[P_LAT] / LATENT_J_G / (rho * V)
    E[X_TA, W_ACT] += zm * th * nb * hpa * sens / act / ca
    E[X_CO2, W_ACT] += zm * th * nb * hpa * tot * kc / act
    E[X_W, W_ACT] += zm * th * nb * hpa * (tot - sens) * kl / act
    if nb > 0:
        dnb = -p[P_BIRDS] * p[P_SURV]  # d n_birds / d age
        E[X_TA, W_AGE] += zm * th * dnb * hpa * sens / ca
        E[X_CO2, W_AGE] += zm * th * dnb * hpa * tot * kc
        E[X_W, W_AGE] += zm * th * dnb * hpa * (tot - sens) * kl
    if w[W_AGE] > 0.5:
        E[X_NH3, W_AGE] += z[C_NH3] * 1e3 * 0.031 * p[P_BIRDS] / 86400.0 / p[P_RHO_NH3] / V
