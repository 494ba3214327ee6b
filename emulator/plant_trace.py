"""The emulator's ``--trace``: the plant truth (demodulated signals, the command applied, the input angle)
every ``run.trace_hz``, and the slow variables E, Q, Li, theta, dphi along it (docs/firmware.md, section 3)."""

from __future__ import annotations

from typing import Any

import numpy as np

from hrg_node.trace import Trace
from hrg_wire import conventions

from .gyro import Command, GyroEmulator, GyroState

TRACE_NAMES = ("t", "Cx", "Sx", "Cy", "Sy", "Fxc", "Fxs", "Fyc", "Fys", "nco_hz", "input_angle")


def slow_traces(cx, sx, cy, sy) -> dict[str, np.ndarray]:
    """E, Q, Li, theta (tracked, rad), dphi (rad) along a trace of demodulated signals."""
    n = len(cx)
    E, Q, Li, th, dp = (np.zeros(n) for _ in range(5))
    prev = 0.0
    for i in range(n):
        v = conventions.slow_variables(cx[i], sx[i], cy[i], sy[i])
        prev = conventions.track_angle(conventions.pattern_angle(v), prev)
        E[i], Q[i], Li[i], th[i], dp[i] = v.E, v.Q, v.Li, prev, conventions.phase_error(v)
    return {"E": E, "Q": Q, "Li": Li, "theta": th, "dphi": dp}


class PlantTrace:
    """Rows of :data:`TRACE_NAMES` every :attr:`every` cycles (cycle rate / trace rate)."""

    def __init__(self, gyro: GyroEmulator, cfg: dict[str, Any]):
        self.gyro = gyro
        self._trace = Trace(TRACE_NAMES, cfg["run.cycle_hz"], cfg["run.trace_hz"])
        self.every = self._trace.every

    def record(self, state: GyroState, cmd: Command) -> None:
        """One row: the plant ``state`` and the command ``cmd`` applied over the cycle before it."""
        z = state.z
        self._trace.record(self.gyro.time(state), z[0].real, z[0].imag, z[1].real, z[1].imag, *cmd, state.angle)

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded traces, with the slow variables of the plant truth."""
        out = self._trace.arrays()
        out.update(slow_traces(out["Cx"], out["Sx"], out["Cy"], out["Sy"]))
        return out
