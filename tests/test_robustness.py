"""A few rows of the robustness table of issue 13 (hrg_rig.robustness) as short in-process variants: the
improved estimator on gyros whose mean damping and NCO offset the controller does not know, both plant
models.  (The table itself: ``scripts/robustness``, README.md.)  Shorter than the table's runs (30 s of
estimation instead of 110 s, 20 s of drift instead of 60 s, two pattern angles), with the table's goal."""

from pathlib import Path

import pytest

from hrg_rig import robustness

ROOT = Path(__file__).resolve().parents[1]

SHORT = dict(thetas=(0, 40), estimation_s=40.0, drift_s=20.0)


@pytest.mark.parametrize("row,Q_cmd", [("q2e4", 0.01), ("nco+10", 0.0), ("all", 0.01)])
def test_rows_on_the_averaged_model_meet_the_goal(row, Q_cmd):
    """The mean damping 5x the model's (Q 2e4 against 1e5: the first-order estimator had tau_c 8145 % off and
    drifted -3200 deg/h), a 10 mHz NCO offset at Q_cmd = 0 (tau_s -31 %, 64 deg/h for 1 mHz) and everything
    at once with a 3 Hz split: every imperfection within 1 % (measured <= 1e-5), the mean damping and the NCO
    offset identified, and the compensated drift within 0.01 deg/h (measured <= 2e-3)."""
    r = robustness.evaluate(row, "averaged", Q_cmd, **SHORT)
    assert r["max_relative_error"] < 1e-4, r["relative_error"]
    assert abs(r["inv_tau_relative_error"]) < 1e-4
    assert abs(r["nco_offset_error_hz"]) < 1e-6  # 1 uHz of a 10 mHz offset
    assert r["worst_drift_deg_per_h"] < robustness.GOAL_DEG_H, r["drift_deg_per_h"]


def test_carrier_and_averaged_estimates_agree():
    """Issue 13, item 3: on the carrier-resolved plant (eq. 3 behind a sampled DAC, ADC and demodulator) the
    estimates agree with the averaged plant's within 0.05 % (measured 1e-5: the first-order averaged model
    had tau_s 0.53 % and tau_c 0.13 % apart), and its compensated drift is within the goal."""
    avg = robustness.evaluate("table1", "averaged", 0.01, **SHORT)
    car = robustness.evaluate("table1", "carrier", 0.01, **SHORT)
    for k in ("omega_c", "omega_s", "tau_c", "tau_s"):
        assert abs(car["estimates"][k] - avg["estimates"][k]) < 5e-4 * abs(avg["truth"][k]), k
    assert car["max_relative_error"] < 1e-4
    assert car["worst_drift_deg_per_h"] < robustness.GOAL_DEG_H, car["drift_deg_per_h"]


def test_table_goes_between_the_readme_markers(tmp_path):
    r = {"row": "table1", "model": "averaged", "Q_cmd": 0.01, "relative_error": dict.fromkeys(
        ("omega_c", "omega_s", "tau_c", "tau_s"), 1e-6), "inv_tau_relative_error": 2e-6, "nco_offset_error_hz": 3e-9,
        "worst_drift_deg_per_h": 0.002, "worst_theta0_deg": 40, "within_goal": True}
    table = robustness.table_markdown([r, {**r, "worst_drift_deg_per_h": 0.02, "within_goal": False}])
    assert "| Table 1 | averaged | 0.01 | +0.0001 % |" in table and "**no**" in table
    readme = tmp_path / "README.md"
    readme.write_text(f"before\n{robustness.BEGIN}\nold\n{robustness.END}\nafter\n")
    robustness.write_readme(readme, table)
    text = readme.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "old" not in text and table in text
    assert robustness.BEGIN in (ROOT / "README.md").read_text()  # the README has the markers
