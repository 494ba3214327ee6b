"""hrg_node.scenario.to_toml: the scenario.toml a run keeps (written by tomli_w) means what it was written from."""

from __future__ import annotations

import math
import tomllib

from hrg_controller.config import SCHEMA as CONTROLLER_SCHEMA, resolve_controller
from hrg_emulator.config import SCHEMA as EMULATOR_SCHEMA, resolve_emulator
from hrg_node import scenario
from hrg_node.scenario import ESTIMATE_KEYS


def _as_loaded(value):
    """``value`` as TOML gives it back: tuples are arrays, read as lists."""
    if isinstance(value, dict):
        return {k: _as_loaded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_as_loaded(v) for v in value]
    return value


def _round_trip(flat, tmp_path):
    path = tmp_path / "scenario.toml"
    path.write_text(scenario.to_toml(flat))
    return scenario.load(path)


def _defaults() -> dict:
    return {name: key.default for schema in (EMULATOR_SCHEMA, CONTROLLER_SCHEMA) for name, key in schema.items()}


def test_default_schema_of_both_sides_round_trips(tmp_path):
    flat = _defaults()
    assert any(isinstance(v, tuple) for v in flat.values())  # the controller's windows: written as arrays
    assert any(isinstance(v, float) and math.isinf(v) for v in flat.values())  # controller.theta_hold_until_s
    loaded = _round_trip(flat, tmp_path)
    assert loaded == _as_loaded(flat)
    assert resolve_emulator(loaded) == resolve_emulator(flat)
    assert resolve_controller(loaded) == resolve_controller(flat)


def test_inf_nested_tables_faults_and_strings_round_trip(tmp_path):
    flat = {**_defaults(),
            "run.duration_s": 3.0,
            "controller.theta_hold_until_s": math.inf,
            "controller.improved_window_s": (10.0, math.inf),
            **{f"controller.estimates.{k}": 0.25 * (i + 1) for i, k in enumerate(ESTIMATE_KEYS)},
            "faults.inject": [{"fault": "delay", "frame": "forcer", "delay_cycles": 20, "from_s": 7.0},
                              {"fault": "drop", "frame": "pickoff", "at_cycles": [3, 5, 8]}],
            "plant.rate_profile": [[0.0, 0.0], [1.5, -20.0]],
            "run.mode": 'a "quoted" \\ name'}
    loaded = _round_trip(flat, tmp_path)
    assert loaded == _as_loaded(flat)
    assert math.isinf(loaded["controller.theta_hold_until_s"]) and loaded["controller.theta_hold_until_s"] > 0
    assert loaded["controller.improved_window_s"] == [10.0, math.inf]
    # dotted keys are nested tables: [controller.estimates] inside [controller]
    assert tomllib.loads(scenario.to_toml(flat))["controller"]["estimates"]["omega_c"] == 0.25


def test_none_in_a_table_is_left_out():
    """TOML has no null: a None inside a table is not written (the fault's own default applies)."""
    text = scenario.to_toml({"faults.inject": [{"fault": "drop", "frame": "forcer", "at_cycles": None}]})
    assert tomllib.loads(text) == {"faults": {"inject": [{"fault": "drop", "frame": "forcer"}]}}
