"""The controller's schedule, pure (no I/O, no TOML): its estimator modes and its switching points in whole
cycles.  The controller steps by it (:mod:`hrg_controller.loops`), the emulator's verdict reads a run by it
(:mod:`hrg_emulator.verdict`) and the set-point keys offer its modes (:mod:`hrg_node.setpoints`).
"""

from __future__ import annotations

import math

ESTIMATORS = ("off", "paper", "improved")  # controller.estimator's modes


def schedule_cycle(startup_s: float, t_s: float, cycle_hz: float) -> float:
    """The first cycle (sample count) at or after ``t_s`` seconds after the start-up stage of ``startup_s``
    seconds, which itself ends on the nearest whole cycle.  (A float time compared cycle by cycle can meet a
    threshold on two successive cycles.)

    :param startup_s: the start-up stage [s]
    :param t_s: the time after the start-up stage [s]; +-inf is kept
    :param cycle_hz: the control cycle rate [Hz]
    :returns: the cycle, or ``t_s`` where it is infinite
    """
    if math.isinf(t_s):
        return t_s
    return round(startup_s * cycle_hz) + math.ceil(t_s * cycle_hz - 1e-9)
