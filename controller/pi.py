"""The PI law of eq. 15 (Pi & Bang 2013, after Lynch 1995), discrete: its gains.

    u = K [ e + 1/(2 tau_I) * integral(e dt) ]

The integral is a forward sum, I_k = I_{k-1} + e_k dt, so the command of cycle k uses the error of cycle k.
The law itself is applied, inlined, in :func:`.loops.step` (amplitude, quadrature, pattern-angle hold, PLL).
"""

from __future__ import annotations

from typing import NamedTuple


class PIGains(NamedTuple):
    K: float      # proportional gain
    tau: float    # tau_I of eq. 15 [s]: the integral term is integral / (2 tau)
