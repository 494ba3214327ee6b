"""Feedback-linearisation drift compensation of the pattern angle (eq. 16-19), and an exact variant.

Paper mode (eq. 19, with tau_e, omega_e read as tau_c, omega_c and the tau_s sign corrected, see
shared/docs/equations.md notes 2-3):

    f_qs^FL = omega / (a cos dphi) [ E (tau_c sin 2th - tau_s cos 2th) + Q (omega_c cos 2th + omega_s sin 2th) ]

Improved mode: the f_qs that makes the model's theta' (without the unknown -k Omega) vanish given the
commanded f_as and f_qc, i.e. the terms eq. 19 drops (q f_as sin dphi and a f_qc sin dphi) are cancelled
too; theta' is affine in f_qs, so two evaluations of the model give it exactly.

Both divide by the forcer's leverage on theta' (a cos dphi): below ``MIN_LEVERAGE`` of its nominal size
the compensation is withheld (f_qs = 0) and the cycle is counted, never a huge or undefined force.
"""

from __future__ import annotations

import math

from hrg_wire.conventions import forces_xy

from . import model
from .model import ModelParams

MIN_LEVERAGE = 0.05  # |cos dphi| (paper) or |d theta'/d f_qs| relative to a/(2 omega sqrt(E^2-Q^2)) (improved)


def fl_paper(m: ModelParams, E: float, Q: float, theta: float, dphi: float, p) -> float | None:
    """eq. 19; None where a cos(dphi) is too small to divide by."""
    a = 0.5 * (math.sqrt(max(E + Q, 0.0)) + math.sqrt(max(E - Q, 0.0)))
    lever = a * math.cos(dphi)
    if not abs(lever) > MIN_LEVERAGE * a or a <= 0.0:
        return None
    wc, ws, tc, ts = p[0], p[1], p[2], p[3]
    s2, c2 = math.sin(2 * theta), math.cos(2 * theta)
    return m.omega / lever * (E * (tc * s2 - ts * c2) + Q * (wc * c2 + ws * s2))


def fl_exact(m: ModelParams, z, E: float, Q: float, theta: float, f_as: float, f_qc: float, p) -> float | None:
    """f_qs cancelling the model's theta' at state z; None where the forcer has too little leverage."""
    imp = model.imperfection_rate(z, p)

    def theta_rate(f_qs: float) -> float:
        fxc, fxs, fyc, fys = forces_xy(theta, f_as, f_qc, f_qs)
        kz = model.known_rate(m, z, (complex(fxc, fxs), complex(fyc, fys)), 0.0)
        return model.slow_rates(z, (kz[0] + imp[0], kz[1] + imp[1]))[2]

    base = theta_rate(0.0)
    slope = theta_rate(1.0) - base
    root = math.sqrt(max(E * E - Q * Q, 0.0))
    a = 0.5 * (math.sqrt(max(E + Q, 0.0)) + math.sqrt(max(E - Q, 0.0)))
    nominal = a / (2.0 * m.omega * root) if root > 0 else 0.0
    if not abs(slope) > MIN_LEVERAGE * nominal or nominal == 0.0:
        return None
    return -base / slope
