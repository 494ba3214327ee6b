"""Sensor electronics around the resonator: reference oscillator (NCO), pickoff demodulators, forcers.

- NCO: runs at nco_nominal_hz + the controller's NcoFreqOffset [Hz]; its detuning from the resonator's
  mean frequency, nu = 2 pi f_ref - omega [rad/s], is what moves the demodulation frame (plant (A1)).
- Pickoff: the demodulated amplitudes (Cx, Sx, Cy, Sy) times a gain, plus white noise, quantised (the
  demodulation itself, the mean over the last cycle: :mod:`.gyro`, :mod:`.carrier`).
- Forcer: the commanded amplitudes (Fxc, Fxs, Fyc, Fys), each saturated at +-force_limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class ElectronicsParams:
    nco_nominal_hz: float       # nominal reference frequency [Hz]
    pickoff_gain: float = 1.0   # demodulator gain [-]
    pickoff_noise_rms: float = 0.0  # white noise per demodulated signal [displacement unit]
    pickoff_lsb: float = 0.0    # demodulator quantisation step, 0 = none [displacement unit]
    force_limit: float = 1.0e6  # forcer saturation per amplitude [displacement unit / s^2]


def detuning(p: ElectronicsParams, omega: float, nco_offset_hz: float) -> float:
    """nu [rad/s] of the reference at nominal + offset [Hz] against the resonator's omega [rad/s]."""
    return TWO_PI * (p.nco_nominal_hz + nco_offset_hz) - omega


def pickoff(p: ElectronicsParams, z, rng: np.random.Generator | None) -> tuple[float, ...]:
    """Measured (Cx, Sx, Cy, Sy) of plant state z = (z0, z1) (complex; a tuple or an array).

    Python floats throughout (numpy only for the noise draw): the same arithmetic as element-wise numpy,
    without its per-call overhead.
    """
    z0, z1 = z[0], z[1]
    g = p.pickoff_gain
    v = [z0.real * g, z0.imag * g, z1.real * g, z1.imag * g]
    if p.pickoff_noise_rms > 0.0 and rng is not None:
        n = rng.normal(0.0, p.pickoff_noise_rms, 4).tolist()
        v = [v[0] + n[0], v[1] + n[1], v[2] + n[2], v[3] + n[3]]
    if p.pickoff_lsb > 0.0:
        lsb = p.pickoff_lsb
        v = [_rint(x / lsb) * lsb for x in v]
    return float(v[0]), float(v[1]), float(v[2]), float(v[3])


def _rint(x: float) -> float:
    """Round half to even, as numpy.round; non-finite values unchanged."""
    return float(round(x)) if math.isfinite(x) else x


def forcer(p: ElectronicsParams, fxc: float, fxs: float, fyc: float, fys: float
           ) -> tuple[tuple[complex, complex], bool]:
    """Complex forcer amplitudes w = (Fxc + i Fxs, Fyc + i Fys) after saturation, and whether it saturated."""
    lim = p.force_limit
    nlim = -lim
    if nlim <= fxc <= lim and nlim <= fxs <= lim and nlim <= fyc <= lim and nlim <= fys <= lim:
        return (fxc + 1j * fxs, fyc + 1j * fys), False  # nothing to clamp (NaN takes the path below)
    vals = [min(max(f, -lim), lim) for f in (fxc, fxs, fyc, fys)]
    saturated = vals != [fxc, fxs, fyc, fys]
    return (vals[0] + 1j * vals[1], vals[2] + 1j * vals[3]), saturated
