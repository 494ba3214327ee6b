"""Sensor electronics around the resonator: reference oscillator (NCO), pickoff demodulators, forcers.

- NCO: runs at nco_nominal_hz + the controller's NcoFreqOffset [Hz]; its detuning from the resonator's
  mean frequency, nu = 2 pi f_ref - omega [rad/s], is what moves the demodulation frame (plant (A1)).
- Pickoff: the demodulated amplitudes (Cx, Sx, Cy, Sy) times a gain, plus white noise, quantised (the
  demodulation itself, the mean over the last cycle: :mod:`.gyro`, :mod:`.carrier`).
- Forcer: the commanded amplitudes (Fxc, Fxs, Fyc, Fys), each saturated at +-force_limit.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

TWO_PI = 2.0 * math.pi


class ElectronicsParams(NamedTuple):
    """The electronics' parameters (scenario section ``electronics``), in SI and displacement units."""
    nco_nominal_hz: float       # nominal reference frequency [Hz]
    pickoff_gain: float = 1.0   # demodulator gain [-]
    pickoff_noise_rms: float = 0.0  # white noise per demodulated signal [displacement unit]
    pickoff_lsb: float = 0.0    # demodulator quantisation step, 0 = none [displacement unit]
    force_limit: float = 1.0e6  # forcer saturation per amplitude [displacement unit / s^2]


def detuning(p: ElectronicsParams, omega: float, nco_offset_hz: float) -> float:
    """The reference's detuning from the resonator: nu = 2 pi f_ref - omega.

    :param p: the electronics
    :param omega: the resonator's mean frequency [rad/s]
    :param nco_offset_hz: the NCO's offset from its nominal frequency [Hz] (the controller's ``NcoFreqOffset``)
    :returns: nu [rad/s]
    """
    return TWO_PI * (p.nco_nominal_hz + nco_offset_hz) - omega


NO_NOISE = (0.0, 0.0, 0.0, 0.0)


def pickoff(p: ElectronicsParams, z, rng: np.random.Generator | None) -> tuple[float, ...]:
    """The measured pickoff signals of a plant state: gain, white noise, quantisation.

    :param p: the electronics
    :param z: plant state (z0, z1), complex (a tuple or an array)
    :param rng: where the noise is drawn from (4 normal draws a call, when the noise is on); None: no noise
    :returns: (Cx, Sx, Cy, Sy)
    """
    noise = rng.normal(0.0, p.pickoff_noise_rms, 4).tolist() if p.pickoff_noise_rms > 0.0 and rng is not None \
        else NO_NOISE
    return measured(p, z[0], z[1], noise)


def measured(p: ElectronicsParams, z0: complex, z1: complex, noise) -> tuple[float, float, float, float]:
    """:func:`pickoff` with its noise given.

    Python floats: the same arithmetic as element-wise numpy without its per-call overhead, and compiled by
    numba as it stands (the campaign kernel, ``hrg_rig.kernel``).

    :param p: the electronics
    :param z0: plant state, x axis
    :param z1: plant state, y axis
    :param noise: 4 values, added when the noise is on
    :returns: (Cx, Sx, Cy, Sy)
    """
    g = p.pickoff_gain
    v0, v1, v2, v3 = z0.real * g, z0.imag * g, z1.real * g, z1.imag * g
    if p.pickoff_noise_rms > 0.0:
        v0, v1, v2, v3 = v0 + noise[0], v1 + noise[1], v2 + noise[2], v3 + noise[3]
    if p.pickoff_lsb > 0.0:
        lsb = p.pickoff_lsb
        v0, v1, v2, v3 = _rint(v0 / lsb) * lsb, _rint(v1 / lsb) * lsb, _rint(v2 / lsb) * lsb, _rint(v3 / lsb) * lsb
    return float(v0), float(v1), float(v2), float(v3)


def _rint(x: float) -> float:
    """Round half to even, as numpy.round; non-finite values unchanged."""
    return float(round(x)) if math.isfinite(x) else x


def forcer(p: ElectronicsParams, fxc: float, fxs: float, fyc: float, fys: float
           ) -> tuple[tuple[complex, complex], bool]:
    """The forcer's drive of commanded amplitudes, each saturated at +-``force_limit``.

    :param p: the electronics
    :param fxc: commanded x amplitude, cos(phi)
    :param fxs: commanded x amplitude, sin(phi)
    :param fyc: commanded y amplitude, cos(phi)
    :param fys: commanded y amplitude, sin(phi)
    :returns: ((Fxc + i Fxs, Fyc + i Fys) after saturation, whether it saturated); a NaN saturates
    """
    lim = p.force_limit
    nlim = -lim
    if nlim <= fxc <= lim and nlim <= fxs <= lim and nlim <= fyc <= lim and nlim <= fys <= lim:
        return (fxc + 1j * fxs, fyc + 1j * fys), False  # nothing to clamp (NaN takes the path below)
    c0, c1, c2, c3 = min(max(fxc, nlim), lim), min(max(fxs, nlim), lim), min(max(fyc, nlim), lim), \
        min(max(fys, nlim), lim)
    saturated = c0 != fxc or c1 != fxs or c2 != fyc or c3 != fys
    return (c0 + 1j * c1, c2 + 1j * c3), saturated
