"""Meaning of the demodulated signals on the wire: the slow variables of Lynch (1995).

Both sides of the bus read the pickoff signals the same way, so the conventions live here, beside the
DBC binding.  With phi the NCO phase, x = Cx cos(phi) + Sx sin(phi), y = Cy cos(phi) + Sy sin(phi)
(docs/equations.md, section 2):

    E  = Cx^2 + Sx^2 + Cy^2 + Sy^2                 (energy, = a^2 + q^2)
    Q  = 2 (Cx Sy - Cy Sx)                          (quadrature, = 2 a q)
    R  = Cx^2 + Sx^2 - Cy^2 - Sy^2 = sqrt(E^2-Q^2) cos(2 theta)
    S  = 2 (Cx Cy + Sx Sy)         = sqrt(E^2-Q^2) sin(2 theta)
    Lr = Cx^2 + Cy^2 - Sx^2 - Sy^2 = sqrt(E^2-Q^2) cos(2 dphi)
    Li = 2 (Cx Sx + Cy Sy)         = sqrt(E^2-Q^2) sin(2 dphi)      ("Im(L)" of eq. 15)

theta is the antinode (pattern) angle from the x axis, counter-clockwise towards y; dphi is the phase
of the reference ahead of the resonator (the resonator moves as cos(phi - dphi) along the antinode), so a
positive NCO frequency offset makes dphi grow.  The pattern-frame forces (f_as on the antinode, in
phase with sin(phi); f_qc and f_qs on the node, with cos(phi) and sin(phi)) map to the forcer
amplitudes by the rotation through theta (:func:`forces_xy`).  What one HRG_FORCER frame carries, the
controller's command and the electronics' input alike, is a :class:`ForcerCommand`.
"""

from __future__ import annotations

import math
from typing import NamedTuple


class ForcerCommand(NamedTuple):
    """One HRG_FORCER frame's content (:data:`FORCER_SIGNALS`): the forcer amplitudes [1/s^2 units] and the NCO
    frequency offset [Hz], as the controller commands them and the electronics apply them over a cycle."""

    fxc: float
    fxs: float
    fyc: float
    fys: float
    nco_hz: float


PICKOFF_SIGNALS = ("Cx", "Sx", "Cy", "Sy")  # the HRG_PICKOFF signals of a sample, in order
FORCER_SIGNALS = ("Fxc", "Fxs", "Fyc", "Fys", "NcoFreqOffset")  # the HRG_FORCER signals of its fields, in order
FORCER_OFF = ForcerCommand(0.0, 0.0, 0.0, 0.0, 0.0)  # forcers off, NCO at nominal (no command yet, safe state)


class SlowVariables(NamedTuple):
    """The slow variables of one pickoff (the module's doc): energy E, quadrature Q, the pattern pair R, S
    and the phase pair Lr, Li, all in the pickoff's amplitude units squared.
    """
    E: float
    Q: float
    R: float
    S: float
    Lr: float
    Li: float


def slow_variables(cx: float, sx: float, cy: float, sy: float) -> SlowVariables:
    """E, Q, R, S, Lr, Li of the demodulated signals.

    :param cx: the x pickoff's cos(phi) amplitude
    :param sx: the x pickoff's sin(phi) amplitude
    :param cy: the y pickoff's cos(phi) amplitude
    :param sy: the y pickoff's sin(phi) amplitude
    :returns: the slow variables (the module's doc)
    """
    return SlowVariables(
        cx * cx + sx * sx + cy * cy + sy * sy,   # E
        2.0 * (cx * sy - cy * sx),               # Q
        cx * cx + sx * sx - cy * cy - sy * sy,   # R
        2.0 * (cx * cy + sx * sy),               # S
        cx * cx + cy * cy - sx * sx - sy * sy,   # Lr
        2.0 * (cx * sx + cy * sy),               # Li
    )


def pattern_angle(v: SlowVariables) -> float:
    """The pattern angle theta = atan2(S, R) / 2; defined only mod pi, see :func:`track_angle`.

    :param v: the slow variables of a pickoff
    :returns: theta in (-pi/2, pi/2] [rad]
    """
    return 0.5 * math.atan2(v.S, v.R)


def phase_error(v: SlowVariables) -> float:
    """The phase error dphi = atan2(Li, Lr) / 2 of the reference ahead of the resonator.

    :param v: the slow variables of a pickoff
    :returns: dphi [rad]
    """
    return 0.5 * math.atan2(v.Li, v.Lr)


def track_angle(raw: float, previous: float) -> float:
    """Continuous angle from a readout defined mod pi: the branch of the readout nearest to the last angle.

    Rotating the pattern-frame forces with the raw readout would flip their sign at each pass through
    +-90 degrees (docs/equations.md, note 8); every angle that rotates forces or is reported is
    tracked with this.

    :param raw: the readout [rad], defined mod pi
    :param previous: the tracked angle so far [rad]
    :returns: raw + n pi nearest to ``previous`` [rad]
    """
    return previous + (raw - previous + 0.5 * math.pi) % math.pi - 0.5 * math.pi


def wrapped(x: float, period: float) -> float:
    """An angle modulo a period, as telemetry carries the tracked angles.

    ``Theta`` mod 2 pi [rad], ``AngleReadout`` mod 360 [deg]; docs/firmware.md, section 1.  A receiver unwraps
    with :func:`track_angle`'s rule for the period: the branch nearest its last value.

    :param x: the angle
    :param period: its period, in the angle's unit
    :returns: x modulo ``period``, in [-period/2, period/2)
    """
    return x - period * math.floor(x / period + 0.5)


def forces_xy(theta: float, f_as: float, f_qc: float, f_qs: float) -> tuple[float, float, float, float]:
    """The forcer amplitudes of the pattern-frame forces, rotated by the pattern angle.

    Antinode axis (cos th, sin th) carries f_as sin(phi); node axis (-sin th, cos th) carries
    f_qc cos(phi) + f_qs sin(phi).

    :param theta: the pattern angle [rad]
    :param f_as: the antinode force, in phase with sin(phi)
    :param f_qc: the node force in phase with cos(phi)
    :param f_qs: the node force in phase with sin(phi)
    :returns: (Fxc, Fxs, Fyc, Fys)
    """
    c, s = math.cos(theta), math.sin(theta)
    return (-s * f_qc, c * f_as - s * f_qs, c * f_qc, s * f_as + c * f_qs)


def pattern_forces(theta: float, fxc: float, fxs: float, fyc: float, fys: float) -> tuple[float, float, float]:
    """The pattern-frame forces of forcer amplitudes: the inverse of :func:`forces_xy`.

    :param theta: the pattern angle [rad]
    :param fxc: the x forcer's cos(phi) amplitude
    :param fxs: the x forcer's sin(phi) amplitude
    :param fyc: the y forcer's cos(phi) amplitude
    :param fys: the y forcer's sin(phi) amplitude
    :returns: (f_as, f_qc, f_qs); f_qc is read from the node axis' cos(phi) amplitudes, Fyc cos th - Fxc sin th
    """
    c, s = math.cos(theta), math.sin(theta)
    return c * fxs + s * fys, -s * fxc + c * fyc, -s * fxs + c * fys
