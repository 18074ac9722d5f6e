"""Flow and flock-production terms shared by the physics model (:mod:`twin.model`) and the
learned residual (:mod:`twin.residual.kernel`), which moves them in its physical channels."""

from __future__ import annotations

from flocktwin._jit import njit
from flocktwin.twin.layout import (
    P_BIRDS,
    P_HRV_EFF,
    P_HRV_Q,
    P_QLEAK,
    P_QSW,
    P_QTU,
    P_RHOCP,
    P_SURV,
    P_VENT_EFF,
    U_SW,
    U_TU,
    W_ACT,
    W_AGE,
    W_TOUT,
    X_M,
    X_TA,
    X_VE,
)

CO2_HOUSE_M3_H_HPU = 0.180  # Pedersen et al. (2008), house level, birds >= 0.5 kg
LATENT_J_G = 2450.0
CP_OVER_HFG_G = 1006.0 / 2450.0  # g water per kg air per K of evaporative cooling


@njit(cache=True)
def _bio(x, w, p):
    """Flock heat terms: (n_birds, hpu*activity, sensible/hpu, total/hpu, d sens/dT, d tot/dT)."""
    age = w[W_AGE]
    nb = p[P_BIRDS] * max(1.0 - p[P_SURV] * age, 0.0)
    m = max(x[X_M], 0.01)
    hpa = 10.62 * m**0.75 / 1000.0 * w[W_ACT]
    t = x[X_TA]
    tot = 1000.0 + 20.0 * (20.0 - t)
    sens = 0.61 * tot - 0.228 * t * t
    dsens = -12.2 - 0.456 * t
    dtot = -20.0
    if sens < 0.0:
        sens = 0.0
        dsens = 0.0
    return nb, hpa, sens, tot, dsens, dtot


@njit(cache=True)
def flows(x, u, p):
    """Total and tunnel ventilation flow, fan flow scaled by the calibrated effectiveness
    and the EKF's ventilation multiplier. [m³/s]"""
    ev = p[P_VENT_EFF] * x[X_VE]
    qtu = ev * p[P_QTU] * u[U_TU]
    qv = ev * p[P_QSW] * u[U_SW] + qtu + p[P_QLEAK]
    return qv, qtu


@njit(cache=True)
def hrv_recovery(x, u, w, p):
    """Heat the heat-recovery ventilators return to the air, and its derivatives.

    The HRVs take the first part of the side-wall fans' commanded flow, up to their capacity,
    while the house is heated (no tunnel fans running, outdoor air more than 1 K colder than
    the house); the supply is preheated by effectiveness x (T_a - T_out). Returns
    (Q_rec [W], dQ/dT_a [W/K], dQ/dT_out [W/K], dQ/du_sw [W], dQ/d theta_vent [W])."""
    cap = p[P_HRV_Q]
    if cap <= 0.0 or u[U_TU] > 0.0 or w[W_TOUT] >= x[X_TA] - 1.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    ev = p[P_VENT_EFF] * x[X_VE]
    q_req = ev * p[P_QSW] * u[U_SW]
    if q_req <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    if q_req < cap:
        q, dq_du, dq_dve = q_req, ev * p[P_QSW], p[P_VENT_EFF] * p[P_QSW] * u[U_SW]
    else:
        q, dq_du, dq_dve = cap, 0.0, 0.0
    k = p[P_RHOCP] * p[P_HRV_EFF]
    dt = x[X_TA] - w[W_TOUT]
    return k * q * dt, k * q, -k * q, k * dt * dq_du, k * dt * dq_dve
