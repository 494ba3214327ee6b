"""Estimators of the imperfection parameters, from the pickoff samples and the controller's own commands.

Paper mode: Friedland's reduced-order observers (eq. 6-14)
-----------------------------------------------------------
    p_hat = phi(x) + z,   z' = -Phi(x) f(x, u, p_hat),   Phi = d phi / dx                     (eq. 6)

for P_omega = [omega_c, omega_s] and P_tau = [tau_c, tau_s] (eq. 9), x = (E, Q, theta, dphi), with

    phi_omega = -sqrt(E^2-Q^2) [-K3 sin 2th, K4 cos 2th],  phi_tau = -sqrt(E^2-Q^2) [K1 cos 2th, K2 sin 2th]
                                                                                               (eq. 11)
and Phi of eq. 12, so that with F of eq. 10 the error dynamics are e' = -L e, L_omega = Q diag(K3, K4),
L_tau = E diag(K1, K2) (eq. 13).  f is the controller's model (:mod:`.model`, eq. 5 corrected) evaluated
with the current estimates -- the other parameter pair held at its estimate, which is where the paper's
steady errors come from (shared/docs/equations.md, note 4).
Discretely, over the cycle [k, k+1] (forcer command u_k held), the update is the exact increment of phi
plus the midpoint rule for the integral of Phi f:

    p_hat_{k+1} = p_hat_k + phi(x_{k+1}) - phi(x_k) - h Phi(x_mid) f(x_mid, u_k, p_hat_k).

Improved mode: joint least squares on the demodulated model
-----------------------------------------------------------
The four imperfection parameters p = [omega_c, omega_s, tau_c, tau_s] enter (M1) linearly.  Each cycle
gives four real equations (z_{k+1} - z_k)/h - known(z_mid, u_k) = H(z_mid) p; they are accumulated with
exponential forgetting (time constant ``forgetting_s``) and solved.  Unlike the paper's observers this
uses all four equations -- in slow variables, the dphi row too, i.e. the PLL's NCO command, which is what
separates omega_c from tau_s at a held pattern angle -- and estimates both pairs jointly, so no pair's
error leaks into the other (the paper's steady errors, note 4 of shared/docs/equations.md).  The
regressor has full rank at any held theta and any Q, Q = 0 included.  It assumes, like the paper's
observers, the nominal mean frequency and damping of the model and a gyro at rest.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import model
from .model import ModelParams

N_JOINT = 4  # omega_c, omega_s, tau_c, tau_s


class ObserverGains(NamedTuple):
    K1: float = 1e4   # Table 1
    K2: float = 1e4
    K3: float = 1e3
    K4: float = 1e3


class Sample(NamedTuple):
    """One pickoff sample in the forms the estimators need."""

    z: tuple[complex, complex]
    E: float
    Q: float
    theta: float  # tracked


def _root(E: float, Q: float) -> float:
    return math.sqrt(max(E * E - Q * Q, 0.0))


def phi_omega(g: ObserverGains, E: float, Q: float, theta: float) -> tuple[float, float]:
    r = _root(E, Q)
    return g.K3 * r * math.sin(2 * theta), -g.K4 * r * math.cos(2 * theta)


def phi_tau(g: ObserverGains, E: float, Q: float, theta: float) -> tuple[float, float]:
    r = _root(E, Q)
    return -g.K1 * r * math.cos(2 * theta), -g.K2 * r * math.sin(2 * theta)


def Phi_omega(g: ObserverGains, E: float, Q: float, theta: float) -> tuple[tuple[float, ...], ...]:
    """Jacobian of phi_omega in (E, Q, theta, dphi) (eq. 12)."""
    r = _root(E, Q)
    s, c = math.sin(2 * theta), math.cos(2 * theta)
    return ((g.K3 * E * s / r, -g.K3 * Q * s / r, 2 * g.K3 * r * c, 0.0),
            (-g.K4 * E * c / r, g.K4 * Q * c / r, 2 * g.K4 * r * s, 0.0))


def Phi_tau(g: ObserverGains, E: float, Q: float, theta: float) -> tuple[tuple[float, ...], ...]:
    """Jacobian of phi_tau in (E, Q, theta, dphi) (eq. 12)."""
    r = _root(E, Q)
    s, c = math.sin(2 * theta), math.cos(2 * theta)
    return ((-g.K1 * E * c / r, g.K1 * Q * c / r, 2 * g.K1 * r * s, 0.0),
            (-g.K2 * E * s / r, g.K2 * Q * s / r, -2 * g.K2 * r * c, 0.0))


def slow_model(m: ModelParams, z, w, nu: float, p) -> tuple[float, float, float, float]:
    """f(x, u, p) of eq. 7: (E', Q', theta', dphi') of the model with parameters p (4)."""
    kz = model.known_rate(m, z, w, nu)
    iz = model.imperfection_rate(z, p)
    return model.slow_rates(z, (kz[0] + iz[0], kz[1] + iz[1]))


def paper_step(m: ModelParams, g: ObserverGains, p_hat: tuple[float, float, float, float], prev: Sample,
               cur: Sample, w, nu: float, h: float, omega_on: bool, tau_on: bool
               ) -> tuple[float, float, float, float]:
    """New (omega_c, omega_s, tau_c, tau_s) estimate over the cycle from ``prev`` to ``cur`` (command w, nu)."""
    if not (omega_on or tau_on):
        return p_hat
    zm = ((prev.z[0] + cur.z[0]) * 0.5, (prev.z[1] + cur.z[1]) * 0.5)
    Em, Qm, thm = (prev.E + cur.E) * 0.5, (prev.Q + cur.Q) * 0.5, (prev.theta + cur.theta) * 0.5
    if _root(Em, Qm) <= 0.0:
        return p_hat
    f = slow_model(m, zm, w, nu, p_hat)
    wc, ws, tc, ts = p_hat
    if omega_on:
        a1, b1 = phi_omega(g, cur.E, cur.Q, cur.theta)
        a0, b0 = phi_omega(g, prev.E, prev.Q, prev.theta)
        d0, d1 = (_dot(row, f) for row in Phi_omega(g, Em, Qm, thm))
        wc, ws = wc + (a1 - a0) - h * d0, ws + (b1 - b0) - h * d1
    if tau_on:
        a1, b1 = phi_tau(g, cur.E, cur.Q, cur.theta)
        a0, b0 = phi_tau(g, prev.E, prev.Q, prev.theta)
        d0, d1 = (_dot(row, f) for row in Phi_tau(g, Em, Qm, thm))
        tc, ts = tc + (a1 - a0) - h * d0, ts + (b1 - b0) - h * d1
    return wc, ws, tc, ts


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]


class LeastSquares(NamedTuple):
    """Exponentially weighted normal equations A p = b of the joint estimator (A as 16 floats, row-major)."""

    A: tuple[float, ...]
    b: tuple[float, ...]
    samples: int = 0

    @classmethod
    def empty(cls) -> "LeastSquares":
        return cls((0.0,) * (N_JOINT * N_JOINT), (0.0,) * N_JOINT, 0)


def joint_step(m: ModelParams, ls: LeastSquares, prev: Sample, cur: Sample, w, nu: float, h: float,
               forget: float) -> LeastSquares:
    """Accumulate one cycle's four real equations y = H p with forgetting factor ``forget``.

    The rows are the real and imaginary parts of the two complex equations
    (z_{k+1} - z_k)/h - known(z_mid, u_k) = sum_j c_j(z_mid) p_j, so (H^T H)_ij = Re(c_i . conj c_j)
    and (H^T y)_i = Re(y . conj c_i), summed over the two axes."""
    zm = ((prev.z[0] + cur.z[0]) * 0.5, (prev.z[1] + cur.z[1]) * 0.5)
    kz = model.known_rate(m, zm, w, nu)
    y0 = (cur.z[0] - prev.z[0]) / h - kz[0]
    y1 = (cur.z[1] - prev.z[1]) / h - kz[1]
    cols = model.regressor_columns(zm)
    A = [forget * a for a in ls.A]
    b = [forget * x for x in ls.b]
    for i, ci in enumerate(cols):
        ci0, ci1 = ci[0].conjugate(), ci[1].conjugate()
        b[i] += (y0 * ci0 + y1 * ci1).real
        for j in range(i, N_JOINT):
            cj = cols[j]
            v = (cj[0] * ci0 + cj[1] * ci1).real
            A[i * N_JOINT + j] += v
            if j != i:
                A[j * N_JOINT + i] += v
    return LeastSquares(tuple(A), tuple(b), ls.samples + 1)


def joint_solve(ls: LeastSquares) -> tuple[np.ndarray, float]:
    """Least-squares estimate of the four parameters and the condition number of the normal equations."""
    if ls.samples == 0:
        return np.zeros(N_JOINT), math.inf
    A = np.array(ls.A).reshape(N_JOINT, N_JOINT)
    cond = float(np.linalg.cond(A))
    if not math.isfinite(cond) or cond > 1e14:
        return np.full(N_JOINT, math.nan), cond
    return np.linalg.solve(A, np.array(ls.b)), cond
