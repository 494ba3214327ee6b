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
    """The resonator's temperature T(t) [K]: the breakpoints (t [s], T [K]) piecewise linear, held beyond the
    ends (the chamber's), seen through a first-order thermal lag of time constant ``lag_s`` (0: none).

    With the lag, T' = (u - T) / lag_s for the chamber's u(t), from equilibrium at the first breakpoint; over a
    segment of slope s from (t_i, u_i) the exact solution is T(t) = u(t) - s lag_s + (T_i - u_i + s lag_s)
    e^-(t - t_i) / lag_s (docs/equations.md, section 7.5): a chamber's ramp reaches the resonator smoothly, its
    corners rounded over ~lag_s, as a housing and a vacuum package deliver them.

    :param points: the breakpoints, times increasing
    :param lag_s: the thermal time constant [s] (>= 0)
    :raises ValueError: if the times do not increase, or the lag is negative
    """

    def __init__(self, points: list[tuple[float, float]], lag_s: float = 0.0):
        self.t = np.array([pt[0] for pt in points], float)
        self.kelvin = np.array([pt[1] for pt in points], float)
        if np.any(np.diff(self.t) <= 0):
            raise ValueError("temperature profile times must increase")
        if not lag_s >= 0.0:
            raise ValueError("the thermal lag must be >= 0")
        self.lag_s = float(lag_s)
        # the lagged temperature at each breakpoint, and each segment's slope (the last: held)
        self.slope = np.append(np.diff(self.kelvin) / np.diff(self.t), 0.0)
        self.at = self.kelvin.copy()
        if self.lag_s > 0.0:
            for i in range(1, len(self.t)):
                self.at[i] = self._segment(i - 1, self.t[i])

    def _segment(self, i: int, t: float) -> float:
        s, tau, dt = self.slope[i], self.lag_s, t - self.t[i]
        u = self.kelvin[i] + s * dt
        return float(u - s * tau + (self.at[i] - self.kelvin[i] + s * tau) * math.exp(-dt / tau))

    def __call__(self, t: float) -> float:
        if self.lag_s == 0.0:
            return float(np.interp(t, self.t, self.kelvin))
        if t <= self.t[0]:
            return float(self.kelvin[0])
        return self._segment(int(np.searchsorted(self.t, t, side="right")) - 1, t)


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
