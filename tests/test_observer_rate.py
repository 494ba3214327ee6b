"""The improved estimator's NCO offset as a polynomial in time (controller.frequency_order,
hrg_controller.observer.RATE_COLUMN): its normal equations kept by shearing are the ones of
the rows with their rate and acceleration columns written out, and a mean frequency moving with temperature no
longer biases online tracking while it moves."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hrg_controller import model, observer
from hrg_node.scenario import load

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


@pytest.mark.parametrize("order", [1, 2, 3])
def test_sheared_normal_equations_are_those_of_the_rows_with_their_rate_columns(order):
    """Rows x_i (the nine columns) at t_i = i h, forgetting f: sum f^(K-i) x~ x~^T with x~ the columns with the
    columns x_n s^j / j! (j = 1 ... order) inserted, s = t_i - t_K, equals the
    recursion shear-then-accumulate (observer.joint_step's); some steps sheared by 3 h at once (lost pickoffs)."""
    rng = np.random.default_rng(5)
    h, f, K = 5e-4, 0.999, 400
    rows = rng.normal(size=(K, 4, model.N_COLUMNS))
    ys = rng.normal(size=(K, 4))
    times = np.cumsum(np.where(np.arange(K) % 37 == 5, 3 * h, h))
    size = model.N_COLUMNS + order
    A, b = np.zeros((size, size)), np.zeros(size)
    for i in range(K):
        X = np.zeros((4, size))
        X[:, :observer.RATE_COLUMN] = rows[i][:, :observer.RATE_COLUMN]
        X[:, observer.RATE_COLUMN + order:] = rows[i][:, observer.RATE_COLUMN:]
        A, b = observer.shear(A, b, times[i] - times[i - 1]) if i else (A, b)
        A, b = observer.accumulate(A, b, X, ys[i], f)
    want_A, want_b = np.zeros((size, size)), np.zeros(size)
    for i in range(K):
        s, x_n = times[i] - times[-1], rows[i][:, observer.RATE_COLUMN - 1]
        polynomial = [x_n * s ** j / math.factorial(j) for j in range(1, order + 1)]
        X = np.insert(rows[i], [observer.RATE_COLUMN] * order, np.stack(polynomial, axis=1), axis=1)
        w = f ** (K - 1 - i)
        want_A += w * X.T @ X
        want_b += w * X.T @ ys[i]
    np.testing.assert_allclose(A, want_A, rtol=1e-10, atol=1e-12 * np.abs(want_A).max())
    np.testing.assert_allclose(b, want_b, rtol=1e-10, atol=1e-12 * np.abs(want_b).max())


def _tracked_bias(order: int) -> float:
    """The readout's rate [deg/h] over the linear middle of a 10 K ramp of the mean frequency (0.002 Hz/K), the
    improved estimator tracking online (its window open, forgetting 5 s) from 120 s, the kernel."""
    kernel = pytest.importorskip("hrg_rig.kernel")
    flat = {**load(SCENARIOS / "table1.toml"), "controller.startup_s": 30.0, "controller.startup_gain": 10.0,
            "controller.estimator": "improved", "controller.improved_window_s": [10.0, 1e9],
            "controller.theta_hold_until_s": 120.0, "controller.compensation": "improved",
            "controller.compensation_from_s": 120.0, "controller.forgetting_s": 5.0,
            "controller.frequency_order": order, "plant.temperature_profile": [[0.0, 300.0], [300.0, 300.0],
                                                                             [900.0, 310.0]],
            "plant.tempco.omega_hz_per_k": 0.002, "run.duration_s": 800.0, "run.trace_hz": 10.0}
    r = kernel.run(flat, every=200)
    t, a = r.controller["t"], r.controller["angle"]
    m = (t >= 450.0) & (t < 800.0)
    return float(np.polyfit(t[m], a[m], 1)[0] * math.degrees(1.0) * 3600.0)


def test_a_moving_mean_frequency_no_longer_biases_online_tracking():
    without, with_rate = _tracked_bias(0), _tracked_bias(1)
    assert abs(without) > 1.0                  # deg/h: measured 15.8 (the ramp: 5.6e-6 Hz/s)
    assert abs(with_rate) < 0.01 * abs(without), (without, with_rate)   # measured -0.0037
