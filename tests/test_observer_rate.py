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


@pytest.mark.parametrize("order", [1, 2, 3, 4])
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


def _tracked_bias(order: int, profile: list, tempco_hz_per_k: float, window_s: tuple[float, float],
                  tracking: dict | None = None) -> float:
    """The readout's rate [deg/h] over ``window_s`` under a temperature ``profile`` moving the mean frequency,
    the improved estimator tracking online (its window open; forgetting 5 s unless ``tracking`` says) from 120 s,
    the kernel."""
    kernel = pytest.importorskip("hrg_rig.kernel")
    flat = {**load(SCENARIOS / "table1.toml"), "controller.startup_s": 30.0, "controller.startup_gain": 10.0,
            "controller.estimator": "improved", "controller.improved_window_s": [10.0, 1e9],
            "controller.theta_hold_until_s": 120.0, "controller.compensation": "improved",
            "controller.compensation_from_s": 120.0, "controller.forgetting_s": 5.0, **(tracking or {}),
            "controller.frequency_order": order, "plant.temperature_profile": profile,
            "plant.tempco.omega_hz_per_k": tempco_hz_per_k, "run.duration_s": window_s[1], "run.trace_hz": 10.0}
    r = kernel.run(flat, every=200)
    t, a = r.controller["t"], r.controller["angle"]
    m = (t >= window_s[0]) & (t < window_s[1])
    return float(np.polyfit(t[m], a[m], 1)[0] * math.degrees(1.0) * 3600.0)


RAMP = [[0.0, 300.0], [300.0, 300.0], [900.0, 310.0]]   # 10 K in 10 minutes


def test_a_moving_mean_frequency_no_longer_biases_online_tracking():
    """A linear ramp of the mean frequency (0.002 Hz/K), over its middle: the offset's rate takes it."""
    without, with_rate = (_tracked_bias(order, RAMP, 0.002, (450.0, 800.0)) for order in (0, 1))
    assert abs(without) > 1.0                  # deg/h: measured 15.8 (the ramp: 5.6e-6 Hz/s)
    assert abs(with_rate) < 0.001 * abs(without), (without, with_rate)   # measured 0.00015


def cycloid(t0: float, t1: float, kelvin: float, points: int = 61) -> list:
    """A smooth ramp by ``kelvin`` from ``t0`` to ``t1`` [s]: T' and T'' 0 at both ends (a cycloid), on
    ``points`` breakpoints."""
    x = np.linspace(0.0, 1.0, points)
    return [[0.0, 300.0]] + [[t0 + u * (t1 - t0), 300.0 + kelvin * (u - math.sin(2 * math.pi * u) / (2 * math.pi))]
                             for u in x]


def test_a_cubic_follows_a_curving_mean_frequency():
    """A smooth 10 K ramp in 10 minutes at 0.3 Hz/K (3 Hz; fused silica's order), the memory 10 s and the
    excitation's period 2.5 s (the example's tracking): the rate alone leaves the curvature, the cubic takes it."""
    fast = {"controller.forgetting_s": 10.0, "controller.excitation_period_s": 2.5}
    bias = {order: _tracked_bias(order, cycloid(300.0, 900.0, 10.0), 0.3, (350.0, 850.0), fast)
            for order in (0, 1, 3)}
    # measured: -3.27, 0.152, -0.0135 deg/h
    assert abs(bias[0]) > 1.0 and abs(bias[1]) > 0.05 and abs(bias[3]) < 0.1 * abs(bias[1]), bias
