"""Feedback-linearisation drift compensation of the pattern angle (eq. 16-19), and an exact variant.

Paper mode (:func:`fl_paper`): the node force f_qs^FL of eq. 19, with tau_e, omega_e read as tau_c, omega_c
and the tau_s sign corrected (docs/equations.md, notes 2 and 3).  Improved mode (:func:`linearising_forces`):
E, Q and theta linearised together on the second-order model (M2) with the estimated mean damping, the
second-order terms and the forcer's split- and detuning-dependent gain cancelled too.  Both divide by the
forcer's leverage on theta' (a cos dphi) and withhold the compensation below ``MIN_LEVERAGE`` of it.  The
equations, the terms and their sizes: docs/equations.md, section 6.5.
"""

from __future__ import annotations

import math

from hrg_wire.conventions import forces_xy

from . import model
from .model import ModelParams

MIN_LEVERAGE = 0.05  # |cos dphi| (paper), or each direct lever relative to its dphi = 0 value (improved)


def fl_paper(m: ModelParams, E: float, Q: float, theta: float, dphi: float, p) -> float:
    """The paper's compensating node force f_qs^FL of eq. 19 (the module's doc).

    :param m: the controller's nominal model
    :param E: energy
    :param Q: quadrature
    :param theta: pattern angle [rad]
    :param dphi: phase error [rad]
    :param p: the estimate (omega_c, omega_s, tau_c, tau_s, ...) [rad/s, 1/s]
    :returns: f_qs^FL; NaN where a cos(dphi) is below :data:`MIN_LEVERAGE` of a (a float either way: numba
        compiles it)
    """
    a = 0.5 * (math.sqrt(max(E + Q, 0.0)) + math.sqrt(max(E - Q, 0.0)))
    lever = a * math.cos(dphi)
    if not abs(lever) > MIN_LEVERAGE * a or a <= 0.0:
        return math.nan
    wc, ws, tc, ts = p[0], p[1], p[2], p[3]
    s2, c2 = math.sin(2 * theta), math.cos(2 * theta)
    return m.omega / lever * (E * (tc * s2 - ts * c2) + Q * (wc * c2 + ws * s2))


def linearising_forces(m: ModelParams, z, E: float, Q: float, theta: float, est, nu: float, f_as_pi: float,
                       f_qc_pi: float) -> tuple[float, float, float] | None:
    """Pattern-frame forces that linearise E, Q and theta together on the model (M2), the improved mode.

    With them the model moves E and Q as the PI forces alone would through their direct levers, with the mean
    damping and the imperfections cancelled, and keeps theta' = 0 but for the unknown -k Omega.  The slow
    rates are affine in the three forces at a given state, so four evaluations of the model give the 3x3
    system J f = r_des - r0 exactly (r0: the rates without forces, J: their force Jacobian).

    :param m: the controller's nominal model
    :param z: the pickoff state (Cx + i Sx, Cy + i Sy)
    :param E: energy
    :param Q: quadrature
    :param theta: pattern angle [rad]
    :param est: the estimate (omega_c, omega_s, tau_c, tau_s, d, n) (:mod:`.model`)
    :param nu: the NCO command [rad/s] (the forcer's gain depends on the detuning)
    :param f_as_pi: the amplitude loop's PI force
    :param f_qc_pi: the quadrature loop's PI force
    :returns: (f_as, f_qc, f_qs), or None where the forcer's leverage is too small
    """
    def rates(f_as: float, f_qc: float, f_qs: float) -> tuple[float, float, float]:
        fxc, fxs, fyc, fys = forces_xy(theta, f_as, f_qc, f_qs)
        zd = model.rate(m, z[0], z[1], complex(fxc, fxs), complex(fyc, fys), nu, est)
        e, q, th, _ = model.slow_rates(z, (complex(zd[0]), complex(zd[1])))
        return e, q, th

    r0 = rates(0.0, 0.0, 0.0)
    c0, c1, c2 = rates(1.0, 0.0, 0.0), rates(0.0, 1.0, 0.0), rates(0.0, 0.0, 1.0)
    J = ((c0[0] - r0[0], c1[0] - r0[0], c2[0] - r0[0]), (c0[1] - r0[1], c1[1] - r0[1], c2[1] - r0[1]),
         (c0[2] - r0[2], c1[2] - r0[2], c2[2] - r0[2]))
    root = math.sqrt(max(E * E - Q * Q, 0.0))
    a = 0.5 * (math.sqrt(max(E + Q, 0.0)) + math.sqrt(max(E - Q, 0.0)))
    if root <= 0.0 or a <= 0.0:
        return None
    nominal_theta = a / (2.0 * m.omega * root)  # |d theta'/d f_qs| at dphi = 0
    nominal_eq = a / m.omega                    # |d E'/d f_as|, |d Q'/d f_qc| at dphi = 0
    if not (abs(J[2][2]) > MIN_LEVERAGE * nominal_theta and abs(J[0][0]) > MIN_LEVERAGE * nominal_eq
            and abs(J[1][1]) > MIN_LEVERAGE * nominal_eq):
        return None
    rhs = (J[0][0] * f_as_pi - r0[0], J[1][1] * f_qc_pi - r0[1], -r0[2])
    return _solve3(J, rhs)


def _det3(M) -> float:
    return (M[0][0] * (M[1][1] * M[2][2] - M[1][2] * M[2][1]) - M[0][1] * (M[1][0] * M[2][2] - M[1][2] * M[2][0])
            + M[0][2] * (M[1][0] * M[2][1] - M[1][1] * M[2][0]))


def _solve3(A, b) -> tuple[float, float, float] | None:
    """Cramer's rule for a 3x3 system A x = b (rows of A and b as tuples; None if singular)."""
    d = _det3(A)
    if d == 0.0 or not math.isfinite(d):
        return None
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = A
    b0, b1, b2 = b
    return (_det3(((b0, a01, a02), (b1, a11, a12), (b2, a21, a22))) / d,
            _det3(((a00, b0, a02), (a10, b1, a12), (a20, b2, a22))) / d,
            _det3(((a00, a01, b0), (a10, a11, b1), (a20, a21, b2))) / d)
