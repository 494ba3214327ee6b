"""The reference controller's control cycle: the paper's full controller (eq. 15 PI loops, observers of
eq. 6-14, drift compensation of eq. 16-19) with the staged procedure of section 5.1, and an improved
estimation and compensation mode.

    f_as   =  K_E [ (E - E_cmd) + 1/(2 tau_E) int(E - E_cmd) ]          amplitude
    f_qc   = -K_Q [ (Q - Q_cmd) + 1/(2 tau_Q) int(Q - Q_cmd) ]          quadrature
    f_qs   =  K_Q [ (th - th_cmd) + 1/(2 tau_Q) int(th - th_cmd) ]      pattern-angle hold (Lynch's PI with
                                                                        the quadrature loop's gains, sec. 5.1)
             + f_qs^FL                                                   drift compensation (eq. 19)
    phi'   = -K_Li [ Li + 1/(2 tau_Li) int(Li) ]                         PLL (Li_cmd = 0)

each the PI law of eq. 15, u = K [ e + 1/(2 tau_I) int(e dt) ] (:class:`PIGains`), inlined in :func:`step` (integral a forward sum: cycle k's command uses
cycle k's error).

The signs give negative feedback with the averaged dynamics (E' ~ -(a/w) f_as cos dphi,
Q' ~ (a/w) f_qc cos dphi, th' ~ -a f_qs cos dphi / (2 w sqrt(E^2-Q^2)), dphi' ~ nu; :mod:`.model`).  The
pattern-frame forces are rotated into x/y by the *tracked* pattern angle (docs/equations.md, note 8).

Schedule (times after the start-up stage of ``startup_s``, during which only the PI loops and the
theta-hold run): the paper's observers on in their windows (omega 10-50 s, tau 50-120 s; outside a window
an estimate is held), or in improved mode the joint estimator in ``improved_window``, with the quadrature
command moved by its excitation (:mod:`.observer`); the theta-hold released after ``theta_hold_until_s``;
compensation on from ``compensation_from_s``.  Every switching point is decided once, in whole cycles
(:class:`ControllerParams`): the first cycle at or after its time; a float time compared cycle by cycle can
meet a threshold on two successive cycles.

Pure: :func:`step` takes the parameters, the state, one pickoff sample, the command that was applied
over the last cycle (as it went on the wire) and the samples missed since the last one (a pickoff Counter
jump: the schedule counts them, the estimators skip that interval), and returns the new state, the command
and the readout.

Timing (docs/firmware.md, section 3): the pickoff of cycle k is the demodulated mean over cycle k - 1, so
two successive samples span the second half of cycle k - 2 and the first half of cycle k - 1: the
estimators see the commands of both (:mod:`.observer`), and the improved compensation evaluates the model
a whole cycle ahead of the sample, in the middle of the cycle its command acts over.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from hrg_node import table1
from hrg_node.schedule import ESTIMATORS, schedule_cycle
from hrg_wire import conventions
from hrg_wire.conventions import FORCER_OFF, ForcerCommand

from . import compensation, observer
from .model import ModelParams
from .observer import LeastSquares, ObserverGains, Sample


class PIGains(NamedTuple):
    """The gains of one PI loop of eq. 15, u = K [ e + 1/(2 tau_I) int(e dt) ]."""
    K: float      # proportional gain
    tau: float    # tau_I of eq. 15 [s]: the integral term is integral / (2 tau)


# The PLL's command: Im(L) = Li = sqrt(E^2 - Q^2) sin(2 dphi) driven to zero (eq. 15; docs/equations.md,
# note 5).  Its output phi' is in rad/s; the wire carries Hz (HRG_FORCER.NcoFreqOffset), hence a 2 pi.
LI_CMD = 0.0

# Table 1 of Pi & Bang (2013) (hrg_node.table1).
TABLE1_AMPLITUDE = PIGains(K=table1.K_E, tau=table1.TAU_E_S)
TABLE1_QUADRATURE = PIGains(K=table1.K_Q, tau=table1.TAU_Q_S)
TABLE1_PLL = PIGains(K=table1.K_LI, tau=table1.TAU_LI_S)
TABLE1_OMEGA = 2 * math.pi * table1.OMEGA_HZ
TABLE1_MODEL = ModelParams(omega=TABLE1_OMEGA, inv_tau=TABLE1_OMEGA / (2 * table1.Q_FACTOR))

INF = math.inf
TWO_PI = 2.0 * math.pi
COMPENSATIONS = ("off", "paper", "improved")
OFF, PAPER, IMPROVED = 0, 1, 2  # the modes' codes (their index in ESTIMATORS, COMPENSATIONS), which step compares
# (a string comparison took ~20 ns a cycle each, compiled: a fifth of the PI cycle)
JOINT_SOLVE_EVERY = 50  # cycles between solves of the joint estimator's normal equations


class _Fields(NamedTuple):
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
    # the schedule's switching points in whole cycles (sample counts), decided by ControllerParams
    startup_cycles: int = 0
    compensation_cycle: float = 0.0
    hold_until_cycle: float = INF
    omega_cycles: tuple[float, float] = (0.0, 0.0)
    tau_cycles: tuple[float, float] = (0.0, 0.0)
    improved_cycles: tuple[float, float] = (0.0, 0.0)
    estimator_mode: int = OFF      # ESTIMATORS.index(estimator), decided by ControllerParams
    compensation_mode: int = OFF   # COMPENSATIONS.index(compensation)
    # improved estimator: the theta-hold's command moved by this over the window's second half [rad] (0: not),
    # so that the estimator sees the pattern at two angles (docs/equations.md, section 6.4); its cycles [from, to)
    excitation_theta: float = 0.0
    excitation_theta_cycles: tuple[float, float] = (0.0, 0.0)
    # improved estimator: the NCO offset n fitted as a polynomial in time of this order over the memory (a mean
    # frequency moving with temperature: observer.RATE_COLUMN), its normal equations then 9 + order square
    # (initial_state)
    frequency_order: int = 0


class ControllerParams(_Fields):
    """The controller's parameters (keywords up to ``initial_estimates``) and the schedule's switching
    points in whole cycles and the modes' codes, decided once here.  A NamedTuple of numbers, strings and tuples of the same
    types for every scenario: :func:`step` runs unchanged as plain Python (the node) and compiled by numba
    (the campaign kernel, ``hrg_rig.kernel``)."""

    __slots__ = ()

    def __new__(cls, *args, **kwargs):
        p = _Fields.__new__(cls, *args, **kwargs)
        if p.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {p.estimator!r}")
        if p.compensation not in COMPENSATIONS:
            raise ValueError(f"compensation must be one of {COMPENSATIONS}, got {p.compensation!r}")
        at = p.cycle_at

        def cycles(window):  # an estimator window [a, b): the cycles [j, j + 1] with a <= j dt - startup_s < b
            return float(at(window[0])), float(at(window[1]))

        def floats(xs):
            return tuple(float(x) for x in xs)

        return p._replace(
            omega_window=floats(p.omega_window), tau_window=floats(p.tau_window),
            improved_window=floats(p.improved_window), initial_estimates=floats(p.initial_estimates),
            excitation_theta=float(p.excitation_theta),
            excitation_theta_cycles=(float(at(0.5 * (p.improved_window[0] + p.improved_window[1]))),
                                     float(at(p.improved_window[1]))),
            startup_cycles=int(at(0.0)), compensation_cycle=float(max(at(p.compensation_from_s), 0)),
            hold_until_cycle=float(at(p.theta_hold_until_s)), omega_cycles=cycles(p.omega_window),
            tau_cycles=cycles(p.tau_window), improved_cycles=cycles(p.improved_window),
            estimator_mode=ESTIMATORS.index(p.estimator), compensation_mode=COMPENSATIONS.index(p.compensation))

    def cycle_at(self, t_s: float) -> float:
        """The first cycle (sample count) at or after ``t_s`` seconds after the start-up stage (+-inf kept)."""
        return schedule_cycle(self.startup_s, t_s, 1.0 / self.dt)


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


NO_SAMPLE = Sample((0j, 0j), 0.0, 0.0, 0.0)


class ControllerState(NamedTuple):
    """The state between cycles (:func:`initial_state`: a cold start).  No field is ever None -- what is not
    there yet has its ``has_*`` flag False -- so its types stay the same from cycle to cycle (the campaign
    kernel compiles :func:`step` for them)."""

    i_E: float = 0.0       # integrals of the PI loops
    i_Q: float = 0.0
    i_Li: float = 0.0
    i_theta: float = 0.0
    theta: float = 0.0     # tracked pattern angle [rad]
    cycles: int = 0        # samples processed
    p_hat: tuple[float, ...] = (0.0,) * 6  # (omega_c, omega_s, tau_c, tau_s, d, n) estimate (:mod:`.model`)
    joint: LeastSquares = LeastSquares.empty()  # improved estimator's normal equations
    prev: Sample = NO_SAMPLE      # last sample (estimators, improved compensation), if has_prev
    last_out: ForcerCommand = FORCER_OFF  # last command (unquantised), if has_last
    fl_withheld: int = 0   # cycles where the compensation could not be computed
    before: ForcerCommand = FORCER_OFF    # the command applied over the cycle before the last one, if has_before
    has_prev: bool = False
    has_last: bool = False
    has_before: bool = False


def initial_state(p: ControllerParams) -> ControllerState:
    """A cold start: integrators at 0, the estimate at ``p.initial_estimates``."""
    if p.frequency_order:
        return ControllerState(p_hat=p.initial_estimates, joint=LeastSquares.empty(p.frequency_order))
    return ControllerState(p_hat=p.initial_estimates)


def _within(j: int, window: tuple[float, float]) -> bool:
    return window[0] <= j < window[1]


def step(p: ControllerParams, s: ControllerState, cx: float, sx: float, cy: float, sy: float,
         applied: ForcerCommand | None = None, gap: int = 0) -> tuple[ControllerState, ForcerCommand, Readout]:
    """One control cycle on one pickoff sample; ``applied`` is the command of the last cycle as the
    electronics received it (None: as computed); ``gap`` the samples missed since the last one (a jump of
    the pickoff's Counter, minus one), over which the electronics held that command: the schedule counts
    them (its switching points stay on the electronics' cycles), the PI integrals take this sample's error
    over them, and the estimators leave out the interval, which no longer spans one cycle."""
    v = conventions.slow_variables(cx, sx, cy, sy)
    E, Q, Li = v.E, v.Q, v.Li
    raw = conventions.pattern_angle(v)
    theta = raw if s.cycles == 0 else conventions.track_angle(raw, s.theta)
    dphi = conventions.phase_error(v)
    dt = p.dt
    k = s.cycles + gap                       # this sample's cycle; the estimators look at cycle [k - 1, k]
    first = s.cycles                         # the first cycle since the last sample (k if none was missed)
    h = dt * (1 + gap)                       # the time since the last sample
    p_hat = s.p_hat
    joint = s.joint
    cur = Sample((complex(cx, sx), complex(cy, sy)), E, Q, theta)  # the sample in the estimators' form

    # -- estimation over the last cycle [k - 1, k] ----------------------------------------------------
    has_last = applied is not None or s.has_last
    last = s.last_out if applied is None else applied
    if p.estimator_mode != OFF:
        # the cycle from sample k - 1 to sample k: half under the command before the last, half under the last
        before = s.before
        solve = False  # the joint estimator's normal equations every JOINT_SOLVE_EVERY samples ...
        if s.has_prev and has_last and s.has_before and k > p.startup_cycles and gap == 0:
            w_a = (complex(before.fxc, before.fxs), complex(before.fyc, before.fys))
            w_b = (complex(last.fxc, last.fxs), complex(last.fyc, last.fys))
            nu_a, nu_b = TWO_PI * before.nco_hz, TWO_PI * last.nco_hz
            if p.estimator_mode == PAPER:
                w = (0.5 * (w_a[0] + w_b[0]), 0.5 * (w_a[1] + w_b[1]))
                # eq. 14: the omega observer's error dynamics e' = -Q diag(K3, K4) e (eq. 13) converge only
                # while Q > 0: it holds its estimate otherwise (a cold start's transient has Q < 0 for seconds:
                # run on, the error grew as exp(K3 |Q| t) to NaN 3 s after the window opened), unless asked
                # to run without excitation (Fig. 6)
                omega_on = _within(k - 1, p.omega_cycles) and (p.allow_no_excitation or s.prev.Q + cur.Q > 0.0)
                p_hat = observer.paper_step(p.model, p.observer_gains, p_hat, s.prev, cur, w, 0.5 * (nu_a + nu_b),
                                            dt, omega_on, _within(k - 1, p.tau_cycles))
            elif p.estimator_mode == IMPROVED and _within(k - 1, p.improved_cycles):
                joint = observer.joint_step(p.model, joint, s.prev.z, cur.z, w_a, w_b, nu_a, nu_b, dt,
                                            math.exp(-dt / p.forgetting_s), p.forgetting_s)
                solve = joint.samples % JOINT_SOLVE_EVERY == 0
        elif p.frequency_order and gap > 0 and p.estimator_mode == IMPROVED and _within(k - 1, p.improved_cycles):
            # samples missed: no interval to add, but the time goes on for the offset's rate columns (the step this
            # sample would have taken and the gap's)
            A_r, b_r = observer.shear(joint.A, joint.b, (1 + gap) * dt / p.forgetting_s)
            joint = LeastSquares(A_r, b_r, joint.samples)
        # ... and once more as the window closes (in this sample's span of cycles, after a gap too)
        closing = first <= p.improved_cycles[1] <= k
        if p.estimator_mode == IMPROVED and (solve or closing):
            # the estimate for the cycles until the next solve: the offset (where its derivatives are fitted) at
            # their middle; the one the window closes with, as of now
            est, _ = observer.joint_solve(p.model, joint,
                                          0.0 if closing else 0.5 * JOINT_SOLVE_EVERY * dt / p.forgetting_s)
            if np.all(np.isfinite(est)):
                p_hat = (float(est[0]), float(est[1]), float(est[2]), float(est[3]), float(est[4]), float(est[5]))

    # -- loops: the PI law of eq. 15, inlined ------------------------------------------------------------
    amp, quad = p.amplitude, p.quadrature
    K_E, tau_E, K_Q, tau_Q = amp.K, amp.tau, quad.K, quad.tau
    i_E, i_Q, i_theta = s.i_E, s.i_Q, s.i_theta
    Q_cmd = p.Q_cmd
    if p.estimator_mode == IMPROVED and _within(k, p.improved_cycles):
        # the estimator's excitation (:mod:`.observer`): a slow sine on the quadrature command
        Q_cmd += p.excitation_Q * math.sin(TWO_PI * (k - p.improved_cycles[0]) * dt / p.excitation_period_s)
    theta_cmd = p.theta_cmd
    if p.estimator_mode == IMPROVED and p.excitation_theta != 0.0:
        # ... and the pattern held at a second angle over the window's second half: the hold's command moved
        # there and back after the window along ramps of one excitation period (a step would whip the pattern
        # round faster than the averaged model the estimator fits holds)
        ramp = (k - p.excitation_theta_cycles[0]) * dt / p.excitation_period_s
        back = (k - p.excitation_theta_cycles[1]) * dt / p.excitation_period_s
        if 0.0 <= ramp and back < 0.0:
            theta_cmd += p.excitation_theta * min(ramp, 1.0)
        elif 0.0 <= back < 1.0:
            theta_cmd += p.excitation_theta * (1.0 - back)
    e_E, e_Q, e_th = E - p.E_cmd, Q - Q_cmd, theta - theta_cmd
    if p.startup_gain != 1.0:
        r = p.startup_gain
        if k < p.startup_cycles:
            K_E, K_Q = K_E * r, K_Q * r
        elif first <= p.startup_cycles and k > 0:
            # end of the start-up stage: bumpless transfer to the nominal gains (same command this cycle)
            i_E = r * i_E + 2.0 * tau_E * e_E * (r - 1.0)
            i_Q = r * i_Q + 2.0 * tau_Q * e_Q * (r - 1.0)
            i_theta = r * i_theta + 2.0 * tau_Q * e_th * (r - 1.0)
    i_E = i_E + e_E * h
    f_as = K_E * (e_E + i_E / (2.0 * tau_E))
    i_Q = i_Q + e_Q * h
    f_qc = -(K_Q * (e_Q + i_Q / (2.0 * tau_Q)))
    if p.theta_hold and k < p.hold_until_cycle:
        i_theta = i_theta + e_th * h
        f_qs = K_Q * (e_th + i_theta / (2.0 * tau_Q))
    else:
        f_qs = 0.0
    pll = p.pll
    e_Li = Li - LI_CMD
    i_Li = s.i_Li + e_Li * h
    nco_hz = -(pll.K * (e_Li + i_Li / (2.0 * pll.tau))) / TWO_PI

    f_fl, withheld = 0.0, s.fl_withheld
    if p.compensation_mode != OFF and k >= p.compensation_cycle:
        if p.compensation_mode == PAPER:
            fl = compensation.fl_paper(p.model, E, Q, theta, dphi, p_hat)
            if math.isnan(fl):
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
            if s.has_prev and gap == 0:
                z = (2.0 * z[0] - s.prev.z[0], 2.0 * z[1] - s.prev.z[1])
            elif s.has_prev:  # the last sample 1 + gap cycles ago
                z = (z[0] + (z[0] - s.prev.z[0]) / (1 + gap), z[1] + (z[1] - s.prev.z[1]) / (1 + gap))
            if first <= p.compensation_cycle:
                # switching on: the PI integrators carry what the linearisation now provides; hand it over
                # bumplessly (the same total command this cycle)
                ff = compensation.linearising_forces(p.model, z, E, Q, theta, p_hat, nu_cmd, 0.0, 0.0)
                if ff is not None:
                    ff_as, ff_qc, _ = ff
                    i_E -= 2.0 * tau_E * ff_as / K_E
                    i_Q += 2.0 * tau_Q * ff_qc / K_Q
                    f_as -= ff_as
                    f_qc -= ff_qc
            lin = compensation.linearising_forces(p.model, z, E, Q, theta, p_hat, nu_cmd, f_as, f_qc)
            if lin is None:
                withheld += 1
            else:
                f_as, f_qc, f_fl = lin
                f_qs += f_fl

    fxc, fxs, fyc, fys = conventions.forces_xy(theta, f_as, f_qc, f_qs)
    out = ForcerCommand(fxc, fxs, fyc, fys, nco_hz)
    state = ControllerState(i_E, i_Q, i_Li, i_theta, theta, k + 1, p_hat, joint, cur, out, withheld, last,
                            True, True, has_last)
    wc, ws, tc, ts, d, n = p_hat
    readout = Readout(E, Q, Li, theta, dphi, -theta / p.angular_gain, wc, ws, tc, ts, p.model.inv_tau + d,
                      n / TWO_PI, f_fl)
    return state, out, readout
