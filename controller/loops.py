"""The reference controller's control cycle: the paper's full controller (eq. 15 PI loops, observers of
eq. 6-14, drift compensation of eq. 16-19) with the staged procedure of section 5.1, and an improved
estimation and compensation mode.

    f_as   =  K_E [ (E - E_cmd) + 1/(2 tau_E) int(E - E_cmd) ]          amplitude
    f_qc   = -K_Q [ (Q - Q_cmd) + 1/(2 tau_Q) int(Q - Q_cmd) ]          quadrature
    f_qs   =  K_Q [ (th - th_cmd) + 1/(2 tau_Q) int(th - th_cmd) ]      pattern-angle hold (Lynch's PI with
                                                                        the quadrature loop's gains, sec. 5.1)
             + f_qs^FL                                                   drift compensation (eq. 19)
    phi'   = -K_Li [ Li + 1/(2 tau_Li) int(Li) ]                         PLL (:mod:`.pll`)

each the PI law of :mod:`.pi`, inlined in :func:`step` (integral a forward sum: cycle k's command uses
cycle k's error).

The signs give negative feedback with the averaged dynamics (E' ~ -(a/w) f_as cos dphi,
Q' ~ (a/w) f_qc cos dphi, th' ~ -a f_qs cos dphi / (2 w sqrt(E^2-Q^2)), dphi' ~ nu; :mod:`.model`).  The
pattern-frame forces are rotated into x/y by the *tracked* pattern angle (shared/docs/equations.md, note 8).

Schedule (times after the start-up stage of ``startup_s``, during which only the PI loops and the
theta-hold run): the paper's observers on in their windows (omega 10-50 s, tau 50-120 s; outside a window
an estimate is held), or in improved mode the joint estimator in ``improved_window``; the theta-hold
released after ``theta_hold_until_s``; compensation on from ``compensation_from_s``.

Pure: :func:`step` takes the parameters, the state, one pickoff sample and the command that was applied
over the last cycle (as it went on the wire), and returns the new state, the command and the readout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from hrg_wire import conventions

from . import compensation, observer
from .model import ModelParams
from .observer import LeastSquares, ObserverGains, Sample
from .pi import PIGains
from .pll import LI_CMD

# Table 1 of Pi & Bang (2013).
TABLE1_AMPLITUDE = PIGains(K=2e5, tau=1.7)
TABLE1_QUADRATURE = PIGains(K=2e5, tau=1.7)
TABLE1_PLL = PIGains(K=5e3, tau=1.7)
TABLE1_OMEGA = 2 * math.pi * 7412.0
TABLE1_MODEL = ModelParams(omega=TABLE1_OMEGA, inv_tau=TABLE1_OMEGA / (2 * 1e5))

INF = math.inf
TWO_PI = 2.0 * math.pi
ESTIMATORS = ("off", "paper", "improved")
COMPENSATIONS = ("off", "paper", "improved")
JOINT_SOLVE_EVERY = 50  # cycles between solves of the joint estimator's normal equations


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
    model: ModelParams = TABLE1_MODEL
    startup_s: float = 0.0
    startup_gain: float = 1.0      # amplitude, quadrature and theta-hold gains x this during start-up
    theta_hold_until_s: float = INF
    estimator: str = "off"
    observer_gains: ObserverGains = ObserverGains()
    omega_window: tuple[float, float] = (10.0, 50.0)
    tau_window: tuple[float, float] = (50.0, 120.0)
    improved_window: tuple[float, float] = (10.0, 120.0)
    forgetting_s: float = 20.0
    compensation: str = "off"
    compensation_from_s: float = 0.0
    initial_estimates: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        # the schedule's switching points in whole cycles, decided once: a float time compared cycle by
        # cycle (k dt - startup_s) can meet a threshold on two successive cycles
        start = round(self.startup_s / self.dt)
        object.__setattr__(self, "startup_cycles", start)
        object.__setattr__(self, "compensation_cycle",
                           max(start + math.ceil(self.compensation_from_s / self.dt - 1e-9), 0))
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        if self.compensation not in COMPENSATIONS:
            raise ValueError(f"compensation must be one of {COMPENSATIONS}, got {self.compensation!r}")


class ControllerState(NamedTuple):
    i_E: float = 0.0       # integrals of the PI loops
    i_Q: float = 0.0
    i_Li: float = 0.0
    i_theta: float = 0.0
    theta: float = 0.0     # tracked pattern angle [rad]
    cycles: int = 0        # samples processed
    p_hat: tuple[float, float, float, float] | None = None   # (omega_c, omega_s, tau_c, tau_s) estimate
    joint: LeastSquares | None = None                        # improved estimator's normal equations
    prev: Sample | None = None                               # last sample (estimators, improved compensation)
    last_out: "Output | None" = None                         # last command (unquantised)
    fl_withheld: int = 0   # cycles where the compensation could not be computed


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
    omega_c: float  # estimates [rad/s], [1/s]
    omega_s: float
    tau_c: float
    tau_s: float
    f_qs_fl: float  # drift compensation force (0 when off or withheld)


def _within(t: float, window: tuple[float, float]) -> bool:
    return window[0] <= t < window[1]


# The hot path builds its NamedTuples with tuple.__new__ (what their generated __new__ does, without the
# Python-level call): ~0.1-0.3 us less per tuple, three tuples a cycle.
_new = tuple.__new__


def step(p: ControllerParams, s: ControllerState, cx: float, sx: float, cy: float, sy: float,
         applied: Output | None = None) -> tuple[ControllerState, Output, Readout]:
    """One control cycle on one pickoff sample; ``applied`` is the command of the last cycle as the
    electronics received it (default: as computed)."""
    v = conventions.slow_variables(cx, sx, cy, sy)
    E, Q, Li = v.E, v.Q, v.Li
    raw = conventions.pattern_angle(v)
    theta = raw if s.cycles == 0 else conventions.track_angle(raw, s.theta)
    dphi = conventions.phase_error(v)
    dt = p.dt
    t = s.cycles * dt - p.startup_s          # time of this sample after the start-up stage
    p_hat = s.p_hat if s.p_hat is not None else tuple(p.initial_estimates)
    joint = s.joint
    # the sample in the estimators' form: kept only for the estimators and the improved compensation
    cur = Sample((complex(cx, sx), complex(cy, sy)), E, Q, theta) \
        if p.estimator != "off" or p.compensation == "improved" else None

    # -- estimation over the last cycle [t - dt, t] ------------------------------------------------------
    if p.estimator != "off":
        last = applied if applied is not None else s.last_out
        if s.prev is not None and last is not None and t > 0.0:
            t_mid = t - 0.5 * dt
            w = (complex(last.fxc, last.fxs), complex(last.fyc, last.fys))
            nu = TWO_PI * last.nco_hz
            if p.estimator == "paper":
                p_hat = observer.paper_step(p.model, p.observer_gains, p_hat, s.prev, cur, w, nu, dt,
                                            _within(t_mid, p.omega_window), _within(t_mid, p.tau_window))
            elif p.estimator == "improved" and _within(t_mid, p.improved_window):
                joint = observer.joint_step(p.model, joint or LeastSquares.empty(), s.prev, cur, w, nu, dt,
                                            math.exp(-dt / p.forgetting_s))
                if joint.samples % JOINT_SOLVE_EVERY == 0 or not _within(t_mid + dt, p.improved_window):
                    est, _ = observer.joint_solve(joint)
                    if all(math.isfinite(x) for x in est):
                        p_hat = tuple(float(x) for x in est)

    # -- loops: the PI law of eq. 15, inlined ------------------------------------------------------------
    amp, quad = p.amplitude, p.quadrature
    K_E, tau_E, K_Q, tau_Q = amp.K, amp.tau, quad.K, quad.tau
    i_E, i_Q, i_theta = s.i_E, s.i_Q, s.i_theta
    e_E, e_Q, e_th = E - p.E_cmd, Q - p.Q_cmd, theta - p.theta_cmd
    if p.startup_gain != 1.0:
        r = p.startup_gain
        if s.cycles < p.startup_cycles:
            K_E, K_Q = K_E * r, K_Q * r
        elif s.cycles == p.startup_cycles and s.cycles > 0:
            # end of the start-up stage: bumpless transfer to the nominal gains (same command this cycle)
            i_E = r * i_E + 2.0 * tau_E * e_E * (r - 1.0)
            i_Q = r * i_Q + 2.0 * tau_Q * e_Q * (r - 1.0)
            i_theta = r * i_theta + 2.0 * tau_Q * e_th * (r - 1.0)
    i_E = i_E + e_E * dt
    f_as = K_E * (e_E + i_E / (2.0 * tau_E))
    i_Q = i_Q + e_Q * dt
    f_qc = -(K_Q * (e_Q + i_Q / (2.0 * tau_Q)))
    if p.theta_hold and t < p.theta_hold_until_s:
        i_theta = i_theta + e_th * dt
        f_qs = K_Q * (e_th + i_theta / (2.0 * tau_Q))
    else:
        f_qs = 0.0
    pll = p.pll
    e_Li = Li - LI_CMD
    i_Li = s.i_Li + e_Li * dt
    nco_hz = -(pll.K * (e_Li + i_Li / (2.0 * pll.tau))) / TWO_PI

    f_fl, withheld = 0.0, s.fl_withheld
    if p.compensation != "off" and s.cycles >= p.compensation_cycle:
        if p.compensation == "paper":
            fl = compensation.fl_paper(p.model, E, Q, theta, dphi, p_hat)
            if fl is None:
                withheld += 1
            else:
                f_fl = fl
                f_qs += fl
        else:
            # evaluate at mid-cycle, where the command acts on average: z extrapolated half a cycle
            z = cur.z
            if s.prev is not None:
                z = (1.5 * z[0] - 0.5 * s.prev.z[0], 1.5 * z[1] - 0.5 * s.prev.z[1])
            if s.cycles == p.compensation_cycle:
                # switching on: the PI integrators carry what the linearisation now provides; hand it over
                # bumplessly (the same total command this cycle)
                ff = compensation.linearising_forces(p.model, z, E, Q, theta, p_hat, 0.0, 0.0)
                if ff is not None:
                    i_E -= 2.0 * tau_E * ff[0] / K_E
                    i_Q += 2.0 * tau_Q * ff[1] / K_Q
                    f_as -= ff[0]
                    f_qc -= ff[1]
            lin = compensation.linearising_forces(p.model, z, E, Q, theta, p_hat, f_as, f_qc)
            if lin is None:
                withheld += 1
            else:
                f_as, f_qc, f_fl = lin
                f_qs += f_fl

    fxc, fxs, fyc, fys = conventions.forces_xy(theta, f_as, f_qc, f_qs)
    out = _new(Output, (fxc, fxs, fyc, fys, nco_hz))
    state = _new(ControllerState, (i_E, i_Q, i_Li, i_theta, theta, s.cycles + 1, p_hat, joint, cur, out, withheld))
    wc, ws, tc, ts = p_hat
    readout = _new(Readout, (E, Q, Li, theta, dphi, -theta / p.angular_gain, wc, ws, tc, ts, f_fl))
    return state, out, readout
