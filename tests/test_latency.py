"""``hrg-run latency``: the report of a short real-time run, the latency budget's theory (rig/hrg_rig/budget.py)
against its closed forms, and a lock-step delay sweep against the theory."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from hrg_rig import budget

HARNESS = [sys.executable, "-m", "hrg_rig.harness", "latency"]
TABLE1 = {"controller.E_cmd": 0.1, "controller.Q_cmd": 0.01, "plant.omega_hz": 7412.0, "plant.q_factor": 1e5,
          "controller.gains.K_E": 2e5, "controller.gains.tau_E": 1.7, "controller.gains.K_Q": 2e5,
          "controller.gains.tau_Q": 1.7, "controller.gains.K_Li": 5e3, "controller.gains.tau_Li": 1.7}


def strict_json(path):
    def refuse(c):
        raise ValueError(f"non-strict JSON constant {c}")
    return json.loads(path.read_text(), parse_constant=refuse)


def test_pure_delay_loop_limit_is_the_closed_form():
    """Without the integral (c = 0) and a pure integrator plant, (B1) is 2 z^(D+1) (z - 1) + a (z + 1) = 0: on
    the unit circle 2 |z - 1| = a |z + 1| and (D + 1) w = pi/2, so it is stable iff a < 2 tan(pi / (4 (D + 1)))
    (the sample the mean over the cycle before: half a cycle more than an instantaneous one)."""
    for D in range(0, 8):
        a_max = 2.0 * math.tan(math.pi / (4 * (D + 1)))
        assert budget.fast_pole(budget.Loop("p", 0.99 * a_max, 1.0, 0.0), D) < 1.0
        assert budget.fast_pole(budget.Loop("p", 1.01 * a_max, 1.0, 0.0), D) > 1.0
        assert abs(budget.critical_delay(budget.Loop("p", a_max, 1.0, 0.0)) - D) < 0.01


def test_table1_pll_limits():
    """The PLL at Table 1 (a = 2 sqrt(E^2-Q^2) K_Li h = 0.995 at 1 kHz): docs/equations.md, section 5.2: the figures are
    for an instantaneous sample (one cycle of delay marginal at 1 kHz, |z| ~ 0.998; 0.71 at 2 kHz); with the
    demodulator's half cycle one cycle of delay is unstable at 1 kHz (|z| = 1.064), damped at 2 kHz (0.847)
    and at 4 kHz (0.68); PLL first, far ahead of the other loops."""
    poles = {hz: budget.fast_pole(budget.loops({**TABLE1, "run.cycle_hz": hz})[0], 1) for hz in (1e3, 2e3, 4e3)}
    assert poles[1e3] == pytest.approx(1.064, abs=1e-3) and poles[2e3] == pytest.approx(0.847, abs=2e-3)
    assert poles[4e3] == pytest.approx(0.68, abs=0.01)
    for hz, lockstep, realtime in ((1e3, 1, 0), (2e3, 3, 2), (4e3, 6, 5)):
        loops = budget.loops({**TABLE1, "run.cycle_hz": hz})
        assert [lp.name for lp in loops] == ["pll", "amplitude", "quadrature", "theta_hold"]
        assert budget.first_unstable(loops[0]) == lockstep and budget.first_unstable(loops[0], 1) == realtime
        assert min(budget.critical_delay(lp) for lp in loops[1:]) > 100 * budget.critical_delay(loops[0])


def test_measured_pole_recovers_the_recursion():
    """The fit of :func:`budget.measured_pole` on a free response of (B1) without its integral mode: a pure
    integrator under proportional control of the cycle's mean, y_k = (x_{k-1} + x_k)/2, D cycles late."""
    for D, a in ((0, 0.5), (2, 0.4), (5, 0.2)):
        x, u = np.zeros(900), np.zeros(900)
        x[300] = 0.01
        for k in range(300, 899):
            u[k] = -0.5 * (x[k - 1] + x[k])
            x[k + 1] = x[k] + a * (u[k - D] if k - D >= 300 else 0.0)
        rho = budget.fast_pole(budget.Loop("p", a, 1.0, 0.0), D)
        assert budget.measured_pole(x + 1e-3, 300, D) == pytest.approx(rho, rel=1e-6)


@pytest.mark.realtime
def test_latency_report_of_a_short_real_time_run(tmp_path):
    p = subprocess.run([*HARNESS, "--rates", "2000", "--duration-s", "2", "--rtt-count", "300", "--out",
                        str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r = strict_json(tmp_path / "latency.json")
    rate = r["rates"]["2000"]
    lat, rtt = rate["latency"], rate["rtt"]
    assert 0 < lat["p50_us"] <= lat["p90_us"] <= lat["p99_us"] <= lat["p99.9_us"] <= lat["max_us"]
    assert 0 < rtt["p50_us"] <= rtt["p99_us"] and rtt["count"] == 300
    run = rate["runs"][0]
    # the start handshake: the clock starts at the controller's first answer, however slow its start, so
    # every one of the 4000 ticks counts (none is start-up); cycle 0, the handshake itself, is not timed
    assert run["deadline"]["startup_unanswered"] == 0 and run["deadline"]["answered_cycles"] == 4000
    assert run["latency"]["sent"] == 4000 and 0 < run["latency"]["answered"] <= 3999
    assert r["clock"].startswith("time.perf_counter()")   # localbus (the default): one monotonic clock
    assert rate["deadline_cycles"] > 0 and 0 <= rate["deadline_misses"] <= rate["deadline_cycles"]
    assert (tmp_path / "latency.png").stat().st_size > 0
    assert "p99.9" in p.stderr and "[1/1] 2000 Hz" in p.stderr


def test_lockstep_delay_sweep_agrees_with_the_theory(tmp_path):
    """2 kHz lock-step: stable with 2 cycles of added command delay (the measured decay that of (B1) at the
    step's operating point), lock lost with 3, as the theory says."""
    p = subprocess.run([*HARNESS, "--budget", "--rates", "2000", "--schedules", "lockstep", "--delays", "2,3",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r = strict_json(tmp_path / "budget.json")
    sweep = r["sweeps"]["lockstep_2000"]
    assert sweep["theory_first_unstable_d"] == 3 and sweep["measured_first_unstable_d"] == 3
    assert sweep["agrees_within_one_cycle"] and r["agrees_within_one_cycle"]
    stable = sweep["delays"][0]
    assert not stable["lost"] and stable["measured_pole"] == pytest.approx(stable["theory_pole_at_step"], abs=2e-3)
    assert (tmp_path / "budget.png").stat().st_size > 0


@pytest.mark.parametrize("argv, words", [(["--rates", "0"], "--rates"), (["--duration-s", "-1"], "--duration-s"),
                                         (["--budget", "--delays", "x"], "--delays"),
                                         (["--firmware", " "], "--firmware: empty command")])
def test_bad_input_is_one_line(tmp_path, argv, words):
    p = subprocess.run([*HARNESS, *argv, "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and ": error: " in err[0] and words in err[0], err


@pytest.mark.realtime
def test_a_rate_below_the_default_trace_rate_runs(tmp_path):
    """Issue 19: ``--rates 100`` (any run.cycle_hz below the default run.trace_hz, 200 Hz) exited 2 with
    "run.trace_hz: at most one sample per cycle"; a trace rate above the cycle rate now records every cycle."""
    p = subprocess.run([*HARNESS, "--rates", "100", "--duration-s", "1", "--rtt-count", "20", "--out",
                        str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert "trace_hz" not in p.stderr and p.returncode in (0, 3), p.stderr
    report = strict_json(tmp_path / "latency.json")
    assert report["rates"]["100"]["runs"][0]["latency"]["sent"] == 100
    trace = np.load(tmp_path / "100hz_0" / "emulator_trace.npz")
    assert len(trace["t"]) == 101 and len(trace["latency_us"]) == 100   # every cycle, and the final state
