"""Linear time-varying prediction model for the MPC, along a nominal trajectory.

The twin's bilinear ventilation terms are re-linearised at every stage of the nominal
path (the previous solution, shifted): ``x[k+1] = Ad_k x[k] + Bd_k u[k] + cd_k`` on the
physical states (air and structure temperature, CO2, NH3, humidity ratio). The EKF's
augmented states (multipliers, NH3 emission) and the bird mass are held along the
horizon as parameters, so the affine term carries them exactly. Discretisation is the
exact zero-order hold (matrix exponential, Padé 6/6 with scaling and squaring) at the
control step; everything runs compiled, one call per MPC step.

QP inputs are fractions 0..1: side-wall fans, tunnel fans, heater (of its capacity),
pads.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from flocktwin import _jit  # noqa: F401
from flocktwin.twin.layout import NU, NX, U_HT, U_PAD, U_SW, U_TU, X_CO2, X_NH3, X_TA, X_TW, X_W, Y_RH
from flocktwin.twin.model import f, h, h_jacobian, jacobians, rk4_step

PHYS = np.array([X_TA, X_TW, X_CO2, X_NH3, X_W], dtype=np.int64)
NXR = 5
R_TA, R_TW, R_CO2, R_NH3, R_W = range(5)
NUQ = 4
Q_SW, Q_TU, Q_HT, Q_PAD = range(4)
TWIN_COL = np.array([U_SW, U_TU, U_HT, U_PAD], dtype=np.int64)

_PADE6 = np.array([1.0, 1 / 2, 5 / 44, 1 / 66, 1 / 792, 1 / 15840, 1 / 665280])


@njit(cache=True)
def expm_pade(M):
    """Matrix exponential by scaling and squaring with the [6/6] Padé approximant
    (Moler & Van Loan 2003, method 3); relative error ~1e-13 after scaling to ‖M‖ < 0.5."""
    n = M.shape[0]
    nrm = 0.0
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += abs(M[i, j])
        nrm = max(nrm, s)
    sq = 0
    if nrm > 0.5:
        sq = int(np.ceil(np.log2(nrm / 0.5)))
    A = M / (2.0**sq)
    num = np.eye(n) * _PADE6[0]
    den = np.eye(n) * _PADE6[0]
    P = np.eye(n)
    sign = 1.0
    for j in range(1, 7):
        P = P @ A
        sign = -sign
        num += _PADE6[j] * P
        den += sign * _PADE6[j] * P
    E = np.ascontiguousarray(np.linalg.solve(den, num))
    for _ in range(sq):
        E = E @ E
    return E


@njit(cache=True)
def twin_input(uq, heater_kw, inlet):
    """Twin input vector (NU) from the QP's fractions."""
    u = np.zeros(NU)
    u[U_SW] = uq[Q_SW]
    u[U_TU] = uq[Q_TU]
    u[2] = inlet
    u[U_HT] = uq[Q_HT] * heater_kw
    u[U_PAD] = uq[Q_PAD]
    return u


@njit(cache=True)
def nominal_path(x0, Uq, Wd, p, dt, substeps, heater_kw):
    """Nonlinear RK4 prediction of the full twin state under the QP inputs Uq (N, 4) and
    disturbances Wd (N, NW), each held over one control step. Returns (N+1, NX)."""
    n = Uq.shape[0]
    X = np.zeros((n + 1, NX))
    X[0] = x0
    h_ = dt / substeps
    for k in range(n):
        u = twin_input(Uq[k], heater_kw, 0.0)
        x = X[k].copy()
        for _ in range(substeps):
            x = rk4_step(0.0, x, u, Wd[k], p, h_)
        X[k + 1] = x
    return X


@njit(cache=True)
def ltv_stages(Xn, Uq, Wd, p, dt, heater_kw, Ad, Bd, cd, Hrh, rh0):
    """Fill the stage models along the nominal path.

    For stage k the affine model is exact at (Xn[k], Uq[k]): Ad[k] (N,5,5), Bd[k] (N,5,4),
    cd[k] (N,5). Hrh[k] (N,5) and rh0[k] give the RH linearisation at Xn[k+1]:
    RH ≈ rh0[k] + Hrh[k] · x_phys[k+1]. [%]
    """
    n = Uq.shape[0]
    M = np.zeros((NXR + NUQ + 1, NXR + NUQ + 1))
    for k in range(n):
        u = twin_input(Uq[k], heater_kw, 0.0)
        A, B, _E = jacobians(0.0, Xn[k], u, Wd[k], p)
        f0 = f(0.0, Xn[k], u, Wd[k], p)
        M[:, :] = 0.0
        for i in range(NXR):
            ci = f0[PHYS[i]]
            for j in range(NXR):
                a = A[PHYS[i], PHYS[j]]
                M[i, j] = a * dt
                ci -= a * Xn[k, PHYS[j]]
            for j in range(NUQ):
                b = B[PHYS[i], TWIN_COL[j]] * (heater_kw if j == Q_HT else 1.0)
                M[i, NXR + j] = b * dt
                ci -= b * Uq[k, j]
            M[i, NXR + NUQ] = ci * dt
        # the input/affine columns G enter the top-right block linearly (alpha phi(A dt) G), so
        # scaling them to the size of A dt is exact and saves most of the squarings
        na = 0.0
        ng = 0.0
        for i in range(NXR):
            ra = 0.0
            rg = 0.0
            for j in range(NXR):
                ra += abs(M[i, j])
            for j in range(NXR, NXR + NUQ + 1):
                rg += abs(M[i, j])
            na = max(na, ra)
            ng = max(ng, rg)
        alpha = 1.0
        if ng > max(na, 0.5):
            alpha = max(na, 0.5) / ng
            for i in range(NXR):
                for j in range(NXR, NXR + NUQ + 1):
                    M[i, j] *= alpha
        Phi = expm_pade(M)  # M is C-contiguous
        for i in range(NXR):
            for j in range(NXR):
                Ad[k, i, j] = Phi[i, j]
            for j in range(NUQ):
                Bd[k, i, j] = Phi[i, NXR + j] / alpha
            cd[k, i] = Phi[i, NXR + NUQ] / alpha
        H = h_jacobian(Xn[k + 1], p)
        y = h(Xn[k + 1], p)
        r0 = y[Y_RH]
        for j in range(NXR):
            Hrh[k, j] = H[Y_RH, PHYS[j]]
            r0 -= H[Y_RH, PHYS[j]] * Xn[k + 1, PHYS[j]]
        rh0[k] = r0
