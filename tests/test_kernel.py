"""The campaign kernel (hrg_rig.kernel): the nodes' step functions compiled by numba give what they give
as plain Python (hrg_rig.inprocess), gyro by gyro, on every estimator and compensation mode."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from hrg_controller import observer
from hrg_rig import inprocess, kernel
from hrg_node import scenario

GYROS = [  # short runs that go through every mode's switching points, each a different plant
    {"controller.startup_s": 0.3, "controller.startup_gain": 10.0, "controller.estimator": "improved",
     "controller.improved_window_s": [0.1, 1.0], "controller.theta_hold_until_s": 1.0,
     "controller.compensation": "improved", "controller.compensation_from_s": 1.0, "run.duration_s": 2.0,
     "plant.split_hz": 1.7, "plant.theta_omega_deg": 20.0, "plant.q_factor": 6e4, "electronics.nco_offset_hz": 0.004,
     "electronics.pickoff_noise_rms": 1e-6, "electronics.pickoff_lsb": 1e-7},
    {"controller.estimator": "paper", "controller.omega_observer_s": [0.1, 0.6],
     "controller.tau_observer_s": [0.6, 1.0],
     "controller.compensation": "paper", "controller.compensation_from_s": 1.0, "run.duration_s": 1.5,
     "plant.split_hz": 0.6, "plant.damping_split_per_s": 0.03, "plant.rate_deg_s": 5.0},
    {"run.duration_s": 1.0, "plant.initial.theta_deg": 30.0, "plant.initial.E": 0.08, "electronics.pickoff_gain": 1.01},
    {"controller.estimator": "improved", "controller.improved_window_s": [0.1, 1.0], "controller.excitation_theta_deg": 45.0,
     "controller.excitation_period_s": 0.2, "controller.theta_hold_until_s": 1.3, "controller.compensation": "improved",
     "controller.compensation_from_s": 1.0, "run.duration_s": 1.5, "plant.damping_split_per_s": 0.05},
    {"controller.estimator": "improved", "controller.improved_window_s": [0.1, 10.0], "controller.frequency_order": 3,
     "controller.forgetting_s": 0.5, "controller.compensation": "improved", "controller.compensation_from_s": 1.0,
     "controller.theta_hold_until_s": 1.0, "run.duration_s": 2.0, "plant.temperature_profile": [[0.0, 300.0], [2.0, 310.0]],
     "plant.tempco.omega_hz_per_k": 0.01},
]


ANGLES = ("theta", "dphi", "angle", "input_angle")  # [rad]


@pytest.mark.parametrize("extra", GYROS, ids=["improved", "paper", "pi", "improved_two_angles", "improved_frequency_order"])
def test_the_kernel_equals_the_scalar_cores(extra):
    """Traces (the estimates too, on early, ill-conditioned normal equations) and final state to 1e-9: E, Q,
    Li relative to the energy, angles in rad, the rest relative to their own size.  (On the reference host
    they are equal bit for bit: the kernel's solves are the node's elimination, not LAPACK's.)"""
    want, got = inprocess.run(extra, every=10), kernel.run(extra, every=10)  # Table 1 but for ``extra``
    assert got.cycles == want.cycles and len(got.emulator["t"]) == len(want.emulator["t"])
    energy = float(np.max(want.emulator["E"]))
    for side in ("emulator", "controller"):
        for key, a in getattr(want, side).items():
            b = getattr(got, side)[key]
            scale = energy if key in ("E", "Q", "Li") else 1.0 if key in ANGLES else float(np.max(np.abs(a)))
            assert np.max(np.abs(a - b)) <= 1e-9 * scale, (side, key, float(np.max(np.abs(a - b))), scale)
    s, t = want.state, got.state
    for name in ("i_E", "i_Q", "i_Li", "i_theta", "theta", "p_hat"):
        assert np.allclose(getattr(t, name), getattr(s, name), rtol=1e-9, atol=1e-15), name
    assert (t.cycles, t.fl_withheld, t.joint.samples) == (s.cycles, s.fl_withheld, s.joint.samples)
    assert np.max(np.abs(t.joint.A - s.joint.A)) <= 1e-9 * np.max(np.abs(s.joint.A))


@numba.njit
def _compiled(A, b, X, y, forget):
    return observer.accumulate(A, b, X, y, forget), observer.solve(A[:6, :6].copy(), b[:6].copy())


def test_the_kernels_loops_are_the_estimators_numpy_bit_for_bit():
    """accumulate and solve, which the kernel spells as loops (hrg_rig.kernel), give the node's numpy
    results exactly, on normal equations as ill-conditioned as the estimator meets (rows of 1e-6 .. 1e3)."""
    rng = np.random.default_rng(14)
    for _ in range(50):
        X = rng.normal(size=(4, 9)) * np.logspace(-6, 3, 9)
        A = sum(np.outer(r, r) for r in rng.normal(size=(30, 9)) * np.logspace(-6, 3, 9))
        b, y, forget = rng.normal(size=9), rng.normal(size=4), float(rng.uniform(0.9, 1.0))
        (A1, b1), x = _compiled(A, b, X, y, forget)
        A0, b0 = observer.accumulate(A, b, X, y, forget)
        assert np.array_equal(A1, A0) and np.array_equal(b1, b0)
        x0 = observer.solve(A[:6, :6], b[:6])
        assert np.array_equal(x, x0)
        assert np.allclose(x0, np.linalg.solve(A[:6, :6], b[:6]), rtol=1e-6, atol=0)


def test_unsupported_scenarios_are_refused():
    with pytest.raises(scenario.ScenarioError, match="constant input rate"):
        kernel.run({"plant.rate_profile": [[0.0, 0.0], [1.0, 10.0]], "run.duration_s": 0.01})
    with pytest.raises(scenario.ScenarioError, match="averaged model"):
        kernel.run({"plant.model": "carrier", "run.duration_s": 0.01})
