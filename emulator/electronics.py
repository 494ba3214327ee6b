"""Sensor electronics around the resonator: reference oscillator (NCO), pickoff demodulators, forcers.

- NCO: runs at nco_nominal_hz + the controller's NcoFreqOffset [Hz]; its detuning from the resonator's
  mean frequency, nu = 2 pi f_ref - omega [rad/s], is what moves the demodulation frame (plant (A1)).
- Pickoff: the demodulated amplitudes (Cx, Sx, Cy, Sy) times a gain, plus white noise, quantised.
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
    force_limit: float = 2.0e5  # forcer saturation per amplitude [displacement unit / s^2]


def detuning(p: ElectronicsParams, omega: float, nco_offset_hz: float) -> float:
    """nu [rad/s] of the reference at nominal + offset [Hz] against the resonator's omega [rad/s]."""
    return TWO_PI * (p.nco_nominal_hz + nco_offset_hz) - omega


def pickoff(p: ElectronicsParams, z: np.ndarray, rng: np.random.Generator | None) -> tuple[float, ...]:
    """Measured (Cx, Sx, Cy, Sy) of plant state z."""
    v = np.array([z[0].real, z[0].imag, z[1].real, z[1].imag]) * p.pickoff_gain
    if p.pickoff_noise_rms > 0.0 and rng is not None:
        v = v + rng.normal(0.0, p.pickoff_noise_rms, 4)
    if p.pickoff_lsb > 0.0:
        v = np.round(v / p.pickoff_lsb) * p.pickoff_lsb
    return tuple(float(x) for x in v)


def forcer(p: ElectronicsParams, fxc: float, fxs: float, fyc: float, fys: float) -> tuple[np.ndarray, bool]:
    """Complex forcer amplitudes w = [Fxc + i Fxs, Fyc + i Fys] after saturation, and whether it saturated."""
    lim = p.force_limit
    vals = [min(max(f, -lim), lim) for f in (fxc, fxs, fyc, fys)]
    saturated = vals != [fxc, fxs, fyc, fys]
    return np.array([vals[0] + 1j * vals[1], vals[2] + 1j * vals[3]]), saturated
