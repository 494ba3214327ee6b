"""The slowly varying plant: its parameters piecewise constant over update intervals of a few hundred cycles.

Interval j spans the cycles [j n, (j + 1) n) (n = ``plant.parameter_update_s`` in cycles); over it the
resonator has the parameters of the temperature at its middle, (j + 1/2) n h (:mod:`.thermal`), with the
bias-instability process's sample j (:class:`.noise.GaussMarkov`) added to tau_c and tau_s of eq. 4
(docs/equations.md, sections 7.4 and 7.6).  The gyro recomputes its modal step once per interval
(:meth:`.gyro.GyroEmulator.stage`).
"""

from __future__ import annotations

import math
from dataclasses import replace

from .noise import GaussMarkov
from .plant import PlantParams
from .thermal import Tempco, TemperatureProfile, at_temperature


class SlowParameters:
    """The resonator's parameters per update interval.

    :param nominal: the resonator at the reference temperature, without bias instability
    :param update_cycles: cycles per interval (>= 1)
    :param cycle_s: the cycle's length [s]
    :param temperature: T(t), or None (the reference temperature throughout)
    :param ref_k: the reference temperature [K]
    :param tempco: the coefficients per kelvin
    :param bias: the bias-instability process (components tau_c, tau_s [1/s]), sampled once per interval; or None
    """

    def __init__(self, nominal: PlantParams, update_cycles: int, cycle_s: float,
                 temperature: TemperatureProfile | None = None, ref_k: float = 0.0, tempco: Tempco = Tempco(),
                 bias: GaussMarkov | None = None):
        self.nominal, self.update_cycles, self.cycle_s = nominal, update_cycles, cycle_s
        self.temperature, self.ref_k, self.tempco, self.bias = temperature, ref_k, tempco, bias
        # the mean frequency moves with the temperature (:meth:`frequency_line`)
        self.frequency_moves = temperature is not None and tempco.omega_hz_per_k != 0.0

    def frequency_line(self, j: int) -> tuple[float, float]:
        """The mean frequency over interval ``j`` as a line in the cycle c, omega_at0 + omega_per_cycle c at the
        middle of cycle c: through the temperature at the interval's two ends, so continuous from one interval to
        the next (exact for the piecewise-linear profile between breakpoints).  Held at the middle's value over
        the interval, the frequency was a staircase: a 10 Hz sawtooth the NCO offset's fit could not follow
        (at 0.3 Hz/K over a 10 K ramp of 10 minutes it biased the tracked compensation by -0.010 deg/h;
        docs/equations.md, section 7.6).

        :param j: the interval's index (>= 0)
        :returns: (omega_at0 [rad/s], omega_per_cycle [rad/s per cycle])
        """
        n, h = self.update_cycles, self.cycle_s
        per_k = 2.0 * math.pi * self.tempco.omega_hz_per_k
        w0 = self.nominal.omega + per_k * (self.temperature(j * n * h) - self.ref_k)
        w1 = self.nominal.omega + per_k * (self.temperature((j + 1) * n * h) - self.ref_k)
        b = (w1 - w0) / n
        return w0 + b * (0.5 - j * n), b

    def params(self, j: int) -> PlantParams:
        """The resonator over interval ``j``.

        :param j: the interval's index (>= 0)
        :returns: its parameters
        """
        p = self.nominal
        if self.temperature is not None:
            p = at_temperature(p, self.tempco, self.temperature((j + 0.5) * self.update_cycles * self.cycle_s)
                               - self.ref_k)
        if self.bias is not None:
            xc, xs = self.bias.at(j)
            two = 2.0 * p.theta_tau
            tau_c, tau_s = p.damping_split * math.cos(two) + xc, p.damping_split * math.sin(two) + xs
            p = replace(p, damping_split=math.hypot(tau_c, tau_s), theta_tau=0.5 * math.atan2(tau_s, tau_c))
        return p
