"""Linearisation and discretisation of the twin.

``linearize`` gives the affine model dx/dt = A x + B u + E w + c about an operating point
(c makes it exact at that point). ``zoh`` discretises exactly (matrix exponential of the
augmented system) at any step: 1 s for estimation, 300 s for control. ``euler`` is the
forward-Euler discretisation the reference design used, kept for comparison.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from flocktwin.twin.layout import NYG
from flocktwin.twin.model import f, h, h_jacobian, jacobians


@dataclass(frozen=True)
class LinearModel:
    """dx/dt = A x + B u + E w + c;  y = C x + D u + y0 (per measurement group)."""

    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    c: np.ndarray
    C: np.ndarray
    D: np.ndarray
    y0: np.ndarray


@dataclass(frozen=True)
class DiscreteModel:
    """x[k+1] = Ad x[k] + Bd u[k] + Ed w[k] + cd, with u, w held over the step dt."""

    Ad: np.ndarray
    Bd: np.ndarray
    Ed: np.ndarray
    cd: np.ndarray
    dt: float


def linearize(x0: np.ndarray, u0: np.ndarray, w0: np.ndarray, p: np.ndarray, t: float = 0.0) -> LinearModel:
    A, B, E = jacobians(t, x0, u0, w0, p)
    f0 = f(t, x0, u0, w0, p)
    c = f0 - A @ x0 - B @ u0 - E @ w0
    C = h_jacobian(x0, p)
    y0 = h(x0, p) - C @ x0
    return LinearModel(A=A, B=B, E=E, c=c, C=C, D=np.zeros((NYG, B.shape[1])), y0=y0)


def zoh(lin: LinearModel, dt: float) -> DiscreteModel:
    """Exact zero-order-hold discretisation via the matrix exponential of
    [[A, B, E, c], [0, 0, 0, 0]] dt (Van Loan)."""
    n, m, q = lin.A.shape[0], lin.B.shape[1], lin.E.shape[1]
    M = np.zeros((n + m + q + 1, n + m + q + 1))
    M[:n, :n] = lin.A
    M[:n, n : n + m] = lin.B
    M[:n, n + m : n + m + q] = lin.E
    M[:n, -1] = lin.c
    Phi = expm(M * dt)
    return DiscreteModel(Ad=Phi[:n, :n], Bd=Phi[:n, n : n + m], Ed=Phi[:n, n + m : n + m + q], cd=Phi[:n, -1], dt=dt)


def euler(lin: LinearModel, dt: float) -> DiscreteModel:
    """Forward Euler: Ad = I + A dt, Bd = B dt, Ed = E dt (the reference design's choice)."""
    n = lin.A.shape[0]
    return DiscreteModel(Ad=np.eye(n) + lin.A * dt, Bd=lin.B * dt, Ed=lin.E * dt, cd=lin.c * dt, dt=dt)
