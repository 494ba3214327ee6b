"""The controller's set-points and schedule: the scenario keys a run is judged by.

Both sides need them and neither owns the other: the controller acts on them (``hrg_controller.config``
takes these very keys into its schema), and the emulator's lock verdict (``hrg-emulator --results``)
judges the plant against them, without importing the controller.  They are resolved here, once, with
the same checks and defaults on both sides.
"""

from __future__ import annotations

import math
from typing import Any

from . import table1
from .scenario import MAX_DURATION_S, Key, Schema
from .schedule import ESTIMATORS

INF = math.inf
# Energy command: 1000x the Table-1 E_cmd = 0.1 (model units); the DBC's pickoff range narrows it.
MAX_ENERGY = 100.0

SETPOINTS: Schema = {
    "controller.E_cmd": Key("float", table1.E_CMD, "", "energy command E_cmd (Table 1)", positive=True, hi=MAX_ENERGY,
                             why="1000x Table 1; the DBC's pickoff range narrows it"),
    "controller.Q_cmd": Key("float", table1.Q_CMD, "", "quadrature command Q_cmd (Table 1), |Q_cmd| < E_cmd"),
    "controller.theta_hold": Key("bool", True, "", "pattern-angle hold PI loop (section 5.1)"),
    "controller.theta_cmd_deg": Key("float", 0.0, "deg", "pattern-angle hold command", lo=-180.0, hi=180.0,
                                     why="defined mod 180 deg"),
    "controller.startup_s": Key("float", 0.0, "s", "start-up stage: PI loops and theta-hold only; the "
                                "schedule's times count from its end", lo=0.0, hi=MAX_DURATION_S, why="the longest run"),
    "controller.theta_hold_until_s": Key("float", INF, "s", "release the theta-hold at this time "
                                         "(angle-measurement mode after it)", infinite=True),
    "controller.estimator": Key("str", "off", "", "imperfection estimator", choices=ESTIMATORS),
    "controller.improved_window_s": Key("float_pair", (10.0, 120.0), "s", "improved: joint estimator on in "
                                        "[from, to)"),
}


def resolve_setpoints(flat: dict[str, Any]) -> dict[str, Any]:
    """The set-point keys of the flat scenario ``flat``, checked, with defaults; every other key is left to
    the side that owns it.

    :param flat: a flat scenario (``{"controller.E_cmd": 0.1, ...}``), as :func:`.scenario.load` gives it
    :raises hrg_node.scenario.ScenarioError: a set-point out of its range, in one line
    """
    return {name: key.check(name, flat[name]) if name in flat else key.default for name, key in SETPOINTS.items()}
