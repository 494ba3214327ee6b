"""hrg_rig.characterise.allan: the Allan deviation of a rate record and ARW, BI, RRW read off its slopes, on
synthetic records of known noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hrg_rig.characterise import allan

HZ = 10.0


def white_rate(arw_deg_rt_h: float, n: int, seed: int = 1) -> np.ndarray:
    """White rate noise of angle random walk N [deg/sqrt(h)] sampled at HZ: sigma(tau) = N / sqrt(tau)."""
    n_s = arw_deg_rt_h * 60.0  # deg/h * sqrt(s)
    return np.random.default_rng(seed).normal(0.0, n_s * math.sqrt(HZ), n)


def reference_oadev(rate: np.ndarray, hz: float, m: int) -> float:
    """The overlapping Allan deviation at tau = m / hz, straight from its definition on the integrated rate."""
    x = np.concatenate([[0.0], np.cumsum(rate)]) / hz   # the angle [deg/h * s]
    tau = m / hz
    d = x[2 * m:] - 2 * x[m:-m] + x[:-2 * m]
    return math.sqrt(np.mean(d ** 2) / (2 * tau ** 2))


def test_adev_is_the_overlapping_allan_deviation_of_the_rate_at_its_taus():
    rate = white_rate(0.01, 50_000)
    tau, sigma = allan.adev(rate, HZ)
    assert tau[0] == pytest.approx(1 / HZ) and tau[-1] <= len(rate) / HZ / 4 * 1.0001
    for i in (0, len(tau) // 2, len(tau) - 1):
        m = int(round(tau[i] * HZ))
        assert sigma[i] == pytest.approx(reference_oadev(rate, HZ, m), rel=0.03)


@pytest.mark.parametrize("arw", [0.00025, 0.01, 1.0])
def test_white_rate_noise_gives_its_arw_back_within_10_percent(arw):
    rate = white_rate(arw, 200_000, seed=int(arw * 1e5) + 3)
    tau, sigma = allan.adev(rate, HZ)
    f = allan.noise_figures(tau, sigma)
    assert f["arw_deg_rt_h"] == pytest.approx(arw, rel=0.10)
    line = f["lines"]["arw"]
    assert line["slope"] == -0.5 and line["at_tau_s"] == 3600.0
    assert line["tau_from_s"] < 1.0 and line["tau_to_s"] > 10.0   # the slope holds from the shortest taus on
    assert f["rrw_deg_h_rt_h"] is None and "no +1/2 slope" in f["lines"]["rrw"]["reason"]


def test_power_laws_read_off_exactly():
    tau = np.logspace(-1, 5, 61)
    N, B, K = 0.002, 0.01, 0.05   # deg/sqrt(h), deg/h, deg/h/sqrt(h)
    tau_h = tau / 3600.0
    arw = allan.noise_figures(tau, N / np.sqrt(tau_h))
    assert arw["arw_deg_rt_h"] == pytest.approx(N, rel=1e-9)
    rrw_only = allan.slope_line(tau, K * np.sqrt(tau_h / 3.0), 0.5, allan.RRW_TAU_S)
    assert rrw_only.value == pytest.approx(K, rel=1e-9)
    # the three together: sigma^2 = N^2/tau + (0.664 B)^2 + K^2 tau/3 (tau in h)
    sigma = np.sqrt(N ** 2 / tau_h + (allan.FLICKER_FACTOR * B) ** 2 + K ** 2 * tau_h / 3.0)
    f = allan.noise_figures(tau, sigma)
    assert f["arw_deg_rt_h"] == pytest.approx(N, rel=0.05)
    assert f["rrw_deg_h_rt_h"] == pytest.approx(K, rel=0.10)
    # the floor is where the terms meet: above 0.664 B, so BI is read high, by less than the ARW and RRW there
    assert B < f["bias_instability_deg_h"] < 2.0 * B
    assert f["lines"]["bias_instability"]["floor_reached"]


def test_a_curve_without_a_minus_half_slope_has_no_arw_and_says_why():
    tau = np.logspace(-1, 3, 41)
    f = allan.noise_figures(tau, 1.0 / tau)   # white angle noise: slope -1
    assert f["arw_deg_rt_h"] is None and "no -1/2 slope" in f["lines"]["arw"]["reason"]


def test_too_short_a_record_is_refused():
    with pytest.raises(ValueError, match="8 samples"):
        allan.adev(np.zeros(5), HZ)
