"""The controller's model of the gyro: averaged eq. 3 in demodulated coordinates, affine in the imperfections.

The controller derives this itself from the paper (it imports nothing of the emulator).  With
z = [Cx + i Sx, Cy + i Sy] (the pickoff signals), w = [Fxc + i Fxs, Fyc + i Fys] (the forcer amplitudes)
and nu the NCO frequency offset [rad/s], averaging eq. 3 of Pi & Bang (2013) gives

    z' = (i nu - 1/tau) z + (i / 2 omega) w + H(z) p,     p = [omega_c, omega_s, tau_c, tau_s]   (M1)

    H(z) p = 1/2 [ i omega_c z_x + i omega_s z_y - tau_c z_x - tau_s z_y,
                  -i omega_c z_y + i omega_s z_x + tau_c z_y - tau_s z_x ]

(the input rate enters as k Omega [z_y, -z_x]; the estimators assume Omega = 0, the gyro at rest, as the
paper's calibration does).  The slow variables E, Q, theta, dphi (``hrg_wire.conventions``) move as the
chain rule of their definitions applied to z' (:func:`slow_rates`), which reproduces eq. 5 of the paper with
its misprints corrected (shared/docs/equations.md) and the Jacobians F_omega, F_tau of eq. 10.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

@dataclass(frozen=True)
class ModelParams:
    omega: float     # mean resonance frequency [rad/s] (nominal, known to the controller)
    inv_tau: float   # mean damping 1/tau [1/s] (nominal)


def known_rate(m: ModelParams, z: tuple[complex, complex], w: tuple[complex, complex], nu: float
               ) -> tuple[complex, complex]:
    """The part of (M1) without the imperfections: NCO rotation, mean damping, forcers."""
    a = 1j * nu - m.inv_tau
    g = 0.5j / m.omega
    return a * z[0] + g * w[0], a * z[1] + g * w[1]


def imperfection_rate(z: tuple[complex, complex], p) -> tuple[complex, complex]:
    """H(z) p of (M1) for p = (omega_c, omega_s, tau_c, tau_s)."""
    zx, zy = z
    wc, ws, tc, ts = p[0], p[1], p[2], p[3]
    return (0.5 * ((1j * wc - tc) * zx + (1j * ws - ts) * zy),
            0.5 * ((1j * ws - ts) * zx + (tc - 1j * wc) * zy))


def regressor_columns(z: tuple[complex, complex]) -> tuple[tuple[complex, complex], ...]:
    """d z'/d p for p = (omega_c, omega_s, tau_c, tau_s): four complex pairs (H(z) of (M1))."""
    zx, zy = z
    return ((0.5j * zx, -0.5j * zy), (0.5j * zy, 0.5j * zx), (-0.5 * zx, 0.5 * zy), (-0.5 * zy, -0.5 * zx))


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


def complex_forces(fxc: float, fxs: float, fyc: float, fys: float) -> tuple[complex, complex]:
    return complex(fxc, fxs), complex(fyc, fys)


def nco_rad_s(nco_hz: float) -> float:
    return 2.0 * math.pi * nco_hz
