"""The reference controller over lost pickoffs: in real time a pickoff that does not arrive is a jump of
its Counter (docs/firmware.md, section 4), and the controller steps on with ``gap`` = the samples missed:
its schedule stays on the electronics' cycles, and its estimators leave out the interval that spans more
than one cycle (taken as one, 2 % lost samples biased tau by a third of a percent)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hrg_controller.config import controller_params, resolve_controller
from hrg_controller.loops import initial_state, step
from hrg_rig.campaign.figures import truth
from hrg_emulator.config import build_gyro
from hrg_emulator.config import resolve_emulator
from hrg_rig.inprocess import wire_resolutions
from hrg_wire.contract import DEFAULT_DBC, Contract
from hrg_wire.conventions import ForcerCommand
from hrg_wire.quantisation import on_wire

ESTIMATING = {"controller.estimator": "improved", "controller.improved_window_s": [2.0, 20.0],
              "run.duration_s": 21.0}
LOST = 0.02  # share of the pickoffs lost (drawn per cycle)


def closed_loop(flat, lost: float, gaps: bool, seed: int = 1):
    """The gyro core and the controller core in one process, the wire's resolution both ways; a lost pickoff
    is not stepped on (the plant runs on under the last command), and the next sample carries the gap
    (or not: ``gaps`` False).  Returns the controller's final state, the cycles run, the truth."""
    emu_cfg, ctl_cfg = resolve_emulator(flat), resolve_controller(flat)
    gyro, state = build_gyro(emu_cfg)
    p = controller_params(ctl_cfg)
    ps, q = wire_resolutions(Contract.load(DEFAULT_DBC))
    cs, applied, gap = initial_state(p), None, 0
    n = int(round(emu_cfg["run.duration_s"] * emu_cfg["run.cycle_hz"]))
    rng = np.random.default_rng(seed)
    for k in range(n):
        cx, sx, cy, sy = (on_wire(x, r) for x, r in zip(gyro.sense(state), ps))
        if k > 0 and rng.random() < lost:
            gap += 1
        else:
            cs, out, _ = step(p, cs, cx, sx, cy, sy, applied, gap if gaps else 0)
            applied, gap = ForcerCommand(*(on_wire(x, r) for x, r in zip(out, q))), 0
        state, _ = gyro.advance(state, applied)
    return cs, n, truth(emu_cfg)


def errors_pct(cs, tr) -> tuple[float, float]:
    est = cs.p_hat
    return (100 * math.hypot(est[0] - tr["omega_c"], est[1] - tr["omega_s"]) / math.hypot(tr["omega_c"], tr["omega_s"]),
            100 * math.hypot(est[2] - tr["tau_c"], est[3] - tr["tau_s"]) / math.hypot(tr["tau_c"], tr["tau_s"]))


def test_lost_pickoffs_leave_the_schedule_on_time_and_the_estimates_unbiased():
    cs, n, tr = closed_loop(ESTIMATING, LOST, gaps=True)
    assert cs.cycles == n                                   # the samples' count is the electronics' cycles
    omega_pct, tau_pct = errors_pct(cs, tr)
    assert omega_pct < 1e-5 and tau_pct < 1e-3, (omega_pct, tau_pct)   # measured 1.3e-7 %, 7e-5 %
    # the same losses taken as consecutive samples: the test's scenario is sensitive to them
    cs0, _, _ = closed_loop(ESTIMATING, LOST, gaps=False)
    assert cs0.cycles < 0.99 * n and errors_pct(cs0, tr)[1] > 0.05


def test_a_gap_over_the_end_of_the_start_up_still_hands_over_bumplessly():
    """The start-up stage's end (10x gains -> Table 1) falls inside a gap: the first sample after it is
    handed over as the sample at the end itself would be: the same command with either gains, but for this
    cycle's integral step (its weight differs by the gain ratio: K e h (r - 1) / (2 tau), 6e-4 of e here)."""
    after = controller_params(resolve_controller({"controller.startup_s": 1.0, "controller.startup_gain": 10.0}))
    still = controller_params(resolve_controller({"controller.startup_s": 2.0, "controller.startup_gain": 10.0}))
    end = after.startup_cycles
    s = initial_state(after)._replace(cycles=end - 2, i_E=3e-3, i_Q=-2e-3, i_theta=1e-3, i_Li=1e-4, theta=0.01,
                                      has_prev=True, has_last=True, has_before=True)
    sample = (0.31, 0.01, 0.02, 0.015)  # E ~ 0.1, off the commands: every loop's error is not 0
    handed, out, _ = step(after, s, *sample, None, 3)          # cycles end - 2 .. end + 1: the end inside
    _, out_still, _ = step(still, s, *sample, None, 3)          # the same, still in the start-up (10x gains)
    assert still.startup_cycles > end + 1
    assert handed.cycles == end + 2
    assert np.allclose(out, out_still, rtol=2e-3, atol=0), (out, out_still)


def test_the_improved_estimators_second_angle_holds_the_pattern_there_over_the_windows_second_half_and_back():
    """controller.excitation_theta_deg: the theta-hold's command ramps to the second angle over one excitation
    period from the window's middle, holds it to the window's end and ramps back (the plant's truth)."""
    from hrg_rig import inprocess
    flat = {"controller.estimator": "improved", "controller.improved_window_s": [1.0, 29.0],  # 4-32 s of run time
            "controller.excitation_theta_deg": 30.0, "controller.excitation_period_s": 5.0,
            "controller.theta_hold_until_s": 100.0, "run.duration_s": 70.0, "controller.startup_s": 3.0,
            "controller.startup_gain": 10.0}
    r = inprocess.run(flat, every=200)
    t, th = r.emulator["t"], np.degrees(r.emulator["theta"])

    def at(a, b):
        return th[(t >= a) & (t < b)]
    assert np.all(np.abs(at(4.0, 18.0)) < 1.0)            # the first half at theta_cmd = 0 (the Q excitation: 0.6 deg)
    assert np.all(np.abs(at(26.0, 32.0) - 30.0) < 2.0)    # the second half at 30 deg (the ramp 18-23 s)
    assert np.all(np.abs(at(60.0, 70.0)) < 4.0)           # back after the window (the ramp 32-37 s; the Table-1
    assert np.max(np.abs(at(65.0, 70.0))) < np.max(np.abs(at(60.0, 65.0)))  # hold settles slowly: -3.6 deg at 60 s)
    assert np.max(at(18.0, 32.0)) > 25.0
    off = inprocess.run({**flat, "controller.excitation_theta_deg": 0.0}, every=200)
    assert np.max(np.abs(np.degrees(off.emulator["theta"]))) < 1.0


def test_a_second_angle_needs_the_theta_hold():
    import pytest
    from hrg_node.scenario import ScenarioError
    with pytest.raises(ScenarioError, match="controller.excitation_theta_deg: .* needs controller.theta_hold = true"):
        resolve_controller({"controller.excitation_theta_deg": 45.0, "controller.theta_hold": False,
                            "controller.estimator": "improved"})
    resolve_controller({"controller.excitation_theta_deg": 45.0, "controller.theta_hold": False})  # no estimator: moot


@pytest.mark.parametrize("order", [1, 3])
def test_the_nco_offsets_rate_keeps_time_over_lost_pickoffs(order):
    """controller.frequency_order under a fast ramp of the mean frequency (0.1 Hz in 21 s): the estimates with 2 %
    of the pickoffs lost (gaps) near those without losses -- the offset's columns are sheared over the gaps too
    (without that, order 1: 0.0032 % and 0.20 %; order 3: 7.6e-5 % and 0.0040 %) -- and far better than without
    the rate."""
    ramp = {**ESTIMATING, "plant.temperature_profile": [[0.0, 300.0], [21.0, 310.0]],
            "plant.tempco.omega_hz_per_k": 0.01}
    lossless, _, tr = closed_loop({**ramp, "controller.frequency_order": order}, 0.0, gaps=True)
    lossy, _, _ = closed_loop({**ramp, "controller.frequency_order": order}, LOST, gaps=True)
    without, _, _ = closed_loop({**ramp, "controller.frequency_order": 0}, 0.0, gaps=True)
    (w0, t0), (w1, t1), (w2, t2) = errors_pct(lossless, tr), errors_pct(lossy, tr), errors_pct(without, tr)
    # measured (orders 1 and 3): lossless 2.8e-7 % and 1.5e-5 %, lossy 1.2e-6 % and 2.9e-5 %
    assert w0 < 1e-6 and t0 < 5e-5 and w1 < 1e-5 and t1 < 1e-4, (w0, w1, t0, t1)
    assert w2 > 1e5 * w1 and t2 > 1e5 * t1, (w1, w2, t1, t2)     # measured 4.4 % and 156 %
