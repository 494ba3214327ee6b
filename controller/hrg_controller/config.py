"""The controller's scenario keys (section ``controller``) and the parameters built from them."""

from __future__ import annotations

import math
from typing import Any

from hrg_node import table1
from hrg_node.scenario import (EMULATOR_SECTIONS, ESTIMATE_KEYS, MAX_DURATION_S, RUN_SCHEMA, SHARED_SECTIONS, Key,
                               ScenarioError, Schema, check_run, resolve)
from hrg_node.setpoints import MAX_ENERGY, SETPOINTS

from .loops import COMPENSATIONS, TABLE1_AMPLITUDE, TABLE1_PLL, TABLE1_QUADRATURE, ControllerParams, PIGains
from .model import ModelParams
from .observer import MAX_FREQUENCY_ORDER, ObserverGains

INF = math.inf

# Plausibility ranges of the controller's physical keys (reasons with each; --help-keys prints them).
# Loop and observer gains: 5000x the largest of Table 1 (2e5); beyond that any loop at any cycle rate here
# is unstable and only saturates.
MAX_GAIN = 1e9
# PI time constants and the forgetting time: 1 ms (a cycle at 1 kHz) to the longest run.
TIME_CONSTANT_RANGE = (1e-3, MAX_DURATION_S)
# The model the controller assumes: the same resonators as the emulator's plant.omega_hz / q_factor.
OMEGA_HZ_RANGE = (100.0, 100_000.0)
Q_FACTOR_RANGE = (10.0, 1e9)
# Initial estimates: a split of 10 % of the highest mean frequency, 2 pi 1e4 rad/s; damping splits alike.
MAX_ESTIMATE = 2 * math.pi * 1e4
# Schedule times (theta_hold_until_s, compensation_from_s, the observer windows) are only compared with the
# run's clock: any value is safe (one beyond the run means never, e.g. [0, 1e9] in scripts/bench), so they
# have no range.
_GAIN = dict(positive=True, hi=MAX_GAIN, why="5000x Table 1's largest gain")
_TAU = dict(lo=TIME_CONSTANT_RANGE[0], hi=TIME_CONSTANT_RANGE[1], why="1 ms to the longest run")
_EST = dict(lo=-MAX_ESTIMATE, hi=MAX_ESTIMATE, why="a split of 10 % of 100 kHz")
# The paper's observers, stepped once a cycle, have the error dynamics e_{k+1} = (1 - L h) e_k with
# L_omega = |Q| K3,4 and L_tau = E K1,2 (eq. 13), h = 1/run.cycle_hz: they diverge (to inf, within seconds)
# for L h > 2.  Q is not at Q_cmd during a cold start (|Q| <= E), so the bound takes E_cmd for both and
# allows half of 2.  Measured (Table 1, 2 kHz, 60 s from a cold start): K3 = 2e4 (E_cmd K3 h = 1) converges,
# K3 = 1e5 (|Q_cmd| K3 h = 0.5, E_cmd K3 h = 5) ends in NaN.
MAX_OBSERVER_STEP = 1.0

CONTROLLER_SCHEMA: Schema = {
    "controller.E_cmd": SETPOINTS["controller.E_cmd"],
    "controller.Q_cmd": SETPOINTS["controller.Q_cmd"],
    "controller.theta_hold": SETPOINTS["controller.theta_hold"],
    "controller.theta_cmd_deg": SETPOINTS["controller.theta_cmd_deg"],
    "controller.angular_gain": Key("float", table1.ANGULAR_GAIN, "", "k used by the angle readout -theta/k", positive=True, hi=1.0,
                                    why="a Bryan factor lies in (0, 1]"),
    "controller.gains.K_E": Key("float", TABLE1_AMPLITUDE.K, "", "amplitude loop gain (Table 1)", **_GAIN),
    "controller.gains.tau_E": Key("float", TABLE1_AMPLITUDE.tau, "s", "amplitude loop tau_E (Table 1)",
                                  **_TAU),
    "controller.gains.K_Q": Key("float", TABLE1_QUADRATURE.K, "", "quadrature loop gain (Table 1)", **_GAIN),
    "controller.gains.tau_Q": Key("float", TABLE1_QUADRATURE.tau, "s", "quadrature loop tau_Q (Table 1)",
                                  **_TAU),
    "controller.gains.K_Li": Key("float", TABLE1_PLL.K, "", "PLL gain (Table 1)", **_GAIN),
    "controller.gains.tau_Li": Key("float", TABLE1_PLL.tau, "s", "PLL tau_Li (Table 1)", **_TAU),
    "controller.gains.K1": Key("float", table1.K1, "", "tau observer gain K1 (Table 1)", **_GAIN),
    "controller.gains.K2": Key("float", table1.K2, "", "tau observer gain K2 (Table 1)", **_GAIN),
    "controller.gains.K3": Key("float", table1.K3, "", "omega observer gain K3 (Table 1)", **_GAIN),
    "controller.gains.K4": Key("float", table1.K4, "", "omega observer gain K4 (Table 1)", **_GAIN),
    "controller.model.omega_hz": Key("float", table1.OMEGA_HZ, "Hz", "nominal mean resonance frequency the controller "
                                     "assumes", lo=OMEGA_HZ_RANGE[0], hi=OMEGA_HZ_RANGE[1],
                                     why="as plant.omega_hz"),
    "controller.model.q_factor": Key("float", table1.Q_FACTOR, "", "nominal quality factor the controller assumes",
                                     lo=Q_FACTOR_RANGE[0], hi=Q_FACTOR_RANGE[1], why="as plant.q_factor"),
    "controller.startup_s": SETPOINTS["controller.startup_s"],
    "controller.startup_gain": Key("float", 1.0, "", "amplitude, quadrature and theta-hold gains are "
                                   "multiplied by this during the start-up stage (bumpless back to Table 1)",
                                   positive=True, hi=1e3, why="1000x; the paper's start-up uses 10x"),
    "controller.theta_hold_until_s": SETPOINTS["controller.theta_hold_until_s"],
    "controller.estimator": SETPOINTS["controller.estimator"],
    "controller.omega_observer_s": Key("float_pair", (10.0, 50.0), "s", "paper: omega observer on in [from, to)"),
    "controller.tau_observer_s": Key("float_pair", (50.0, 120.0), "s", "paper: tau observer on in [from, to)"),
    "controller.improved_window_s": SETPOINTS["controller.improved_window_s"],
    "controller.forgetting_s": Key("float", 20.0, "s", "improved: forgetting time constant", **_TAU),
    "controller.excitation_Q": Key("float", 0.01, "", "improved: amplitude of the sine added to Q_cmd while the "
                                   "joint estimator runs (what separates the mean damping and frequency from the "
                                   "imperfections: hrg_controller.observer); |Q_cmd| + it below E_cmd",
                                   positive=True, hi=MAX_ENERGY, why="below E_cmd (checked with it)"),
    "controller.excitation_period_s": Key("float", 20.0, "s", "improved: period of that sine (the Table-1 "
                                          "quadrature loop's time constants are 1.1 s and 2.3 s)", **_TAU),
    "controller.excitation_theta_deg": Key("float", 0.0, "deg", "improved: the theta-hold's command moved by "
                                           "this over the second half of the estimator's window, back after it "
                                           "(0: not): the estimator sees the pattern at two angles, which "
                                           "separates the damping split's two components (45: "
                                           "docs/equations.md, section 6.4); needs controller.theta_hold",
                                           lo=-90.0, hi=90.0, why="the pattern angle is defined modulo 180 deg"),
    "controller.frequency_order": Key("int", 0, "", "improved: fit the NCO offset as a polynomial in time of this "
                                      "order over the estimator's memory (0 a constant, 1 with its rate, 2 with "
                                      "its rate and acceleration), so that a mean frequency moving with "
                                      "temperature does not bias the other estimates while it moves (online "
                                      "tracking; docs/equations.md, section 6.6)", lo=0,
                                      hi=MAX_FREQUENCY_ORDER, why="the polynomials the estimator fits"),
    "controller.compensation": Key("str", "off", "", "drift compensation (eq. 19, or exact)",
                                   choices=COMPENSATIONS),
    "controller.allow_no_excitation": Key("bool", False, "", "run the omega observer with Q_cmd <= 0, and "
                                          "while the measured Q <= 0 (violates eq. 14; the paper's Fig. 6)"),
    "controller.compensation_from_s": Key("float", 0.0, "s", "compensation on from this time"),
    "controller.estimates.omega_c": Key("float", 0.0, "rad/s", "initial estimate of omega_c", **_EST),
    "controller.estimates.omega_s": Key("float", 0.0, "rad/s", "initial estimate of omega_s", **_EST),
    "controller.estimates.tau_c": Key("float", 0.0, "1/s", "initial estimate of tau_c", **_EST),
    "controller.estimates.tau_s": Key("float", 0.0, "1/s", "initial estimate of tau_s", **_EST),
    "controller.estimates.damping_offset_per_s": Key("float", 0.0, "1/s", "initial estimate of the mean damping "
                                                     "1/tau minus the model's (controller.model.q_factor)", **_EST),
    "controller.estimates.nco_offset_hz": Key("float", 0.0, "Hz", "initial estimate of the NCO's nominal "
                                              "frequency minus the resonator's", lo=-OMEGA_HZ_RANGE[1],
                                              hi=OMEGA_HZ_RANGE[1], why="the highest mean frequency"),
}

SCHEMA: Schema = {**CONTROLLER_SCHEMA, **RUN_SCHEMA}
FOREIGN = tuple(s for s in EMULATOR_SECTIONS if s not in SHARED_SECTIONS)


def resolve_controller(flat: dict[str, Any]) -> dict[str, Any]:
    cfg = resolve(flat, SCHEMA, foreign=FOREIGN)
    check_run(cfg)
    if cfg["controller.estimator"] == "paper":
        h = 1.0 / cfg["run.cycle_hz"]
        amp, amp_key = cfg["controller.E_cmd"], "E_cmd"
        for gain in ("K1", "K2", "K3", "K4"):
            step = amp * cfg[f"controller.gains.{gain}"] * h
            if step > MAX_OBSERVER_STEP:
                raise ScenarioError(
                    f"controller.gains.{gain}: the paper's observer steps its error by {amp_key} x {gain} / "
                    f"run.cycle_hz = {step:.3g} per cycle (eq. 13), more than {MAX_OBSERVER_STEP:g}: it diverges; "
                    f"lower controller.gains.{gain} to at most {MAX_OBSERVER_STEP / (amp * h):.3g} or raise "
                    f"run.cycle_hz")
    if not abs(cfg["controller.Q_cmd"]) < cfg["controller.E_cmd"]:
        raise ScenarioError(f"controller.Q_cmd: |Q_cmd| must be below E_cmd = {cfg['controller.E_cmd']:g}, "
                            f"got {cfg['controller.Q_cmd']!r}")
    if cfg["controller.estimator"] == "improved" and \
            not abs(cfg["controller.Q_cmd"]) + cfg["controller.excitation_Q"] < cfg["controller.E_cmd"]:
        raise ScenarioError(f"controller.excitation_Q: |Q_cmd| + excitation_Q must be below E_cmd = "
                            f"{cfg['controller.E_cmd']:g}, got {abs(cfg['controller.Q_cmd']) + cfg['controller.excitation_Q']:g}")
    if cfg["controller.excitation_theta_deg"] != 0.0 and cfg["controller.estimator"] == "improved" and \
            not cfg["controller.theta_hold"]:
        raise ScenarioError("controller.excitation_theta_deg: moves the theta-hold's command; it needs "
                            "controller.theta_hold = true")
    if cfg["controller.estimator"] == "paper" and not cfg["controller.Q_cmd"] > 0 and \
            cfg["controller.omega_observer_s"][1] > cfg["controller.omega_observer_s"][0]:
        # eq. 14: L_omega = Q diag(K3, K4) must be positive definite.  The paper's Fig. 6 shows what happens
        # otherwise; running it anyway is allowed, but only when asked for explicitly.
        if not cfg["controller.allow_no_excitation"]:
            raise ScenarioError("controller.Q_cmd: the omega observer needs E_cmd > Q_cmd > 0 (eq. 14); set "
                                "controller.allow_no_excitation = true to run it without (Fig. 6)")
    return cfg


def controller_params(cfg: dict[str, Any]) -> ControllerParams:
    g = lambda k, t: PIGains(cfg[f"controller.gains.{k}"], cfg[f"controller.gains.{t}"])  # noqa: E731
    omega = 2 * math.pi * cfg["controller.model.omega_hz"]
    return ControllerParams(
        dt=1.0 / cfg["run.cycle_hz"], E_cmd=cfg["controller.E_cmd"], Q_cmd=cfg["controller.Q_cmd"],
        theta_cmd=math.radians(cfg["controller.theta_cmd_deg"]), theta_hold=cfg["controller.theta_hold"],
        angular_gain=cfg["controller.angular_gain"], amplitude=g("K_E", "tau_E"),
        quadrature=g("K_Q", "tau_Q"), pll=g("K_Li", "tau_Li"),
        model=ModelParams(omega=omega, inv_tau=omega / (2 * cfg["controller.model.q_factor"])),
        startup_s=cfg["controller.startup_s"], startup_gain=cfg["controller.startup_gain"],
        theta_hold_until_s=cfg["controller.theta_hold_until_s"],
        estimator=cfg["controller.estimator"],
        observer_gains=ObserverGains(*(cfg[f"controller.gains.K{i}"] for i in (1, 2, 3, 4))),
        omega_window=cfg["controller.omega_observer_s"], tau_window=cfg["controller.tau_observer_s"],
        allow_no_excitation=cfg["controller.allow_no_excitation"],
        improved_window=cfg["controller.improved_window_s"],
        forgetting_s=cfg["controller.forgetting_s"], excitation_Q=cfg["controller.excitation_Q"],
        excitation_period_s=cfg["controller.excitation_period_s"], compensation=cfg["controller.compensation"],
        excitation_theta=math.radians(cfg["controller.excitation_theta_deg"]),
        frequency_order=cfg["controller.frequency_order"],
        compensation_from_s=cfg["controller.compensation_from_s"],
        initial_estimates=(*(cfg[f"controller.estimates.{n}"] for n in ESTIMATE_KEYS[:5]),
                           2 * math.pi * cfg["controller.estimates.nco_offset_hz"]))
