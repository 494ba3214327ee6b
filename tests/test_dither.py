"""The DBC's pickoff quantum and the electronics' noise (docs/equations.md, section 7.3).

A pickoff quieter than the DBC's 1e-9 step is a quantiser without dither: at the mHRG's noise level, with the
pattern released from the theta-hold at exactly theta = 0 (the y-axis amplitudes ~0), the readout no longer
follows the input angle at long taus (its Allan deviation ~half the input's at 300 s).  One step of pickoff
noise (``electronics.pickoff_noise_rms = 1e-9``) makes the quantiser linear on average: the readout's Allan
deviation is the input's again.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hrg_node.scenario import load

pytest.importorskip("numba")
allantools = pytest.importorskip("allantools")

from hrg_rig import kernel  # noqa: E402


SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
TRACE_HZ = 10.0
SETTLE_S = 160.0   # start-up 30 s + estimation to 120 s + 40 s
TAUS_S = np.array([100.0, 300.0])
ARW_DEG_RT_H = 0.00025   # Northrop Grumman's mHRG (issue 23), as the example spec injects it


def _ratio(pickoff_noise: float) -> np.ndarray:
    """The readout's Allan deviation over the input angle's, at TAUS_S (2 h after SETTLE_S, the same seed)."""
    flat = {**load(SCENARIOS / "table1.toml"), "controller.startup_s": 30.0, "controller.startup_gain": 10.0,
            "controller.estimator": "improved", "controller.theta_hold_until_s": 120.0,
            "controller.compensation": "improved", "controller.compensation_from_s": 120.0,
            "plant.rate_noise_deg_rt_h": ARW_DEG_RT_H, "electronics.pickoff_noise_rms": pickoff_noise,
            "run.duration_s": SETTLE_S + 7200.0}
    r = kernel.run(flat, every=int(2000 / TRACE_HZ))
    m = r.controller["t"] >= SETTLE_S
    out = []
    for angle in (r.controller["angle"][m], r.emulator["input_angle"][m]):
        rate = np.diff(angle) * TRACE_HZ * math.degrees(1.0) * 3600.0
        _, ad, _, _ = allantools.oadev(rate, rate=TRACE_HZ, data_type="freq", taus=TAUS_S)
        out.append(ad)
    return out[0] / out[1]


def test_a_pickoff_below_its_quantum_dead_bands_the_readout_and_one_step_of_noise_dithers_it():
    quiet, dithered = _ratio(0.0), _ratio(1e-9)
    assert quiet[1] < 0.7, quiet                  # measured 0.83 / 0.62 at 100 / 300 s
    assert np.all(np.abs(dithered - 1.0) < 0.05), dithered   # measured 1.002 / 1.006
