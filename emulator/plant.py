"""Averaged (slow-varying) HRG resonator in demodulated coordinates, stepped exactly.

Derivation, from eq. 3 of Pi & Bang (2013) by the method of averaging (Lynch 1995)
-------------------------------------------------------------------------------
The emulator's reference oscillator (NCO) has phase phi with rate omega_ref = omega + nu, nu the
detuning [rad/s].  Write the two modal coordinates of eq. 3 in osculating form

    x  = Cx cos(phi) + Sx sin(phi),     x' = omega_ref (-Cx sin(phi) + Sx cos(phi))
    y  = Cy cos(phi) + Sy sin(phi),     y' = omega_ref (-Cy sin(phi) + Sy cos(phi))

and the forcer inputs as fx = Fxc cos(phi) + Fxs sin(phi), fy = Fyc cos(phi) + Fys sin(phi).  Substituting
into eq. 3 and averaging over one carrier period gives a linear system in (Cx, Sx, Cy, Sy) whose 2x2
blocks all have the form alpha*I + beta*J (J the quarter-turn), i.e. complex numbers.  With
z = [Cx + i Sx, Cy + i Sy] and w = [Fxc + i Fxs, Fyc + i Fys]:

    z' = (i nu I + M0) z + (i / (2 omega)) w                                              (A1)

    M0 = [[-1/tau - tau_c/2 + i omega_c/2,    k Omega - tau_s/2 + i omega_s/2],
          [-k Omega - tau_s/2 + i omega_s/2,  -1/tau + tau_c/2 - i omega_c/2]]

with omega_c, omega_s, tau_c, tau_s of eq. 4 and first-order averaging (terms of relative size nu/omega
and Delta omega/omega dropped).  In the slow variables E, Q, theta, delta-phi (conventions of
``hrg_wire.conventions``) (A1) gives eq. 5 with the corrections listed in shared/docs/equations.md:

    E'  = -2E/tau - (tau_c cos2th + tau_s sin2th) sqrt(E^2-Q^2) - (a/omega) f_as cos dphi
          + (q/omega)(f_qc cos dphi + f_qs sin dphi)
    Q'  = -2Q/tau + (-omega_c sin2th + omega_s cos2th) sqrt(E^2-Q^2)
          + (a/omega)(f_qc cos dphi + f_qs sin dphi) - (q/omega) f_as cos dphi
    th' = -k Omega + (tau_c sin2th - tau_s cos2th) E / (2 sqrt) + (omega_c cos2th + omega_s sin2th) Q / (2 sqrt)
          + q f_as sin dphi / (2 omega sqrt) - a (f_qs cos dphi - f_qc sin dphi) / (2 omega sqrt)
    dphi' = nu + (omega_c cos2th + omega_s sin2th) E / (2 sqrt) + (tau_c sin2th - tau_s cos2th) Q / (2 sqrt)
          + a f_as sin dphi / (2 omega sqrt) - q (f_qs cos dphi - f_qc sin dphi) / (2 omega sqrt)

Second order in the small rates (what the plant steps)
-------------------------------------------------------
Write eq. 3 as s'' + D s' + K s = f for s = (x, y), with J = [[0, 1], [-1, 0]],

    D = (2/tau) I + T - 2 k Omega J,   T = [[tau_c, tau_s], [tau_s, -tau_c]]
    K = omega^2 I - omega W,           W = [[omega_c, omega_s], [omega_s, -omega_c]]        (W^2 = Delta omega^2 I)

and the demodulated amplitudes as the complex envelope of the displacements, s = Re(z e^{-i phi}),
f = Re(w e^{-i phi}) (Re((C + i S) e^{-i phi}) = C cos phi + S sin phi).  The complex response z e^{-i phi}
of eq. 3 to w e^{-i phi}, phi' = omega_ref, gives

    z'' + (D - 2 i omega_ref) z' + (K - omega_ref^2 I - i omega_ref D) z = w                    (B1)

and its slow solutions (the two modes near the carrier, w held) are z' = M z + G w with

    M^2 + (D - 2 i omega_ref) M + K - omega_ref^2 I - i omega_ref D = 0,   G = (M + D - 2 i omega_ref I)^-1  (B2)

(substitute z' = M z + G w into (B1)).  Iterating M = (i / 2 omega_ref) (omega_ref^2 - omega^2 + omega W
- M^2 - D M) - D/2 from M = i nu I - D/2 + i W/2, with eps the size of Delta omega, 1/tau, Delta(1/tau),
k Omega and nu (all << omega), gives to second order (the nu^2/omega and nu W/omega terms cancel):

    M = i nu I + M0 + N + O(eps^3 / omega^2),     M0 = -D/2 + i W/2  (the M0 of (A1))
    N = (i / 8 omega) (D^2 + W^2) + (1 / 8 omega) (D W - W D)                                   (A2)
    G = (i / 2 omega) [(1 - nu / 2 omega) I + (W - i D) / (4 omega)] + O(eps^2 / omega^3)         (A3)

with D^2 + W^2 = (4/tau^2 + Delta(1/tau)^2 + Delta omega^2 - 4 k^2 Omega^2) I + (4/tau) T - (8 k Omega/tau) J
and D W - W D = 2 (tau_c omega_s - tau_s omega_c) J - 2 k Omega (J W - W J).  So N holds

- a common frequency pull of both modes by -(Delta omega^2 + Delta(1/tau)^2 + 4/tau^2 - 4 k^2 Omega^2) / (8 omega)
  (1.06e-4 rad/s at Table 1, 9.5e-4 rad/s at a 3 Hz split): the PLL follows it;
- an apparent input rate, r J with k Omega_apparent = r = (tau_c omega_s - tau_s omega_c) / (4 omega)
  = Delta omega Delta(1/tau) sin 2(theta_omega - theta_tau) / (4 omega): the pattern drifts by theta' = -r,
  2.69e-7 rad/s = 0.056 deg/h at Table 1, proportional to the split (this is what the carrier model showed
  beyond the first-order model: tests/test_plant.py);
- (i / 2 omega tau) T: the damping split detunes the axes (5e-8 rad/s at Q = 2e4);
- under rotation, -(k Omega / 4 omega)(J W - W J) - (i k Omega / omega tau) J: a damping anisotropy
  k Omega Delta omega / (2 omega) along the split's axes (1e-4 1/s at 100 deg/s and 3 Hz) and a detuning.

G adds to the forcer's 1/(2 omega) a relative (W - i D)/(4 omega) - nu/(2 omega): the forcer acts more
strongly along the axis of the higher mode, by Delta omega/(4 omega) (3.4e-5 at Table 1).  z in (A2)-(A3)
is the envelope of the displacements x, y alone: what a demodulator fitting x_j = Cx cos phi_j + Sx sin phi_j
to samples of x delivers (:mod:`.carrier`).  (The osculating amplitudes of x and x'/omega_ref are
(I + i M / 2 omega_ref) z, a map that commutes with M: same generator, amplitudes Delta omega/(4 omega) apart.)
Against the exact solvent of (B2), from the eigenvectors of eq. 3, M is right to 8e-9 rad/s at a 1 Hz split and
1.9e-7 rad/s at 3 Hz (the third-order split correction Delta omega^3/(16 omega^2)), G to 2e-9 (1 Hz) and 2e-8
(3 Hz) relative (tests/test_plant.py).  Left out: those third-order terms, and the 2 phi ripple that
averaging removes (the carrier model's demodulator rejects it).

Exact step
----------
For inputs (w, nu) held over a cycle of length h, (A2) is linear with constant coefficients, so one cycle
is  z(h) = exp(M h) z(0) + (integral_0^h exp(M s) ds) g,  M = i nu I + M0 + N,  g = G w of (A3).
i nu I commutes with M0 + N, so with the eigendecomposition M0 + N = V diag(lam) V^-1 (computed once per
input rate Omega) both terms are V diag(.) V^-1 with exp((lam + i nu) h) and h phi1((lam + i nu) h),
phi1(x) = expm1(x)/x.  Where M0 + N is (nearly) defective -- V ill-conditioned, e.g. at a lock-in rate --
the step falls back to scipy.linalg.expm of the augmented matrix [[M, g], [0, 0]] h.

The modal step runs on Python complex scalars (:func:`step_modal`): for 2x2 blocks numpy's
per-call overhead (array creation, ufunc dispatch, matmul) is ~4x the arithmetic.  exp and expm1 of a
complex argument use numpy's own formulas (npy_cexp, nc_expm1) and the products are taken in the order of
the numpy expression, so the two agree to rounding (~1e-15 relative per step; numpy's SIMD complex
multiply fuses multiply-adds where the CPU has FMA, plain IEEE arithmetic here does not, which also makes
the result independent of the CPU).

Everything is SI: rad/s, 1/s, s.  The state is passed in and returned (no hidden state), so a chunked
run equals a whole one.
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
        """Table-1 units: Hz, Hz, quality factor, 1/s, degrees (see shared/docs/equations.md)."""
        omega = 2.0 * math.pi * omega_hz
        return cls(omega=omega, inv_tau=omega / (2.0 * q_factor), split=2.0 * math.pi * split_hz,
                   theta_omega=math.radians(theta_omega_deg), damping_split=damping_split_per_s,
                   theta_tau=math.radians(theta_tau_deg), k=angular_gain)

    # Imperfection parameters of eq. 4 (with 2 theta, as the simulations of section 5 use).
    @property
    def omega_c(self) -> float:
        return self.split * math.cos(2.0 * self.theta_omega)

    @property
    def omega_s(self) -> float:
        return self.split * math.sin(2.0 * self.theta_omega)

    @property
    def tau_c(self) -> float:
        return self.damping_split * math.cos(2.0 * self.theta_tau)

    @property
    def tau_s(self) -> float:
        return self.damping_split * math.sin(2.0 * self.theta_tau)


J = np.array([[0.0, 1.0], [-1.0, 0.0]])  # the quarter-turn of (A2)


def _axes(p: PlantParams, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """D and W of eq. 3 written as s'' + D s' + K s = f, K = omega^2 I - omega W (module docstring)."""
    T = np.array([[p.tau_c, p.tau_s], [p.tau_s, -p.tau_c]])
    W = np.array([[p.omega_c, p.omega_s], [p.omega_s, -p.omega_c]])
    return 2.0 * p.inv_tau * np.eye(2) + T - 2.0 * p.k * rate * J, W


def generator(p: PlantParams, rate: float) -> np.ndarray:
    """M0 + N of (A2) for input rate Omega = ``rate`` [rad/s]: the averaged eq. 3, to second order, without
    the NCO detuning (which adds i nu I)."""
    D, W = _axes(p, rate)
    m0 = -0.5 * D + 0.5j * W
    n = (0.125j / p.omega) * (D @ D + W @ W) + (0.125 / p.omega) * (D @ W - W @ D)
    return m0 + n


def forcing(p: PlantParams, rate: float) -> np.ndarray:
    """P of (A3): G = (i / 2 omega) [(1 - nu / 2 omega) I + P], P = (W - i D) / (4 omega)."""
    D, W = _axes(p, rate)
    return (W - 1j * D) / (4.0 * p.omega)


def derivative(p: PlantParams, z: np.ndarray, w: np.ndarray, nu: float, rate: float) -> np.ndarray:
    """Right-hand side of (A2)-(A3): dz/dt for state z, forcer amplitudes w, detuning nu [rad/s], rate [rad/s]."""
    w = np.asarray(w, complex)
    g = (0.5j / p.omega) * ((1.0 - nu / (2.0 * p.omega)) * w + forcing(p, rate) @ w)
    return (generator(p, rate) + 1j * nu * np.eye(2)) @ z + g


class Propagator:
    """Exact one-cycle propagator of (A2)-(A3) for a cycle of ``h`` seconds.

    Holds only caches (eigendecompositions per input rate); the state goes in and out of :meth:`step`.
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
        """State after one cycle with forcer amplitudes ``w`` and detuning ``nu`` [rad/s] held.

        z, w: complex arrays of shape (2,) as in (A2).  Returns a new array.
        """
        w = np.asarray(w, complex)
        return np.array(self.step2(complex(z[0]), complex(z[1]), complex(w[0]), complex(w[1]), nu, rate))

    def step2(self, z0: complex, z1: complex, w0: complex, w1: complex, nu: float, rate: float = 0.0
              ) -> tuple[complex, complex]:
        """:meth:`step` on scalars: z = (z0, z1), w = (w0, w1); returns the new (z0, z1)."""
        return self.step_mean2(z0, z1, w0, w1, nu, rate)[:2]

    def step_mean2(self, z0: complex, z1: complex, w0: complex, w1: complex, nu: float, rate: float = 0.0
                   ) -> tuple[complex, complex, complex, complex]:
        """:meth:`step2` and the mean of z over the cycle: (z0, z1) at its end, then (mean0, mean1).

        The mean is (1/h) int_0^h z dt = phi1(M h) z(0) + h phi2(M h) g, phi2(x) = (expm1(x)/x - 1)/x: what a
        demodulator averaging over the cycle delivers (:mod:`.gyro`)."""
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
        """The arguments of :func:`step_modal` at input rate ``rate`` [rad/s] but the state, command and
        detuning: (modal scalars, P, c, 1 / (2 omega)); None where M0 + N is (nearly) defective."""
        self._prepare(rate)
        return None if self._scalars is None else (self._scalars, self._p, self._c, self._half_inv_omega)


def forced(pv: tuple[complex, ...], c0: complex, half_inv_omega: float, w0: complex, w1: complex, nu: float
           ) -> tuple[complex, complex]:
    """g = G w of (A3): G = c0 [(1 - nu / 2 omega) I + P], c0 = i / (2 omega), P = ``pv`` row-major."""
    p00, p01, p10, p11 = pv
    c = c0 * (1.0 - nu * half_inv_omega)
    return c * w0 + c0 * (p00 * w0 + p01 * w1), c * w1 + c0 * (p10 * w0 + p11 * w1)


def step_modal(sc: tuple[complex, ...], pv: tuple[complex, ...], c0: complex, half_inv_omega: float, h: float,
               z0: complex, z1: complex, w0: complex, w1: complex, nu: float
               ) -> tuple[complex, complex, complex, complex]:
    """:meth:`Propagator.step_mean2` through the eigendecomposition M0 + N = V diag(lam) V^-1: ``sc`` =
    (lam0, lam1, V row-major, V^-1 row-major) (module docstring, "Exact step").  Python complex scalars
    (the node) or compiled by numba (the campaign kernel, :mod:`.vector`), the same operations."""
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


def modal_exponentials(x0: complex, x1: complex) -> tuple[complex, complex, complex, complex]:
    """exp(x) and expm1(x)/x of both modal exponents: (e0, p0, e1, p1); numpy's IEEE results where Python's
    math raises (non-finite or huge exponents; compiled, math does not raise and gives the same)."""
    try:
        return modal_exponentials_math(x0, x1)
    except (OverflowError, ValueError):
        return _exp(x0), _phi1_scalar(x0), _exp(x1), _phi1_scalar(x1)


def modal_exponentials_math(x0: complex, x1: complex) -> tuple[complex, complex, complex, complex]:
    """:func:`modal_exponentials` in Python's math: _exp and _phi1_scalar inlined (the same operations)."""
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
    """z for given energy E, quadrature Q (|Q| < E), pattern angle theta [rad] and phase delta-phi [rad].

    Inverse of the readout conventions: a^2 + q^2 = E, 2 a q = Q, and
    Cx = a cos(th) cos(dp) + q sin(th) sin(dp),  Sx = a cos(th) sin(dp) - q sin(th) cos(dp),
    Cy = a sin(th) cos(dp) - q cos(th) sin(dp),  Sy = a sin(th) sin(dp) + q cos(th) cos(dp).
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
    """(Cx, Sx, Cy, Sy) of state z."""
    return float(z[0].real), float(z[0].imag), float(z[1].real), float(z[1].imag)
