"""The in-process fast path: the gyro core and the reference controller's core called in turn, no bus.

Each cycle: the pickoff sample (:meth:`GyroEmulator.sense`) quantised as the DBC carries it
(:func:`hrg_wire.quantisation.on_wire`, as the codec does), one controller cycle
(:func:`hrg_controller.loops.step`), the command quantised as the DBC carries it and held over the cycle
(:meth:`GyroEmulator.advance`) -- the same step functions and the same wire resolution as the two bus
nodes in lock-step, without the transport.  It serves the tests and the benchmarks, and is what the campaign
kernel (:mod:`.kernel`, the same functions compiled) is checked against; it is a harness-level tool (it
holds both sides), never part of either node.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from hrg_controller.config import controller_params, resolve_controller
from hrg_controller.loops import ControllerState, Readout, initial_state, step
from hrg_emulator.config import build_gyro, resolve_emulator
from hrg_wire import conventions
from hrg_wire.contract import DEFAULT_DBC, Contract, Resolution
from hrg_wire.conventions import FORCER_SIGNALS, PICKOFF_SIGNALS, ForcerCommand
from hrg_wire.quantisation import on_wire

CONTROLLER_COLUMNS = ("t",) + Readout._fields
EMULATOR_COLUMNS = ("t", "E", "Q", "Li", "theta", "dphi", "input_angle")


class DirectRun(NamedTuple):
    controller: dict[str, np.ndarray]   # the controller's readout per traced cycle (CONTROLLER_COLUMNS)
    emulator: dict[str, np.ndarray]     # the plant's truth per traced cycle (EMULATOR_COLUMNS), theta continuous
    state: ControllerState              # the controller's final state
    cycles: int


def wire_resolutions(contract: Contract) -> tuple[tuple[Resolution, ...], tuple[Resolution, ...]]:
    """How the DBC carries the pickoff signals (Cx, Sx, Cy, Sy) and the forcer command (:data:`FORCER_SIGNALS`).

    :param contract: the DBC contract
    :returns: the pickoff's and the forcer's :class:`hrg_wire.contract.Resolution` per signal, in that order
    """
    pickoff = tuple(contract.pickoff.resolution(n) for n in PICKOFF_SIGNALS)
    forcer = tuple(contract.forcer.resolution(n) for n in FORCER_SIGNALS)
    return pickoff, forcer


def run(flat: dict[str, Any], every: int = 20, dbc=DEFAULT_DBC, quantise: bool = True) -> DirectRun:
    """A closed loop of scenario ``flat`` (dotted keys), traced every ``every`` cycles (cycle 0 included).

    ``quantise``: pickoff and commands at the DBC's resolution, as over the bus (False: full float
    precision, for benchmarks of the cores alone)."""
    emu_cfg, ctl_cfg = resolve_emulator(flat), resolve_controller(flat)
    gyro, state = build_gyro(emu_cfg)
    params = controller_params(ctl_cfg)
    (p0, p1, p2, p3), (q0, q1, q2, q3, q4) = wire_resolutions(Contract.load(dbc))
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
            cx, sx, cy, sy = on_wire(cx, p0), on_wire(sx, p1), on_wire(cy, p2), on_wire(sy, p3)
        cs, out, ro = step(params, cs, cx, sx, cy, sy, applied)
        if quantise:
            fxc, fxs, fyc, fys, nco = out
            applied = ForcerCommand(on_wire(fxc, q0), on_wire(fxs, q1), on_wire(fyc, q2), on_wire(fys, q3), on_wire(nco, q4))
        else:
            applied = out
        if k % every == 0:
            z0, z1 = state.z  # the plant's truth (either model)
            v = conventions.slow_variables(z0.real, z0.imag, z1.real, z1.imag)
            prev_th = conventions.track_angle(conventions.pattern_angle(v), prev_th)
            ctl_rows.append((k * dt, *ro))
            emu_rows.append((k * dt, v.E, v.Q, v.Li, prev_th, conventions.phase_error(v), state.angle))
        state, _ = advance(state, applied)
    return DirectRun(_columns(ctl_rows, CONTROLLER_COLUMNS), _columns(emu_rows, EMULATOR_COLUMNS), cs, n)


def _columns(rows: list[tuple], names: tuple[str, ...]) -> dict[str, np.ndarray]:
    a = np.array(rows, float).reshape(len(rows), len(names))
    return {nm: a[:, i] for i, nm in enumerate(names)}
