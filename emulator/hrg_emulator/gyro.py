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
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hrg_wire import conventions
from hrg_wire.conventions import ForcerCommand

from . import electronics
from .electronics import ElectronicsParams
from .plant import PlantParams, Propagator, state_from_slow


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


class GyroEmulator:
    def __init__(self, plant: PlantParams, elec: ElectronicsParams, cycle_s: float,
                 rate: RateProfile | None = None, seed: int = 0):
        self.plant = plant
        self.elec = elec
        self.cycle_s = cycle_s
        self.rate = rate or RateProfile()  # input rate Omega(t) [rad/s]
        self.propagator = Propagator(plant, cycle_s)
        self.step_gain = 0.25 / (plant.omega * plant.omega)  # the step of z per step of w, 1/(4 omega^2)
        self.rng = np.random.default_rng(seed) if elec.pickoff_noise_rms > 0 else None

    def initial_state(self, E: float, Q: float, theta: float, dphi: float) -> GyroState:
        z = state_from_slow(E, Q, theta, dphi)
        return GyroState((complex(z[0]), complex(z[1])), 0)

    def sense(self, s: GyroState) -> tuple[float, float, float, float]:
        """Pickoff (Cx, Sx, Cy, Sy) at the start of cycle ``s.cycle``: the mean over the cycle before."""
        return electronics.pickoff(self.elec, s.z if s.demod is None else s.demod, self.rng)

    def advance(self, s: GyroState, cmd: ForcerCommand) -> tuple[GyroState, bool]:
        """State one cycle later with ``cmd`` held over the cycle; and whether the forcers saturated."""
        w, saturated = electronics.forcer(self.elec, cmd.fxc, cmd.fxs, cmd.fyc, cmd.fys)
        nu = electronics.detuning(self.elec, self.plant.omega, cmd.nco_hz)
        # Omega at mid-cycle, held over the cycle: exact for the input angle of a piecewise-linear profile
        rate = self.rate((s.cycle + 0.5) * self.cycle_s)
        k = self.step_gain
        z0, z1, m0, m1 = self.propagator.step_mean2(s.z[0] + k * (w[0] - s.w[0]), s.z[1] + k * (w[1] - s.w[1]),
                                                    w[0], w[1], nu, rate)
        return GyroState((z0, z1), s.cycle + 1, s.angle + rate * self.cycle_s, w, (m0, m1)), saturated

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


