"""hrg_node.table1 is the one source of Table 1 of Pi & Bang (2013): scenarios/table1.toml writes out the
same values, and both sides' defaults are them."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from hrg_controller.config import resolve_controller
from hrg_controller.loops import TABLE1_AMPLITUDE, TABLE1_MODEL, TABLE1_PLL, TABLE1_QUADRATURE
from hrg_emulator.config import resolve_emulator
from hrg_node import table1
from hrg_node.scenario import flatten

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "table1.toml"

# scenario key -> the module's constant
KEYS = {
    "plant.omega_hz": table1.OMEGA_HZ, "plant.split_hz": table1.SPLIT_HZ, "plant.q_factor": table1.Q_FACTOR,
    "plant.damping_split_per_s": table1.DAMPING_SPLIT_PER_S, "plant.theta_omega_deg": table1.THETA_OMEGA_DEG,
    "plant.theta_tau_deg": table1.THETA_TAU_DEG, "plant.angular_gain": table1.ANGULAR_GAIN,
    "plant.initial.E": table1.E_CMD, "controller.E_cmd": table1.E_CMD, "controller.Q_cmd": table1.Q_CMD,
    "controller.gains.K_E": table1.K_E, "controller.gains.tau_E": table1.TAU_E_S,
    "controller.gains.K_Q": table1.K_Q, "controller.gains.tau_Q": table1.TAU_Q_S,
    "controller.gains.K_Li": table1.K_LI, "controller.gains.tau_Li": table1.TAU_LI_S,
}
# the defaults that are Table 1 but that table1.toml does not write out
DEFAULT_ONLY = {
    "controller.angular_gain": table1.ANGULAR_GAIN, "controller.model.omega_hz": table1.OMEGA_HZ,
    "controller.model.q_factor": table1.Q_FACTOR, "controller.gains.K1": table1.K1,
    "controller.gains.K2": table1.K2, "controller.gains.K3": table1.K3, "controller.gains.K4": table1.K4,
}


def test_table1_toml_writes_out_the_modules_values():
    written = flatten(tomllib.loads(SCENARIO.read_text()))
    for key, value in KEYS.items():
        assert written[key] == value, key
    # every physical value the file writes is one of the module's (the run keys and the rest are not Table 1)
    table = {k: v for k, v in written.items() if k.startswith(("plant.", "controller.")) and not isinstance(v, bool)}
    assert set(table) - set(KEYS) <= {"plant.rate_deg_s", "plant.initial.Q", "plant.initial.theta_deg",
                                      "plant.initial.dphi_deg"}, set(table) - set(KEYS)


def test_both_sides_default_to_the_modules_values():
    defaults = {**resolve_emulator({}), **resolve_controller({})}
    for key, value in {**KEYS, **DEFAULT_ONLY}.items():
        assert defaults[key] == value, key
    assert TABLE1_AMPLITUDE == (table1.K_E, table1.TAU_E_S) and TABLE1_QUADRATURE == (table1.K_Q, table1.TAU_Q_S)
    assert TABLE1_PLL == (table1.K_LI, table1.TAU_LI_S)
    assert TABLE1_MODEL.omega == 2 * math.pi * table1.OMEGA_HZ
    assert TABLE1_MODEL.inv_tau == TABLE1_MODEL.omega / (2 * table1.Q_FACTOR)


def test_the_table1_scenario_is_the_default_run():
    written = flatten(tomllib.loads(SCENARIO.read_text()))
    assert resolve_emulator(written) == resolve_emulator({})
    assert resolve_controller(written) == resolve_controller({})
