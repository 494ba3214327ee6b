"""Temperature: a piecewise-linear profile and the resonator's coefficients per kelvin.

The coefficients (scenario keys ``plant.tempco.*``, 0 by default: no effect) move the mean frequency, the
frequency split and the mean damping and damping split linearly in T - T_ref, each split along its own axis
(theta_omega, theta_tau held): docs/equations.md, section 7.5.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from .plant import PlantParams


class Tempco(NamedTuple):
    """The resonator's temperature coefficients (scenario keys ``plant.tempco.*``)."""

    omega_hz_per_k: float = 0.0             # mean resonance frequency [Hz/K]
    split_hz_per_k: float = 0.0             # frequency split Delta omega / 2 pi [Hz/K]
    inv_tau_per_s_per_k: float = 0.0        # mean damping 1/tau [1/s/K]
    damping_split_per_s_per_k: float = 0.0  # damping split Delta(1/tau) [1/s/K]


class TemperatureProfile:
    """Temperature T(t) [K]: piecewise linear through breakpoints (t [s], T [K]), held beyond the ends.

    :param points: the breakpoints, times increasing
    :raises ValueError: if the times do not increase
    """

    def __init__(self, points: list[tuple[float, float]]):
        self.t = np.array([pt[0] for pt in points], float)
        self.kelvin = np.array([pt[1] for pt in points], float)
        if np.any(np.diff(self.t) <= 0):
            raise ValueError("temperature profile times must increase")

    def __call__(self, t: float) -> float:
        return float(np.interp(t, self.t, self.kelvin))


def at_temperature(p: PlantParams, tc: Tempco, dT: float) -> PlantParams:
    """The resonator ``dT`` kelvin away from its reference temperature.

    :param p: the resonator at the reference temperature
    :param tc: its coefficients
    :param dT: T - T_ref [K]
    :returns: the resonator at T
    """
    two_pi = 2.0 * math.pi
    return replace(p, omega=p.omega + two_pi * tc.omega_hz_per_k * dT, split=p.split + two_pi * tc.split_hz_per_k * dT,
                   inv_tau=p.inv_tau + tc.inv_tau_per_s_per_k * dT,
                   damping_split=p.damping_split + tc.damping_split_per_s_per_k * dT)
