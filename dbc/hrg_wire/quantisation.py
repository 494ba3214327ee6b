"""Worst-case pattern-angle drift that the wire's quantisation can add (analysis in dbc/README.md).

A constant error of half an LSB is the worst case a loop can be left with (a dithered error averages
out).  Two paths reach the pattern-angle rate theta' (averaged eq. 5, corrected; see hrg_emulator.plant):

- pickoff LSB -> quadrature readout error dQ -> the Q loop holds the true Q off by dQ ->
  theta' error = dQ * d_omega / (2 sqrt(E^2-Q^2)), with |dQ| <= LSB (|Cx|+|Sx|+|Cy|+|Sy|) <= 2 sqrt(E) LSB;
- forcer LSB -> node-axis force error df_qs = -sin(th) dFxs + cos(th) dFys, |df_qs| <= LSB/sqrt(2) ->
  theta' error = a df_qs / (2 omega sqrt(E^2-Q^2)).

The NCO command's LSB only moves the reference phase, which the PLL integrator takes out.
"""

from __future__ import annotations

import math

from .contract import Contract

DEG_PER_H_PER_RAD_S = math.degrees(1.0) * 3600.0


def drift_bound_deg_h(contract: Contract, E: float = 0.1, Q: float = 0.0, omega: float = 2 * math.pi * 7412,
                      split: float = 2 * math.pi * 1.0) -> dict[str, float]:
    """Worst-case pattern-angle drift the wire's quantisation adds, per path (dbc/README.md, "Quantisation").

    :param contract: the DBC contract, whose pickoff and forcer scales are the LSBs
    :param E: the operating point's energy (default Table 1 of Pi & Bang 2013)
    :param Q: its quadrature
    :param omega: the resonance frequency [rad/s]
    :param split: the frequency split [rad/s]
    :returns: the LSBs (``pickoff_lsb``, ``forcer_lsb``) and the drift of each path and in all
        (``pickoff_deg_h``, ``forcer_deg_h``, ``total_deg_h``) [deg/h]
    """
    root = math.sqrt(E * E - Q * Q)
    a = 0.5 * (math.sqrt(E + Q) + math.sqrt(E - Q))
    pick = max(contract.pickoff.message.get_signal_by_name(n).scale for n in ("Cx", "Sx", "Cy", "Sy"))
    force = max(contract.forcer.message.get_signal_by_name(n).scale for n in ("Fxc", "Fxs", "Fyc", "Fys"))
    dq = 2.0 * math.sqrt(E) * pick  # |dQ| <= 2 sum|C| (LSB/2) and sum|C| <= 2 sqrt(E) (Cauchy-Schwarz)
    pickoff = dq * split / (2.0 * root)
    forcer = a * (force / math.sqrt(2.0)) / (2.0 * omega * root)
    return {"pickoff_lsb": pick, "forcer_lsb": force, "pickoff_deg_h": pickoff * DEG_PER_H_PER_RAD_S,
            "forcer_deg_h": forcer * DEG_PER_H_PER_RAD_S,
            "total_deg_h": (pickoff + forcer) * DEG_PER_H_PER_RAD_S}
