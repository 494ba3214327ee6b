"""The controller's model of the gyro: eq. 3 averaged to second order, in demodulated coordinates, linear in
what it does not know but for three small products.

The controller derives this itself from the paper (it imports nothing of the emulator).  With
z = [Cx + i Sx, Cy + i Sy] (the pickoff signals), w = [Fxc + i Fxs, Fyc + i Fys] (the forcer amplitudes),
nu = 2 pi NcoFreqOffset [rad/s] (the NCO command) and the gyro at rest (Omega = 0, as the paper's
calibration assumes), averaging eq. 3 of Pi & Bang (2013) to second order in the small rates gives
(derivation: the slow solvent of the complex envelope equation, docs/equations.md, section 4.2, here
written out for Omega = 0 and beta = 1/tau)

    z' = [i (nu + n + c) - beta] z + (i/2) W z - (1/2) T z + (i beta / 2 omega) T z + r J z
         + (i / 2 omega) (1 - (nu + n) / 2 omega) w + (2 beta w + T w + i W w) / (8 omega^2)        (M2)

    W = [[omega_c, omega_s], [omega_s, -omega_c]],  T = [[tau_c, tau_s], [tau_s, -tau_c]],  J = [[0, 1], [-1, 0]]
    r = (tau_c omega_s - tau_s omega_c) / (4 omega)         the apparent rate (theta' = -r)
    c = (4 beta^2 + omega_c^2 + omega_s^2 + tau_c^2 + tau_s^2) / (8 omega)   the frequency pull

The first-order part is eq. 3 averaged (Lynch 1995): with the slow variables E, Q, theta, dphi
(``hrg_wire.conventions``) it is eq. 5 with its misprints corrected (docs/equations.md, notes 1 and 3) and its
Jacobians in omega_c, omega_s, tau_c, tau_s are F_omega, F_tau of eq. 10 (tests/test_paper.py).

What a real gyro leaves unknown besides the four imperfections of eq. 4: its mean damping and its mean
frequency against the NCO.  The model's ``inv_tau`` and ``omega`` are nominal; the estimates carry

    d = beta - inv_tau            the mean damping's offset from the model's [1/s]
    n                             the NCO's nominal frequency minus the resonator's [rad/s] (plant key
                                  electronics.nco_offset_hz x 2 pi); the PLL absorbs it, the model must not

so an estimate is est = (omega_c, omega_s, tau_c, tau_s, d, n).  (M2) is linear in the nine coefficients

    theta = (omega_c, omega_s, tau_c, tau_s, d, n + c, r, d tau_c, d tau_s)                         (M3)

(:func:`coefficients`), z' = known(z, w, nu) + sum_j theta_j column_j(z, w) (:func:`columns`): the first six
are free, the last three are products of them, and c, a constant times i z, only shifts n (its share of the
forcer term, c w / (4 omega^2), is third order).  The detuning nu + n in the forcer's gain matters: the
PLL holds the NCO on the pattern's frequency, up to split/2 off the mean, and 1 - nu/(2 omega) = 1 + 3.4e-5
there at Table 1 is 2 deg/h of the 0.31 rad/s a compensation cancels at Q = 0.01.  Terms left out:
third order (split^3 / omega^2: 2e-8 relative at a 3 Hz split), the rate-dependent second-order terms (the
gyro is at rest while it is calibrated; under rotation they act as a damping anisotropy
k Omega split / (2 omega), hrg_emulator.plant), and nu^2/omega (which cancels).  omega's own offset from
the resonator (|n| <= 2 pi 10 mHz) scales the 1/omega terms by n/omega ~ 1e-6: left out.

Every function here is elementwise: z and w components may be Python complex numbers or numpy arrays of
any common shape (a batch of gyros), with no branching on their values.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

N_EST = 6       # omega_c, omega_s, tau_c, tau_s, d, n: what a calibration estimates
N_COLUMNS = 9   # the coefficients (M3): the six (n as n + c), and the products r, d tau_c, d tau_s
EST_NAMES = ("omega_c", "omega_s", "tau_c", "tau_s", "d", "n")


class ModelParams(NamedTuple):
    omega: float     # mean resonance frequency [rad/s] (nominal, known to the controller)
    inv_tau: float   # mean damping 1/tau [1/s] (nominal)


def pull(m: ModelParams, est):
    """c of (M2): the second-order frequency pull of both modes [rad/s] at estimate ``est``."""
    wc, ws, tc, ts, d = est[0], est[1], est[2], est[3], est[4]
    beta = m.inv_tau + d
    return (4.0 * beta * beta + wc * wc + ws * ws + tc * tc + ts * ts) / (8.0 * m.omega)


def coefficients(m: ModelParams, est) -> tuple:
    """The nine coefficients theta of (M3) for est = (omega_c, omega_s, tau_c, tau_s, d, n)."""
    wc, ws, tc, ts, d, n = est[0], est[1], est[2], est[3], est[4], est[5]
    return (wc, ws, tc, ts, d, n + pull(m, est), (tc * ws - ts * wc) / (4.0 * m.omega), d * tc, d * ts)


def known(m: ModelParams, zx, zy, wx, wy, nu) -> tuple:
    """The part of (M2) that the nominal model knows: NCO rotation, nominal damping, forcers."""
    a = 1j * nu - m.inv_tau
    g = (0.5j / m.omega) * (1.0 - nu / (2.0 * m.omega)) + m.inv_tau / (4.0 * m.omega * m.omega)
    return a * zx + g * wx, a * zy + g * wy


def column_lists(m: ModelParams, zx, zy, wx, wy) -> tuple[tuple, tuple]:
    """The nine columns of (M3), the x and y rows as tuples (:func:`columns` stacks them)."""
    o = m.omega
    f = 1.0 / (8.0 * o * o)
    k = 0.5j * m.inv_tau / o - 0.5
    e = 0.5j / o
    cx = (0.5j * zx + 1j * f * wx, 0.5j * zy + 1j * f * wy, k * zx + f * wx, k * zy + f * wy,
          -zx + 2.0 * f * wx, 1j * zx - 2j * f * wx, zy, e * zx, e * zy)
    cy = (-0.5j * zy - 1j * f * wy, 0.5j * zx + 1j * f * wx, -k * zy - f * wy, k * zx + f * wx,
          -zy + 2.0 * f * wy, 1j * zy - 2j * f * wy, -zx, -e * zy, e * zx)
    return cx, cy


def columns(m: ModelParams, zx, zy, wx, wy) -> np.ndarray:
    """d z' / d theta_j of (M2) for the nine coefficients (M3): complex array of shape (..., 2, 9), the
    x and y rows.  With Wc = [[1, 0], [0, -1]] and Ws = [[0, 1], [1, 0]] (W = omega_c Wc + omega_s Ws,
    T = tau_c Wc + tau_s Ws):  omega_j: (i/2) W_j z + i W_j w / (8 omega^2);  tau_j: -(1/2) W_j z
    + (i inv_tau / 2 omega) W_j z + W_j w / (8 omega^2);  d: -z + w / (4 omega^2);  n + c: i z
    - i w / (4 omega^2);  r: J z;  d tau_j: (i / 2 omega) W_j z."""
    cx, cy = column_lists(m, zx, zy, wx, wy)
    return np.stack((np.stack(np.broadcast_arrays(*cx), -1), np.stack(np.broadcast_arrays(*cy), -1)), -2)


def rate(m: ModelParams, zx, zy, wx, wy, nu, est) -> tuple:
    """z' of (M2) for the estimate est = (omega_c, omega_s, tau_c, tau_s, d, n)."""
    kx, ky = known(m, zx, zy, wx, wy, nu)
    cx, cy = column_lists(m, zx, zy, wx, wy)
    for th, a, b in zip(coefficients(m, est), cx, cy):
        kx = kx + th * a
        ky = ky + th * b
    return kx, ky


def slow_rates(z: tuple[complex, complex], zd: tuple[complex, complex]) -> tuple[float, float, float, float]:
    """(E', Q', theta', dphi') for demodulated state z moving at z' = zd (chain rule of the definitions)."""
    cx, sx, cy, sy = z[0].real, z[0].imag, z[1].real, z[1].imag
    dcx, dsx, dcy, dsy = zd[0].real, zd[0].imag, zd[1].real, zd[1].imag
    e_d = 2.0 * (cx * dcx + sx * dsx + cy * dcy + sy * dsy)
    q_d = 2.0 * (dcx * sy + cx * dsy - dcy * sx - cy * dsx)
    r = cx * cx + sx * sx - cy * cy - sy * sy
    s = 2.0 * (cx * cy + sx * sy)
    r_d = 2.0 * (cx * dcx + sx * dsx - cy * dcy - sy * dsy)
    s_d = 2.0 * (dcx * cy + cx * dcy + dsx * sy + sx * dsy)
    lr = cx * cx + cy * cy - sx * sx - sy * sy
    li = 2.0 * (cx * sx + cy * sy)
    lr_d = 2.0 * (cx * dcx + cy * dcy - sx * dsx - sy * dsy)
    li_d = 2.0 * (dcx * sx + cx * dsx + dcy * sy + cy * dsy)
    rs2 = r * r + s * s
    ll2 = lr * lr + li * li
    th_d = 0.5 * (r * s_d - s * r_d) / rs2 if rs2 > 0 else 0.0
    dp_d = 0.5 * (lr * li_d - li * lr_d) / ll2 if ll2 > 0 else 0.0
    return e_d, q_d, th_d, dp_d

