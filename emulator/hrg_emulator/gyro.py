"""The emulated gyro: resonator (:mod:`.plant`) behind its electronics (:mod:`.electronics`).

A pure core: :meth:`GyroEmulator.sense` maps a state to the pickoff signals and :meth:`GyroEmulator.advance`
maps (state, forcer command) to the next state, one control cycle later.  No I/O, no clock: the bus
adapter (:mod:`.node`) decides when to call them, in lock-step or real time.

What the pickoff reports is what a demodulator delivers (and :mod:`.carrier`'s does): the amplitudes over
the last cycle, their mean, i.e. half a cycle old (docs/firmware.md, section 3); the first pickoff, before
any cycle was demodulated, the initial state.  The plant's state z is the envelope of the displacements at
the cycle boundary.  When the command changes, z steps by (w_new - w_old) / (4 omega^2): with z' = M z + G w
of (A2)-(A3), the slow solution of (B1) under a varying w has z' = M z + G w - G^2 w', and -G^2 = 1/(4 omega^2)
to leading order (substitute into (B1); the carrier model shows it as the mean over the switching phases
of the step its displacement envelope takes).  It is 3e-6 of the amplitude per 1e4 of force, and while an
estimator moves the forces it is 3e-7 1/s of z' that would bias tau_s by 3e-4 (issue 13).

The sources of noise and drift with a physical meaning (docs/equations.md, section 7), each off unless given:
white input-rate noise (``rate_noise``: the pattern turned by -k dOmega h at the cycle's start, the input
angle advanced by dOmega h), white force noise on the four forcer amplitudes (``force_noise``, added after
the forcers' saturation) and the slowly varying parameters (``slow``: temperature, bias instability; the
modal step recomputed once per update interval, :meth:`GyroEmulator.stage`).  Per cycle k, each draws from
its own generator (:mod:`.noise`): the pickoff noise 4 values as the pickoff of cycle k is sensed (from
``numpy.random.default_rng(seed)``, as always), the rate noise row k of its stream, the force noise row k of
its own; the bias instability row j of its stream at the first cycle of interval j.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hrg_wire import conventions
from hrg_wire.conventions import ForcerCommand

from . import electronics
from .drift import SlowParameters
from .electronics import ElectronicsParams
from .noise import WhiteStream
from .plant import PlantParams, Propagator, propagators, rotated, state_from_slow


class GyroState(NamedTuple):
    """Immutable (a NamedTuple: built every cycle, ~3x cheaper than a frozen dataclass)."""

    z: tuple[complex, complex]   # plant state (A2) at the cycle start: (Cx + i Sx, Cy + i Sy)
    cycle: int                   # control cycles done
    angle: float = 0.0  # input angle, the integral of the input rate [rad]
    w: tuple[complex, complex] = (0j, 0j)  # forcer amplitudes applied over the last cycle
    demod: tuple[complex, complex] | None = None  # mean of z over the last cycle (None: z, no cycle yet)


class RateProfile:
    """Input rate Omega(t) [rad/s]: piecewise linear through breakpoints (t [s], rate [rad/s]), held
    beyond the ends; a single constant without breakpoints."""

    def __init__(self, constant: float = 0.0, points: list[tuple[float, float]] | None = None):
        self.constant = constant
        self.t = np.array([pt[0] for pt in points or []], float)
        self.r = np.array([pt[1] for pt in points or []], float)
        if len(self.t) and np.any(np.diff(self.t) <= 0):
            raise ValueError("rate profile times must increase")

    def __call__(self, t: float) -> float:
        return float(np.interp(t, self.t, self.r)) if len(self.t) else self.constant


class Stage(NamedTuple):
    """The plant over one update interval of its parameters (all of the run where they do not vary)."""

    params: PlantParams
    propagator: Propagator
    step_gain: float  # the step of z per step of w, 1/(4 omega^2)
    # the mean frequency at the middle of cycle c of this interval, omega_at0 + omega_per_cycle c [rad/s]: the
    # temperature's line through the interval, so that the NCO's detuning moves smoothly with it
    # (:meth:`.drift.SlowParameters.frequency_line`); the rest of the stage has the interval's middle
    omega_at0: float = 0.0
    omega_per_cycle: float = 0.0

    def omega(self, cycle: int) -> float:
        """The mean frequency over cycle ``cycle`` [rad/s] (what the detuning takes)."""
        return self.omega_at0 + self.omega_per_cycle * cycle


# Update intervals whose stages are computed together (plant.propagators), in whole batches j // STAGE_BATCH:
# the same numbers whichever cycle asks first (the node, a kernel chunk).
STAGE_BATCH = 64


def stages_of(params: list[PlantParams], cycle_s: float, rate: float) -> list[Stage]:
    """The plant's :class:`Stage` s of ``params``, prepared at input rate ``rate``.

    :param params: the resonators
    :param cycle_s: the cycle's length [s]
    :param rate: the input rate [rad/s]
    :returns: a stage per resonator: its propagator and step gain
    """
    return [Stage(p, prop, 0.25 / (p.omega * p.omega), p.omega)
            for p, prop in zip(params, propagators(params, cycle_s, rate))]


class GyroEmulator:
    """The averaged gyro's core (module docstring).

    :param plant: the resonator (at the reference temperature, without bias instability)
    :param elec: the electronics
    :param cycle_s: the cycle's length [s]
    :param rate: the input rate (None: 0)
    :param seed: the pickoff noise's seed (``electronics.seed``)
    :param rate_noise: the white input-rate noise [rad/s] per cycle, width 1 (None: off)
    :param force_noise: the white force noise per cycle on (Fxc, Fxs, Fyc, Fys), width 4 (None: off)
    :param slow: the slowly varying parameters (None: constant, ``plant``)
    """

    def __init__(self, plant: PlantParams, elec: ElectronicsParams, cycle_s: float,
                 rate: RateProfile | None = None, seed: int = 0, rate_noise: WhiteStream | None = None,
                 force_noise: WhiteStream | None = None, slow: SlowParameters | None = None):
        self.plant = plant
        self.elec = elec
        self.cycle_s = cycle_s
        self.rate = rate or RateProfile()  # input rate Omega(t) [rad/s]
        self.propagator = Propagator(plant, cycle_s)
        self.step_gain = 0.25 / (plant.omega * plant.omega)  # the step of z per step of w, 1/(4 omega^2)
        self.rng = np.random.default_rng(seed) if elec.pickoff_noise_rms > 0 else None
        self.rate_noise, self.force_noise, self.slow = rate_noise, force_noise, slow
        self._stage = Stage(plant, self.propagator, self.step_gain, plant.omega)
        self._batch, self._stages = -1, []  # the batch of stages of the slowly varying parameters at hand

    def stage(self, cycle: int) -> Stage:
        """The plant over cycle ``cycle``: its update interval's (the interval's batch computed at its first call,
        at the input rate there: the kernel's, :func:`.compiled.check`'s constant one).

        :param cycle: the cycle
        :returns: the plant's stage
        """
        if self.slow is None:
            return self._stage
        batch, i = divmod(cycle // self.slow.update_cycles, STAGE_BATCH)
        if batch != self._batch:
            j0 = batch * STAGE_BATCH
            self._stages = stages_of([self.slow.params(j) for j in range(j0, j0 + STAGE_BATCH)], self.cycle_s,
                                     self.rate((j0 + 0.5) * self.slow.update_cycles * self.cycle_s))
            if self.slow.frequency_moves:
                self._stages = [st._replace(omega_at0=a, omega_per_cycle=b) for st, (a, b) in
                                zip(self._stages, (self.slow.frequency_line(j) for j in range(j0, j0 + STAGE_BATCH)))]
            self._batch = batch
        return self._stages[i]

    def initial_state(self, E: float, Q: float, theta: float, dphi: float) -> GyroState:
        z = state_from_slow(E, Q, theta, dphi)
        return GyroState((complex(z[0]), complex(z[1])), 0)

    def sense(self, s: GyroState) -> tuple[float, float, float, float]:
        """Pickoff (Cx, Sx, Cy, Sy) at the start of cycle ``s.cycle``: the mean over the cycle before."""
        return electronics.pickoff(self.elec, s.z if s.demod is None else s.demod, self.rng)

    def advance(self, s: GyroState, cmd: ForcerCommand) -> tuple[GyroState, bool]:
        """State one cycle later with ``cmd`` held over the cycle; and whether the forcers saturated."""
        w, saturated = electronics.forcer(self.elec, cmd.fxc, cmd.fxs, cmd.fyc, cmd.fys)
        if self.force_noise is not None:
            f = self.force_noise.row(s.cycle)
            w = (w[0] + complex(f[0], f[1]), w[1] + complex(f[2], f[3]))
        st = self.stage(s.cycle)
        nu = electronics.detuning(self.elec, st.omega(s.cycle), cmd.nco_hz)
        # Omega at mid-cycle, held over the cycle: exact for the input angle of a piecewise-linear profile
        rate = self.rate((s.cycle + 0.5) * self.cycle_s)
        k = st.step_gain
        z0, z1 = s.z
        if self.rate_noise is None:
            angle = s.angle + rate * self.cycle_s
        else:
            d = self.rate_noise.row(s.cycle)[0]
            z0, z1 = rotated(z0, z1, -self.plant.k * d * self.cycle_s)
            angle = s.angle + (rate + d) * self.cycle_s
        z0, z1, m0, m1 = st.propagator.step_mean2(z0 + k * (w[0] - s.w[0]), z1 + k * (w[1] - s.w[1]),
                                                  w[0], w[1], nu, rate)
        return GyroState((z0, z1), s.cycle + 1, angle, w, (m0, m1)), saturated

    def perturbed(self, s: GyroState, dE: float, dQ: float, dtheta: float, dphi: float) -> GyroState:
        """The state with its slow variables stepped by dE, dQ, dtheta, dphi [rad] (fault ``perturb``), at the
        start of cycle ``s.cycle``: its pickoff (the mean over the cycle before) does not show the step yet,
        the next one does."""
        cx, sx, cy, sy = s.z[0].real, s.z[0].imag, s.z[1].real, s.z[1].imag
        v = conventions.slow_variables(cx, sx, cy, sy)
        th, dp = conventions.pattern_angle(v), conventions.phase_error(v)
        here = state_from_slow(v.E, v.Q, th, dp)
        sign = 1.0 if (here[0] * complex(cx, -sx) + here[1] * complex(cy, -sy)).real >= 0 else -1.0  # theta mod pi
        E = max(v.E + dE, 0.0)
        Q = max(min(v.Q + dQ, E), -E)
        z = sign * state_from_slow(E, Q, th + dtheta, dp + dphi)
        return s._replace(z=(complex(z[0]), complex(z[1])))

    def time(self, s: GyroState) -> float:
        return s.cycle * self.cycle_s


