"""Phase-locked loop of eq. 15: the NCO frequency command from Im(L) = Li.

    phi_dot = -K_Li [ Li - Li_cmd + 1/(2 tau_Li) integral(Li - Li_cmd) dt ],   Li_cmd = 0

Li = sqrt(E^2 - Q^2) sin(2 dphi) and dphi' = nu + ... (plant (A1)), so the minus sign is negative
feedback.  phi_dot is in rad/s; the wire carries Hz (HRG_FORCER.NcoFreqOffset), hence the 2 pi.  The law
(the PI law of :mod:`.pi`) is applied, inlined, in :func:`.loops.step`.
"""

from __future__ import annotations

LI_CMD = 0.0  # eq. 15 (docs/equations.md, note 5)
