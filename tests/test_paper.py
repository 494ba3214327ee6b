"""The paper's observer and compensation (section 5), on the pure cores (in-process fast path), with
stated tolerances.  ``hrg-run paper`` runs the same scenarios over the bus, two processes each."""

import math

import numpy as np
import pytest

from hrg_controller import compensation, model, observer
from hrg_controller.loops import TABLE1_MODEL
from hrg_emulator.plant import PlantParams
from hrg_emulator.plant import state_from_slow
from hrg_node.scenario import ScenarioError

from conftest import run_direct

TRUTH = PlantParams.from_table(7412, 1.0, 1e5, -0.02334, -5, 5, 0.3)
W = np.array([TRUTH.omega_c, TRUTH.omega_s])
T = np.array([TRUTH.tau_c, TRUTH.tau_s])
from hrg_rig.commands.paper import STARTUP_GAIN, STARTUP_S as S  # the start-up stage of hrg-run paper
DEG_H = math.degrees(1) * 3600
G = observer.ObserverGains()


def _F(z):
    """Jacobian of (E', Q', theta', dphi') in p = (omega_c, omega_s, tau_c, tau_s), by the chain rule, of the
    first-order part of the model (M2): no forces, and inv_tau = 0 removes (i / 2 omega tau) T z."""
    cols = model.columns(model.ModelParams(TABLE1_MODEL.omega, 0.0), z[0], z[1], 0j, 0j)[:, :4]
    return np.array([model.slow_rates(z, (complex(cols[0, j]), complex(cols[1, j]))) for j in range(4)]).T


@pytest.mark.parametrize("E,Q,theta", [(0.1, 0.01, 0.0), (0.1, 0.01, 0.7), (0.2, -0.05, -1.1)])
def test_jacobians_are_eq10_and_PhiF_is_eq13(E, Q, theta):
    z5 = state_from_slow(E, Q, theta, 0.0)
    z = (complex(z5[0]), complex(z5[1]))
    F = _F(z)
    r = math.sqrt(E * E - Q * Q)
    s2, c2 = math.sin(2 * theta), math.cos(2 * theta)
    F_omega = np.array([[0, 0], [-r * s2, r * c2], [Q / 2 / r * c2, Q / 2 / r * s2], [E / 2 / r * c2, E / 2 / r * s2]])
    F_tau = np.array([[-r * c2, -r * s2], [0, 0], [E / 2 / r * s2, -E / 2 / r * c2], [Q / 2 / r * s2, -Q / 2 / r * c2]])
    assert np.allclose(F[:, :2], F_omega, atol=1e-12)  # eq. 10 as printed (it agrees with eq. 3)
    assert np.allclose(F[:, 2:], F_tau, atol=1e-12)
    Po, Pt = np.array(observer.Phi_omega(G, E, Q, theta)), np.array(observer.Phi_tau(G, E, Q, theta))
    assert np.allclose(Po @ F_omega, Q * np.diag([G.K3, G.K4]), rtol=1e-10, atol=1e-9)   # eq. 13
    assert np.allclose(Pt @ F_tau, E * np.diag([G.K1, G.K2]), rtol=1e-10, atol=1e-9)     # eq. 13
    # cross terms (docs/equations.md, note 4): the source of the paper's steady errors
    assert np.allclose(Po @ F_tau, G.K3 * E * np.array([[0, -1], [1, 0]]), atol=1e-9)
    assert np.allclose(Pt @ F_omega, G.K1 * Q * np.array([[0, 1], [-1, 0]]), atol=1e-9)


def test_phi_jacobian_matches_finite_differences():
    x = (0.1, 0.01, 0.3)
    for phi, Phi in ((observer.phi_omega, observer.Phi_omega), (observer.phi_tau, observer.Phi_tau)):
        J = np.array(Phi(G, *x))
        for j in range(3):
            d = np.zeros(3)
            d[j] = 1e-7
            num = (np.array(phi(G, *(np.array(x) + d))) - np.array(phi(G, *(np.array(x) - d)))) / 2e-7
            assert np.allclose(J[:, j], num, rtol=1e-6, atol=1e-3)


@pytest.fixture(scope="module")
def paper_observer():
    return run_direct({"controller.startup_s": S, "controller.startup_gain": STARTUP_GAIN, "controller.estimator": "paper", "run.duration_s": S + 120})


def _at(tr, t):
    return int(np.argmin(np.abs(tr["t"] - t)))


def test_paper_omega_observer_converges_with_the_predicted_steady_error(paper_observer):
    c, _, _ = paper_observer
    i = _at(c, S + 50)
    w_hat = np.array([c["omega_c"][i], c["omega_s"][i]])
    err = np.linalg.norm(w_hat - W) / np.linalg.norm(W)
    assert 0.01 < err < 0.10  # Fig. 3: converges, with a small steady error
    # the steady error is the tau-leak of note 4: e_omega = (E/Q) J tau with tau_hat = 0 in stage 2
    predicted = W - 10.0 * np.array([T[1], -T[0]])
    assert np.allclose(w_hat, predicted, atol=5e-3 * np.linalg.norm(W))
    # frozen in stage 3
    assert c["omega_c"][-1] == c["omega_c"][_at(c, S + 51)]


def test_paper_tau_observer_is_poor(paper_observer):
    c, _, _ = paper_observer
    t_hat = np.array([c["tau_c"][-1], c["tau_s"][-1]])
    assert np.linalg.norm(t_hat - T) > 0.5 * np.linalg.norm(T)  # Fig. 4


def test_tau_observer_with_exact_omega_is_exact():
    c, _, _ = run_direct({"controller.startup_s": S, "controller.startup_gain": STARTUP_GAIN, "controller.estimator": "paper",
                          "controller.omega_observer_s": [0.0, 0.0], "controller.estimates.omega_c": TRUTH.omega_c,
                          "controller.estimates.omega_s": TRUTH.omega_s, "run.duration_s": S + 120})
    t_hat = np.array([c["tau_c"][-1], c["tau_s"][-1]])
    assert np.allclose(t_hat, T, rtol=1e-3)  # Fig. 5


def test_omega_observer_diverges_without_quadrature():
    c, _, _ = run_direct({"controller.startup_s": S, "controller.startup_gain": STARTUP_GAIN, "controller.estimator": "paper", "controller.Q_cmd": 0.0,
                          "controller.allow_no_excitation": True, "controller.tau_observer_s": [0.0, 0.0],
                          "run.duration_s": S + 50})
    e0 = np.linalg.norm(W - [c["omega_c"][_at(c, S + 10)], c["omega_s"][_at(c, S + 10)]])
    e1 = np.linalg.norm(W - [c["omega_c"][-1], c["omega_s"][-1]])
    assert e1 > 1.5 * e0  # Fig. 6


@pytest.fixture(scope="module")
def improved_estimates():
    c, _, _ = run_direct({"controller.startup_s": S, "controller.startup_gain": STARTUP_GAIN, "controller.estimator": "improved", "run.duration_s": S + 120})
    return {k: float(c[k][-1]) for k in ("omega_c", "omega_s", "tau_c", "tau_s")}


def test_improved_estimator_within_one_percent(improved_estimates):
    truth = dict(omega_c=TRUTH.omega_c, omega_s=TRUTH.omega_s, tau_c=TRUTH.tau_c, tau_s=TRUTH.tau_s)
    for k, v in improved_estimates.items():
        assert abs(v - truth[k]) < 0.01 * abs(truth[k]), k       # the goal
        assert abs(v - truth[k]) < 1e-5 * abs(truth[k]), k       # what it achieves with wire quantisation


def _drift(flat):
    _, e, cs = run_direct({"controller.startup_s": S, "controller.startup_gain": STARTUP_GAIN, "controller.theta_hold_until_s": 0.0, "run.duration_s": S + 60,
                           **flat})
    i0, i1 = _at(e, S), _at(e, S + 60)
    return abs(e["theta"][i1] - e["theta"][i0]) / 60 * DEG_H, e, cs


@pytest.mark.parametrize("theta0,Q_cmd", [(0, 0.01), (40, 0.01), (70, 0.0)])
def test_improved_compensation_beats_drift_by_100x_and_stays_below_001_deg_h(improved_estimates, theta0, Q_cmd):
    base = {"plant.initial.theta_deg": float(theta0), "controller.theta_cmd_deg": float(theta0),
            "controller.Q_cmd": Q_cmd}
    off, _, _ = _drift(base)
    est = {f"controller.estimates.{k}": v for k, v in improved_estimates.items()}
    on, _, cs = _drift({**base, **est, "controller.compensation": "improved"})
    assert on < 0.01 and on * 100 < off, (on, off)
    assert cs.fl_withheld == 0


@pytest.mark.parametrize("model", ["averaged", "carrier"])
def test_angle_readout_follows_the_input_angle(improved_estimates, model):
    """Over > 300 deg of a rate profile (ramps of 6 deg/s^2 to 30 deg/s and back), on either plant model."""
    est = {f"controller.estimates.{k}": v for k, v in improved_estimates.items()}
    prof = [[S, 0.0], [S + 5, 30.0], [S + 15, 30.0], [S + 20, -10.0]]
    c, e, _ = run_direct({"controller.startup_s": S, "controller.startup_gain": STARTUP_GAIN, "controller.theta_hold_until_s": 0.0, "run.duration_s": S + 25,
                          "controller.Q_cmd": 0.0, "controller.compensation": "improved", "plant.rate_profile": prof,
                          "plant.model": model, **est})
    m = c["t"] >= S
    readout = np.degrees(c["angle"][m] - c["angle"][m][0])
    truth = np.degrees(e["input_angle"][m] - e["input_angle"][m][0])
    assert truth[-1] > 300  # it really rotated (deg)
    assert np.max(np.abs(readout - truth)) < 0.05  # deg, over > 300 deg of input


def test_compensation_guards_its_division():
    assert math.isnan(compensation.fl_paper(TABLE1_MODEL, 0.1, 0.01, 0.0, math.radians(89.9),
                                            (6.0, -1.0, -0.02, -0.004)))
    assert math.isnan(compensation.fl_paper(TABLE1_MODEL, 0.0, 0.0, 0.0, 0.0, (6.0, -1.0, -0.02, -0.004)))


def test_no_vibration_gives_finite_commands():
    from hrg_controller.loops import ControllerParams, ControllerState, step
    p = ControllerParams(dt=5e-4, estimator="improved", compensation="improved", improved_window=(0.0, 1.0))
    s = ControllerState()
    for _ in range(5):
        s, out, _ = step(p, s, 0.0, 0.0, 0.0, 0.0)
        assert all(math.isfinite(v) for v in out)
    assert s.fl_withheld == 5


def test_observer_scenario_needs_persistent_excitation():
    from hrg_controller.config import resolve_controller
    with pytest.raises(ScenarioError, match="E_cmd > Q_cmd > 0"):
        resolve_controller({"controller.estimator": "paper", "controller.Q_cmd": 0.0})
    with pytest.raises(ScenarioError, match="below E_cmd"):
        resolve_controller({"controller.estimator": "paper", "controller.Q_cmd": 0.2})


def test_improved_estimates_over_the_bus_two_processes(tmp_path):
    """The improved estimation stage as hrg-run paper runs it: emulator and controller as two processes
    over the embedded localbus, the estimates read from the controller's results."""
    import json
    import subprocess
    import sys
    out = tmp_path / "improved"
    sets = {"controller.startup_s": S, "controller.startup_gain": STARTUP_GAIN, "controller.estimator": "improved",
            "run.duration_s": S + 120}
    cmd = [sys.executable, "-m", "hrg_rig.harness", "loop", "--out", str(out)]
    for k, v in sets.items():
        cmd += ["--set", f"{k}={json.dumps(v)}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    est = json.loads((out / "controller.json").read_text())["estimates"]
    truth = dict(omega_c=TRUTH.omega_c, omega_s=TRUTH.omega_s, tau_c=TRUTH.tau_c, tau_s=TRUTH.tau_s)
    for k in truth:
        assert abs(est[k] - truth[k]) < 0.01 * abs(truth[k]), (k, est[k], truth[k])


def test_omega_observer_holds_while_the_cold_start_leaves_q_negative():
    """Default cold start with the paper's observers: when the omega window opens (10 s) the quadrature loop
    still has Q < 0 (-0.009), where eq. 13's error dynamics diverge (they reached NaN at 12.7 s); the
    observer holds its estimate until Q > 0 (eq. 14), then moves, and every estimate stays finite."""
    c, e, _ = run_direct({"controller.estimator": "paper", "run.duration_s": 20.0})
    assert all(np.isfinite(c[k]).all() for k in ("omega_c", "omega_s", "tau_c", "tau_s"))
    negative = (c["t"] >= 10.0) & (e["Q"] < -1e-3)
    assert negative.sum() > 10 and (c["omega_c"][negative] == 0.0).all()
    assert abs(c["omega_c"][-1]) > 0.0
