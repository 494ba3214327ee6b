"""hrg-run characterise's thermal procedure: the bias under a temperature profile with the estimates held
and tracked online -- the lag analysis on made-up records of a known lag, a pure damping-split tempco
through the kernel (the held run's bias the known formula, the tracked run's far below it), and the spec's
bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hrg_rig.characterise import procedures
from hrg_rig.characterise.backends import Record
from hrg_rig.characterise.spec import Procedure, Spec
from hrg_rig.harness import main

from characterise_support import TABLE1, characterise, strict, write

DEG_H = math.degrees(1.0) * 3600.0



# -- the analysis alone, on made-up records -----------------------------------------------------------

SETTLE, RAMP_FROM, RAMP_S, MEASURE, BLOCK = 50.0, 500.0, 3600.0, 5000.0, 100.0
T0, T1 = 300.0, 310.0
BETA, C_FIXED, C_TRACK = 0.04, 0.002, -0.0003   # deg/h/K, deg/h, deg/h


def made_up(lag_s: float) -> tuple[Spec, dict[str, Record]]:
    """A ramp T0 -> T1 over RAMP_S from RAMP_FROM into the window; the held run's bias C_FIXED + BETA (T - T0),
    the tracked run's C_TRACK + BETA (T - T_hat), T_hat the temperature seen through an exponential forgetting
    of time constant ``lag_s`` (the exact response: r L (1 - exp(-t/L)) behind on the ramp, decaying after)."""
    proc = Procedure("thermal", MEASURE, {}, {"profile_k": [[RAMP_FROM, T0], [RAMP_FROM + RAMP_S, T1]],
                                              "block_s": BLOCK,
                                              "tracking": {"controller.forgetting_s": lag_s}})
    spec = Spec(Path("made_up.toml"), {}, SETTLE, 10.0, {"thermal": proc})
    t = np.arange(0.0, SETTLE + MEASURE + 1e-9, 0.1)
    u = t - SETTLE - RAMP_FROM                     # time into the ramp
    r = (T1 - T0) / RAMP_S                         # K/s
    temp = T0 + r * np.clip(u, 0.0, RAMP_S)
    behind = np.where(u <= 0, 0.0, r * lag_s * (1.0 - np.exp(-np.clip(u, 0.0, RAMP_S) / lag_s)))
    behind = np.where(u > RAMP_S, behind * np.exp(-(u - RAMP_S) / lag_s), behind)
    recs = {}
    for name, bias in (("thermal_fixed", C_FIXED + BETA * (temp - T0)), ("thermal_tracking", C_TRACK + BETA * behind)):
        rad_s = bias / DEG_H
        angle = np.concatenate([[0.0], np.cumsum(0.5 * (rad_s[1:] + rad_s[:-1]) * np.diff(t))])
        recs[name] = Record(t, angle, True)
    return spec, recs


@pytest.mark.parametrize("lag_s", [20.0, 100.0])
def test_the_lag_of_made_up_records_is_read_back(lag_s):
    """The tracked bias the exponential forgetting's response to the held bias's change, of a known time
    constant: that lag back within 1 % (the ramp's start and the decay after it included), the bias per
    kelvin, the tracked run's own bias and both peaks as made."""
    spec, recs = made_up(lag_s)
    r = procedures.thermal(spec, recs)
    assert r["t_s"][0] == BLOCK / 2 and r["t_s"][-1] == MEASURE - BLOCK / 2 and len(r["t_s"]) == MEASURE / BLOCK
    assert r["temperature_k"][0] == T0 and r["temperature_k"][-1] == T1
    np.testing.assert_allclose(r["bias_fixed_deg_h"], C_FIXED + BETA * (np.array(r["temperature_k"]) - T0),
                               atol=1e-9)
    assert r["bias_untracked_deg_h"] == pytest.approx(C_FIXED + BETA * (T1 - T0), rel=1e-6)
    assert r["bias_per_k_deg_h"] == pytest.approx(BETA, rel=1e-6)
    assert r["lag_s"] == pytest.approx(lag_s, rel=0.01) and r["forgetting_s"] == lag_s
    assert r["lag_offset_deg_h"] == pytest.approx(C_TRACK, abs=0.01 * BETA * (T1 - T0) / RAMP_S * lag_s)
    steady = BETA * (T1 - T0) / RAMP_S * lag_s      # beta T' L, on the ramp
    assert r["bias_deg_h"] == pytest.approx(steady + C_TRACK, rel=0.01)


def test_no_lag_is_read_without_a_temperature_change():
    spec, recs = made_up(20.0)
    proc = spec.procedures["thermal"]
    flat = Procedure("thermal", proc.measure_s, {}, {**proc.params, "profile_k": [[0.0, T0]]})
    r = procedures.thermal(Spec(spec.path, {}, SETTLE, 10.0, {"thermal": flat}), recs)
    assert r["lag_s"] is None and "temperature does not change" in r["lag_reason"]


# -- through the kernel: a pure damping-split tempco ---------------------------------------------------

# A gyro without imperfections at T_ref (no split, no damping split) but a damping split's tempco along
# theta_tau = 45 deg; a 30 s start-up, the improved estimator over the next 40 s, then its compensation with
# the pattern free.  At theta = 0 the readout drifts by -(D / 2k) E / sqrt(E^2 - Q^2) sin 2(0 - 45 deg) =
# +(D / 2k) E / sqrt(E^2 - Q^2) (docs/equations.md, section 4.1), D = c_dtau (T - T_ref), and a drifting
# pattern stays where sin 2(theta - theta_tau) is flat.
DAMPING_TEMPCO = 1e-6       # 1/s/K
RAMP = (50.0, 450.0)        # from the window's start [s]: 300 -> 310 K
FORGETTING_S = 20.0
def thermal_spec(settle_s: float, window_s: float, profile: str, block_s: float, forgetting_s: float,
                 measure_s: float, tempco: float) -> str:
    """A spec of the thermal procedure alone: a damping split's tempco on a gyro with no other imperfection."""
    return f"""
[characterise]
scenario = "TABLE1"
settle_s = {settle_s}
sample_hz = 20.0
[set]
plant.split_hz = 0.0
plant.damping_split_per_s = 0.0
plant.theta_tau_deg = 45.0
controller.startup_s = 30.0
controller.startup_gain = 10.0
controller.estimator = "improved"
controller.improved_window_s = [0.0, {window_s}]
controller.theta_hold_until_s = {window_s}
controller.compensation = "improved"
controller.compensation_from_s = {window_s}
[thermal]
profile_k = {profile}
block_s = {block_s}
measure_s = {measure_s}
[thermal.set]
plant.tempco.damping_split_per_s_per_k = {tempco}
[thermal.tracking]
controller.forgetting_s = {forgetting_s}
"""


KERNEL = thermal_spec(80.0, 40.0, f"[[{RAMP[0]}, 300.0], [{RAMP[1]}, 310.0]]", 50.0, FORGETTING_S, 700.0,
                      DAMPING_TEMPCO) + "[limits]\nthermal_bias_deg_h = LIMIT\n"


@pytest.fixture(scope="module")
def damping_tempco(tmp_path_factory):
    out = tmp_path_factory.mktemp("thermal")
    spec = out / "spec.toml"
    spec.write_text(KERNEL.replace("TABLE1", str(TABLE1)).replace("LIMIT", "1.0"))
    code = main(["characterise", str(spec), "--out", str(out / "out"), "-q"])
    return code, out / "out", strict((out / "out" / "report.json").read_text())


def test_a_damping_split_tempco_held_drifts_as_the_formula_says(damping_tempco):
    code, out, r = damping_tempco
    tm = r["procedures"]["thermal"]
    assert code == 0 and r["errors"] == {} and tm["locked"] == {"fixed": True, "tracking": True}
    E, Q, k = 0.1, 0.01, 0.3
    per_k = DAMPING_TEMPCO / (2 * k) * E / math.sqrt(E * E - Q * Q) * DEG_H    # deg/h/K
    expect = per_k * (np.array(r["thermal"]["temperature_k"]) - 300.0)
    np.testing.assert_allclose(r["thermal"]["bias_fixed_deg_h"], expect, rtol=2e-3, atol=2e-3 * per_k)
    assert tm["bias_per_k_deg_h"] == pytest.approx(per_k, rel=1e-3)
    assert r["thermal_bias_untracked_deg_h"] == pytest.approx(10.0 * per_k, rel=1e-3)
    assert (out / "thermal.png").stat().st_size > 10_000


def test_tracking_online_keeps_the_bias_far_below_and_lags_by_its_forgetting_time(damping_tempco):
    """With the window open to the end the estimator follows D(T): on the ramp its bias is the held one's
    slope times the lag (beta T' L), an exponential forgetting's lag about its forgetting time; off the ramp
    it falls back to the floor."""
    _, _, r = damping_tempco
    tm = r["procedures"]["thermal"]
    t = np.array(r["thermal"]["t_s"])
    track, fixed = np.array(r["thermal"]["bias_tracking_deg_h"]), np.array(r["thermal"]["bias_fixed_deg_h"])
    assert r["thermal_bias_deg_h"] == r["figures"]["thermal_bias_deg_h"] == tm["bias_deg_h"]
    assert r["thermal_bias_deg_h"] < 0.1 * r["thermal_bias_untracked_deg_h"]
    after = t > RAMP[1] + 5 * FORGETTING_S
    assert np.max(np.abs(track[after])) < 0.01 * np.max(np.abs(fixed[after]))
    assert r["thermal_lag_s"] == pytest.approx(FORGETTING_S, rel=0.05)   # measured 19.7 s
    on_ramp = (t > RAMP[0] + 5 * FORGETTING_S) & (t < RAMP[1])
    slope = tm["bias_per_k_deg_h"] * 10.0 / (RAMP[1] - RAMP[0])            # deg/h/s, held
    np.testing.assert_allclose(track[on_ramp], slope * FORGETTING_S, rtol=0.05)
    assert r["limits"]["thermal_bias_deg_h"]["pass"]


@pytest.mark.parametrize("text, message", [
    ("profile_k = 300.0\nblock_s = 10.0\n", "thermal.profile_k must be a non-empty list of [t, K] pairs"),
    ("profile_k = [[10.0, 300.0], [5.0, 310.0]]\nblock_s = 10.0\n", "thermal.profile_k must be a non-empty list"),
    ("profile_k = [[-1.0, 300.0]]\nblock_s = 10.0\n", "t >= 0 [s] increasing"),
    ("profile_k = [[0.0, 300.0]]\n", "thermal.block_s is required"),
    ("profile_k = [[0.0, 300.0]]\nblock_s = 0.0\n", "thermal.block_s must be a number > 0"),
    ("profile_k = [[0.0, 300.0]]\nblock_s = 200.0\n", "thermal.block_s must be at most thermal.measure_s"),
    ("profile_k = [[0.0, 300.0]]\nblock_s = 10.0\n[thermal.set]\ncontroller.estimator = \"off\"\n",
     "thermal needs controller.estimator = \"improved\""),
    ("profile_k = [[0.0, 300.0]]\nblock_s = 10.0\n[thermal.set]\nplant.temperature_profile = [[0.0, 300.0]]\n",
     "the procedure's profile is thermal.profile_k"),
    ("profile_k = [[0.0, 300.0], [10.0, 1e5]]\nblock_s = 10.0\n", "plant.temperature_profile"),
    ("profile_k = [[0.0, 300.0]]\nblock_s = 10.0\ntracking = 3\n", "thermal.tracking must be a table of scenario keys"),
    ("profile_k = [[0.0, 300.0]]\nblock_s = 10.0\n[thermal.tracking]\ncontroller.forgetting_s = -1.0\n",
     "controller.forgetting_s"),
    ("profile_k = [[0.0, 300.0]]\nblock_s = 10.0\n[thermal.tracking]\ncontroller.improved_window_s = [0.0, 1.0]\n",
     "the tracking run keeps the window open"),
    ("profile_k = [[0.0, 300.0]]\nblock_s = 10.0\n[thermal.tracking]\nplant.temperature_profile = [[0.0, 300.0]]\n",
     "thermal.tracking.plant.temperature_profile: the procedure's profile is thermal.profile_k"),
])
def test_bad_thermal_specs_are_one_line_and_exit_2(tmp_path, capsys, text, message):
    spec = write(tmp_path, "[characterise]\nscenario = \"TABLE1\"\n[set]\ncontroller.estimator = \"improved\"\n"
                           "[thermal]\nmeasure_s = 100.0\n" + text)
    code, out, err = characterise([spec, "--out", tmp_path / "out"], capsys)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("hrg-run: error: ") and message in err, err
    assert not (tmp_path / "out" / "report.json").exists()


BUS = thermal_spec(42.0, 10.0, "[[0.0, 300.0], [10.0, 310.0]]", 10.0, 5.0, 20.0, 1e-6)


@pytest.mark.slow
def test_over_the_bus_the_thermal_procedure_reads_what_the_kernel_reads(tmp_path, capsys):
    """Both nodes over the bus (the reference controller's telemetry, AngleReadout) and the kernel: the same
    loops on the same gyro, so the same biases, held and tracked, to 1 % of the held one's peak."""
    spec = write(tmp_path, BUS)
    reports = {}
    for backend in ("kernel", "bus"):
        code, _, err = characterise([spec, "--out", tmp_path / backend, "--backend", backend, "-q"], capsys)
        reports[backend] = strict((tmp_path / backend / "report.json").read_text())
        assert code == 0 and reports[backend]["errors"] == {}, err
        assert reports[backend]["procedures"]["thermal"]["locked"] == {"fixed": True, "tracking": True}
    k, b = reports["kernel"]["thermal"], reports["bus"]["thermal"]
    assert (tmp_path / "bus" / "runs" / "thermal_tracking" / "bus.blf").exists()
    tol = 0.01 * reports["kernel"]["thermal_bias_untracked_deg_h"]
    np.testing.assert_allclose(b["bias_fixed_deg_h"], k["bias_fixed_deg_h"], atol=tol)
    np.testing.assert_allclose(b["bias_tracking_deg_h"], k["bias_tracking_deg_h"], atol=tol)
    assert max(k["bias_tracking_deg_h"]) < 0.5 * max(k["bias_fixed_deg_h"])


def test_a_block_without_two_readout_samples_is_the_procedure_s_error(tmp_path, capsys):
    """block_s shorter than two of the readout's samples: the procedure fails with its reason in the report
    (errors), not a NaN figure."""
    text = KERNEL.replace("block_s = 50.0", "block_s = 0.04").replace("measure_s = 700.0", "measure_s = 1.0")
    code, _, err = characterise([write(tmp_path, text.replace("LIMIT", "1.0")), "--out", tmp_path / "out", "-q"],
                                capsys)
    r = strict((tmp_path / "out" / "report.json").read_text())
    assert code == 5 and "fewer than 2 readout samples" in r["errors"]["thermal"], err
    assert r["thermal_bias_deg_h"] is None and not r["limits"]["thermal_bias_deg_h"]["pass"]
