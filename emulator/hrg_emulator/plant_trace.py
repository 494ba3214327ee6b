"""The emulator's ``--trace``: the plant truth (demodulated signals, the command applied, the input angle)
every ``run.trace_hz``, and the slow variables E, Q, Li, theta, dphi along it (docs/firmware.md, section 3)."""

from __future__ import annotations

from typing import Any

import numpy as np

from hrg_node.trace import Spool, Trace
from hrg_wire import conventions
from hrg_wire.conventions import ForcerCommand

from .gyro import GyroEmulator, GyroState

TRACE_NAMES = ("t", "Cx", "Sx", "Cy", "Sy", "Fxc", "Fxs", "Fyc", "Fys", "nco_hz", "input_angle")


SLOW_NAMES = ("E", "Q", "Li", "theta", "dphi")


def slow_traces(cx, sx, cy, sy) -> dict[str, np.ndarray]:
    """E, Q, Li, theta (tracked) and dphi along a trace of demodulated signals.

    Spooled: bounded memory however long the trace (:class:`hrg_node.trace.Spool`).

    :param cx: the Cx samples
    :param sx: the Sx samples
    :param cy: the Cy samples
    :param sy: the Sy samples
    :returns: {name: array} for :data:`SLOW_NAMES` (angles in rad)
    """
    rows = Spool(len(SLOW_NAMES))
    prev = 0.0
    for i in range(len(cx)):
        v = conventions.slow_variables(float(cx[i]), float(sx[i]), float(cy[i]), float(sy[i]))
        prev = conventions.track_angle(conventions.pattern_angle(v), prev)
        rows.append((v.E, v.Q, v.Li, prev, conventions.phase_error(v)))
    data = rows.array()
    return {n: data[:, i] for i, n in enumerate(SLOW_NAMES)}


class PlantTrace:
    """Rows of :data:`TRACE_NAMES` every :attr:`every` cycles (cycle rate / trace rate).

    :param gyro: the core whose states are recorded (either model)
    :param cfg: the emulator's resolved keys (``run.cycle_hz``, ``run.trace_hz``)
    """

    def __init__(self, gyro: GyroEmulator, cfg: dict[str, Any]):
        self.gyro = gyro
        self._trace = Trace(TRACE_NAMES, cfg["run.cycle_hz"], cfg["run.trace_hz"])
        self.every = self._trace.every
        self._arrays: dict[str, np.ndarray] | None = None  # arrays() of the rows so far

    def record(self, state: GyroState, cmd: ForcerCommand) -> None:
        """Record one row.

        :param state: the plant's state
        :param cmd: the command applied over the cycle before it
        """
        z = state.z
        self._trace.record(self.gyro.time(state), z[0].real, z[0].imag, z[1].real, z[1].imag, *cmd, state.angle)
        self._arrays = None

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded traces, with the slow variables of the plant truth (computed once per set of rows).

        :returns: {name: array}: :data:`TRACE_NAMES` and :func:`slow_traces`'
        """
        if self._arrays is None:
            out = self._trace.arrays()
            out.update(slow_traces(out["Cx"], out["Sx"], out["Cy"], out["Sy"]))
            self._arrays = out
        return self._arrays
