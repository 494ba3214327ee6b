"""Averaged (slow-varying) HRG resonator in demodulated coordinates, stepped exactly.

The resonator of eq. 3 of Pi & Bang (2013), averaged over the carrier (Lynch 1995) to second order in the
small rates: the state is z = [Cx + i Sx, Cy + i Sy], the complex envelope of the two modal displacements
on the NCO phase; the input is the forcer command w = [Fxc + i Fxs, Fyc + i Fys] with the NCO detuning nu
[rad/s] and the input rate Omega [rad/s], held over a cycle.  :class:`Propagator` steps z over one cycle
exactly (z' = M z + G w of (A2)-(A3) is linear with constant coefficients over the cycle) and also gives
z's mean over the cycle (what the demodulator delivers).  The derivation of (A1), (B1)-(B2), (A2)-(A3)
and of the exact step, with the sizes of the second-order terms and the accuracy against the exact slow
dynamics of eq. 3, is docs/equations.md, section 4; the meaning of z in E, Q, theta, dphi is section 2
(code: ``hrg_wire.conventions``).

Everything is SI: rad/s, 1/s, s.  The state is passed in and returned (no hidden state, only caches), so
a chunked run equals a whole one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

# Above this condition number of the eigenvector matrix the modal step loses more than ~1e-10 relative
# accuracy (double precision eps 2.2e-16 times cond), and the expm fallback is used instead.
MAX_EIGENVECTOR_COND = 1e6


@dataclass(frozen=True)
class PlantParams:
    """Resonator parameters in SI units (eq. 1-4).

    omega: mean resonance frequency [rad/s]; inv_tau: mean damping 1/tau [1/s];
    split: frequency split Delta omega [rad/s]; theta_omega: frequency axis [rad];
    damping_split: Delta(1/tau) [1/s]; theta_tau: damping axis [rad]; k: angular gain (Bryan factor).
    """

    omega: float
    inv_tau: float
    split: float
    theta_omega: float
    damping_split: float
    theta_tau: float
    k: float

    @classmethod
    def from_table(cls, omega_hz: float, split_hz: float, q_factor: float, damping_split_per_s: float,
                   theta_omega_deg: float, theta_tau_deg: float, angular_gain: float) -> "PlantParams":
        """Parameters from Table 1's units (docs/equations.md, section 1).

        :param omega_hz: mean resonance frequency [Hz]
        :param split_hz: frequency split Delta omega [Hz] (2 pi rad/s per Hz)
        :param q_factor: quality factor; the mean damping is 1/tau = omega / (2 q_factor)
        :param damping_split_per_s: damping split Delta(1/tau) [1/s]
        :param theta_omega_deg: axis of the frequency split [degrees]
        :param theta_tau_deg: axis of the damping split [degrees]
        :param angular_gain: angular gain k (Bryan factor)
        :returns: the parameters in SI units
        """
        omega = 2.0 * math.pi * omega_hz
        return cls(omega=omega, inv_tau=omega / (2.0 * q_factor), split=2.0 * math.pi * split_hz,
                   theta_omega=math.radians(theta_omega_deg), damping_split=damping_split_per_s,
                   theta_tau=math.radians(theta_tau_deg), k=angular_gain)

    # Imperfection parameters of eq. 4 (with 2 theta, as the simulations of section 5 use).
    @property
    def omega_c(self) -> float:
        """omega_c = Delta omega cos 2 theta_omega of eq. 4 [rad/s]."""
        return self.split * math.cos(2.0 * self.theta_omega)

    @property
    def omega_s(self) -> float:
        """omega_s = Delta omega sin 2 theta_omega of eq. 4 [rad/s]."""
        return self.split * math.sin(2.0 * self.theta_omega)

    @property
    def tau_c(self) -> float:
        """tau_c = Delta(1/tau) cos 2 theta_tau of eq. 4 [1/s]."""
        return self.damping_split * math.cos(2.0 * self.theta_tau)

    @property
    def tau_s(self) -> float:
        """tau_s = Delta(1/tau) sin 2 theta_tau of eq. 4 [1/s]."""
        return self.damping_split * math.sin(2.0 * self.theta_tau)


J = np.array([[0.0, 1.0], [-1.0, 0.0]])  # the quarter-turn of (A2)


def _axes(p: PlantParams, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """D and W of eq. 3 written as s'' + D s' + K s = f, K = omega^2 I - omega W (docs/equations.md, section 4.2).

    :param p: the resonator
    :param rate: input rate Omega [rad/s]
    :returns: (D, W), real 2x2 arrays
    """
    T = np.array([[p.tau_c, p.tau_s], [p.tau_s, -p.tau_c]])
    W = np.array([[p.omega_c, p.omega_s], [p.omega_s, -p.omega_c]])
    return 2.0 * p.inv_tau * np.eye(2) + T - 2.0 * p.k * rate * J, W


def generator(p: PlantParams, rate: float) -> np.ndarray:
    """M0 + N of (A2): the averaged eq. 3, to second order, without the NCO detuning (which adds i nu I).

    :param p: the resonator
    :param rate: input rate Omega [rad/s]
    :returns: the 2x2 complex generator [1/s]
    """
    D, W = _axes(p, rate)
    m0 = -0.5 * D + 0.5j * W
    n = (0.125j / p.omega) * (D @ D + W @ W) + (0.125 / p.omega) * (D @ W - W @ D)
    return m0 + n


def forcing(p: PlantParams, rate: float) -> np.ndarray:
    """P of (A3): G = (i / 2 omega) [(1 - nu / 2 omega) I + P], P = (W - i D) / (4 omega).

    :param p: the resonator
    :param rate: input rate Omega [rad/s]
    :returns: the 2x2 complex P
    """
    D, W = _axes(p, rate)
    return (W - 1j * D) / (4.0 * p.omega)


def derivative(p: PlantParams, z: np.ndarray, w: np.ndarray, nu: float, rate: float) -> np.ndarray:
    """Right-hand side of (A2)-(A3).

    :param p: the resonator
    :param z: state, complex (2,)
    :param w: forcer amplitudes [Fxc + i Fxs, Fyc + i Fys]
    :param nu: NCO detuning [rad/s]
    :param rate: input rate Omega [rad/s]
    :returns: dz/dt, complex (2,)
    """
    w = np.asarray(w, complex)
    g = (0.5j / p.omega) * ((1.0 - nu / (2.0 * p.omega)) * w + forcing(p, rate) @ w)
    return (generator(p, rate) + 1j * nu * np.eye(2)) @ z + g


class Propagator:
    """Exact one-cycle propagator of (A2)-(A3) (docs/equations.md, section 4.3).

    Holds only caches (eigendecompositions per input rate); the state goes in and out of :meth:`step`.

    :param params: the resonator
    :param h: the cycle's length [s]
    :raises ValueError: if ``h`` is not positive
    """

    def __init__(self, params: PlantParams, h: float):
        if not h > 0:
            raise ValueError(f"cycle length must be positive, got {h!r} s")
        self.params = params
        self.h = float(h)
        self._rate: float | None = None
        self._modal: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._scalars: tuple[complex, ...] | None = None
        self._c = 0.5j / params.omega  # G = c [(1 - nu / 2 omega) I + P] of (A3)
        self._half_inv_omega = 0.5 / params.omega
        self._m0 = np.zeros((2, 2), complex)
        self._p = (0j, 0j, 0j, 0j)  # P of (A3), row-major

    def _prepare(self, rate: float) -> None:
        if rate == self._rate:
            return
        self._rate = rate
        self._m0 = generator(self.params, rate)
        self._p = tuple(complex(x) for x in forcing(self.params, rate).ravel())
        lam, vec = np.linalg.eig(self._m0)
        if np.linalg.cond(vec) > MAX_EIGENVECTOR_COND:
            self._modal = None
            self._scalars = None
        else:
            inv = np.linalg.inv(vec)
            self._modal = (lam, vec, inv)
            self._scalars = tuple(complex(x) for x in (*lam, *vec.ravel(), *inv.ravel()))

    def step(self, z: np.ndarray, w: np.ndarray, nu: float, rate: float = 0.0) -> np.ndarray:
        """State after one cycle with forcer amplitudes and detuning held.

        :param z: state, complex (2,) as in (A2)
        :param w: forcer amplitudes, complex (2,)
        :param nu: NCO detuning [rad/s]
        :param rate: input rate Omega [rad/s]
        :returns: a new state array
        """
        w = np.asarray(w, complex)
        return np.array(self.step2(complex(z[0]), complex(z[1]), complex(w[0]), complex(w[1]), nu, rate))

    def step2(self, z0: complex, z1: complex, w0: complex, w1: complex, nu: float, rate: float = 0.0
              ) -> tuple[complex, complex]:
        """:meth:`step` on scalars.

        :param z0: state, x axis (Cx + i Sx)
        :param z1: state, y axis (Cy + i Sy)
        :param w0: forcer amplitudes Fxc + i Fxs
        :param w1: forcer amplitudes Fyc + i Fys
        :param nu: NCO detuning [rad/s]
        :param rate: input rate Omega [rad/s]
        :returns: the new (z0, z1)
        """
        return self.step_mean2(z0, z1, w0, w1, nu, rate)[:2]

    def step_mean2(self, z0: complex, z1: complex, w0: complex, w1: complex, nu: float, rate: float = 0.0
                   ) -> tuple[complex, complex, complex, complex]:
        """:meth:`step2` and the mean of z over the cycle.

        The mean is (1/h) int_0^h z dt = phi1(M h) z(0) + h phi2(M h) g, phi2(x) = (expm1(x)/x - 1)/x: what a
        demodulator averaging over the cycle delivers (:mod:`.gyro`).

        :param z0: state, x axis
        :param z1: state, y axis
        :param w0: forcer amplitudes Fxc + i Fxs
        :param w1: forcer amplitudes Fyc + i Fys
        :param nu: NCO detuning [rad/s]
        :param rate: input rate Omega [rad/s]
        :returns: (z0, z1) at the end of the cycle, then (mean0, mean1)
        """
        if rate != self._rate:
            self._prepare(rate)
        if self._scalars is None:
            return self._step_expm(z0, z1, w0, w1, nu)
        return step_modal(self._scalars, self._p, self._c, self._half_inv_omega, self.h, z0, z1, w0, w1, nu)

    def _step_expm(self, z0: complex, z1: complex, w0: complex, w1: complex, nu: float
                   ) -> tuple[complex, complex, complex, complex]:
        """:meth:`step_mean2` where M0 + N is (nearly) defective: [[M h, g h, 0], [0, 0, 0]] and its phi1
        through the block exponential [[X, I], [0, 0]]."""
        g0, g1 = forced(self._p, self._c, self._half_inv_omega, w0, w1, nu)
        h = self.h
        aug = np.zeros((6, 6), complex)
        aug[:2, :2] = (self._m0 + 1j * nu * np.eye(2)) * h
        aug[:2, 2] = (g0 * h, g1 * h)
        aug[:3, 3:] = np.eye(3)
        ex = scipy.linalg.expm(aug)
        y0 = np.array([z0, z1, 1.0])
        out, mean = ex[:3, :3] @ y0, ex[:3, 3:] @ y0
        return complex(out[0]), complex(out[1]), complex(mean[0]), complex(mean[1])

    def modal(self, rate: float) -> tuple[tuple[complex, ...], tuple[complex, ...], complex, float] | None:
        """The arguments of :func:`step_modal` at an input rate but the state, command and detuning.

        :param rate: input rate Omega [rad/s]
        :returns: (modal scalars, P, c, 1 / (2 omega)); None where M0 + N is (nearly) defective
        """
        self._prepare(rate)
        return None if self._scalars is None else (self._scalars, self._p, self._c, self._half_inv_omega)


def forced(pv: tuple[complex, ...], c0: complex, half_inv_omega: float, w0: complex, w1: complex, nu: float
           ) -> tuple[complex, complex]:
    """g = G w of (A3): G = c0 [(1 - nu / 2 omega) I + P].

    :param pv: P of (A3), row-major
    :param c0: i / (2 omega)
    :param half_inv_omega: 1 / (2 omega) [s/rad]
    :param w0: forcer amplitudes Fxc + i Fxs
    :param w1: forcer amplitudes Fyc + i Fys
    :param nu: NCO detuning [rad/s]
    :returns: (g0, g1)
    """
    p00, p01, p10, p11 = pv
    c = c0 * (1.0 - nu * half_inv_omega)
    return c * w0 + c0 * (p00 * w0 + p01 * w1), c * w1 + c0 * (p10 * w0 + p11 * w1)


def step_modal(sc: tuple[complex, ...], pv: tuple[complex, ...], c0: complex, half_inv_omega: float, h: float,
               z0: complex, z1: complex, w0: complex, w1: complex, nu: float
               ) -> tuple[complex, complex, complex, complex]:
    """:meth:`Propagator.step_mean2` through the eigendecomposition M0 + N = V diag(lam) V^-1.

    The modal step of docs/equations.md, section 4.3.  Python complex scalars (the node) or compiled by
    numba (the campaign kernel, ``hrg_rig.kernel``), the same operations.

    :param sc: (lam0, lam1, V row-major, V^-1 row-major) of M0 + N
    :param pv: P of (A3), row-major
    :param c0: i / (2 omega)
    :param half_inv_omega: 1 / (2 omega) [s/rad]
    :param h: cycle length [s]
    :param z0: state, x axis
    :param z1: state, y axis
    :param w0: forcer amplitudes Fxc + i Fxs
    :param w1: forcer amplitudes Fyc + i Fys
    :param nu: NCO detuning [rad/s]
    :returns: (z0, z1) at the end of the cycle, then (mean0, mean1), z's mean over it
    """
    g0, g1 = forced(pv, c0, half_inv_omega, w0, w1, nu)
    l0, l1, v00, v01, v10, v11, i00, i01, i10, i11 = sc
    inu = 1j * nu
    x0 = (l0 + inu) * h
    x1 = (l1 + inu) * h
    e0, p0, e1, p1 = modal_exponentials(x0, x1)
    q0, q1 = _phi2(x0, p0), _phi2(x1, p1)
    a0, a1 = i00 * z0 + i01 * z1, i10 * z0 + i11 * z1  # modal coordinates of z(0) and of g
    b0, b1 = i00 * g0 + i01 * g1, i10 * g0 + i11 * g1
    m0 = e0 * a0 + h * p0 * b0
    m1 = e1 * a1 + h * p1 * b1
    n0 = p0 * a0 + h * q0 * b0
    n1 = p1 * a1 + h * q1 * b1
    return v00 * m0 + v01 * m1, v10 * m0 + v11 * m1, v00 * n0 + v01 * n1, v10 * n0 + v11 * n1


def rotated(z0: complex, z1: complex, alpha: float) -> tuple[complex, complex]:
    """The state with its vibration pattern turned by ``alpha`` about the case: the x/y rotation
    [[cos, -sin], [sin, cos]] on the envelope (theta + alpha; E, Q, delta-phi kept).  An input rate Omega held
    over a time t turns an isotropic resonator's pattern by -k Omega t (the k Omega J of (A1)): the rate noise's
    step (docs/equations.md, section 7.1).  Python complex scalars, compiled by numba as it stands.

    :param z0: state, x axis
    :param z1: state, y axis
    :param alpha: the angle [rad]
    :returns: the turned (z0, z1)
    """
    c, s = math.cos(alpha), math.sin(alpha)
    return c * z0 - s * z1, s * z0 + c * z1


def modal_exponentials(x0: complex, x1: complex) -> tuple[complex, complex, complex, complex]:
    """exp(x) and expm1(x)/x of both modal exponents.

    numpy's IEEE results where Python's math raises (non-finite or huge exponents; compiled, math does not
    raise and gives the same).

    :param x0: the first modal exponent (lam0 + i nu) h
    :param x1: the second
    :returns: (e0, p0, e1, p1)
    """
    try:
        return modal_exponentials_math(x0, x1)
    except (OverflowError, ValueError):
        return _exp(x0), _phi1_scalar(x0), _exp(x1), _phi1_scalar(x1)


def modal_exponentials_math(x0: complex, x1: complex) -> tuple[complex, complex, complex, complex]:
    """:func:`modal_exponentials` in Python's math: _exp and _phi1_scalar inlined (the same operations).

    :param x0: the first modal exponent
    :param x1: the second
    :returns: (e0, p0, e1, p1)
    :raises OverflowError: where Python's math does (a huge exponent)
    :raises ValueError: where Python's math does (a non-finite exponent)
    """
    re, im = x0.real, x0.imag
    r, co, si, a = math.exp(re), math.cos(im), math.sin(im), math.sin(im / 2)
    e0 = complex(r * co, r * si)
    p0 = complex(math.expm1(re) * co - 2 * a * a, r * si) / x0 if abs(x0) > 1e-300 else 1 + 0j
    re, im = x1.real, x1.imag
    r, co, si, a = math.exp(re), math.cos(im), math.sin(im), math.sin(im / 2)
    e1 = complex(r * co, r * si)
    p1 = complex(math.expm1(re) * co - 2 * a * a, r * si) / x1 if abs(x1) > 1e-300 else 1 + 0j
    return e0, p0, e1, p1


# Below this |x| phi2 is taken from its series (error < x^4/720 < 2e-15); above, (phi1 - 1)/x loses at most
# eps/|x| ~ 2e-13 to cancellation.
PHI2_SERIES_BELOW = 1e-3


def _phi2(x: complex, phi1: complex) -> complex:
    """(expm1(x)/x - 1)/x = 1/2 + x/6 + x^2/24 + ..., given phi1(x) = expm1(x)/x."""
    if abs(x) < PHI2_SERIES_BELOW:
        return 0.5 + x * (1.0 / 6.0 + x * (1.0 / 24.0 + x / 120.0))
    return (phi1 - 1.0) / x


def _exp(x: complex) -> complex:
    """exp of a complex argument, as npy_cexp for finite x: exp(re) (cos im + i sin im)."""
    try:
        r = math.exp(x.real)
        return complex(r * math.cos(x.imag), r * math.sin(x.imag))
    except (OverflowError, ValueError):  # non-finite or huge arguments: numpy's IEEE results
        return complex(np.exp(x))


def _phi1_scalar(x: complex) -> complex:
    """expm1(x)/x, continuous at 0; complex expm1 as numpy's nc_expm1."""
    if abs(x) > 1e-300:
        try:
            a = math.sin(x.imag / 2)
            em1 = complex(math.expm1(x.real) * math.cos(x.imag) - 2 * a * a, math.exp(x.real) * math.sin(x.imag))
        except (OverflowError, ValueError):
            em1 = complex(np.expm1(x))
        return em1 / x
    return 1 + 0j


def state_from_slow(E: float, Q: float, theta: float, dphi: float) -> np.ndarray:
    """The state of given slow variables: the inverse of the readout conventions (docs/equations.md, section 2).

    a^2 + q^2 = E, 2 a q = Q, and
    Cx = a cos(th) cos(dp) + q sin(th) sin(dp),  Sx = a cos(th) sin(dp) - q sin(th) cos(dp),
    Cy = a sin(th) cos(dp) - q cos(th) sin(dp),  Sy = a sin(th) sin(dp) + q cos(th) cos(dp).

    :param E: energy
    :param Q: quadrature, |Q| <= E
    :param theta: pattern angle [rad]
    :param dphi: phase error delta-phi [rad]
    :returns: z, complex (2,)
    :raises ValueError: unless E >= |Q| >= 0
    """
    if not (E >= 0 and abs(Q) <= E):
        raise ValueError(f"need E >= |Q| >= 0, got E={E!r}, Q={Q!r}")
    a = 0.5 * (math.sqrt(E + Q) + math.sqrt(E - Q))
    q = 0.5 * (math.sqrt(E + Q) - math.sqrt(E - Q))
    ct, st, cd, sd = math.cos(theta), math.sin(theta), math.cos(dphi), math.sin(dphi)
    cx = a * ct * cd + q * st * sd
    sx = a * ct * sd - q * st * cd
    cy = a * st * cd - q * ct * sd
    sy = a * st * sd + q * ct * cd
    return np.array([cx + 1j * sx, cy + 1j * sy])


def demodulated(z: np.ndarray) -> tuple[float, float, float, float]:
    """The demodulated signals of a state.

    :param z: state, complex (2,)
    :returns: (Cx, Sx, Cy, Sy)
    """
    return float(z[0].real), float(z[0].imag), float(z[1].real), float(z[1].imag)
