"""Carrier-resolved gyro: eq. 3 of Pi & Bang (2013) at the carrier, behind sampled electronics.

Where :mod:`.gyro` steps the averaged model (A2) and reads the demodulated amplitudes off its state, this
model (``plant.model = "carrier"``) keeps the two modal displacements and velocities s = (x, y, x', y') of
eq. 3 and lets the electronics do what real ones do, at an ADC/DAC rate f_s = N x the control rate: the NCO
as a phase accumulator, the forcer DAC's zero-order hold calibrated to unit gain, the pickoff ADC sampled
mid-hold, and the demodulator as a one-cycle sine fit whose output is the cycle's mean (half a cycle of
latency, as the averaged model's pickoff).  The resonator is stepped exactly, one linear map per cycle
interpolated over a grid of input rates (:data:`RATE_GRID_RAD_S`).  What each part does and why, with its
sizes: docs/equations.md, section 4.4.

The state goes in and out explicitly (chunked runs equal a whole one); the averaged model's truth z is
reported as the osculating amplitudes of s on the NCO phase.  Everything is SI: rad/s, 1/s, s;
displacements and forces in the units of eq. 3.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import NamedTuple

import numpy as np
import scipy.linalg

from hrg_wire.conventions import ForcerCommand

from . import electronics
from .electronics import ElectronicsParams
from .gyro import RateProfile
from .plant import PlantParams, state_from_slow

# The cycle map is built exactly at input rates on a grid of this step [rad/s] and interpolated linearly in
# between: the error is ~ (step * 2 k h)^2 / 8 relative (second derivative of the map in Omega), measured
# 2.5e-13 at 1e-2 rad/s and scaling as step^2, so ~3e-15 here: at the rounding level of the map product
# itself.  A rate ramp then costs one map build per 0.057 deg/s instead of one per cycle.
RATE_GRID_RAD_S = 1e-3
RATE_CACHE_SIZE = 8  # grid maps kept (a ramp needs two at a time; a profile that comes back reuses them)


def resonator_matrix(p: PlantParams, rate: float) -> np.ndarray:
    """A of eq. 3, ds/dt = A s + B (fx, fy), s = (x, y, x', y').

    x'' = -(omega^2 - omega omega_c) x + omega omega_s y - (2/tau + tau_c) x' + (2 k Omega - tau_s) y' + fx
    y'' = omega omega_s x - (omega^2 + omega omega_c) y - (2 k Omega + tau_s) x' - (2/tau - tau_c) y' + fy

    :param p: the resonator
    :param rate: input rate Omega [rad/s]
    :returns: the real 4x4 A
    """
    W = p.omega
    two_k_om = 2.0 * p.k * rate
    return np.array([
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [-(W * W - W * p.omega_c), W * p.omega_s, -(2.0 * p.inv_tau + p.tau_c), two_k_om - p.tau_s],
        [W * p.omega_s, -(W * W + W * p.omega_c), -(two_k_om + p.tau_s), -(2.0 * p.inv_tau - p.tau_c)],
    ])


def cycle_map(p: PlantParams, rate: float, ts: float, n: int) -> np.ndarray:
    """The exact linear map of one cycle of holds at an input rate.

    [x_0..x_{n-1}, y_0..y_{n-1}, s_n] = M [s_0, fx_0..fx_{n-1}, fy_0..fy_{n-1}], x_j, y_j the displacements in
    the middle of hold j, s_n the state at the end of the cycle.  With Phi = exp(A ts),
    Gamma = int_0^ts exp(A r) dr B (and Phi_h, Gamma_h the same over ts/2):
    s_j = Phi^j s_0 + sum_{i<j} Phi^{j-1-i} Gamma u_i, and the mid-hold state Phi_h s_j + Gamma_h u_j.

    :param p: the resonator
    :param rate: input rate Omega [rad/s]
    :param ts: the hold's length [s]
    :param n: holds per cycle
    :returns: M, shape (2n + 4, 4 + 2n)
    """
    aug = np.zeros((6, 6))
    aug[:4, :4] = resonator_matrix(p, rate)
    aug[2, 4] = aug[3, 5] = 1.0  # B: the forces drive the accelerations
    # expm of the balanced matrix D^-1 aug D, D = diag(1, 1, omega, omega, omega^2, omega^2) (entries ~omega
    # instead of omega^2: ~10 fewer squarings, ~10x faster), then exp(aug ts) = D exp(D^-1 aug D ts) D^-1
    d = np.array([1.0, 1.0, p.omega, p.omega, p.omega ** 2, p.omega ** 2])
    balanced = aug * d[None, :] / d[:, None]
    ex = scipy.linalg.expm(balanced * ts) * d[:, None] / d[None, :]
    half = scipy.linalg.expm(balanced * (ts / 2)) * d[:, None] / d[None, :]
    phi, gamma = ex[:4, :4], ex[:4, 4:]
    phi_h, gamma_h = half[:4, :4], half[:4, 4:]
    powers = np.empty((n + 1, 4, 4))  # Phi^0 .. Phi^n, by doubling
    powers[0] = np.eye(4)
    powers[1] = phi
    filled = 2
    while filled <= n:
        cnt = min(filled, n + 1 - filled)
        powers[filled:filled + cnt] = (powers[filled - 1] @ phi) @ powers[:cnt]
        filled += cnt
    markov = powers[:n] @ gamma  # Phi^m Gamma, m = 0 .. n-1: the response to one held sample, m holds later
    # at mid-hold: Gamma_h for the sample being held, Phi_h Phi^(m-1) Gamma for one held m >= 1 holds before
    sampled = np.concatenate((gamma_h[None], phi_h @ markov[:n - 1]))
    mid = phi_h @ powers[:n]  # Phi_h Phi^j: the initial state seen in the middle of hold j
    m = np.zeros((2 * n + 4, 4 + 2 * n))
    for row, axis in ((0, 0), (n, 1)):  # x rows, y rows
        m[row:row + n, :4] = mid[:, axis, :]
        for col, inp in ((4, 0), (4 + n, 1)):
            m[row:row + n, col:col + n] = _lower_toeplitz(sampled[:, axis, inp])
    m[2 * n:, :4] = powers[n]
    m[2 * n:, 4:4 + n] = markov[::-1, :, 0].T
    m[2 * n:, 4 + n:] = markov[::-1, :, 1].T
    return m


def _lower_toeplitz(h: np.ndarray) -> np.ndarray:
    """T[r, i] = h[r - i] for r >= i, else 0 (a view: windows of [0 .. 0, h] read backwards)."""
    n = len(h)
    return np.lib.stride_tricks.sliding_window_view(np.concatenate((np.zeros(n - 1), h)), n)[:, ::-1]


def sine_fit(samples: np.ndarray, basis: np.ndarray) -> tuple[complex, complex]:
    """Least-squares fit of samples[r, j] = C_r cos(phi_j) + S_r sin(phi_j) + e_rj for the two rows r.

    The normal equations [[cc, cs], [cs, ss]] (C, S) = (xc, xs) are solved in closed form (2 x 2).

    :param samples: shape (2, N): the x and y samples of a cycle
    :param basis: shape (2, N): the rows cos(phi_j) and sin(phi_j)
    :returns: (C_0 + i S_0, C_1 + i S_1)
    """
    (cc, cs), (_, ss) = (basis @ basis.T).tolist()
    (x0c, x0s), (x1c, x1s) = (samples @ basis.T).tolist()
    det = cc * ss - cs * cs
    return (complex((ss * x0c - cs * x0s) / det, (cc * x0s - cs * x0c) / det),
            complex((ss * x1c - cs * x1s) / det, (cc * x1s - cs * x1c) / det))


def osculating(s, phase: float, omega_ref: float) -> tuple[complex, complex]:
    """Demodulated amplitudes z = (Cx + i Sx, Cy + i Sy) of a carrier state on the NCO's phase and rate.

    Cx = x cos(phi) - x'/omega_ref sin(phi), Sx = x sin(phi) + x'/omega_ref cos(phi) (the inverse of
    x = Cx cos(phi) + Sx sin(phi), x' = omega_ref (-Cx sin(phi) + Sx cos(phi))).

    :param s: (x, y, x', y') of eq. 3
    :param phase: the NCO phase phi [rad]
    :param omega_ref: the NCO's frequency [rad/s]
    :returns: (z0, z1)
    """
    c, sn = math.cos(phase), math.sin(phase)
    x, y, xd, yd = s
    xd, yd = xd / omega_ref, yd / omega_ref
    return complex(x * c - xd * sn, x * sn + xd * c), complex(y * c - yd * sn, y * sn + yd * c)


class CarrierState(NamedTuple):
    """The carrier model's state at a cycle boundary (the fields' comments); passed in and returned."""
    z: tuple[complex, complex]      # truth: osculating amplitudes of s on the NCO (as z of gyro.GyroState)
    cycle: int                      # control cycles done
    angle: float                    # input angle, the integral of the input rate [rad]
    s: tuple[float, float, float, float]  # (x, y, x', y') of eq. 3 at the cycle start
    phase: float                    # NCO phase at the cycle start [rad], in [0, 2 pi)
    demod: tuple[complex, complex]  # demodulator output over the last cycle, before gain / noise / LSB


class CarrierGyroEmulator:
    """The carrier-resolved core, with the interface of :class:`.gyro.GyroEmulator`.

    :param plant: the resonator
    :param elec: the electronics
    :param cycle_s: the control cycle [s]
    :param samples_per_cycle: N, the ADC/DAC samples of a cycle
    :param rate: the input rate profile (default: at rest)
    :param seed: the seed of the pickoff noise
    :param adc_lsb: the ADC's quantisation step (0: none) [displacement unit]
    :raises ValueError: for fewer than 2 samples per cycle
    """

    def __init__(self, plant: PlantParams, elec: ElectronicsParams, cycle_s: float, samples_per_cycle: int,
                 rate: RateProfile | None = None, seed: int = 0, adc_lsb: float = 0.0):
        if samples_per_cycle < 2:
            raise ValueError(f"need at least 2 ADC samples per cycle, got {samples_per_cycle}")
        self.plant = plant
        self.elec = elec
        self.cycle_s = cycle_s
        self.n = n = int(samples_per_cycle)
        self.ts = ts = cycle_s / n
        self.rate = rate or RateProfile()
        self.adc_lsb = adc_lsb
        self.rng = np.random.default_rng(seed) if elec.pickoff_noise_rms > 0 else None
        self.dac_calibrated = True  # the DAC's hold gain divided out (at each cycle's NCO frequency)
        # times within a cycle of the DAC samples and of the ADC samples: both mid-hold
        self._times = ts * (np.arange(n) + 0.5)
        self._maps: OrderedDict[float, np.ndarray] = OrderedDict()
        self._v = np.empty(4 + 2 * n)  # input vector of the cycle map (s_0, fx, fy), reused
        self._v_forces = self._v[4:].reshape(2, n)
        self._trig = np.empty((3, n))  # cos, sin and phase of the NCO at self._times

    def _map(self, i: int) -> np.ndarray:
        """The exact cycle map at the grid rate i * RATE_GRID_RAD_S (cached)."""
        m = self._maps.get(i)
        if m is None:
            m = self._maps[i] = cycle_map(self.plant, i * RATE_GRID_RAD_S, self.ts, self.n)
            if len(self._maps) > RATE_CACHE_SIZE:
                self._maps.popitem(last=False)
        else:
            self._maps.move_to_end(i)
        return m

    def apply_map(self, rate: float, v: np.ndarray) -> np.ndarray:
        """The cycle map at an input rate applied to a vector: exact on the rate grid, linear in between.

        :param rate: input rate Omega [rad/s]
        :param v: [s_0, fx_0..fx_{n-1}, fy_0..fy_{n-1}]
        :returns: [x_0..x_{n-1}, y_0..y_{n-1}, s_n] (:func:`cycle_map`)
        """
        x = rate / RATE_GRID_RAD_S
        i = math.floor(x)
        f = x - i
        out = self._map(i) @ v
        if f != 0.0:
            out += f * (self._map(i + 1) @ v - out)
        return out

    def initial_state(self, E: float, Q: float, theta: float, dphi: float) -> CarrierState:
        """The state whose osculating amplitudes at NCO phase 0 and nominal frequency are those of slow variables.

        The first pickoff reports them exactly (no cycle demodulated yet).

        :param E: energy
        :param Q: quadrature
        :param theta: pattern angle [rad]
        :param dphi: phase error [rad]
        :returns: the state at cycle 0
        """
        z = state_from_slow(E, Q, theta, dphi)
        wr = electronics.TWO_PI * self.elec.nco_nominal_hz
        z0, z1 = complex(z[0]), complex(z[1])
        s = (z0.real, z1.real, wr * z0.imag, wr * z1.imag)
        return CarrierState((z0, z1), 0, 0.0, s, 0.0, (z0, z1))

    def sense(self, st: CarrierState) -> tuple[float, float, float, float]:
        """The pickoff at the start of a cycle: the demodulated last cycle, through the electronics.

        :param st: the state
        :returns: (Cx, Sx, Cy, Sy)
        """
        return electronics.pickoff(self.elec, st.demod, self.rng)

    def advance(self, st: CarrierState, cmd: ForcerCommand) -> tuple[CarrierState, bool]:
        """The state one cycle later with a command held over the cycle.

        :param st: the state
        :param cmd: the forcer amplitudes and the NCO offset of the cycle
        :returns: (the new state, whether the forcers saturated)
        """
        w, saturated = electronics.forcer(self.elec, cmd.fxc, cmd.fxs, cmd.fyc, cmd.fys)
        wr = electronics.TWO_PI * (self.elec.nco_nominal_hz + cmd.nco_hz)
        rate = self.rate((st.cycle + 0.5) * self.cycle_s)
        n = self.n
        trig = self._trig
        np.multiply(self._times, wr, out=trig[2])
        trig[2] += st.phase
        np.cos(trig[2], out=trig[0])
        np.sin(trig[2], out=trig[1])
        x = 0.5 * wr * self.ts  # half the NCO phase advance per hold
        g = x / math.sin(x) if self.dac_calibrated else 1.0
        dac = np.array(((g * w[0].real, g * w[0].imag), (g * w[1].real, g * w[1].imag)))
        v = self._v
        v[:4] = st.s
        np.matmul(dac, trig[:2], out=self._v_forces)  # (fx, fy) at mid-hold phases: the DAC samples
        out = self.apply_map(rate, v)
        samples = out[:2 * n].reshape(2, n)  # x_0..x_{n-1}, y_0..y_{n-1}: the ADC samples, mid-hold
        if self.adc_lsb > 0.0:
            samples = np.round(samples / self.adc_lsb) * self.adc_lsb
        demod = sine_fit(samples, trig[:2])
        s = tuple(out[2 * n:].tolist())
        phase = math.fmod(st.phase + wr * self.cycle_s, electronics.TWO_PI)
        return CarrierState(osculating(s, phase, wr), st.cycle + 1, st.angle + rate * self.cycle_s, s, phase,
                            demod), saturated

    def time(self, st: CarrierState) -> float:
        """The run time at a state's cycle boundary.

        :param st: the state
        :returns: cycles done x cycle length [s]
        """
        return st.cycle * self.cycle_s
