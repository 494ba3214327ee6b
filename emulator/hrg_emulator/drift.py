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
            tau_c, tau_s = p.tau_c + xc, p.tau_s + xs
            p = replace(p, damping_split=math.hypot(tau_c, tau_s), theta_tau=0.5 * math.atan2(tau_s, tau_c))
        return p
