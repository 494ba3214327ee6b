"""Latency budget: how much command delay each loop of the reference controller tolerates, in theory and
as measured.

Each loop of eq. 15, linearised at the operating point, is a first-order plant under its PI law whose command
is applied D cycles after the sample it answers, the sample being the demodulated mean over the cycle
before it; its characteristic polynomial is (L1) of docs/equations.md, section 5.2, which derives it, gives
the loops' plant rates and gains (:func:`loops`) and the stability bounds.  :func:`fast_pole` is the largest
root of (L1) apart from the PI's slow integral mode: the per-cycle decay of a disturbance, >= 1 once the loop
has lost stability; :func:`critical_delay` is where it reaches 1 by the discrete Nyquist criterion, for the
slow loops whose limit is thousands of cycles; :func:`first_unstable` the added delay d at which it does.
Measured: :func:`measured_pole` fits the decay (or growth) of the plant's dphi after a step of it
(``hrg-run latency --budget``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

SETTLE_FRACTION = 0.02   # settling: a disturbance down to 2 % of itself
LINEAR_RAD = 0.2         # dphi beyond this is out of the linear range of sin 2 dphi (the fit stops there)
FLOOR_FRACTION = 1e-3    # ... and below this fraction of the step it is the slow integral mode's tail
TREND_CYCLES = 50        # dphi's own slow drift before the step, fitted over this many cycles, is taken out


@dataclass(frozen=True)
class Loop:
    """One loop of (L1) (docs/equations.md, section 5.2): its gain, its plant's decay, its PI integral.

    ``a`` the loop gain per cycle g K h, ``phi`` the plant's own decay per cycle, ``ch`` the PI integral per
    cycle c h = h / (2 tau_I).
    """

    name: str
    a: float      # loop gain per cycle g K h
    phi: float    # plant's own decay per cycle
    ch: float     # PI integral per cycle, c h = h / (2 tau_I)


def loops(cfg: dict[str, Any], E: float | None = None, Q: float | None = None) -> list[Loop]:
    """The four loops of the reference controller at an operating point (docs/equations.md, section 5.2).

    :param cfg: both sides' resolved keys (``run.cycle_hz``, ``plant.*``, ``controller.*``)
    :param E: energy (default: the command E_cmd)
    :param Q: quadrature (default: the command Q_cmd)
    :returns: the PLL, amplitude, quadrature and, when ``controller.theta_hold`` is on, theta-hold loops
    """
    h = 1.0 / cfg["run.cycle_hz"]
    E = cfg["controller.E_cmd"] if E is None else E
    Q = cfg["controller.Q_cmd"] if Q is None else Q
    omega = 2.0 * math.pi * cfg["plant.omega_hz"]
    inv_tau = omega / (2.0 * cfg["plant.q_factor"])
    root = math.sqrt(E * E - Q * Q)
    amp = math.sqrt(0.5 * (E + root))   # antinode amplitude a: E = a^2 + q^2, Q = 2 a q
    g = cfg["controller.gains.K_E"], cfg["controller.gains.tau_E"], cfg["controller.gains.K_Q"]
    tau_Q, K_Li, tau_Li = cfg["controller.gains.tau_Q"], cfg["controller.gains.K_Li"], cfg["controller.gains.tau_Li"]
    decay = math.exp(-2.0 * inv_tau * h)
    out = [Loop("pll", 2.0 * root * K_Li * h, 1.0, h / (2.0 * tau_Li)),
           Loop("amplitude", amp / omega * g[0] * h, decay, h / (2.0 * g[1])),
           Loop("quadrature", amp / omega * g[2] * h, decay, h / (2.0 * tau_Q))]
    if cfg.get("controller.theta_hold", True):
        out.append(Loop("theta_hold", amp / (2.0 * omega * root) * g[2] * h, 1.0, h / (2.0 * tau_Q)))
    return out


def poles(loop: Loop, D: int) -> np.ndarray:
    """The roots of (L1) for a delay of D cycles.

    :param loop: the loop
    :param D: the cycles between a sample and its command's application
    :returns: the roots, complex
    """
    lead = np.polymul([2.0, 0.0], np.polymul([1.0, -1.0], [1.0, -loop.phi]))   # 2 z (z - 1)(z - phi)
    poly = np.concatenate([lead, np.zeros(D)])                                   # ... z^D
    poly[-3:] += loop.a * np.polymul([1.0 + loop.ch, -1.0], [1.0, 1.0])          # + a ((1 + c h) z - 1)(z + 1)
    return np.roots(poly)


def fast_pole(loop: Loop, D: int) -> float:
    """|z| of the loop's own mode: the largest root of (L1) once the PI's integral mode is set aside.

    :param loop: the loop
    :param D: the cycles between a sample and its command's application
    :returns: the per-cycle decay of a disturbance, >= 1 once the loop has lost stability
    """
    r = poles(loop, D)
    slow = int(np.argmin(np.abs(r - math.exp(-loop.ch))))
    rest = np.delete(r, slow)
    return float(np.max(np.abs(rest))) if rest.size else 0.0


def settling_cycles(rho: float) -> float:
    """Cycles for a disturbance to fall to :data:`SETTLE_FRACTION` of itself.

    :param rho: its per-cycle decay
    :returns: the cycles; inf where it never does (rho outside (0, 1))
    """
    return math.log(SETTLE_FRACTION) / math.log(rho) if 0.0 < rho < 1.0 else math.inf


def critical_delay(loop: Loop) -> float:
    """The delay at which the loop loses stability, by the discrete Nyquist criterion.

    The phase margin of the delay-free loop L(z) = a (z - 1 + c h z)(z + 1) / (2 z (z - 1)(z - phi)) at its
    crossover over the crossover frequency.

    :param loop: the loop
    :returns: the delay [cycles], >= 0; 0 where |L| never falls below 1
    """
    w = np.geomspace(1e-7, math.pi, 200001)                               # rad per cycle
    z = np.exp(1j * w)
    L = loop.a * (z - 1.0 + loop.ch * z) * (z + 1.0) / (2.0 * z * (z - 1.0) * (z - loop.phi))
    i = int(np.argmax(np.abs(L) < 1.0))
    if np.abs(L[i]) >= 1.0:
        return math.inf if np.all(np.abs(L) < 1.0) else 0.0
    margin = math.remainder(math.pi + float(np.angle(L[i])), 2.0 * math.pi)  # in [-pi, pi]
    return max(margin, 0.0) / w[i]


def first_unstable(loop: Loop, extra: int = 0, limit: int = 64) -> int:
    """The smallest added delay d at which :func:`fast_pole` reaches 1.

    For loops whose limit is beyond ``limit`` cycles, the discrete Nyquist estimate (:func:`critical_delay`)
    rounded up.

    :param loop: the loop
    :param extra: the cycles the schedule adds, D = d + extra (0 lock-step, 1 real time)
    :param limit: the largest d rooted
    :returns: d [cycles], >= 0
    """
    for d in range(limit + 1):
        if fast_pole(loop, d + extra) >= 1.0:
            return d
    return max(math.ceil(critical_delay(loop)) - extra, 0)


def measured_pole(dphi: np.ndarray, k0: int, D: int) -> float | None:
    """The per-cycle decay (> 1: growth) of dphi after a step of it.

    The largest root of the recursion x_{k+1} = sum_i alpha_i x_{k-i}, i = 0..D+1 ((L1) without its slow
    integral mode), fitted by least squares to x, dphi's departure from its trend over the :data:`TREND_CYCLES`
    before the step (a line), from D + 2 cycles after the step on (before that the command still answers
    samples the step is not in, or half in: the mean over the cycle it came in) while x is within
    :data:`LINEAR_RAD` and above :data:`FLOOR_FRACTION` of the step.

    :param dphi: the plant's dphi [rad], one sample per cycle
    :param k0: the cycle of the step
    :param D: the cycles between a sample and its command's application
    :returns: the decay; None where dphi was not at rest before the step (the loop was lost already) or fewer
        than 2 (D + 2) samples qualify
    """
    n0 = min(TREND_CYCLES, k0)
    if n0 < 2 or k0 >= len(dphi):
        return None
    before = np.asarray(dphi[k0 - n0:k0], float)
    trend = np.polyfit(np.arange(-n0, 0, dtype=float), before, 1)
    rest = before - np.polyval(trend, np.arange(-n0, 0, dtype=float))
    x = np.asarray(dphi[k0:], float) - np.polyval(trend, np.arange(len(dphi) - k0, dtype=float))
    step = abs(x[0])
    if np.ptp(rest) > FLOOR_FRACTION * step:
        return None   # not at rest before the step: the loop was lost already
    big = np.flatnonzero(np.abs(x) > LINEAR_RAD)
    x = x[:big[0]] if big.size else x
    above = np.flatnonzero(np.abs(x) > FLOOR_FRACTION * step)
    x = x[:above[-1] + 1] if above.size else x[:1]
    m = D + 1                                        # the recursion's depth beyond x_k
    first = 2 * m + 1                                # the first row whose terms all follow the free response
    rows = len(x) - 1 - first
    if rows < 2 * (m + 1):
        return None
    A = np.column_stack([x[first - i:first - i + rows] for i in range(m + 1)])
    alpha = np.linalg.lstsq(A, x[first + 1:first + 1 + rows], rcond=None)[0]
    return float(np.max(np.abs(np.roots(np.concatenate([[1.0], -alpha])))))
