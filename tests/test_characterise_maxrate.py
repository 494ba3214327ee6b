"""The maximum-rate procedure's verdict under rotation (hrg_rig.characterise.procedures.rate_held): a rate is
held while the amplitude and quadrature loops are locked and the readout follows the input within
``max_rate.sf_tolerance_ppm``; the PLL's Li is not judged (under rotation the split turns under the PLL)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hrg_rig.characterise import procedures
from hrg_rig.characterise import spec as specmod
from hrg_rig.characterise.backends import Record

ROOT = Path(__file__).resolve().parents[1]
SPEC = """
[characterise]
scenario = "TABLE1"
settle_s = 100.0
sample_hz = 20.0
[set]
controller.startup_s = 30.0
controller.startup_gain = 10.0
controller.estimator = "improved"
controller.improved_window_s = [0.0, 60.0]
controller.theta_hold_until_s = 60.0
controller.compensation = "improved"
controller.compensation_from_s = 60.0
[static]
measure_s = 10.0
[max_rate]
from_deg_s = 1.0
to_deg_s = 9000.0
resolution_deg_s = 1000.0
measure_s = 10.0
static_estimates = true
TOLERANCE
[max_rate.set]
controller.theta_hold = false
"""


def load(tmp_path: Path, tolerance: str = "") -> specmod.Spec:
    p = tmp_path / "spec.toml"
    p.write_text(SPEC.replace("TABLE1", str(ROOT / "scenarios" / "table1.toml")).replace("TOLERANCE", tolerance))
    return specmod.load(p)


def record(rate_deg_s: float, sf_error: float, checks: dict[str, bool] | None, locked: bool = True) -> Record:
    t = np.arange(0.0, 110.0, 0.05)
    return Record(t, math.radians(rate_deg_s) * (1.0 + sf_error) * t, locked, None, checks)


LOCKED = {"E": True, "Q": True, "Li": True}


@pytest.mark.parametrize("sf_error, checks, held", [
    (500e-6, LOCKED, True),
    (1500e-6, LOCKED, False),                               # the readout off by more than 1000 ppm
    (-900e-6, {**LOCKED, "Li": False}, True),               # the PLL's Li is not judged under rotation
    (0.0, {**LOCKED, "E": False}, False),                   # the amplitude loop lost
    (0.0, {**LOCKED, "Q": False}, False),                   # the quadrature loop lost
])
def test_a_rate_is_held_by_the_amplitude_and_quadrature_loops_and_the_readout(tmp_path, sf_error, checks, held):
    ok, sf, why = procedures.rate_held(load(tmp_path), 100.0, record(100.0, sf_error, checks))
    assert ok is held and sf == pytest.approx(sf_error * 1e6, abs=1e-3)
    assert (why is None) is held


def test_the_tolerance_is_the_specs_and_a_record_without_checks_takes_the_lock_verdict(tmp_path):
    spec = load(tmp_path, "sf_tolerance_ppm = 2000.0")
    assert procedures.rate_held(spec, 10.0, record(10.0, 1500e-6, LOCKED))[0]
    assert procedures.rate_held(spec, 10.0, record(10.0, 0.0, None, locked=True))[0]
    ok, _, why = procedures.rate_held(spec, 10.0, record(10.0, 0.0, None, locked=False))
    assert not ok and "lock lost" in why


def test_the_table1_gyro_calibrated_holds_100_deg_s_with_li_off_its_stationary_tolerance(tmp_path):
    pytest.importorskip("numba")
    from hrg_rig.characterise.backends import KernelBackend
    spec = load(tmp_path)
    estimates = KernelBackend().run("static", procedures.scenario_of(spec, spec.procedures["static"], {})).estimates
    rec = KernelBackend().run(*procedures.max_rate_run(spec, 100.0, estimates))
    assert rec.checks["E"] and rec.checks["Q"] and not rec.checks["Li"] and not rec.locked
    ok, sf, why = procedures.rate_held(spec, 100.0, rec)
    assert ok, why
    assert abs(sf) < 200.0                                   # measured -116 ppm (README: -h/tau)
    lost = KernelBackend().run(*procedures.max_rate_run(spec, 3000.0, estimates))
    assert not procedures.rate_held(spec, 3000.0, lost)[0]
