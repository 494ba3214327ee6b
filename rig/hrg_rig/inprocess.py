"""The in-process fast path: the gyro core and the reference controller's core called in turn, no bus.

Each cycle: the pickoff sample (:meth:`GyroEmulator.sense`) quantised as the DBC carries it, one controller
cycle (:func:`hrg_controller.loops.step`), the command quantised as the DBC carries it and held over the
cycle (:meth:`GyroEmulator.advance`) -- the same step functions and the same wire resolution as the two bus
nodes in lock-step, without the transport.  It serves the tests and the benchmarks, and is what the campaign
kernel (:mod:`.kernel`, the same functions compiled) is checked against; it is a harness-level tool (it
holds both sides), never part of either node.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from hrg_controller.config import controller_params, resolve_controller
from hrg_controller.loops import ControllerState, Output, Readout, initial_state, step
from hrg_wire import conventions
from hrg_wire.contract import DEFAULT_DBC, Contract

from hrg_emulator.config import build_gyro
from hrg_emulator.config import resolve_emulator
from hrg_emulator.gyro import Command

CONTROLLER_COLUMNS = ("t",) + Readout._fields
EMULATOR_COLUMNS = ("t", "E", "Q", "Li", "theta", "dphi", "input_angle")


class DirectRun(NamedTuple):
    controller: dict[str, np.ndarray]   # the controller's readout per traced cycle (CONTROLLER_COLUMNS)
    emulator: dict[str, np.ndarray]     # the plant's truth per traced cycle (EMULATOR_COLUMNS), theta continuous
    state: ControllerState              # the controller's final state
    cycles: int


def wire_steps(contract: Contract) -> tuple[float, tuple[float, ...]]:
    """The DBC's resolution of the pickoff signals and of the forcer command (Fxc, Fxs, Fyc, Fys, NCO)."""
    pick = contract.pickoff.message.get_signal_by_name("Cx").scale
    forcer = tuple(contract.forcer.message.get_signal_by_name(n).scale
                   for n in ("Fxc", "Fxs", "Fyc", "Fys", "NcoFreqOffset"))
    return pick, forcer


def on_wire(x: float, scale: float) -> float:
    """``x`` at the resolution ``scale`` of its DBC signal (round half to even, as the codec)."""
    return round(x / scale) * scale


def run(flat: dict[str, Any], every: int = 20, dbc=DEFAULT_DBC, quantise: bool = True) -> DirectRun:
    """A closed loop of scenario ``flat`` (dotted keys), traced every ``every`` cycles (cycle 0 included).

    ``quantise``: pickoff and commands at the DBC's resolution, as over the bus (False: full float
    precision, for benchmarks of the cores alone)."""
    emu_cfg, ctl_cfg = resolve_emulator(flat), resolve_controller(flat)
    gyro, state = build_gyro(emu_cfg)
    params = controller_params(ctl_cfg)
    ps, (q0, q1, q2, q3, q4) = wire_steps(Contract.load(dbc))
    cs = initial_state(params)
    n = int(round(emu_cfg["run.duration_s"] * emu_cfg["run.cycle_hz"]))
    ctl_rows: list[tuple] = []
    emu_rows: list[tuple] = []
    applied = None
    prev_th = 0.0
    sense, advance, dt = gyro.sense, gyro.advance, params.dt
    for k in range(n):
        cx, sx, cy, sy = sense(state)
        if quantise:
            cx, sx, cy, sy = on_wire(cx, ps), on_wire(sx, ps), on_wire(cy, ps), on_wire(sy, ps)
        cs, out, ro = step(params, cs, cx, sx, cy, sy, applied)
        if quantise:
            fxc, fxs, fyc, fys, nco = out
            applied = Output(on_wire(fxc, q0), on_wire(fxs, q1), on_wire(fyc, q2), on_wire(fys, q3), on_wire(nco, q4))
        else:
            applied = out
        if k % every == 0:
            z0, z1 = state.z  # the plant's truth (either model)
            v = conventions.slow_variables(z0.real, z0.imag, z1.real, z1.imag)
            prev_th = conventions.track_angle(conventions.pattern_angle(v), prev_th)
            ctl_rows.append((k * dt, *ro))
            emu_rows.append((k * dt, v.E, v.Q, v.Li, prev_th, conventions.phase_error(v), state.angle))
        state, _ = advance(state, Command(*applied))
    return DirectRun(_columns(ctl_rows, CONTROLLER_COLUMNS), _columns(emu_rows, EMULATOR_COLUMNS), cs, n)


def _columns(rows: list[tuple], names: tuple[str, ...]) -> dict[str, np.ndarray]:
    a = np.array(rows, float).reshape(len(rows), len(names))
    return {nm: a[:, i] for i, nm in enumerate(names)}
