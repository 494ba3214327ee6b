"""hrg-run characterise: the smoke spec end to end (report, rate record, plots, exit codes), the known answers
of the procedures (a scale-factor error, a pure angle-dependent term), and a firmware over the bus."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from hrg_rig.harness import main

from characterise_support import characterise, strict, write

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "scenarios" / "characterise_smoke.toml"
EXAMPLE = ROOT / "scenarios" / "characterise.toml"
FIRMWARE_PY = ROOT / "examples" / "firmware_py" / "firmware.py"


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    code = main(["characterise", str(SMOKE), "--out", str(out), "-q"])
    return code, out, strict((out / "report.json").read_text())


def test_smoke_spec_writes_the_report_the_rate_record_and_the_plots(smoke):
    code, out, r = smoke
    assert code == 0 and r["passed"] and r["limits"] == {} and r["errors"] == {}
    for key in ("arw_deg_rt_h", "bias_instability_deg_h", "rrw_deg_h_rt_h", "allan", "sf_ppm", "sfn_ppm",
                "asymmetry_ppm", "bias_vs_theta", "max_rate_deg_s", "turn_on", "limits", "provenance"):
        assert key in r
    assert r["backend"] == "kernel"
    assert len(r["sf_ppm"]) == len(r["rates_deg_s"]) == 4
    assert r["bias_vs_theta"]["theta_deg"] == [0.0, 30.0, 60.0] and len(r["bias_vs_theta"]["bias_deg_h"]) == 3
    assert r["turn_on"]["seeds"] == [1, 2]
    mr = r["procedures"]["max_rate"]
    assert r["max_rate_deg_s"] is None or 1.0 <= r["max_rate_deg_s"] <= 9000.0
    assert r["max_rate_deg_s"] == mr.get("max_rate_deg_s") and mr["tried"][0][0] == 1.0
    assert r["max_rate_deg_s"] is not None or mr["reason"]
    # the static run's estimates were handed on: the rate table reads the Table-1 gyro's rates to 1 ppm
    assert r["procedures"]["static"]["estimates"]["omega_c"] == pytest.approx(6.18773, rel=1e-3)
    assert max(abs(x) for x in r["sf_ppm"]) < 1.0 and r["sfn_ppm"] < 1.0
    assert "kernel runs constant input rates only" in r["procedures"]["ramp"]["reason"]
    rec = np.load(out / "rate.npz")
    assert set(rec.files) == {"t", "rate_deg_h"} and len(rec["t"]) == len(rec["rate_deg_h"])
    assert rec["t"][0] >= 100.0 and rec["t"][-1] <= 300.0   # the measurement window: settle_s + measure_s
    for png in ("allan.png", "scale_factor.png", "bias_vs_theta.png"):
        assert (out / png).stat().st_size > 10_000


def test_the_allan_deviation_is_allantools_on_the_exported_record(smoke):
    import allantools
    _, out, r = smoke
    rec = np.load(out / "rate.npz")
    hz = 1.0 / float(np.median(np.diff(rec["t"])))
    assert hz == pytest.approx(20.0)   # the smoke spec's sample_hz
    tau = np.array(r["allan"]["tau_s"])
    t2, dev, _, _ = allantools.oadev(rec["rate_deg_h"], rate=hz, data_type="freq", taus=tau)
    np.testing.assert_allclose(t2, tau)
    np.testing.assert_allclose(r["allan"]["adev_deg_h"], dev, rtol=0.03)
    # and the record is the readout's rate: its mean is the static bias
    assert np.mean(rec["rate_deg_h"]) == pytest.approx(r["bias_deg_h"], rel=0.05, abs=1e-3)


STATIC_ONLY = """
[characterise]
scenario = "TABLE1"
settle_s = 40.0
sample_hz = 20.0
[set]
controller.startup_s = 30.0
controller.startup_gain = 10.0
controller.theta_hold = false
[static]
measure_s = 60.0
[limits]
{limits}
"""


def test_exit_codes_follow_the_spec_sheet(tmp_path, capsys):
    spec = write(tmp_path, STATIC_ONLY.format(limits="bias_deg_h = 1e6\nbias_instability_deg_h = 1e6"))
    code, _, err = characterise([spec, "--out", tmp_path / "pass", "-q"], capsys)
    r = strict((tmp_path / "pass" / "report.json").read_text())
    assert code == 0 and r["passed"] and all(v["pass"] for v in r["limits"].values()), err
    spec = write(tmp_path, STATIC_ONLY.format(limits="bias_deg_h = 1e6\nbias_instability_deg_h = 0.0\n"
                                                     "sfn_ppm = 1.0"))
    code, _, err = characterise([spec, "--out", tmp_path / "fail", "-q"], capsys)
    r = strict((tmp_path / "fail" / "report.json").read_text())
    assert code == 5 and not r["passed"]
    assert r["limits"]["bias_deg_h"]["pass"] and not r["limits"]["bias_instability_deg_h"]["pass"]
    assert r["limits"]["sfn_ppm"] == {"value": None, "limit": 1.0, "unit": "ppm", "kind": "<=",
                                      "meaning": "scale-factor nonlinearity over the rate table", "pass": False}
    assert "FAIL" in err


@pytest.mark.parametrize("text, message", [
    ("[static]\nmeasure_s = 1.0\n[oops]\n", "unknown table 'oops'"),
    ("[characterise]\nsettle_s = -1.0\n[static]\nmeasure_s = 1.0\n", "characterise.settle_s must be a time >= 0"),
    ("[static]\nmeasure_s = 0.0\n", "static.measure_s must be a time > 0"),
    ("[rate_table]\nmeasure_s = 1.0\n", "rate_table.rates_deg_s is required"),
    ("[rate_table]\nmeasure_s = 1.0\nrates_deg_s = []\n", "rate_table.rates_deg_s must be a non-empty list"),
    ("[turn_on]\nmeasure_s = 1.0\nseeds = [-1]\n", "turn_on.seeds must be a non-empty list of integers >= 0"),
    ("[max_rate]\nmeasure_s = 1.0\nfrom_deg_s = 5.0\nto_deg_s = 1.0\nresolution_deg_s = 1.0\n",
     "max_rate.from_deg_s must be below max_rate.to_deg_s"),
    ("[static]\nmeasure_s = 1.0\n[limits]\nnoise = 1.0\n", "unknown figure limits.noise"),
    ("[theta_bias]\nmeasure_s = 1.0\ntheta0_deg = [0.0, 90.0]\n", "theta_bias.theta0_deg must be within [-90, 90)"),
    ("[rate_table]\nmeasure_s = 1.0\nrates_deg_s = [1.0]\nstatic_estimates = true\n",
     "rate_table.static_estimates needs a [static] procedure"),
    ("[characterise]\nsettle_s = 1.0\n", "names no procedure"),
    ("[static]\nmeasure_s = 1.0\n[static.set]\nplant.q_factor = -1.0\n", "plant.q_factor"),
    ("[static]\nmeasure_s = 1.0\n[set]\nplant.rate_profile = [[0.0, 1.0], [1.0, 2.0]]\n", "plant.rate_profile"),
])
def test_bad_specs_are_one_line_and_exit_2(tmp_path, capsys, text, message):
    spec = write(tmp_path, text)
    code, out, err = characterise([spec, "--out", tmp_path / "out"], capsys)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("hrg-run: error: ") and message in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "out" / "report.json").exists()


def test_firmware_is_run_over_the_bus_not_the_kernel(tmp_path, capsys):
    code, _, err = characterise([SMOKE, "--out", tmp_path, "--backend", "kernel", "--firmware",
                                 f"{sys.executable} {FIRMWARE_PY}"], capsys)
    assert code == 2 and "--firmware runs over the bus" in err


# A gyro without imperfections: no split, no damping split (a rate reads back as itself but for the
# angular gains' ratio); the PI loops alone from a 30 s start-up.
IDEAL = """
[characterise]
scenario = "TABLE1"
settle_s = 40.0
sample_hz = 20.0
[set]
plant.split_hz = 0.0
plant.damping_split_per_s = {damping}
plant.theta_tau_deg = 5.0
controller.startup_s = 30.0
controller.startup_gain = 10.0
controller.theta_hold = false
controller.angular_gain = {k_ctl!r}
"""
SF_ERROR = 500e-6


def test_a_known_scale_factor_error_is_read_back_per_rate(tmp_path, capsys):
    """The controller's angular gain k_c below the plant's k = 0.3 by 1 + 500 ppm: the readout -theta/k_c of
    theta' = -k Omega is (k / k_c) Omega, a scale-factor error of 500 ppm at every rate, linear and symmetric."""
    reports = {}
    for name, k_ctl in (("same", 0.3), ("off", 0.3 / (1 + SF_ERROR))):
        spec = write(tmp_path, IDEAL.format(damping=0.0, k_ctl=k_ctl) + RATE_TABLE, f"{name}.toml")
        code, _, err = characterise([spec, "--out", tmp_path / name, "-q"], capsys)
        assert code == 0, err
        reports[name] = strict((tmp_path / name / "report.json").read_text())
        assert all(reports[name]["procedures"]["rate_table"]["locked"])
    same, off = reports["same"], reports["off"]
    # the ideal gyro's own scale factor (the same at every rate: -116 ppm at E = 0.1, Q = 0.01), then 500 ppm more
    assert max(same["sf_ppm"]) - min(same["sf_ppm"]) < 1.0
    for a, b in zip(same["sf_ppm"], off["sf_ppm"]):
        assert b - a == pytest.approx(SF_ERROR * 1e6, abs=1.0)
    assert off["sfn_ppm"] < 1.0 and abs(off["asymmetry_ppm"]) < 1.0


RATE_TABLE = """
[rate_table]
rates_deg_s = [-200.0, -20.0, -2.0, 2.0, 20.0, 200.0]
measure_s = 10.0
"""
DAMPING_SPLIT = 1e-4   # 1/s


def test_a_pure_damping_split_gives_the_sin_2_theta_bias_of_its_size(tmp_path, capsys):
    """A damping split alone (docs/equations.md, section 4.1: theta' = -k Omega + (tau_c sin 2th - tau_s cos 2th)
    E / (2 sqrt(E^2 - Q^2)), tau_c + i tau_s = D e^{2i theta_tau}), compensation off: the readout -theta/k drifts
    by -(D / 2k) E / sqrt(E^2 - Q^2) sin 2(theta0 - theta_tau), a sine of amplitude 34.5 deg/h at 2 theta0."""
    text = IDEAL.format(damping=DAMPING_SPLIT, k_ctl=0.3) + """
[theta_bias]
theta0_deg = [-75.0, -45.0, -30.0, 0.0, 15.0, 30.0, 45.0, 60.0, 75.0]
measure_s = 10.0
[theta_bias.set]
controller.theta_hold = true          # the start-up holds the pattern at theta0, released at its end
controller.theta_hold_until_s = 0.0
"""
    code, _, err = characterise([write(tmp_path, text), "--out", tmp_path / "out", "-q"], capsys)
    r = strict((tmp_path / "out" / "report.json").read_text())
    assert code == 0, err
    E, Q, k = 0.1, 0.01, 0.3
    amplitude = DAMPING_SPLIT / (2 * k) * E / math.sqrt(E * E - Q * Q) * math.degrees(1.0) * 3600.0
    th = np.array(r["bias_vs_theta"]["theta_deg"])
    expect = -amplitude * np.sin(np.radians(2 * (th - 5.0)))
    np.testing.assert_allclose(r["bias_vs_theta"]["bias_deg_h"], expect, rtol=0.01, atol=0.01 * amplitude)
    fit = r["procedures"]["theta_bias"]["fit"]
    assert fit["amplitude_deg_h"] == pytest.approx(amplitude, rel=0.01)
    assert math.cos(math.radians(2 * (fit["theta_p_deg"] - 5.0 - 90.0))) > 0.9999   # -sin 2(th - 5) = sin 2(th - 95)
    assert abs(fit["mean_deg_h"]) < 0.01 * amplitude


BUS = """
[characterise]
scenario = "TABLE1"
settle_s = 35.0
sample_hz = 20.0
[set]
plant.split_hz = 0.0                  # firmware_py compensates nothing: a split would lock the pattern in
plant.damping_split_per_s = 0.0
controller.startup_s = 30.0
controller.startup_gain = 10.0
controller.theta_hold = false
[rate_table]
rates_deg_s = [-20.0, 20.0]
measure_s = 5.0
ramp_s = 8.0
"""


@pytest.mark.slow
def test_a_firmware_over_the_bus_is_characterised_from_its_own_angle_readout(tmp_path, capsys):
    """examples/firmware_py on an ideal gyro, pattern free, its AngleReadout = -theta/k with k 500 ppm below
    the plant's: the rate table and the ramp read the reference controller's scale factor on the kernel (the
    same loops, the same gyro) and 500 ppm more, from its telemetry frames in the bus logs."""
    base = write(tmp_path, BUS.replace("ramp_s = 8.0\n", ""), "kernel.toml")
    code, _, err = characterise([base, "--out", tmp_path / "kernel", "-q"], capsys)
    assert code == 0, err
    own = strict((tmp_path / "kernel" / "report.json").read_text())["sf_ppm"]
    k = 0.3 / (1 + SF_ERROR)
    fw = f"{sys.executable} {FIRMWARE_PY} --quiet --no-theta-hold --angular-gain {k!r} --boost-gain 10 --boost-s 30"
    code, _, err = characterise([write(tmp_path, BUS), "--out", tmp_path / "out", "--firmware", fw, "-q"], capsys)
    r = strict((tmp_path / "out" / "report.json").read_text())
    assert code == 0 and r["backend"] == "bus" and r["errors"] == {}, err
    assert (tmp_path / "out" / "runs" / "rate_+20" / "bus.blf").exists()
    for a, b in zip(own, r["sf_ppm"]):
        assert b - a == pytest.approx(SF_ERROR * 1e6, abs=20.0)
    ramp = r["procedures"]["ramp"]
    assert ramp["scale_factor_ppm"] - np.mean(own) == pytest.approx(SF_ERROR * 1e6, abs=50.0)
    assert max(abs(x) for x in ramp["input_deg_s"]) > 15.0 and ramp["sfn_ppm"] < 1.0


NOISY = """
[characterise]
scenario = "TABLE1"
settle_s = 40.0
sample_hz = 10.0
[set]
plant.split_hz = 0.0
plant.damping_split_per_s = 0.0
plant.rate_noise_deg_rt_h = {arw!r}
controller.startup_s = 30.0
controller.startup_gain = 10.0
controller.theta_hold = false
[static]
measure_s = 3000.0
[turn_on]
seeds = [1, 2, 3]
measure_s = 100.0
[limits]
arw_deg_rt_h = {limit!r}
"""


@pytest.mark.parametrize("arw", [0.01, 0.1])
def test_injected_white_rate_noise_reads_back_as_its_arw_through_the_kernel(tmp_path, capsys, arw):
    """plant.rate_noise_deg_rt_h (white input-rate noise: the readout's ARW is that value) through the compiled
    kernel and the reference controller: the static run's ARW within 10 %, read off its -1/2 slope; each
    turn-on (electronics.seed) its own noise, so their biases differ, by about the ARW over the window."""
    spec = write(tmp_path, NOISY.format(arw=arw, limit=1.1 * arw))
    code, _, err = characterise([spec, "--out", tmp_path / "out", "-q"], capsys)
    r = strict((tmp_path / "out" / "report.json").read_text())
    assert code == 0 and r["limits"]["arw_deg_rt_h"]["pass"], err
    assert r["arw_deg_rt_h"] == pytest.approx(arw, rel=0.10)
    line = r["procedures"]["static"]["lines"]["arw"]
    assert line["tau_from_s"] <= 1.0 and line["tau_to_s"] >= 10.0   # from the shortest tau on, over decades
    bias = r["turn_on"]["bias_deg_h"]
    assert len(set(bias)) == 3
    # the mean rate over T of white rate noise: sigma = N / sqrt(T) (N in deg/h sqrt(s))
    assert 0.0 < r["turn_on"]["repeatability_deg_h"] < 5 * arw * 60.0 / math.sqrt(100.0)


def test_runs_in_worker_processes_give_the_same_report(smoke, tmp_path, capsys):
    """--jobs 2: the runs in two worker processes (spawned, the kernel loaded from its cache), the same
    figures as in one process."""
    _, _, one = smoke
    code, _, err = characterise([SMOKE, "--out", tmp_path, "--jobs", "2"], capsys)
    two = strict((tmp_path / "report.json").read_text())
    assert code == 0, err
    assert two["figures"] == one["figures"] and two["allan"] == one["allan"]
    assert "2 at a time" in err and "runs, static" in err   # the progress lines
