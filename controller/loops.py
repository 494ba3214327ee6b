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
an estimate is held), or in improved mode the joint estimator in ``improved_window``, with the quadrature
command moved by its excitation (:mod:`.observer`); the theta-hold released after ``theta_hold_until_s``;
compensation on from ``compensation_from_s``.  Every switching point is decided once, in whole cycles
(:class:`ControllerParams`): the first cycle at or after its time; a float time compared cycle by cycle can
meet a threshold on two successive cycles.

Pure: :func:`step` takes the parameters, the state, one pickoff sample and the command that was applied
over the last cycle (as it went on the wire), and returns the new state, the command and the readout.

Timing (docs/firmware.md, section 3): the pickoff of cycle k is the demodulated mean over cycle k - 1, so
two successive samples span the second half of cycle k - 2 and the first half of cycle k - 1: the
estimators see the commands of both (:mod:`.observer`), and the improved compensation evaluates the model
a whole cycle ahead of the sample, in the middle of the cycle its command acts over.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from hrg_wire import conventions
from hrg_wire.scenario import schedule_cycle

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
    allow_no_excitation: bool = False  # paper: run the omega observer while Q <= 0 too (violates eq. 14)
    tau_window: tuple[float, float] = (50.0, 120.0)
    improved_window: tuple[float, float] = (10.0, 120.0)
    forgetting_s: float = 20.0
    excitation_Q: float = 0.01         # improved estimator: amplitude of the quadrature command's sine
    excitation_period_s: float = 20.0  # ... and its period [s]
    compensation: str = "off"
    compensation_from_s: float = 0.0
    # (omega_c, omega_s, tau_c, tau_s, d, n): [rad/s], [1/s], mean damping offset [1/s], NCO offset [rad/s]
    initial_estimates: tuple[float, ...] = (0.0,) * 6

    def __post_init__(self):
        # the schedule's switching points in whole cycles (sample counts), decided once
        start = self.cycle_at(0.0)
        at = self.cycle_at
        object.__setattr__(self, "startup_cycles", start)
        object.__setattr__(self, "compensation_cycle", max(at(self.compensation_from_s), 0))
        object.__setattr__(self, "hold_until_cycle", at(self.theta_hold_until_s))
        # an estimator window [a, b): the cycles [j, j + 1] with a <= j dt - startup_s < b
        for name in ("omega_window", "tau_window", "improved_window"):
            a, b = getattr(self, name)
            object.__setattr__(self, name.replace("window", "cycles"), (at(a), at(b)))
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        if self.compensation not in COMPENSATIONS:
            raise ValueError(f"compensation must be one of {COMPENSATIONS}, got {self.compensation!r}")

    def cycle_at(self, t_s: float) -> float:
        """The first cycle (sample count) at or after ``t_s`` seconds after the start-up stage (+-inf kept)."""
        return schedule_cycle(self.startup_s, t_s, 1.0 / self.dt)


class ControllerState(NamedTuple):
    i_E: float = 0.0       # integrals of the PI loops
    i_Q: float = 0.0
    i_Li: float = 0.0
    i_theta: float = 0.0
    theta: float = 0.0     # tracked pattern angle [rad]
    cycles: int = 0        # samples processed
    p_hat: tuple[float, ...] | None = None  # (omega_c, omega_s, tau_c, tau_s, d, n) estimate (:mod:`.model`)
    joint: LeastSquares | None = None                        # improved estimator's normal equations
    prev: Sample | None = None                               # last sample (estimators, improved compensation)
    last_out: "Output | None" = None                         # last command (unquantised)
    fl_withheld: int = 0   # cycles where the compensation could not be computed
    before: "Output | None" = None  # the command applied over the cycle before the last one (estimators)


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
    inv_tau: float        # estimated mean damping 1/tau [1/s] (the model's, plus d)
    nco_offset_hz: float  # estimated NCO offset from the resonator, n / 2 pi [Hz]
    f_qs_fl: float  # drift compensation force (0 when off or withheld)


def _within(j: int, window: tuple[float, float]) -> bool:
    return window[0] <= j < window[1]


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
    k = s.cycles                             # this sample's cycle; the estimators look at cycle [k - 1, k]
    p_hat = s.p_hat if s.p_hat is not None else tuple(p.initial_estimates)
    joint = s.joint
    # the sample in the estimators' form: kept only for the estimators and the improved compensation
    cur = Sample((complex(cx, sx), complex(cy, sy)), E, Q, theta) \
        if p.estimator != "off" or p.compensation == "improved" else None

    # -- estimation over the last cycle [k - 1, k] ----------------------------------------------------
    last = applied if applied is not None else s.last_out
    if p.estimator != "off":
        # the cycle from sample k - 1 to sample k: half under the command before the last, half under the last
        before = s.before
        if s.prev is not None and last is not None and before is not None and k > p.startup_cycles:
            w_a = (complex(before.fxc, before.fxs), complex(before.fyc, before.fys))
            w_b = (complex(last.fxc, last.fxs), complex(last.fyc, last.fys))
            nu_a, nu_b = TWO_PI * before.nco_hz, TWO_PI * last.nco_hz
            if p.estimator == "paper":
                w = (0.5 * (w_a[0] + w_b[0]), 0.5 * (w_a[1] + w_b[1]))
                # eq. 14: the omega observer's error dynamics e' = -Q diag(K3, K4) e (eq. 13) converge only
                # while Q > 0: it holds its estimate otherwise (a cold start's transient has Q < 0 for seconds:
                # run on, the error grew as exp(K3 |Q| t) to NaN 3 s after the window opened), unless asked
                # to run without excitation (Fig. 6)
                omega_on = _within(k - 1, p.omega_cycles) and (p.allow_no_excitation or s.prev.Q + cur.Q > 0.0)
                p_hat = observer.paper_step(p.model, p.observer_gains, p_hat, s.prev, cur, w, 0.5 * (nu_a + nu_b),
                                            dt, omega_on, _within(k - 1, p.tau_cycles))
            elif p.estimator == "improved" and _within(k - 1, p.improved_cycles):
                joint = observer.joint_step(p.model, joint or LeastSquares.empty(), np.array(s.prev.z),
                                            np.array(cur.z), np.array(w_a), np.array(w_b), nu_a, nu_b, dt,
                                            math.exp(-dt / p.forgetting_s))
                if joint.samples % JOINT_SOLVE_EVERY == 0 or k == p.improved_cycles[1]:
                    est, _ = observer.joint_solve(p.model, joint)
                    if np.all(np.isfinite(est)):
                        p_hat = tuple(float(x) for x in est)

    # -- loops: the PI law of eq. 15, inlined ------------------------------------------------------------
    amp, quad = p.amplitude, p.quadrature
    K_E, tau_E, K_Q, tau_Q = amp.K, amp.tau, quad.K, quad.tau
    i_E, i_Q, i_theta = s.i_E, s.i_Q, s.i_theta
    Q_cmd = p.Q_cmd
    if p.estimator == "improved" and _within(k, p.improved_cycles):
        # the estimator's excitation (:mod:`.observer`): a slow sine on the quadrature command
        Q_cmd += p.excitation_Q * math.sin(TWO_PI * (k - p.improved_cycles[0]) * dt / p.excitation_period_s)
    e_E, e_Q, e_th = E - p.E_cmd, Q - Q_cmd, theta - p.theta_cmd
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
    if p.theta_hold and k < p.hold_until_cycle:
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
            # evaluate in the middle of this cycle, where its command acts on average: the sample (the mean
            # over the last cycle, half a cycle old) extrapolated one cycle; the forcer's gain with the NCO
            # command of this cycle (:mod:`.model`)
            nu_cmd = TWO_PI * nco_hz
            z = cur.z
            if s.prev is not None:
                z = (2.0 * z[0] - s.prev.z[0], 2.0 * z[1] - s.prev.z[1])
            if s.cycles == p.compensation_cycle:
                # switching on: the PI integrators carry what the linearisation now provides; hand it over
                # bumplessly (the same total command this cycle)
                ff = compensation.linearising_forces(p.model, z, E, Q, theta, p_hat, nu_cmd, 0.0, 0.0)
                if ff is not None:
                    i_E -= 2.0 * tau_E * ff[0] / K_E
                    i_Q += 2.0 * tau_Q * ff[1] / K_Q
                    f_as -= ff[0]
                    f_qc -= ff[1]
            lin = compensation.linearising_forces(p.model, z, E, Q, theta, p_hat, nu_cmd, f_as, f_qc)
            if lin is None:
                withheld += 1
            else:
                f_as, f_qc, f_fl = lin
                f_qs += f_fl

    fxc, fxs, fyc, fys = conventions.forces_xy(theta, f_as, f_qc, f_qs)
    out = _new(Output, (fxc, fxs, fyc, fys, nco_hz))
    state = _new(ControllerState, (i_E, i_Q, i_Li, i_theta, theta, s.cycles + 1, p_hat, joint, cur, out, withheld,
                                   last))
    wc, ws, tc, ts, d, n = p_hat
    readout = _new(Readout, (E, Q, Li, theta, dphi, -theta / p.angular_gain, wc, ws, tc, ts, p.model.inv_tau + d,
                             n / TWO_PI, f_fl))
    return state, out, readout
