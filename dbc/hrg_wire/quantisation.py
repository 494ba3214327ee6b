"""The wire's quantisation: a value as a DBC signal carries it (:func:`on_wire`), and the worst-case
pattern-angle drift that it can add (:func:`drift_bound_deg_h`, analysis in dbc/README.md).

:func:`on_wire` is the one quantisation the in-process path (:mod:`hrg_rig.inprocess`) and the campaign
kernel (:mod:`hrg_rig.kernel`, compiled by numba: plain float math) apply, with the parameters the codec
reads from the DBC (:meth:`hrg_wire.contract.Codec.resolution`); the codec's encoder and decoder do the same
arithmetic inlined (``_Layout``, cantools' own), and tests/test_quantisation.py checks the two agree across
and beyond every forcer and pickoff signal's range.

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

from .contract import Contract, Resolution
from .conventions import FORCER_SIGNALS, PICKOFF_SIGNALS


def on_wire(x: float, r: Resolution) -> float:
    """``x`` as the codec encodes and decodes it: clamped to the signal's range, then rounded to the nearest
    raw value (half to even, Python's and numba's ``round``) and scaled back.

    :param x: a finite physical value (the codec refuses to send any other)
    :param r: the signal's resolution
    :returns: the value the receiver decodes
    """
    if x < r.lo:
        x = r.lo
    elif x > r.hi:
        x = r.hi
    return round((x - r.offset) / r.scale) * r.scale + r.offset

DEG_PER_H_PER_RAD_S = math.degrees(1.0) * 3600.0


def drift_bound_deg_h(contract: Contract, E: float, Q: float, omega: float, split: float) -> dict[str, float]:
    """Worst-case pattern-angle drift the wire's quantisation adds, per path (dbc/README.md, "Quantisation"),
    at an operating point (``hrg-run dbc-report``: Table 1's, :mod:`hrg_node.table1`).

    :param contract: the DBC contract, whose pickoff and forcer scales are the LSBs
    :param E: the operating point's energy
    :param Q: its quadrature
    :param omega: the resonance frequency [rad/s]
    :param split: the frequency split [rad/s]
    :returns: the LSBs (``pickoff_lsb``, ``forcer_lsb``) and the drift of each path and in all
        (``pickoff_deg_h``, ``forcer_deg_h``, ``total_deg_h``) [deg/h]
    """
    root = math.sqrt(E * E - Q * Q)
    a = 0.5 * (math.sqrt(E + Q) + math.sqrt(E - Q))
    pick = max(contract.pickoff.message.get_signal_by_name(n).scale for n in PICKOFF_SIGNALS)
    force = max(contract.forcer.message.get_signal_by_name(n).scale for n in FORCER_SIGNALS[:4])
    dq = 2.0 * math.sqrt(E) * pick  # |dQ| <= 2 sum|C| (LSB/2) and sum|C| <= 2 sqrt(E) (Cauchy-Schwarz)
    pickoff = dq * split / (2.0 * root)
    forcer = a * (force / math.sqrt(2.0)) / (2.0 * omega * root)
    return {"pickoff_lsb": pick, "forcer_lsb": force, "pickoff_deg_h": pickoff * DEG_PER_H_PER_RAD_S,
            "forcer_deg_h": forcer * DEG_PER_H_PER_RAD_S,
            "total_deg_h": (pickoff + forcer) * DEG_PER_H_PER_RAD_S}
