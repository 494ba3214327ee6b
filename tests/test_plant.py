"""The averaged plant (A1): exact step against a direct numerical integration of the same ODE; the scalar step
(:meth:`Propagator.step2`) against the numpy expression it replaced, and on the expm fallback."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hrg_emulator import plant
from hrg_emulator.plant import PlantParams, Propagator

TABLE1 = PlantParams.from_table(omega_hz=7412, split_hz=1.0, q_factor=1e5, damping_split_per_s=-0.02334,
                                theta_omega_deg=-5, theta_tau_deg=5, angular_gain=0.3)


def test_table1_imperfection_parameters():
    # docs/equations.md, section 1: omega_c = 2 pi cos(-10 deg) etc.
    assert TABLE1.omega_c == pytest.approx(6.18773, rel=1e-5)
    assert TABLE1.omega_s == pytest.approx(-1.09106, rel=1e-5)
    assert TABLE1.tau_c == pytest.approx(-0.0229854, rel=1e-5)
    assert TABLE1.tau_s == pytest.approx(-0.0040529, rel=1e-4)
    assert TABLE1.inv_tau == pytest.approx(0.232856, rel=1e-5)


def _D_W(p, rate):
    """D and W of eq. 3 as docs/equations.md, section 4.2, defines them (s'' + D s' + (omega^2 I - omega W) s = f)."""
    c2t, s2t = math.cos(2 * p.theta_tau), math.sin(2 * p.theta_tau)
    c2w, s2w = math.cos(2 * p.theta_omega), math.sin(2 * p.theta_omega)
    J = np.array([[0.0, 1.0], [-1.0, 0.0]])
    D = 2 * p.inv_tau * np.eye(2) + p.damping_split * np.array([[c2t, s2t], [s2t, -c2t]]) - 2 * p.k * rate * J
    return D, p.split * np.array([[c2w, s2w], [s2w, -c2w]])


def _second_order(p, rate):
    """N and P of (A2)-(A3), written here anew."""
    D, W = _D_W(p, rate)
    N = 1j / (8 * p.omega) * (D @ D + W @ W) + (D @ W - W @ D) / (8 * p.omega)
    return N, (W - 1j * D) / (4 * p.omega)


def _rhs_real(p, w, nu, rate):
    """(A2)-(A3) in real coordinates (Cx, Sx, Cy, Sy): (A1) written out, plus N z and the forcer's P w,
    independently of plant.generator."""
    N, P = _second_order(p, rate)
    g = 1j / (2 * p.omega) * ((1 - nu / (2 * p.omega)) * np.asarray(w) + P @ w)
    kO = p.k * rate

    def f(t, s):
        cx, sx, cy, sy = s
        a1, a2 = nu + p.omega_c / 2, nu - p.omega_c / 2
        b = p.omega_s / 2
        first = [
            -(p.inv_tau + p.tau_c / 2) * cx - a1 * sx + (kO - p.tau_s / 2) * cy - b * sy,
            a1 * cx - (p.inv_tau + p.tau_c / 2) * sx + b * cy + (kO - p.tau_s / 2) * sy,
            (-kO - p.tau_s / 2) * cx - b * sx - (p.inv_tau - p.tau_c / 2) * cy - a2 * sy,
            b * cx + (-kO - p.tau_s / 2) * sx + a2 * cy - (p.inv_tau - p.tau_c / 2) * sy,
        ]
        second = N @ np.array([cx + 1j * sx, cy + 1j * sy]) + g
        return [first[0] + second[0].real, first[1] + second[0].imag, first[2] + second[1].real,
                first[3] + second[1].imag]
    return f


def _exact_slow(p, rate, nu):
    """The exact generator M and forcer map G of (B2): from the eigenvectors of eq. 3 (the carrier model's
    matrix), the two modes near -i omega_ref, z = the envelope of their displacements."""
    from hrg_emulator.carrier import resonator_matrix
    lam, vec = np.linalg.eig(resonator_matrix(p, rate))
    keep = lam.imag < 0
    U = vec[:2, keep]
    M = U @ np.diag(lam[keep] + 1j * (p.omega + nu)) @ np.linalg.inv(U)
    D, _ = _D_W(p, rate)
    G = np.linalg.inv(M + D - 2j * (p.omega + nu) * np.eye(2))
    return M, G


@pytest.mark.parametrize("split_hz,q_factor,rate_deg_s,nu", [(1.0, 1e5, 0.0, 0.0), (3.0, 2e4, 0.0, 2.0),
                                                            (3.0, 1e6, 100.0, -9.0), (0.1, 1e5, 0.0, 0.06)])
def test_second_order_model_is_the_exact_slow_dynamics_of_eq3(split_hz, q_factor, rate_deg_s, nu):
    """(A2)-(A3) against the exact slow generator and forcer map of eq. 3: third-order close (measured 8e-9 rad/s
    at 1 Hz, 1.9e-7 rad/s at 3 Hz; G 2e-9 .. 2e-8 relative), where the first-order (A1) is off by the
    frequency pull split^2/(8 omega) (1e-4 .. 1e-3 rad/s), the apparent rate r and the forcer's split/(4 omega)."""
    p = PlantParams.from_table(7412, split_hz, q_factor, -0.02334, -5, 5, 0.3)
    rate = math.radians(rate_deg_s)
    M, G = _exact_slow(p, rate, nu)
    got_M = plant.generator(p, rate) + 1j * nu * np.eye(2)
    got_G = 0.5j / p.omega * ((1 - nu / (2 * p.omega)) * np.eye(2) + plant.forcing(p, rate))
    third = (p.split + 2 * p.inv_tau + abs(nu)) ** 3 / (8 * p.omega ** 2)  # (eps)^3 / omega^2, eps ~ split/2 ..
    assert np.max(np.abs(got_M - M)) < third
    rel_G = np.max(np.abs(got_G - G)) * 2 * p.omega
    assert rel_G < ((p.split + 2 * p.inv_tau + abs(nu)) / p.omega) ** 2
    assert np.max(np.abs(0.5j / p.omega * np.eye(2) - G)) * 2 * p.omega > 0.9 * p.split / (4 * p.omega) > 30 * rel_G
    first_M = np.array([[-p.inv_tau - p.tau_c / 2 + 0.5j * p.omega_c, p.k * rate - p.tau_s / 2 + 0.5j * p.omega_s],
                        [-p.k * rate - p.tau_s / 2 + 0.5j * p.omega_s, -p.inv_tau + p.tau_c / 2 - 0.5j * p.omega_c]])
    pull = p.split ** 2 / (8 * p.omega)
    assert np.max(np.abs(first_M + 1j * nu * np.eye(2) - M)) > 0.9 * pull > 30 * np.max(np.abs(got_M - M))
    # the apparent rate: the antisymmetric real part, (tau_c omega_s - tau_s omega_c) / (4 omega)
    r = (p.tau_c * p.omega_s - p.tau_s * p.omega_c) / (4 * p.omega)
    assert (M[0, 1] - M[1, 0]).real / 2 - p.k * rate == pytest.approx(r, rel=1e-3, abs=1e-12)


@pytest.mark.parametrize("rate_deg_s", [0.0, 45.0])
def test_exact_step_matches_numerical_integration(rate_deg_s):
    rate = math.radians(rate_deg_s)
    h = 0.5e-3
    prop = Propagator(TABLE1, h)
    z0 = plant.state_from_slow(0.1, 0.01, 0.4, 0.05)
    w = np.array([1500.0 - 800j, -300 + 6000j])
    nu = 2 * math.pi * 0.37
    n = 2000  # 1 s: the state changes by O(1) relative through damping, split and forcing
    z = z0
    for _ in range(n):
        z = prop.step(z, w, nu, rate)
    sol = solve_ivp(_rhs_real(TABLE1, w, nu, rate), (0, n * h), [z0[0].real, z0[0].imag, z0[1].real, z0[1].imag],
                    method="DOP853", rtol=1e-12, atol=1e-15)
    ref = sol.y[:, -1]
    got = np.array([z[0].real, z[0].imag, z[1].real, z[1].imag])
    change = np.linalg.norm(ref - np.array([z0[0].real, z0[0].imag, z0[1].real, z0[1].imag]))
    assert change > 0.05  # the comparison is not trivial
    assert np.linalg.norm(got - ref) < 1e-9 * np.linalg.norm(ref)


@pytest.mark.parametrize("rate_deg_s", [0.0, 45.0])
def test_cycle_mean_is_the_mean_of_the_trajectory(rate_deg_s):
    """Propagator.step_mean2's mean of z over the cycle against the mean of 2000 sub-steps (midpoint rule,
    error ~ (h/2000)^2 |M|^2 / 24), on the modal path and on the expm fallback."""
    rate = math.radians(rate_deg_s)
    h = 0.5e-3
    z0 = plant.state_from_slow(0.1, 0.01, 0.4, 0.05)
    w, nu = np.array([1500.0 - 800j, -300 + 6000j]), 2 * math.pi * 0.37
    for p in (TABLE1, PlantParams(omega=1000.0, inv_tau=0.2, split=0.0, theta_omega=0.0, damping_split=0.4,
                                  theta_tau=0.0, k=1.0)):
        r = rate if p is TABLE1 else p.tau_c / 2  # the second: the defective generator (expm fallback)
        full, sub = Propagator(p, h), Propagator(p, h / 2000)
        end0, end1, m0, m1 = full.step_mean2(complex(z0[0]), complex(z0[1]), complex(w[0]), complex(w[1]), nu, r)
        assert (full._scalars is None) == (p is not TABLE1)
        z, acc = z0, np.zeros(2, complex)
        for _ in range(2000):
            z_next = sub.step(z, w, nu, r)
            acc += 0.5 * (z + z_next) / 2000
            z = z_next
        assert np.allclose([end0, end1], z, rtol=1e-12, atol=1e-15)
        assert np.max(np.abs(np.array([m0, m1]) - acc)) < 1e-10 * np.max(np.abs(acc))
        assert np.max(np.abs(np.array([m0, m1]) - z)) > 1e4 * 1e-10 * np.max(np.abs(acc))  # the mean is not the end


def test_derivative_is_the_generator():
    z = plant.state_from_slow(0.1, 0.02, -0.3, 0.2)
    w = np.array([10.0 + 20j, -5 + 1j])
    f = _rhs_real(TABLE1, w, 1.3, 0.2)
    d = plant.derivative(TABLE1, z, w, 1.3, 0.2)
    assert np.allclose([d[0].real, d[0].imag, d[1].real, d[1].imag],
                       f(0, [z[0].real, z[0].imag, z[1].real, z[1].imag]), rtol=1e-13, atol=1e-15)


def test_defective_generator_falls_back_to_expm():
    # M0 is defective (double eigenvalue, one eigenvector) where u^2 + v^2 = (k Omega)^2 with
    # u = (-tau_c + i omega_c)/2, v = (-tau_s + i omega_s)/2: here no split and a damping split balanced by
    # the rate, k Omega = tau_c / 2.  The modal step is ill-conditioned there; the expm fallback must be used.
    p = PlantParams(omega=1000.0, inv_tau=0.2, split=0.0, theta_omega=0.0, damping_split=0.4, theta_tau=0.0, k=1.0)
    lock_in = p.tau_c / 2
    prop = Propagator(p, 1e-3)
    z0 = np.array([0.3 + 0.1j, -0.2 + 0.05j])
    w = np.array([3.0 + 1j, 0.5 - 2j])
    got = prop.step(z0, w, 0.7, lock_in)
    assert prop._modal is None
    import scipy.linalg
    aug = np.zeros((3, 3), complex)
    aug[:2, :2] = plant.generator(p, lock_in) + 0.7j * np.eye(2)
    aug[:2, 2] = 0.5j / p.omega * ((1 - 0.7 / (2 * p.omega)) * w + plant.forcing(p, lock_in) @ w)
    ex = scipy.linalg.expm(aug * 1e-3)
    assert np.allclose(got, ex[:2, :2] @ z0 + ex[:2, 2], rtol=1e-13, atol=1e-16)


def test_chunked_run_equals_whole_run():
    prop_a, prop_b = Propagator(TABLE1, 1e-3), Propagator(TABLE1, 1e-3)
    z = za = plant.state_from_slow(0.1, 0.0, 0.0, 0.0)
    w = np.array([100.0 + 5000j, 20j])
    for _ in range(500):
        z = prop_a.step(z, w, 0.1)
    for _ in range(250):
        za = prop_b.step(za, w, 0.1)
    zb = za.copy()  # state handed over explicitly to a fresh propagator
    prop_c = Propagator(TABLE1, 1e-3)
    for _ in range(250):
        zb = prop_c.step(zb, w, 0.1)
    assert np.array_equal(z, zb)


@pytest.mark.parametrize("E,Q,theta,dphi", [(0.1, 0.0, 0.0, 0.0), (0.1, 0.01, 0.3, -0.2), (2.0, -1.5, -1.2, 1.0)])
def test_slow_variables_round_trip(E, Q, theta, dphi):
    from hrg_wire import conventions
    v = conventions.slow_variables(*plant.demodulated(plant.state_from_slow(E, Q, theta, dphi)))
    assert v.E == pytest.approx(E, rel=1e-12)
    assert v.Q == pytest.approx(Q, abs=1e-12)
    assert conventions.pattern_angle(v) == pytest.approx(theta, abs=1e-9)
    assert conventions.phase_error(v) == pytest.approx(dphi, abs=1e-9)
    root = math.sqrt(E * E - Q * Q)
    assert v.Li == pytest.approx(root * math.sin(2 * dphi), abs=1e-12)
    assert v.R == pytest.approx(root * math.cos(2 * theta), abs=1e-12)


def test_angle_tracking_is_continuous_through_90_degrees():
    from hrg_wire import conventions
    prev = 0.0
    for deg in np.arange(0.0, 400.0, 7.0):
        raw = 0.5 * math.atan2(math.sin(2 * math.radians(deg)), math.cos(2 * math.radians(deg)))
        prev = conventions.track_angle(raw, prev)
        assert prev == pytest.approx(math.radians(deg), abs=1e-12)


def _numpy_step(prop, z, w, nu):
    """The numpy expression Propagator.step used before step2 (modal branch), with the forcer of (A3)."""
    lam, vec, inv = prop._modal
    w = np.asarray(w, complex)
    om = prop.params.omega
    g = (0.5j / om) * ((1 - nu / (2 * om)) * w + np.array(prop._p).reshape(2, 2) @ w)
    x = (lam + 1j * nu) * prop.h
    phi1 = np.expm1(x) / x
    return vec @ (np.exp(x) * (inv @ z) + prop.h * phi1 * (inv @ g))


@pytest.mark.parametrize("rate", [0.0, 0.3, math.radians(45)])
def test_scalar_plant_step_is_the_numpy_step(rate):
    from hrg_emulator import plant
    p = plant.PlantParams.from_table(7412, 1.0, 1e5, -0.02334, -5, 5, 0.3)
    prop = plant.Propagator(p, 5e-4)
    rng = np.random.default_rng(2)
    z = plant.state_from_slow(0.1, 0.01, 0.3, 0.1)
    for _ in range(3000):
        w = rng.normal(0, 3000, 2) + 1j * rng.normal(0, 3000, 2)
        nu = float(rng.normal(0, 3))
        got = np.array(prop.step2(complex(z[0]), complex(z[1]), complex(w[0]), complex(w[1]), nu, rate))
        ref = _numpy_step(prop, z, w, nu)
        assert np.max(np.abs(got - ref)) <= 4e-15 * np.max(np.abs(ref))
        assert np.array_equal(prop.step(z, w, nu, rate), got)
        z = got


def test_scalar_plant_step_on_the_expm_fallback():
    import scipy.linalg
    from hrg_emulator import plant
    p = plant.PlantParams(omega=1000.0, inv_tau=0.2, split=0.0, theta_omega=0.0, damping_split=0.4, theta_tau=0.0,
                          k=1.0)
    prop = plant.Propagator(p, 1e-3)
    z0, w = (0.3 + 0.1j, -0.2 + 0.05j), (3.0 + 1j, 0.5 - 2j)
    got = prop.step2(*z0, *w, 0.7, p.tau_c / 2)
    assert prop._scalars is None
    aug = np.zeros((3, 3), complex)
    aug[:2, :2] = plant.generator(p, p.tau_c / 2) + 0.7j * np.eye(2)
    aug[:2, 2] = 0.5j / p.omega * ((1 - 0.7 / (2 * p.omega)) * np.array(w) + plant.forcing(p, p.tau_c / 2) @ w)
    ex = scipy.linalg.expm(aug * 1e-3)
    assert np.allclose(got, ex[:2, :2] @ np.array(z0) + ex[:2, 2], rtol=1e-13, atol=1e-16)
