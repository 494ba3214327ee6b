"""The PI law of eq. 15 (Pi & Bang 2013, after Lynch 1995), discrete, state in and out.

    u = K [ e + 1/(2 tau_I) * integral(e dt) ]

The integral is a forward sum, I_k = I_{k-1} + e_k dt, so the command of cycle k uses the error of cycle k.
"""

from __future__ import annotations

from typing import NamedTuple


class PIGains(NamedTuple):
    K: float      # proportional gain
    tau: float    # tau_I of eq. 15 [s]: the integral term is integral / (2 tau)


def pi_step(g: PIGains, integral: float, error: float, dt: float) -> tuple[float, float]:
    """(command, new integral) for ``error`` over a cycle of ``dt`` seconds."""
    integral = integral + error * dt
    return g.K * (error + integral / (2.0 * g.tau)), integral
