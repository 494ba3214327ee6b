"""The reference controller's control cycle: eq. 15 PI loops plus the theta-hold loop of section 5.1.

    f_as   =  K_E [ (E - E_cmd) + 1/(2 tau_E) int(E - E_cmd) ]          amplitude
    f_qc   = -K_Q [ (Q - Q_cmd) + 1/(2 tau_Q) int(Q - Q_cmd) ]          quadrature
    f_qs   =  K_Q [ (th - th_cmd) + 1/(2 tau_Q) int(th - th_cmd) ]      pattern-angle hold (Lynch's PI,
                                                                        the quadrature loop's gains)
    phi'   = -K_Li [ Li + 1/(2 tau_Li) int(Li) ]                         PLL (:mod:`.pll`)

The signs give negative feedback with the averaged dynamics (E' ~ -(a/w) f_as cos dphi,
Q' ~ (a/w) f_qc cos dphi, th' ~ -a f_qs cos dphi / (2 w sqrt(E^2-Q^2)), dphi' ~ nu; see
``hrg_emulator``'s docs only for the derivation -- this package reads nothing of it).  The pattern-frame
forces are rotated into x/y by the *tracked* (continuous) pattern angle (shared/docs/equations.md, note 8).

Pure: :func:`step` takes the parameters, the state and one pickoff sample, and returns the new state,
the forcer command and the readout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from hrg_wire import conventions

from .pi import PIGains, pi_step
from .pll import pll_step

# Table 1 of Pi & Bang (2013).
TABLE1_AMPLITUDE = PIGains(K=2e5, tau=1.7)
TABLE1_QUADRATURE = PIGains(K=2e5, tau=1.7)
TABLE1_PLL = PIGains(K=5e3, tau=1.7)


@dataclass(frozen=True)
class ControllerParams:
    dt: float                      # control cycle [s]
    E_cmd: float = 0.1             # energy command
    Q_cmd: float = 0.01            # quadrature command
    theta_cmd: float = 0.0         # pattern-angle hold command [rad]
    theta_hold: bool = True        # section 5.1's pattern-angle PI loop on f_qs
    angular_gain: float = 0.3      # k, for the angle readout -theta/k
    amplitude: PIGains = TABLE1_AMPLITUDE
    quadrature: PIGains = TABLE1_QUADRATURE
    pll: PIGains = TABLE1_PLL


class ControllerState(NamedTuple):
    i_E: float = 0.0       # integrals of the PI loops
    i_Q: float = 0.0
    i_Li: float = 0.0
    i_theta: float = 0.0
    theta: float = 0.0     # tracked pattern angle [rad]
    cycles: int = 0        # samples processed


class Output(NamedTuple):
    """Forcer amplitudes [1/s^2 units] and NCO offset [Hz]: the HRG_FORCER frame."""

    fxc: float
    fxs: float
    fyc: float
    fys: float
    nco_hz: float


class Readout(NamedTuple):
    E: float
    Q: float
    Li: float
    theta: float   # rad, continuous
    dphi: float    # rad
    angle: float   # input-angle readout -theta/k [rad]


def step(p: ControllerParams, s: ControllerState, cx: float, sx: float, cy: float, sy: float
         ) -> tuple[ControllerState, Output, Readout]:
    """One control cycle on one pickoff sample."""
    v = conventions.slow_variables(cx, sx, cy, sy)
    raw = conventions.pattern_angle(v)
    theta = raw if s.cycles == 0 else conventions.track_angle(raw, s.theta)
    dphi = conventions.phase_error(v)

    f_as, i_E = pi_step(p.amplitude, s.i_E, v.E - p.E_cmd, p.dt)
    u_q, i_Q = pi_step(p.quadrature, s.i_Q, v.Q - p.Q_cmd, p.dt)
    f_qc = -u_q
    if p.theta_hold:
        f_qs, i_theta = pi_step(p.quadrature, s.i_theta, theta - p.theta_cmd, p.dt)
    else:
        f_qs, i_theta = 0.0, s.i_theta
    nco_hz, i_Li = pll_step(p.pll, s.i_Li, v.Li, p.dt)

    out = Output(*conventions.forces_xy(theta, f_as, f_qc, f_qs), nco_hz)
    state = ControllerState(i_E, i_Q, i_Li, i_theta, theta, s.cycles + 1)
    readout = Readout(v.E, v.Q, v.Li, theta, dphi, -theta / p.angular_gain if p.angular_gain else math.nan)
    return state, out, readout
