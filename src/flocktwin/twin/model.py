"""The twin's grey-box model: single-zone 3R2C thermal network plus mass balances.

One dynamics contract, ``f(t, x, u, w, p) -> dx/dt`` (python-control style), with exact
Jacobians ``A = df/dx``, ``B = df/du``, ``E = df/dw`` and the output map ``h(x, p)`` with
``H = dh/dx``. Energy balance of the air:

    C_a dT_a/dt = Q_met + Q_vent + Q_heat + Q_struct + Q_floor
    Q_met   = theta_met n_b phi_s(m, T_a) a                (CIGR house-level sensible heat)
    Q_vent  = rho c_p [Q_v (T_out - T_a) - Q_tu u_pad eta (T_out - T_wb)]
    Q_struct = G_sa (T_w - T_a),  Q_floor = G_f (T_g - T_a)
    C_w dT_w/dt = theta_ua G_os (T_out - T_w) + A_sol GHI - G_sa (T_w - T_a)

with Q_v = e_v (q_sw u_sw + q_tu u_tu) + q_leak. Ventilation makes it bilinear. CO2, NH3
and humidity follow V dc/dt = Q_v (c_in - c) + G. The moisture production G_w is the
birds' latent heat (CIGR) plus combustion water plus a moisture source state g_w (litter
and drinker evaporation, which no blueprint gives and which dominates with chicks on
wet litter). theta_met, theta_ua, theta_vent, the NH3 emission rate and g_w are
random-walk states for the EKF.

Hybrid: when ``p`` carries a residual block after its NP physics entries, ``f`` adds the
learned correction M z(φ) of :mod:`twin.residual.kernel` and the Jacobians add its exact
derivative (the MLP's analytic Jacobian), so the EKF, RK4 and the MPC's LTV stages run the
hybrid model unchanged.

Compiled with numba so the 1-Hz EKF costs microseconds; call the functions with numpy
arrays from Python as well.
"""

from __future__ import annotations

import numpy as np

from flocktwin._jit import njit
from flocktwin.twin.layout import (
    NU,
    NW,
    NX,
    NYG,
    P_BIRDS,
    P_CA,
    P_CO2_OUT,
    P_CW,
    P_GF,
    P_GOS,
    P_GSA,
    P_HEAT_CO2,
    P_HEAT_EFF,
    P_HEAT_H2O,
    P_HRV_Q,
    P_LAT,
    P_PAD_ETA,
    P_PATM,
    P_QSW,
    P_QTU,
    P_RHO,
    P_RHO_NH3,
    P_RHOCP,
    P_SOL,
    P_SURV,
    P_TABLE,
    P_TG,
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
    W_TWB,
    W_WOUT,
    X_CO2,
    X_GN,
    X_GW,
    X_M,
    X_MET,
    X_NH3,
    X_TA,
    X_TW,
    X_UA,
    X_VE,
    X_W,
    Y_CO2,
    Y_NH3,
    Y_RH,
    Y_T,
)
from flocktwin.twin.residual.kernel import has_residual, residual_add_f, residual_add_jacobians, residual_add_jx
from flocktwin.twin.terms import CO2_HOUSE_M3_H_HPU, CP_OVER_HFG_G, LATENT_J_G, _bio, flows, hrv_recovery

__all__ = ["CO2_HOUSE_M3_H_HPU", "CP_OVER_HFG_G", "LATENT_J_G", "flows"]


@njit(cache=True)
def _growth(age, p):
    """Expected daily-table growth rate and its slope in age. [kg/s], [kg/s/d]"""
    d = int(min(max(age, 0.0), 69.0))
    g0 = p[P_TABLE + d + 1] - p[P_TABLE + d]
    return g0 / 86400.0


@njit(cache=True)
def f(t, x, u, w, p):
    """Time derivative of the twin state. Units per state: see ``layout.STATE_UNITS`` per s."""
    dx = np.zeros(NX)
    f_into(t, x, u, w, p, dx)
    return dx


@njit(cache=True)
def f_into(t, x, u, w, p, dx):
    """:func:`f` written into ``dx`` (no allocation; the 1-Hz EKF calls it 3.6 million times)."""
    dx[:] = 0.0
    qv, qtu = flows(x, u, p)
    nb, hpa, sens, tot, _, _ = _bio(x, w, p)
    th = x[X_MET]
    dwb = w[W_TOUT] - w[W_TWB]
    pad = u[U_PAD] * p[P_PAD_ETA]
    q_met = th * nb * hpa * sens
    q_heat = p[P_HEAT_EFF] * u[U_HT] * 1000.0
    q_vent = p[P_RHOCP] * (qv * (w[W_TOUT] - x[X_TA]) - qtu * pad * dwb)
    q_sa = p[P_GSA] * (x[X_TW] - x[X_TA])
    q_f = p[P_GF] * (p[P_TG] - x[X_TA])
    dx[X_TA] = (q_met + q_vent + q_heat + q_sa + q_f) / p[P_CA]
    if p[P_HRV_Q] > 0.0:  # a separate term, so that a house without HRVs computes as before
        dx[X_TA] += hrv_recovery(x, u, w, p)[0] / p[P_CA]
    dx[X_TW] = (x[X_UA] * p[P_GOS] * (w[W_TOUT] - x[X_TW]) + p[P_SOL] * w[W_GHI] - q_sa) / p[P_CW]
    V = p[P_V]
    # combustion products follow the heat delivered (a derated heater burns less fuel)
    g_co2 = th * nb * hpa * tot / 1000.0 * CO2_HOUSE_M3_H_HPU / 3600.0 + q_heat * p[P_HEAT_CO2]
    dx[X_CO2] = (qv * (p[P_CO2_OUT] - x[X_CO2]) + 1e6 * g_co2) / V
    dx[X_NH3] = (-qv * x[X_NH3] + 1e3 * x[X_GN] / p[P_RHO_NH3]) / V
    latent_g = p[P_LAT] * th * nb * hpa * (tot - sens) / LATENT_J_G + q_heat * p[P_HEAT_H2O] * 1000.0 + x[X_GW]
    dx[X_W] = (qv * (w[W_WOUT] - x[X_W]) + qtu * pad * dwb * CP_OVER_HFG_G + latent_g / p[P_RHO]) / V
    dx[X_M] = _growth(w[W_AGE], p)
    if has_residual(p):
        residual_add_f(x, u, w, p, dx)


@njit(cache=True)
def jacobian_x(x, u, w, p, A):
    """Fill A = df/dx in place (used by the EKF without allocating)."""
    _jacobian_x_physics(x, u, w, p, A)
    if has_residual(p):
        residual_add_jx(x, u, w, p, A)


@njit(cache=True)
def _jacobian_x_physics(x, u, w, p, A):
    """A = df/dx of the physics alone, in place."""
    A[:, :] = 0.0
    qv, _ = flows(x, u, p)
    nb, hpa, sens, tot, dsens, dtot = _bio(x, w, p)
    th = x[X_MET]
    ca, cw, V, rcp = p[P_CA], p[P_CW], p[P_V], p[P_RHOCP]
    m = max(x[X_M], 0.01)
    dhpa_dm = 0.75 * hpa / m
    A[X_TA, X_TA] = (th * nb * hpa * dsens - rcp * qv - p[P_GSA] - p[P_GF]) / ca
    A[X_TA, X_TW] = p[P_GSA] / ca
    A[X_TA, X_M] = th * nb * dhpa_dm * sens / ca
    A[X_TA, X_MET] = nb * hpa * sens / ca
    # ventilation multiplier: d(qv)/d(theta_vent) and d(qtu)/d(theta_vent)
    dqv = p[P_VENT_EFF] * (p[P_QSW] * u[U_SW] + p[P_QTU] * u[U_TU])
    dqt = p[P_VENT_EFF] * p[P_QTU] * u[U_TU]
    dwb = w[W_TOUT] - w[W_TWB]
    pad = u[U_PAD] * p[P_PAD_ETA]
    A[X_TA, X_VE] = rcp * (dqv * (w[W_TOUT] - x[X_TA]) - dqt * pad * dwb) / ca
    A[X_CO2, X_VE] = dqv * (p[P_CO2_OUT] - x[X_CO2]) / V
    A[X_NH3, X_VE] = -dqv * x[X_NH3] / V
    A[X_W, X_VE] = (dqv * (w[W_WOUT] - x[X_W]) + dqt * pad * dwb * CP_OVER_HFG_G) / V
    A[X_TW, X_TW] = (-x[X_UA] * p[P_GOS] - p[P_GSA]) / cw
    A[X_TW, X_TA] = p[P_GSA] / cw
    A[X_TW, X_UA] = p[P_GOS] * (w[W_TOUT] - x[X_TW]) / cw
    k = CO2_HOUSE_M3_H_HPU / 3600.0 / 1000.0 * 1e6 / V
    A[X_CO2, X_CO2] = -qv / V
    A[X_CO2, X_TA] = th * nb * hpa * dtot * k
    A[X_CO2, X_M] = th * nb * dhpa_dm * tot * k
    A[X_CO2, X_MET] = nb * hpa * tot * k
    A[X_NH3, X_NH3] = -qv / V
    A[X_NH3, X_GN] = 1e3 / p[P_RHO_NH3] / V
    kl = p[P_LAT] / (LATENT_J_G * p[P_RHO] * V)
    lat = tot - sens
    dlat = dtot - dsens
    A[X_W, X_W] = -qv / V
    A[X_W, X_TA] = th * nb * hpa * dlat * kl
    A[X_W, X_M] = th * nb * dhpa_dm * lat * kl
    A[X_W, X_MET] = nb * hpa * lat * kl
    A[X_W, X_GW] = 1.0 / (p[P_RHO] * V)
    if p[P_HRV_Q] > 0.0:
        _, d_ta, _, _, d_ve = hrv_recovery(x, u, w, p)
        A[X_TA, X_TA] += d_ta / ca
        A[X_TA, X_VE] += d_ve / ca


@njit(cache=True)
def jacobians(t, x, u, w, p):
    """Exact Jacobians (A, B, E) of :func:`f` at (x, u, w)."""
    A = np.zeros((NX, NX))
    _jacobian_x_physics(x, u, w, p, A)
    B = np.zeros((NX, NU))
    E = np.zeros((NX, NW))
    qv, qtu = flows(x, u, p)
    nb, hpa, sens, tot, _dsens, _dtot = _bio(x, w, p)
    th = x[X_MET]
    ca, cw, V, rcp = p[P_CA], p[P_CW], p[P_V], p[P_RHOCP]
    dwb = w[W_TOUT] - w[W_TWB]
    pad = u[U_PAD] * p[P_PAD_ETA]
    ev = p[P_VENT_EFF] * x[X_VE]
    B[X_TA, U_SW] = rcp * ev * p[P_QSW] * (w[W_TOUT] - x[X_TA]) / ca
    B[X_TA, U_TU] = rcp * ev * p[P_QTU] * ((w[W_TOUT] - x[X_TA]) - pad * dwb) / ca
    B[X_TA, U_HT] = p[P_HEAT_EFF] * 1000.0 / ca
    B[X_TA, U_PAD] = -rcp * qtu * p[P_PAD_ETA] * dwb / ca
    E[X_TA, W_TOUT] = rcp * (qv - qtu * pad) / ca
    E[X_TA, W_TWB] = rcp * qtu * pad / ca
    E[X_TA, W_ACT] = th * nb * hpa * sens / max(w[W_ACT], 1e-9) / ca
    E[X_TA, W_AGE] = -th * p[P_BIRDS] * p[P_SURV] * hpa * sens / ca if nb > 0 else 0.0
    if p[P_HRV_Q] > 0.0:
        _, _, d_tout, d_usw, _ = hrv_recovery(x, u, w, p)
        E[X_TA, W_TOUT] += d_tout / ca
        B[X_TA, U_SW] += d_usw / ca
    E[X_TW, W_TOUT] = x[X_UA] * p[P_GOS] / cw
    E[X_TW, W_GHI] = p[P_SOL] / cw
    k = CO2_HOUSE_M3_H_HPU / 3600.0 / 1000.0 * 1e6 / V
    dc = p[P_CO2_OUT] - x[X_CO2]
    B[X_CO2, U_SW] = ev * p[P_QSW] * dc / V
    B[X_CO2, U_TU] = ev * p[P_QTU] * dc / V
    B[X_CO2, U_HT] = 1e6 * p[P_HEAT_EFF] * 1000.0 * p[P_HEAT_CO2] / V
    E[X_CO2, W_ACT] = th * nb * hpa * tot * k / max(w[W_ACT], 1e-9)
    E[X_CO2, W_AGE] = -th * p[P_BIRDS] * p[P_SURV] * hpa * tot * k if nb > 0 else 0.0
    B[X_NH3, U_SW] = -ev * p[P_QSW] * x[X_NH3] / V
    B[X_NH3, U_TU] = -ev * p[P_QTU] * x[X_NH3] / V
    kl = p[P_LAT] / (LATENT_J_G * p[P_RHO] * V)
    lat = tot - sens
    dw = w[W_WOUT] - x[X_W]
    B[X_W, U_SW] = ev * p[P_QSW] * dw / V
    B[X_W, U_TU] = ev * p[P_QTU] * (dw + pad * dwb * CP_OVER_HFG_G) / V
    B[X_W, U_PAD] = qtu * p[P_PAD_ETA] * dwb * CP_OVER_HFG_G / V
    B[X_W, U_HT] = p[P_HEAT_EFF] * 1000.0 * p[P_HEAT_H2O] * 1000.0 / (p[P_RHO] * V)
    E[X_W, W_WOUT] = qv / V
    E[X_W, W_TOUT] = qtu * pad * CP_OVER_HFG_G / V
    E[X_W, W_TWB] = -qtu * pad * CP_OVER_HFG_G / V
    E[X_W, W_ACT] = th * nb * hpa * lat * kl / max(w[W_ACT], 1e-9)
    E[X_W, W_AGE] = -th * p[P_BIRDS] * p[P_SURV] * hpa * lat * kl if nb > 0 else 0.0
    if has_residual(p):  # one forward pass and one reverse sweep for A, B and E
        residual_add_jacobians(x, u, w, p, A, B, E)
    return A, B, E


@njit(cache=True)
def saturation_pressure(t_c):
    """Magnus saturation pressure (twin's own, Alduchov & Eskridge 1996). [Pa]"""
    return 610.94 * np.exp(17.625 * t_c / (t_c + 243.04))


@njit(cache=True)
def h(x, p):
    """Model output per measurement group: (T [°C], RH [%], CO2 [ppm], NH3 [ppm])."""
    y = np.zeros(NYG)
    h_into(x, p, y)
    return y


@njit(cache=True)
def h_into(x, p, y):
    """:func:`h` written into ``y``."""
    pw = p[P_PATM] * x[X_W] / (621.945 + x[X_W])
    y[Y_T] = x[X_TA]
    y[Y_RH] = 100.0 * pw / saturation_pressure(x[X_TA])
    y[Y_CO2] = x[X_CO2]
    y[Y_NH3] = x[X_NH3]


@njit(cache=True)
def h_jacobian(x, p):
    """H = dh/dx, shape (4, NX)."""
    H = np.zeros((NYG, NX))
    h_jacobian_into(x, p, H)
    return H


@njit(cache=True)
def h_jacobian_into(x, p, H):
    """:func:`h_jacobian` written into ``H`` (only the structural entries are set)."""
    t = x[X_TA]
    ps = saturation_pressure(t)
    pw = p[P_PATM] * x[X_W] / (621.945 + x[X_W])
    rh = 100.0 * pw / ps
    H[Y_T, X_TA] = 1.0
    H[Y_RH, X_TA] = -rh * 17.625 * 243.04 / (t + 243.04) ** 2
    H[Y_RH, X_W] = 100.0 / ps * p[P_PATM] * 621.945 / (621.945 + x[X_W]) ** 2
    H[Y_CO2, X_CO2] = 1.0
    H[Y_NH3, X_NH3] = 1.0


@njit(cache=True)
def rk4_step(t, x, u, w, p, dt):
    """One classical Runge-Kutta step with u and w held."""
    k1 = f(t, x, u, w, p)
    k2 = f(t + 0.5 * dt, x + 0.5 * dt * k1, u, w, p)
    k3 = f(t + 0.5 * dt, x + 0.5 * dt * k2, u, w, p)
    k4 = f(t + dt, x + dt * k3, u, w, p)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


@njit(cache=True)
def simulate(x0, U, Wd, p, dt, t0=0.0):
    """Nonlinear prediction: RK4 with U[k], Wd[k] held over step k. Returns states (n+1, NX)."""
    n = U.shape[0]
    X = np.zeros((n + 1, NX))
    X[0] = x0
    for k in range(n):
        X[k + 1] = rk4_step(t0 + k * dt, X[k], U[k], Wd[k], p, dt)
    return X


@njit(cache=True)
def h_batch(X, p):
    """:func:`h` for every row of X. (n, NYG)"""
    out = np.zeros((X.shape[0], NYG))
    for k in range(X.shape[0]):
        out[k] = h(X[k], p)
    return out
