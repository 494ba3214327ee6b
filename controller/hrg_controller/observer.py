"""Estimators of the imperfection parameters, from the pickoff samples and the controller's own commands.

Paper mode (:func:`paper_step`): Friedland's reduced-order observers of eq. 6-14 for P_omega =
[omega_c, omega_s] and P_tau = [tau_c, tau_s], with phi of eq. 11 and its Jacobian Phi of eq. 12, f the
controller's model (:mod:`.model`) at the current estimates -- the other pair held at its estimate, which
is where the paper's steady errors come from (docs/equations.md, note 4).  One cycle is the exact
increment of phi plus the midpoint rule for the integral of Phi f (docs/equations.md, section 6.2).

Improved mode (:func:`joint_step`, :func:`joint_solve`): joint least squares on the second-order model for
est = (omega_c, omega_s, tau_c, tau_s, d, n), the mean damping's offset and the NCO's offset included: each
interval between two pickoffs gives the four real equations (E1), whose pickoffs are the demodulated means
over the cycle before (so each interval weighs the two commands half each), accumulated with exponential
forgetting into normal equations and solved as (E2) by fixed-point iteration over the three product
coefficients (docs/equations.md, section 6.3).  The six are identifiable at a held pattern angle only
while the quadrature command is excited (docs/equations.md, section 6.4).  It assumes a gyro at rest
during estimation.

Every function here works on one gyro (z, w pairs of complex, normal equations (9, 9)) in the subset
of Python and numpy that numba compiles: the node runs them as plain Python, the campaign kernel
(``hrg_rig.kernel``) compiled.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from hrg_node import table1

from . import model
from .model import ModelParams


class ObserverGains(NamedTuple):
    """The gains K1..K4 of the paper's observers (eq. 11, Table 1)."""
    K1: float = table1.K1   # Table 1
    K2: float = table1.K2
    K3: float = table1.K3
    K4: float = table1.K4


class Sample(NamedTuple):
    """One pickoff sample in the forms the estimators need."""

    z: tuple[complex, complex]
    E: float
    Q: float
    theta: float  # tracked


def _root(E: float, Q: float) -> float:
    return math.sqrt(max(E * E - Q * Q, 0.0))


def phi_omega(g: ObserverGains, E: float, Q: float, theta: float) -> tuple[float, float]:
    """phi of eq. 11 for P_omega = [omega_c, omega_s].

    :param g: the observer gains
    :param E: energy
    :param Q: quadrature
    :param theta: pattern angle [rad]
    :returns: (K3 sqrt(E^2-Q^2) sin 2 theta, -K4 sqrt(E^2-Q^2) cos 2 theta)
    """
    r = _root(E, Q)
    return g.K3 * r * math.sin(2 * theta), -g.K4 * r * math.cos(2 * theta)


def phi_tau(g: ObserverGains, E: float, Q: float, theta: float) -> tuple[float, float]:
    """phi of eq. 11 for P_tau = [tau_c, tau_s].

    :param g: the observer gains
    :param E: energy
    :param Q: quadrature
    :param theta: pattern angle [rad]
    :returns: (-K1 sqrt(E^2-Q^2) cos 2 theta, -K2 sqrt(E^2-Q^2) sin 2 theta)
    """
    r = _root(E, Q)
    return -g.K1 * r * math.cos(2 * theta), -g.K2 * r * math.sin(2 * theta)


def Phi_omega(g: ObserverGains, E: float, Q: float, theta: float) -> tuple[tuple[float, ...], ...]:
    """Jacobian of :func:`phi_omega` in (E, Q, theta, dphi) (eq. 12).

    :param g: the observer gains
    :param E: energy
    :param Q: quadrature
    :param theta: pattern angle [rad]
    :returns: 2 rows of 4
    """
    r = _root(E, Q)
    s, c = math.sin(2 * theta), math.cos(2 * theta)
    return ((g.K3 * E * s / r, -g.K3 * Q * s / r, 2 * g.K3 * r * c, 0.0),
            (-g.K4 * E * c / r, g.K4 * Q * c / r, 2 * g.K4 * r * s, 0.0))


def Phi_tau(g: ObserverGains, E: float, Q: float, theta: float) -> tuple[tuple[float, ...], ...]:
    """Jacobian of :func:`phi_tau` in (E, Q, theta, dphi) (eq. 12).

    :param g: the observer gains
    :param E: energy
    :param Q: quadrature
    :param theta: pattern angle [rad]
    :returns: 2 rows of 4
    """
    r = _root(E, Q)
    s, c = math.sin(2 * theta), math.cos(2 * theta)
    return ((-g.K1 * E * c / r, g.K1 * Q * c / r, 2 * g.K1 * r * s, 0.0),
            (-g.K2 * E * s / r, g.K2 * Q * s / r, -2 * g.K2 * r * c, 0.0))


def slow_model(m: ModelParams, z, w, nu: float, p) -> tuple[float, float, float, float]:
    """f(x, u, p) of eq. 7, as the paper's observers assume it.

    (E', Q', theta', dphi') of the model (M2) with the imperfections p and the nominal mean damping and
    frequency (d = n = 0).

    :param m: the controller's nominal model
    :param z: the pickoff state (pair of complex)
    :param w: the forcer command (pair of complex)
    :param nu: the NCO command [rad/s]
    :param p: the imperfections (omega_c, omega_s, tau_c, tau_s, ...)
    :returns: (E', Q', theta', dphi')
    """
    zd = model.rate(m, z[0], z[1], w[0], w[1], nu, (p[0], p[1], p[2], p[3], 0.0, 0.0))
    return model.slow_rates(z, (complex(zd[0]), complex(zd[1])))


def paper_step(m: ModelParams, g: ObserverGains, p_hat: tuple[float, ...], prev: Sample, cur: Sample, w,
               nu: float, h: float, omega_on: bool, tau_on: bool) -> tuple[float, ...]:
    """One cycle of the paper's observers (eq. 6-14; docs/equations.md, section 6.2).

    :param m: the controller's nominal model
    :param g: the observer gains
    :param p_hat: the estimate (omega_c, omega_s, tau_c, tau_s, d, n), of which the observers move the first four
    :param prev: the sample at the cycle's start
    :param cur: the sample at its end
    :param w: the forcer command over the cycle (pair of complex)
    :param nu: the NCO command over the cycle [rad/s]
    :param h: the cycle's length [s]
    :param omega_on: the omega observer runs
    :param tau_on: the tau observer runs
    :returns: the new estimate (the old one where neither runs, or at E = |Q|)
    """
    if not (omega_on or tau_on):
        return p_hat
    zm = ((prev.z[0] + cur.z[0]) * 0.5, (prev.z[1] + cur.z[1]) * 0.5)
    Em, Qm, thm = (prev.E + cur.E) * 0.5, (prev.Q + cur.Q) * 0.5, (prev.theta + cur.theta) * 0.5
    if _root(Em, Qm) <= 0.0:
        return p_hat
    f = slow_model(m, zm, w, nu, p_hat)
    wc, ws, tc, ts = p_hat[:4]
    if omega_on:
        a1, b1 = phi_omega(g, cur.E, cur.Q, cur.theta)
        a0, b0 = phi_omega(g, prev.E, prev.Q, prev.theta)
        r0, r1 = Phi_omega(g, Em, Qm, thm)
        d0, d1 = _dot(r0, f), _dot(r1, f)
        wc, ws = wc + (a1 - a0) - h * d0, ws + (b1 - b0) - h * d1
    if tau_on:
        a1, b1 = phi_tau(g, cur.E, cur.Q, cur.theta)
        a0, b0 = phi_tau(g, prev.E, prev.Q, prev.theta)
        r0, r1 = Phi_tau(g, Em, Qm, thm)
        d0, d1 = _dot(r0, f), _dot(r1, f)
        tc, ts = tc + (a1 - a0) - h * d0, ts + (b1 - b0) - h * d1
    return (wc, ws, tc, ts, p_hat[4], p_hat[5])


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]


SOLVE_ITERATIONS = 3   # fixed-point steps of (E2): the products are ~1e-4 of the rest, 3 steps leave ~1e-12 relative
MAX_CONDITION = 1e12   # of A_66: beyond it the estimate is not defined by the data (NaN)


class LeastSquares(NamedTuple):
    """Exponentially weighted normal equations A theta = b of (E1): A (9, 9), b (9,)."""

    A: np.ndarray
    b: np.ndarray
    samples: int = 0

    @classmethod
    def empty(cls, frequency_order: int = 0) -> "LeastSquares":
        """No equations yet.

        :param frequency_order: the NCO offset's polynomial over the memory (controller.frequency_order): 0 a
            constant (9 unknowns), 1 with its rate (:data:`RATE_COLUMN`: 10), ... (9 + order)
        :returns: A and b zero, no samples
        """
        n = model.N_COLUMNS + frequency_order
        return cls(np.zeros((n, n)), np.zeros(n), 0)


# With controller.frequency_order >= 1 the normal equations fit the NCO offset as a polynomial in time over the
# estimator's memory, n + sum_j c_j u^j / j!, u = (t - t_now) / T, t_now the newest interval's time and T the
# forgetting time, so that a mean frequency moving with temperature (the resonator's, which the NCO follows)
# does not bias the other estimates while it moves (docs/equations.md, section 6.6): c_j = n^(j) T^j [rad/s], its
# derivatives in the memory's unit, j = 1 ... order, from this index on (the six estimates before them, the three
# products after; in seconds, the columns s^j / j! grew as T^j and order 3 over a 20 s memory made A_66 singular
# beyond MAX_CONDITION).  A new interval's columns for them are 0; each cycle the older intervals' move with
# t_now (:func:`shear`).
RATE_COLUMN = model.N_EST
MAX_FREQUENCY_ORDER = 4


def regression(m: ModelParams, z0, z1, w_a, w_b, nu_a: float, nu_b: float, h: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """(X, y) of (E1) for one interval between two pickoffs (docs/equations.md, section 6.3).

    :param m: the controller's nominal model
    :param z0: the pickoff at the interval's start (pair of complex: x and y axes)
    :param z1: the next pickoff
    :param w_a: the earlier of the two forcer commands the interval weighs half each (pair of complex)
    :param w_b: the later one
    :param nu_a: the NCO command with ``w_a`` [rad/s]
    :param nu_b: the NCO command with ``w_b`` [rad/s]
    :param h: the cycle's length [s]
    :returns: X real (4, 9), y real (4,) (rows: real x, real y, imaginary x, imaginary y)
    """
    zx, zy = 0.5 * (z0[0] + z1[0]), 0.5 * (z0[1] + z1[1])
    wx, wy = 0.5 * (w_a[0] + w_b[0]), 0.5 * (w_a[1] + w_b[1])
    kx, ky = model.known(m, zx, zy, wx, wy, 0.5 * (nu_a + nu_b))
    step = 4.0 * m.omega * m.omega * h
    yx = (z1[0] - z0[0]) / h - kx - (w_b[0] - w_a[0]) / step
    yy = (z1[1] - z0[1]) / h - ky - (w_b[1] - w_a[1]) / step
    cx, cy = model.column_lists(m, zx, zy, wx, wy)
    X = np.empty((4, model.N_COLUMNS))
    for j in range(model.N_COLUMNS):
        a, b = cx[j], cy[j]
        X[0, j], X[1, j], X[2, j], X[3, j] = a.real, b.real, a.imag, b.imag
    return X, np.array([yx.real, yy.real, yx.imag, yy.imag])


def accumulate(A: np.ndarray, b: np.ndarray, X: np.ndarray, y: np.ndarray, forget: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """New normal equations for four more rows, with forgetting.

    The sums over the rows in their order.  Compiled (``hrg_rig.kernel``) the same operations in the same
    order are written as loops (numba's matrix product calls BLAS, whose set-up for a 4 x 9 block took ~500 ns
    a cycle, two thirds of the estimator's; its array expressions ~300 ns): bit for bit the same result.

    :param A: the normal matrix (9, 9)
    :param b: the right-hand side (9,)
    :param X: the rows (4, 9)
    :param y: their right-hand sides (4,)
    :param forget: the forgetting factor applied to A and b first
    :returns: (forget A + X^T X, forget b + X^T y), new arrays
    """
    x0, x1, x2, x3 = X[0], X[1], X[2], X[3]
    return (forget * A + (x0[:, None] * x0 + x1[:, None] * x1 + x2[:, None] * x2 + x3[:, None] * x3),
            forget * b + (x0 * y[0] + x1 * y[1] + x2 * y[2] + x3 * y[3]))


def joint_step(m: ModelParams, ls: LeastSquares, z0, z1, w_a, w_b, nu_a: float, nu_b: float, h: float,
               forget: float, unit_s: float = 1.0) -> LeastSquares:
    """Accumulate one interval's equations (E1) (:func:`regression`) with forgetting.

    :param m: the controller's nominal model
    :param ls: the normal equations so far
    :param z0: the pickoff at the interval's start (pair of complex: x and y axes)
    :param z1: the next pickoff
    :param w_a: the earlier of the two forcer commands the interval weighs half each (pair of complex)
    :param w_b: the later one
    :param nu_a: the NCO command with ``w_a`` [rad/s]
    :param nu_b: the NCO command with ``w_b`` [rad/s]
    :param h: the cycle's length [s]
    :param forget: the forgetting factor
    :param unit_s: the time unit of the offset's polynomial [s] (:data:`RATE_COLUMN`; the forgetting time)
    :returns: the new normal equations
    """
    X, y = regression(m, z0, z1, w_a, w_b, nu_a, nu_b, h)
    order = ls.A.shape[0] - model.N_COLUMNS
    if order == 0:
        A, b = accumulate(ls.A, ls.b, X, y, forget)
        return LeastSquares(A, b, ls.samples + 1)
    Xr = np.zeros((4, model.N_COLUMNS + order))   # the offset's derivatives' columns 0 at the newest
    Xr[:, :RATE_COLUMN] = X[:, :RATE_COLUMN]
    Xr[:, RATE_COLUMN + order:] = X[:, RATE_COLUMN:]
    A, b = shear(ls.A, ls.b, h / unit_s)
    A, b = accumulate(A, b, Xr, y, forget)
    return LeastSquares(A, b, ls.samples + 1)


def shear(A: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The normal equations of the rows so far with t_now moved on by ``h``.

    With the offset n + sum_j c_j u^j / j! over the memory (u = (t - t_now) / T, j = 1 ... order), a row's
    column for c_j is x_j = x_n u^j / j! (x_0 = x_n its NCO offset column); u -> u - h makes it
    x_j -> sum_(i <= j) x_i (-h)^(j - i) / (j - i)! (the binomial theorem), i.e. x -> x M with M upper triangular
    on those columns, and the normal equations M^T A M and M^T b.  Exact for any ``h``: two shears by h1 and h2
    are one by h1 + h2.

    :param A: the normal matrix (9 + order, 9 + order), the offset's columns from :data:`RATE_COLUMN`
    :param b: the right-hand side (9 + order,)
    :param h: the time step in the polynomial's unit T (a cycle: h / T)
    :returns: new arrays
    """
    order = A.shape[0] - model.N_COLUMNS
    n = RATE_COLUMN - 1
    A1, b1 = A.copy(), b.copy()
    for j in range(order, 0, -1):   # the highest first: each takes the lower ones as they were
        r = n + j
        c = 1.0
        for i in range(j - 1, -1, -1):   # c = (-h)^(j - i) / (j - i)!
            c = c * (-h) / (j - i)
            q = n + i
            A1[r, :] = A1[r, :] + c * A1[q, :]
            b1[r] = b1[r] + c * b1[q]
    for j in range(order, 0, -1):
        r = n + j
        c = 1.0
        for i in range(j - 1, -1, -1):
            c = c * (-h) / (j - i)
            q = n + i
            A1[:, r] = A1[:, r] + c * A1[:, q]
    return A1, b1


def joint_solve(m: ModelParams, ls: LeastSquares, ahead: float = 0.0) -> tuple[np.ndarray, float]:
    """The estimate of (E2) from the normal equations, by fixed-point iteration over the three products.

    :param m: the controller's nominal model
    :param ls: the normal equations
    :param ahead: with the offset's derivatives fitted (controller.frequency_order), n is their polynomial this
        far ahead of the newest interval, in their unit T (:data:`RATE_COLUMN`): where the estimate will be used
        (between solves the offset moves on)
    :returns: (est = (omega_c, omega_s, tau_c, tau_s, d, n), shape (6,), the condition number of A_66); est NaN
        where the data do not define it (condition above :data:`MAX_CONDITION`, or none yet)
    """
    nf = ls.A.shape[0] - (model.N_COLUMNS - model.N_EST)   # the unknowns solved for: six, and the offset's rates
    A6, Ap = ls.A[:nf, :nf].copy(), ls.A[:nf, nf:].copy()
    b6 = ls.b[:nf].copy()
    cond = condition(A6)
    if not cond < MAX_CONDITION:
        return np.full(model.N_EST, np.nan), cond
    theta_p = np.zeros(model.N_COLUMNS - model.N_EST)
    est = np.empty(model.N_EST)
    for _ in range(SOLVE_ITERATIONS):
        t6 = solve(A6, b6 - Ap @ theta_p)
        est = t6[:model.N_EST].copy()
        est[5] = t6[5] - model.pull(m, t6)
        theta_p = np.array(model.coefficients(m, est)[6:])
    term = 1.0
    for j in range(1, nf - model.N_EST + 1):   # n + sum_j n^(j) ahead^j / j!
        term = term * ahead / j
        est[5] = est[5] + t6[RATE_COLUMN + j - 1] * term
    return est, cond


def condition(A: np.ndarray) -> float:
    """The 2-norm condition number of a symmetric matrix (normal equations).

    What np.linalg.cond gives from the SVD, at half its cost.

    :param A: the matrix
    :returns: the ratio of its largest to its smallest eigenvalue in magnitude, inf if singular
    """
    lam = np.abs(np.linalg.eigvalsh(A))
    lo, hi = lam.min(), lam.max()
    return hi / lo if lo > 0.0 else math.inf


def solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with A x = b: Gaussian elimination with partial pivoting (LAPACK's getrf/getrs).

    Written out so that compiled (``hrg_rig.kernel``) it gives the node's result bit for bit.

    :param A: the matrix (n, n)
    :param b: the right-hand side (n,)
    :returns: x (n,)
    """
    M, x = eliminate(A, b)
    return back_substitute(M, x)


def eliminate(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The forward elimination of :func:`solve` with partial pivoting, on copies.

    Compiled (``hrg_rig.kernel``) the same operations are written as loops (numba's solve calls LAPACK
    through copies, ~1.5 us for a 6 x 6 system; its array expressions ~1 us).

    :param A: the matrix (n, n)
    :param b: the right-hand side (n,)
    :returns: (the upper triangle, the right-hand side), new arrays
    """
    n = A.shape[0]
    M, x = A.copy(), b.copy()
    for c in range(n):
        piv = c + int(np.argmax(np.abs(M[c:, c])))
        if piv != c:
            row = M[c].copy()
            M[c] = M[piv]
            M[piv] = row
            x[c], x[piv] = x[piv], x[c]
        f = M[c + 1:, c] / M[c, c]
        M[c + 1:, c + 1:] -= f[:, None] * M[c, c + 1:]
        x[c + 1:] -= f * x[c]
    return M, x


def back_substitute(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """x of an upper-triangular system M x = rhs.

    :param M: the upper triangle (n, n)
    :param x: the right-hand side on entry; overwritten
    :returns: ``x``, the solution
    """
    n = M.shape[0]
    for c in range(n - 1, -1, -1):
        acc = x[c]
        for j in range(c + 1, n):
            acc -= M[c, j] * x[j]
        x[c] = acc / M[c, c]
    return x
