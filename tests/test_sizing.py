"""hrg_node.sizing.run_values: each side fills what it knows, the other side's key or Table 1 the rest."""

from __future__ import annotations

import dataclasses

import pytest

from hrg_controller.config import resolve_controller
from hrg_emulator.config import resolve_emulator
from hrg_node import table1
from hrg_node.sizing import run_values
from hrg_wire import headroom
from hrg_wire.contract import Contract, ContractError


def test_each_side_fills_what_it_knows():
    flat = {"plant.omega_hz": 5000.0, "controller.model.omega_hz": 6000.0, "plant.split_hz": 2.0,
            "controller.estimates.omega_c": -30.0, "electronics.force_limit": 2e6, "plant.rate_profile": [[0, 3.0], [1, -7.0]]}
    emu, ctl = resolve_emulator(flat), resolve_controller(flat)
    e, c, both = run_values(emu), run_values(ctl), run_values(emu, ctl)
    assert (e.omega_hz, c.omega_hz, both.omega_hz) == (5000.0, 6000.0, 5000.0)  # the plant's where known
    assert e.force_limit == both.force_limit == 2e6 and c.force_limit is None      # forcers sized by the electronics
    assert e.nco_offset_hz == 0.0 and c.nco_offset_hz is None
    assert e.rate_deg_s == 7.0 and c.rate_deg_s == 0.0
    assert c.estimates == both.estimates == (-30.0, 0.0, 0.0, 0.0) and e.estimates == (0.0, 0.0, 0.0, 0.0)
    assert c.E_initial == 0.0 and e.E_initial == table1.E_CMD


def test_nothing_known_is_table1():
    v = run_values({})
    assert (v.E_cmd, v.omega_hz, v.q_factor, v.angular_gain_plant, v.angular_gain_controller) == \
        (table1.E_CMD, table1.OMEGA_HZ, table1.Q_FACTOR, table1.ANGULAR_GAIN, table1.ANGULAR_GAIN)
    assert v.force_limit is None and v.nco_offset_hz is None and v.estimates is None


def test_the_refusal_names_the_scenario_keys():
    """A forcer saturation beyond the DBC's forcer range (the schema allows at most 1e9: set here directly)."""
    v = dataclasses.replace(run_values(resolve_emulator({}), resolve_controller({})), force_limit=1e12)
    with pytest.raises(ContractError, match=r"HRG_FORCER\.Fxc carries \[-1e\+11, 1e\+11\] but the scenario needs up to "
                                            r"1e\+12 \(the forcer saturation\); widen the signal in the DBC or change "
                                            r"electronics\.force_limit, plant\.split_hz$"):
        headroom.check(Contract.load(), v)
