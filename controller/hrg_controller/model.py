"""The controller's model of the gyro: eq. 3 averaged to second order, in demodulated coordinates, linear in
what it does not know but for three small products.

The controller derives this itself from the paper (it imports nothing of the emulator).  With
z = [Cx + i Sx, Cy + i Sy] (the pickoff signals), w = [Fxc + i Fxs, Fyc + i Fys] (the forcer amplitudes),
nu = 2 pi NcoFreqOffset [rad/s] (the NCO command) and the gyro at rest, z' is (M2) of docs/equations.md,
section 6.1 (the averaged eq. 3 of section 4.2 at Omega = 0: first order, eq. 5 with notes 1 and 3
applied; second order, the frequency pull c, the apparent rate r and the forcer's split- and
detuning-dependent gain, at the resonator's frequency omega - n).  What it does not know is
est = (omega_c, omega_s, tau_c, tau_s, d, n): the
four imperfections of eq. 4, the mean damping's offset d from the nominal ``inv_tau`` [1/s] and the NCO's
offset n from the resonator [rad/s].  (M2) is linear in the nine coefficients (M3)

    theta = (omega_c, omega_s, tau_c, tau_s, d, n + c, r, d tau_c, d tau_s)

(:func:`coefficients`): z' = known(z, w, nu) + sum_j theta_j column_j(z, w) (:func:`known`,
:func:`columns`); the last three are products of the first six.  What is left out, and why: section 6.1.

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
    """What the controller's model knows of the gyro: its nominal frequency and damping."""
    omega: float     # mean resonance frequency [rad/s] (nominal, known to the controller)
    inv_tau: float   # mean damping 1/tau [1/s] (nominal)


def pull(m: ModelParams, est):
    """c of (M2): the second-order frequency pull of both modes (docs/equations.md, section 6.1).

    :param m: the controller's nominal model
    :param est: the estimate (omega_c, omega_s, tau_c, tau_s, d, n) [rad/s, 1/s, 1/s, rad/s]
    :returns: c [rad/s]
    """
    wc, ws, tc, ts, d = est[0], est[1], est[2], est[3], est[4]
    beta = m.inv_tau + d
    return (4.0 * beta * beta + wc * wc + ws * ws + tc * tc + ts * ts) / (8.0 * m.omega)


def coefficients(m: ModelParams, est) -> tuple:
    """The nine coefficients theta of (M3).

    :param m: the controller's nominal model
    :param est: the estimate (omega_c, omega_s, tau_c, tau_s, d, n) [rad/s, 1/s, 1/s, rad/s]
    :returns: (omega_c, omega_s, tau_c, tau_s, d, n + c, r, d tau_c, d tau_s)
    """
    wc, ws, tc, ts, d, n = est[0], est[1], est[2], est[3], est[4], est[5]
    return (wc, ws, tc, ts, d, n + pull(m, est), (tc * ws - ts * wc) / (4.0 * m.omega), d * tc, d * ts)


def known(m: ModelParams, zx, zy, wx, wy, nu) -> tuple:
    """The part of (M2) that the nominal model knows: NCO rotation, nominal damping, forcers.

    :param m: the controller's nominal model
    :param zx: pickoff state, x axis (Cx + i Sx)
    :param zy: pickoff state, y axis (Cy + i Sy)
    :param wx: forcer amplitudes, x axis (Fxc + i Fxs)
    :param wy: forcer amplitudes, y axis (Fyc + i Fys)
    :param nu: the NCO command 2 pi NcoFreqOffset [rad/s]
    :returns: (x, y) rows of that part of z'
    """
    a = 1j * nu - m.inv_tau
    g = (0.5j / m.omega) * (1.0 - nu / (2.0 * m.omega)) + m.inv_tau / (4.0 * m.omega * m.omega)
    return a * zx + g * wx, a * zy + g * wy


def column_lists(m: ModelParams, zx, zy, wx, wy) -> tuple[tuple, tuple]:
    """The nine columns of (M3), the x and y rows as tuples (:func:`columns` stacks them).

    :param m: the controller's nominal model
    :param zx: pickoff state, x axis (Cx + i Sx)
    :param zy: pickoff state, y axis (Cy + i Sy)
    :param wx: forcer amplitudes, x axis (Fxc + i Fxs)
    :param wy: forcer amplitudes, y axis (Fyc + i Fys)
    :returns: (the x row's nine, the y row's nine)
    """
    o = m.omega
    f = 1.0 / (8.0 * o * o)
    k = 0.5j * m.inv_tau / o - 0.5
    e = 0.5j / o
    cx = (0.5j * zx + 1j * f * wx, 0.5j * zy + 1j * f * wy, k * zx + f * wx, k * zy + f * wy,
          -zx + 2.0 * f * wx, 1j * zx + 2j * f * wx, zy, e * zx, e * zy)
    cy = (-0.5j * zy - 1j * f * wy, 0.5j * zx + 1j * f * wx, -k * zy - f * wy, k * zx + f * wx,
          -zy + 2.0 * f * wy, 1j * zy + 2j * f * wy, -zx, -e * zy, e * zx)
    return cx, cy


def columns(m: ModelParams, zx, zy, wx, wy) -> np.ndarray:
    """d z' / d theta_j of (M2) for the nine coefficients (M3).

    With Wc = [[1, 0], [0, -1]] and Ws = [[0, 1], [1, 0]] (W = omega_c Wc + omega_s Ws,
    T = tau_c Wc + tau_s Ws):  omega_j: (i/2) W_j z + i W_j w / (8 omega^2);  tau_j: -(1/2) W_j z
    + (i inv_tau / 2 omega) W_j z + W_j w / (8 omega^2);  d: -z + w / (4 omega^2);  n + c: i z
    + i w / (4 omega^2) (the forcer's gain is the resonator's, at omega - n: docs/equations.md, section 6.1);
    r: J z;  d tau_j: (i / 2 omega) W_j z.

    :param m: the controller's nominal model
    :param zx: pickoff state, x axis (Cx + i Sx)
    :param zy: pickoff state, y axis (Cy + i Sy)
    :param wx: forcer amplitudes, x axis (Fxc + i Fxs)
    :param wy: forcer amplitudes, y axis (Fyc + i Fys)
    :returns: complex array of shape (..., 2, 9): the x and y rows
    """
    cx, cy = column_lists(m, zx, zy, wx, wy)
    return np.stack((np.stack(np.broadcast_arrays(*cx), -1), np.stack(np.broadcast_arrays(*cy), -1)), -2)


def rate(m: ModelParams, zx, zy, wx, wy, nu, est) -> tuple:
    """z' of (M2) at an estimate.

    :param m: the controller's nominal model
    :param zx: pickoff state, x axis (Cx + i Sx)
    :param zy: pickoff state, y axis (Cy + i Sy)
    :param wx: forcer amplitudes, x axis (Fxc + i Fxs)
    :param wy: forcer amplitudes, y axis (Fyc + i Fys)
    :param nu: the NCO command [rad/s]
    :param est: the estimate (omega_c, omega_s, tau_c, tau_s, d, n) [rad/s, 1/s, 1/s, rad/s]
    :returns: (zx', zy')
    """
    kx, ky = known(m, zx, zy, wx, wy, nu)
    cx, cy = column_lists(m, zx, zy, wx, wy)
    for th, a, b in zip(coefficients(m, est), cx, cy):
        kx = kx + th * a
        ky = ky + th * b
    return kx, ky


def slow_rates(z: tuple[complex, complex], zd: tuple[complex, complex]) -> tuple[float, float, float, float]:
    """The rates of the slow variables of a moving demodulated state (chain rule of the definitions).

    :param z: the state (Cx + i Sx, Cy + i Sy)
    :param zd: its rate z'
    :returns: (E', Q', theta', dphi') [1/s, 1/s, rad/s, rad/s]
    """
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

