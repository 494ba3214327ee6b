"""The averaged plant (A1) against the carrier-resolved model of eq. 3 (Pi & Bang 2013).

This is an independent check of the averaging in ``emulator/hrg_emulator/plant.py``: eq. 3 is integrated here at
the carrier, demodulated with the osculating transform on the NCO phase, and compared with the exact
steps of :class:`~hrg_emulator.plant.Propagator`.  The carrier comparisons use neither ``plant.generator``
nor ``plant.derivative``; the carrier model is written out from the paper.  (The second-order terms of
(A2)-(A3) against the exact slow dynamics of eq. 3: ``tests/test_plant.py``.)

Choice of carrier.  The Table-1 carrier (7412 Hz) is used.  First-order averaging leaves a zero-mean
ripple at 2 phi of relative size ~ c / (2 omega) (c below), while the imperfection effects we want to
resolve grow like (rate) * T; the integration cost grows like the number of carrier periods
omega T / (2 pi).  Their ratio depends only on that number of periods, not on the carrier, and the
second-order secular drift (~ c^2 T / (2 omega)) is smallest at the highest carrier, so a lower carrier
would buy nothing here.  0.3 s (2224 periods) resolves even the smallest imperfection, tau_s = -0.004
1/s, by ~6x the tolerance and takes ~4 s per carrier run.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hrg_emulator import plant
from hrg_emulator.plant import PlantParams, Propagator
from hrg_wire import conventions

TABLE1 = PlantParams.from_table(omega_hz=7412, split_hz=1.0, q_factor=1e5, damping_split_per_s=-0.02334,
                                theta_omega_deg=-5, theta_tau_deg=5, angular_gain=0.3)

WINDOW_S = 0.3          # integration window of the carrier model
N_SAMPLES = 1000        # Propagator steps (= comparison points) over the window
PHI0 = 0.7              # NCO phase at t = 0 [rad]; (A1) must not depend on it
RTOL, ATOL = 1e-11, 1e-13
MAX_STEP_PERIODS = 1 / 8  # DOP853 max_step as a fraction of the carrier period

# Tolerance of averaged vs carrier (relative to |z(0)|).
#   The carrier solution, demodulated with the osculating transform, is z_c = zeta + u(zeta, phi) where
#   u = N conj(zeta) e^{2 i phi} / (2 i omega_r) + O(eps^2) is the first-order averaging ripple and zeta
#   obeys (A1) up to second order.  N collects the coefficients of conj(z) e^{2 i phi}, of magnitude at most
#   c = Delta omega/2 + |nu| + 1/tau + |Delta(1/tau)|/2 + k|Omega| + |w| / (2 omega |z|).
#   Both runs start at the same z, so z_c - z_avg = u(t) - e^{M t} u(0) + drift, bounded by c / omega_r
#   (twice the ripple amplitude) plus T times a secular rate: the second-order terms, ~ c^2 / (2 omega),
#   and the terms (A1) drops by construction (relative size nu/omega): nu (|nu|/2 + Delta omega/2) / omega
#   for the detuning and the omega/omega_r factor on the split, |nu| |w| / (2 omega^2 |z|) on the forcing.
#   AVERAGING_SAFETY covers the crudeness of these estimates (magnitudes added, not vector-summed).
#   At Table 1 this is O(Delta omega / omega) = 1.35e-4: 1.6e-4 (free) and 8.3e-4 (forced, see below, where
#   c ~ 8 1/s is dominated by nu and the split); measured 6.7e-5 and 1.5e-4.
AVERAGING_SAFETY = 1.5


def averaging_tolerance(p: PlantParams, z0: np.ndarray, w: np.ndarray, nu: float, rate: float, T: float) -> float:
    omega_r = p.omega + nu
    zn = float(np.linalg.norm(z0))
    fw = float(np.linalg.norm(w)) / (2 * p.omega * zn)
    c = p.split / 2 + abs(nu) + p.inv_tau + abs(p.damping_split) / 2 + abs(p.k * rate) + fw
    ripple = c / omega_r
    drift = c * c / (2 * omega_r) + abs(nu) * (abs(nu) / 2 + p.split / 2) / p.omega + abs(nu) * fw / p.omega
    return AVERAGING_SAFETY * (ripple + drift * T)


def carrier_solution(p: PlantParams, z0: np.ndarray, w: np.ndarray, nu: float, rate: float,
                     t: np.ndarray) -> np.ndarray:
    """Integrate eq. 3 at the carrier from the state whose osculating amplitudes are z0; demodulated z(t).

    NCO phase phi(t) = PHI0 + (omega + nu) t; fx = Fxc cos(phi) + Fxs sin(phi), fy likewise;
    Cx = x cos(phi) - (x'/omega_r) sin(phi), Sx = x sin(phi) + (x'/omega_r) cos(phi), same for y.
    """
    W, wr = p.omega, p.omega + nu
    wc, ws, tc, ts = p.omega_c, p.omega_s, p.tau_c, p.tau_s
    two_k_om = 2 * p.k * rate
    # state s = (x1, y1, x2, y2), eq. 3 of the paper
    A = np.array([
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [-(W * W - W * wc), W * ws, -(2 * p.inv_tau + tc), two_k_om - ts],
        [W * ws, -(W * W + W * wc), -(two_k_om + ts), -(2 * p.inv_tau - tc)],
    ])
    fxc, fxs, fyc, fys = w[0].real, w[0].imag, w[1].real, w[1].imag

    def rhs(tt, s):
        ph = PHI0 + wr * tt
        c, sn = math.cos(ph), math.sin(ph)
        d = A @ s
        d[2] += fxc * c + fxs * sn
        d[3] += fyc * c + fys * sn
        return d

    c0, s0 = math.cos(PHI0), math.sin(PHI0)
    cx, sx, cy, sy = z0[0].real, z0[0].imag, z0[1].real, z0[1].imag
    y0 = [cx * c0 + sx * s0, cy * c0 + sy * s0, wr * (-cx * s0 + sx * c0), wr * (-cy * s0 + sy * c0)]
    sol = solve_ivp(rhs, (t[0], t[-1]), y0, method="DOP853", rtol=RTOL, atol=ATOL,
                    max_step=MAX_STEP_PERIODS * 2 * math.pi / wr, t_eval=t)
    assert sol.success, sol.message
    ph = PHI0 + wr * sol.t
    cph, sph = np.cos(ph), np.sin(ph)
    x, y, xd, yd = sol.y
    zx = (x * cph - xd / wr * sph) + 1j * (x * sph + xd / wr * cph)
    zy = (y * cph - yd / wr * sph) + 1j * (y * sph + yd / wr * cph)
    return np.stack([zx, zy], axis=1)


def averaged_solution(p: PlantParams, z0: np.ndarray, w: np.ndarray, nu: float, rate: float, h: float,
                      n: int) -> np.ndarray:
    prop = Propagator(p, h)
    out = np.empty((n + 1, 2), complex)
    out[0] = z = np.asarray(z0, complex)
    for i in range(n):
        z = prop.step(z, w, nu, rate)
        out[i + 1] = z
    return out


def rel_max_dev(za: np.ndarray, zb: np.ndarray, z0: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(za - zb, axis=1)) / np.linalg.norm(z0))


@dataclasses.dataclass
class Case:
    p: PlantParams
    z0: np.ndarray
    w: np.ndarray
    nu: float
    rate: float
    h: float
    n: int
    carrier: np.ndarray
    tol: float

    def averaged(self, p=None, w=None, nu=None, rate=None) -> np.ndarray:
        return averaged_solution(self.p if p is None else p, self.z0, self.w if w is None else w,
                                 self.nu if nu is None else nu, self.rate if rate is None else rate,
                                 self.h, self.n)

    def dev(self, **kw) -> float:
        return rel_max_dev(self.carrier, self.averaged(**kw), self.z0)


def _make_case(w, nu, rate) -> Case:
    z0 = plant.state_from_slow(E=0.1, Q=0.01, theta=0.3, dphi=0.1)
    h = WINDOW_S / N_SAMPLES
    t = np.arange(N_SAMPLES + 1) * h
    zc = carrier_solution(TABLE1, z0, w, nu, rate, t)
    return Case(TABLE1, z0, w, nu, rate, h, N_SAMPLES, zc,
                averaging_tolerance(TABLE1, z0, w, nu, rate, WINDOW_S))


@pytest.fixture(scope="module")
def free_case() -> Case:
    return _make_case(np.zeros(2, complex), 0.0, 0.0)


# Forced: |w| / (2 omega) ~ a / tau, i.e. a forcer that can hold the amplitude against damping, with cos and
# sin parts on both axes so that a wrong forcing phase or axis would show.
A0 = math.sqrt(0.1)
W_FORCED = 2 * TABLE1.omega * A0 * TABLE1.inv_tau * np.array([0.3 + 1.0j, -0.5 + 0.4j])
NU_FORCED = 2 * math.pi * 0.7
RATE_FORCED = math.radians(30.0)


@pytest.fixture(scope="module")
def forced_case() -> Case:
    return _make_case(W_FORCED, NU_FORCED, RATE_FORCED)


# ---------------------------------------------------------------------------------------------------------
# 1. free decay with imperfections

def test_free_decay_matches_carrier(free_case):
    c = free_case
    assert c.tol < 2 * TABLE1.split / TABLE1.omega  # the tolerance is O(split/omega)
    err = c.dev()
    assert err < c.tol, f"averaged vs carrier: {err:.3e} > tol {c.tol:.3e}"


def test_free_decay_imperfections_matter(free_case):
    c = free_case
    # the imperfections change the state by far more than the tolerance over the window ...
    ideal = dataclasses.replace(TABLE1, split=0.0, damping_split=0.0)
    assert c.dev(p=ideal) > 100 * c.tol
    # ... and so does the damping split alone
    no_tau = dataclasses.replace(TABLE1, damping_split=0.0)
    assert c.dev(p=no_tau) > 10 * c.tol


def _flipped(p: PlantParams, which: str) -> PlantParams:
    """p with exactly one of omega_c, omega_s, tau_c, tau_s negated, through the axis angles."""
    if which == "omega_c":
        q = dataclasses.replace(p, theta_omega=math.pi / 2 - p.theta_omega)
    elif which == "omega_s":
        q = dataclasses.replace(p, theta_omega=-p.theta_omega)
    elif which == "tau_c":
        q = dataclasses.replace(p, theta_tau=math.pi / 2 - p.theta_tau)
    else:
        q = dataclasses.replace(p, theta_tau=-p.theta_tau)
    for name in ("omega_c", "omega_s", "tau_c", "tau_s"):
        sign = -1.0 if name == which else 1.0
        assert getattr(q, name) == pytest.approx(sign * getattr(p, name), rel=1e-12, abs=1e-15)
    return q


@pytest.mark.parametrize("which", ["omega_c", "omega_s", "tau_c", "tau_s"])
def test_sign_flip_is_detected(free_case, which):
    c = free_case
    dev = c.dev(p=_flipped(TABLE1, which))
    # the smallest, tau_s = -0.004 1/s, gives 1.0e-3 over 0.3 s against tol 1.6e-4
    assert dev > 3 * c.tol, f"flipping {which} moves the averaged run by only {dev:.3e} (tol {c.tol:.3e})"


# ---------------------------------------------------------------------------------------------------------
# 2. forced, detuned, rotating

def test_forced_matches_carrier(forced_case):
    c = forced_case
    err = c.dev()
    assert err < c.tol, f"averaged vs carrier: {err:.3e} > tol {c.tol:.3e}"


@pytest.mark.parametrize("variant", ["no force", "-w", "i w", "conj w", "x<->y w", "no detuning", "-nu",
                                     "no rate", "-rate"])
def test_forced_inputs_matter(forced_case, variant):
    """Each input's effect (and sign/phase) is resolved: a wrong coupling would not pass the match above."""
    c = forced_case
    kw = {
        "no force": dict(w=np.zeros(2, complex)),
        "-w": dict(w=-c.w),
        "i w": dict(w=1j * c.w),
        "conj w": dict(w=np.conj(c.w)),
        "x<->y w": dict(w=c.w[::-1].copy()),
        "no detuning": dict(nu=0.0),
        "-nu": dict(nu=-c.nu),
        "no rate": dict(rate=0.0),
        "-rate": dict(rate=-c.rate),
    }[variant]
    assert c.dev(**kw) > 10 * c.tol


# ---------------------------------------------------------------------------------------------------------
# 3. slow-variable equations of docs/equations.md, section 4.1, against finite differences of Propagator steps

def _slow(z: np.ndarray) -> tuple[float, float, float, float]:
    v = conventions.slow_variables(*plant.demodulated(z))
    return v.E, v.Q, conventions.pattern_angle(v), conventions.phase_error(v)


def _docstring_rates(p: PlantParams, E, Q, th, dp, f_as, f_qc, f_qs, nu, rate):
    """Terms of E', Q', theta', dphi' as written in docs/equations.md, section 4.1 (lists, summed by caller)."""
    sq = math.sqrt(E * E - Q * Q)
    a = 0.5 * (math.sqrt(E + Q) + math.sqrt(E - Q))
    q = 0.5 * (math.sqrt(E + Q) - math.sqrt(E - Q))
    W = p.omega
    c2, s2, cd, sd = math.cos(2 * th), math.sin(2 * th), math.cos(dp), math.sin(dp)
    wc, ws, tc, ts = p.omega_c, p.omega_s, p.tau_c, p.tau_s
    dE = [-2 * E * p.inv_tau, -tc * c2 * sq, -ts * s2 * sq, -(a / W) * f_as * cd,
          (q / W) * f_qc * cd, (q / W) * f_qs * sd]
    dQ = [-2 * Q * p.inv_tau, -wc * s2 * sq, ws * c2 * sq, (a / W) * f_qc * cd, (a / W) * f_qs * sd,
          -(q / W) * f_as * cd]
    dth = [-p.k * rate, tc * s2 * E / (2 * sq), -ts * c2 * E / (2 * sq), wc * c2 * Q / (2 * sq),
           ws * s2 * Q / (2 * sq), q * f_as * sd / (2 * W * sq), -a * f_qs * cd / (2 * W * sq),
           a * f_qc * sd / (2 * W * sq)]
    ddp = [nu, wc * c2 * E / (2 * sq), ws * s2 * E / (2 * sq), tc * s2 * Q / (2 * sq), -ts * c2 * Q / (2 * sq),
           a * f_as * sd / (2 * W * sq), -q * f_qs * cd / (2 * W * sq), q * f_qc * sd / (2 * W * sq)]
    return dE, dQ, dth, ddp


# Central difference with h = 1e-4 s: truncation ~ (h * rate)^2 / 6 with rates up to ~5 rad/s, ~4e-8;
# measured <= 4e-7 of the scale (sum of the terms' magnitudes; scales as h^2, 4e-5 at h = 1e-3).  A looser
# 1e-4 would not resolve the smallest terms (tau_s Q / sqrt in dphi' is ~2e-5 of its scale), hence 2e-6.
SLOW_REL_TOL = 2e-6
SLOW_STATES = [
    (0.1, 0.01, 0.3, 0.4),
    (0.1, -0.03, 1.1, -0.7),   # past 45 deg (cos 2 theta < 0), negative quadrature and phase
    (0.05, 0.02, -0.6, 1.3),
    (0.1, 0.08, 0.5, 0.6),     # large quadrature: the Q / sqrt(E^2 - Q^2) terms are O(1)
]
SLOW_NU, SLOW_RATE = 2 * math.pi * 0.7, math.radians(30.0)
# pattern-frame forces with effects (a/omega) f ~ E/tau, comparable to damping and imperfections
SLOW_FORCES = (2000.0, -1500.0, 2500.0)


@pytest.mark.parametrize("E, Q, theta, dphi", SLOW_STATES)
def test_slow_variable_equations(E, Q, theta, dphi):
    p = TABLE1
    nu, rate = SLOW_NU, SLOW_RATE
    f_as, f_qc, f_qs = SLOW_FORCES
    z0 = plant.state_from_slow(E, Q, theta, dphi)
    E0, Q0, th0, dp0 = _slow(z0)
    assert (E0, Q0, th0, dp0) == pytest.approx((E, Q, theta, dphi), rel=1e-12, abs=1e-12)
    fxc, fxs, fyc, fys = conventions.forces_xy(th0, f_as, f_qc, f_qs)
    w = np.array([fxc + 1j * fxs, fyc + 1j * fys])

    h = 1e-4
    prop = Propagator(p, h)
    # central difference about z0: the state one step before z0 (backwards step = the inverse map),
    # so that z0 is exactly the state where the formulas are evaluated
    z_prev = _inverse_step(prop, z0, w, nu, rate)
    z_next = prop.step(z0, w, nu, rate)
    assert np.allclose(prop.step(z_prev, w, nu, rate), z0, rtol=1e-13, atol=1e-15)
    Em, Qm, thm, dpm = _slow(z_prev)
    Ep, Qp, thp, dpp = _slow(z_next)
    fd = [
        (Ep - Em) / (2 * h),
        (Qp - Qm) / (2 * h),
        (conventions.track_angle(thp, th0) - conventions.track_angle(thm, th0)) / (2 * h),
        (conventions.track_angle(dpp, dp0) - conventions.track_angle(dpm, dp0)) / (2 * h),
    ]
    # the second-order part of (A2)-(A3) (N z and the forcer's correction), carried into the slow variables by
    # the chain rule, numerically: the equations of docs/equations.md, section 4.1, are the first-order ones
    dz2 = plant.generator(p, rate) @ z0 - _first_order_generator(p, rate) @ z0 + (0.5j / p.omega) * (
        -nu / (2 * p.omega) * w + plant.forcing(p, rate) @ w)
    eps = 1e-6
    hi, lo = _slow(z0 + eps * dz2), _slow(z0 - eps * dz2)
    second = [(a - b) / (2 * eps) for a, b in zip(hi, lo)]
    for name, terms, got, extra in zip(("E'", "Q'", "theta'", "dphi'"),
                                       _docstring_rates(p, E0, Q0, th0, dp0, f_as, f_qc, f_qs, nu, rate), fd, second):
        scale = sum(abs(t) for t in terms)
        want = sum(terms) + extra
        assert abs(got - want) < SLOW_REL_TOL * scale, \
            f"{name}: finite difference {got:.9g}, docs {want:.9g}, rel {abs(got - want) / scale:.2e}"


def _first_order_generator(p: PlantParams, rate: float) -> np.ndarray:
    """M0 of (A1), written out."""
    kw = p.k * rate
    return np.array([[-p.inv_tau - p.tau_c / 2 + 0.5j * p.omega_c, kw - p.tau_s / 2 + 0.5j * p.omega_s],
                     [-kw - p.tau_s / 2 + 0.5j * p.omega_s, -p.inv_tau + p.tau_c / 2 - 0.5j * p.omega_c]])


def _inverse_step(prop: Propagator, z1: np.ndarray, w: np.ndarray, nu: float, rate: float) -> np.ndarray:
    """z0 with prop.step(z0, w, nu, rate) == z1: the step is affine, z1 = P z0 + b."""
    b = prop.step(np.zeros(2, complex), w, nu, rate)
    P = np.column_stack([prop.step(np.eye(2, dtype=complex)[:, j], np.zeros(2, complex), nu, rate)
                         for j in range(2)])
    return np.linalg.solve(P, z1 - b)


def test_slow_variable_terms_are_resolved():
    """Each term of docs/equations.md, section 4.1, is, in at least one test state, large enough that flipping its sign would fail."""
    per_state = [_docstring_rates(TABLE1, *st, *SLOW_FORCES, SLOW_NU, SLOW_RATE) for st in SLOW_STATES]
    for g, name in enumerate(("E'", "Q'", "theta'", "dphi'")):
        n_terms = len(per_state[0][g])
        for j in range(n_terms):
            best = max(abs(r[g][j]) / sum(abs(t) for t in r[g]) for r in per_state)
            # a sign error changes the sum by 2 |term|; ask for 5x the tolerance
            assert 2 * best > 5 * SLOW_REL_TOL, f"{name} term {j}: at most {best:.1e} of the scale"
