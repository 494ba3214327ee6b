"""The controller's model (M2) (hrg_controller.model) against the plant's second-order model (A2)-(A3)
(hrg_emulator.plant.derivative) at the truth: the resonator at omega - n, the NCO offset n the estimate's, the
detuning nu + n.  The forcer's gain is the resonator's 1/(2 omega_r), not the nominal 1/(2 omega): at a mean
frequency 3 Hz off the nominal (a 10 K change at 0.3 Hz/K) the nominal gain is 4e-4 off, which the compensation
multiplies into ~26 deg/h of the split's cancelled quadrature drift (docs/equations.md, section 6.1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hrg_controller import model
from hrg_emulator import plant

TRUTH = plant.PlantParams.from_table(7412.0, 1.0, 1e5, 0.05, 10.0, 30.0, 0.3)  # Table 1 at rest
ZERO = np.zeros(2, complex)


def _both(n: float, z: np.ndarray, w: np.ndarray, nu: float) -> tuple[np.ndarray, np.ndarray]:
    """z' of the plant with its resonator at omega - n and of the controller's model with the estimate n."""
    resonator = plant.PlantParams(TRUTH.omega - n, TRUTH.inv_tau, TRUTH.split, TRUTH.theta_omega,
                                  TRUTH.damping_split, TRUTH.theta_tau, TRUTH.k)
    est = (TRUTH.omega_c, TRUTH.omega_s, TRUTH.tau_c, TRUTH.tau_s, 0.0, n)
    want = plant.derivative(resonator, z, w, nu + n, 0.0)
    got = np.array(model.rate(model.ModelParams(TRUTH.omega, TRUTH.inv_tau), z[0], z[1], w[0], w[1], nu, est))
    return got, want


@pytest.mark.parametrize("offset_hz", [0.0, 3.0, -3.0, 0.01])
def test_the_forcers_gain_is_the_resonators(offset_hz):
    rng = np.random.default_rng(7)
    n = 2.0 * math.pi * offset_hz
    for _ in range(20):
        w = (rng.normal(size=2) + 1j * rng.normal(size=2)) * 50.0
        nu = -n - math.pi + rng.normal()      # the PLL holds the NCO on the pattern, ~half the split off the mean
        got, want = _both(n, ZERO, w, nu)
        # relative: (n / omega)^2 = 1.6e-7 at 3 Hz and the third order (2e-8: docs/equations.md, section 4.2);
        # the nominal gain 1/(2 omega) was n / omega = 4.0e-4 off
        np.testing.assert_allclose(got, want, rtol=3e-7)


@pytest.mark.parametrize("offset_hz", [0.0, 3.0, -3.0])
def test_the_free_motion_is_the_resonators(offset_hz):
    rng = np.random.default_rng(8)
    n = 2.0 * math.pi * offset_hz
    for _ in range(20):
        z = (rng.normal(size=2) + 1j * rng.normal(size=2)) * 0.3
        got, want = _both(n, z, ZERO, -n - math.pi)
        # the frequency pull c over omega instead of omega_r: c n / omega = 4.3e-8 rad/s at 3 Hz (a common
        # frequency, which the estimate of n + c takes up)
        assert np.abs(got - want).max() < 5e-8 * np.abs(z).max() + 1e-12, (got, want)
