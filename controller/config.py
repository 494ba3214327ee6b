"""The controller's scenario keys (section ``controller``) and the parameters built from them."""

from __future__ import annotations

import math
from typing import Any

from hrg_wire.scenario import EMULATOR_SECTIONS, RUN_SCHEMA, SHARED_SECTIONS, Key, ScenarioError, Schema, resolve

from .loops import TABLE1_AMPLITUDE, TABLE1_PLL, TABLE1_QUADRATURE, ControllerParams
from .pi import PIGains

CONTROLLER_SCHEMA: Schema = {
    "controller.E_cmd": Key("float", 0.1, "", "energy command E_cmd (Table 1)", positive=True),
    "controller.Q_cmd": Key("float", 0.01, "", "quadrature command Q_cmd (Table 1), |Q_cmd| < E_cmd"),
    "controller.theta_hold": Key("bool", True, "", "pattern-angle hold PI loop (section 5.1)"),
    "controller.theta_cmd_deg": Key("float", 0.0, "deg", "pattern-angle hold command"),
    "controller.angular_gain": Key("float", 0.3, "", "k used by the angle readout -theta/k", positive=True),
    "controller.gains.K_E": Key("float", TABLE1_AMPLITUDE.K, "", "amplitude loop gain (Table 1)", positive=True),
    "controller.gains.tau_E": Key("float", TABLE1_AMPLITUDE.tau, "s", "amplitude loop tau_E (Table 1)",
                                  positive=True),
    "controller.gains.K_Q": Key("float", TABLE1_QUADRATURE.K, "", "quadrature loop gain (Table 1)", positive=True),
    "controller.gains.tau_Q": Key("float", TABLE1_QUADRATURE.tau, "s", "quadrature loop tau_Q (Table 1)",
                                  positive=True),
    "controller.gains.K_Li": Key("float", TABLE1_PLL.K, "", "PLL gain (Table 1)", positive=True),
    "controller.gains.tau_Li": Key("float", TABLE1_PLL.tau, "s", "PLL tau_Li (Table 1)", positive=True),
}

SCHEMA: Schema = {**CONTROLLER_SCHEMA, **RUN_SCHEMA}
FOREIGN = tuple(s for s in EMULATOR_SECTIONS if s not in SHARED_SECTIONS)


def resolve_controller(flat: dict[str, Any]) -> dict[str, Any]:
    cfg = resolve(flat, SCHEMA, foreign=FOREIGN)
    if not abs(cfg["controller.Q_cmd"]) < cfg["controller.E_cmd"]:
        raise ScenarioError(f"controller.Q_cmd: |Q_cmd| must be below E_cmd = {cfg['controller.E_cmd']:g}, "
                            f"got {cfg['controller.Q_cmd']!r}")
    return cfg


def controller_params(cfg: dict[str, Any]) -> ControllerParams:
    g = lambda k, t: PIGains(cfg[f"controller.gains.{k}"], cfg[f"controller.gains.{t}"])  # noqa: E731
    return ControllerParams(
        dt=1.0 / cfg["run.cycle_hz"], E_cmd=cfg["controller.E_cmd"], Q_cmd=cfg["controller.Q_cmd"],
        theta_cmd=math.radians(cfg["controller.theta_cmd_deg"]), theta_hold=cfg["controller.theta_hold"],
        angular_gain=cfg["controller.angular_gain"], amplitude=g("K_E", "tau_E"),
        quadrature=g("K_Q", "tau_Q"), pll=g("K_Li", "tau_Li"))
