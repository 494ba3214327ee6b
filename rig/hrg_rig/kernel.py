"""The campaign kernel: many gyros' closed loops compiled by numba from the nodes' own step functions.

Per cycle it does what :func:`hrg_rig.inprocess.run` does -- the pickoff (:func:`.electronics.measured`)
quantised as the DBC carries it (:func:`hrg_wire.quantisation.on_wire`), one controller cycle
(:func:`hrg_controller.loops.step`), the command quantised, the forcer (:func:`.electronics.forcer`) and
the exact plant step (:func:`.plant.step_modal`) -- with the very same functions the nodes' compiled cycles
run (:mod:`hrg_controller.compiled`, :mod:`hrg_emulator.compiled`: they register the cores with numba, each
side's own, and spell three otherwise compiled -- the estimator's normal-equation update and its 6 x 6
elimination as loops doing the node's numpy operations in the node's order, so the kernel's estimates are the
node's bit for bit, tests/test_kernel.py, and the modal exponentials without Python's exceptions), which numba
compiles together into one kernel per process.  So there is one source of truth for the physics and the
controller; what is specific to this module is the loop, its state in local variables, and the trace.  It is
cached on disk as the sides' cycles are (:func:`hrg_wire.compiled.jit`, a digest of :data:`MODULES`).

Numba was chosen over numpy arrays of shape (N,) through the same functions: the cycle has ~1000
floating-point operations in ~150 small steps (2x2 complex blocks, a 4x9 regression, 3x3 and 6x6 solves), where
numpy's per-call overhead (~1 us a call) needs N ~ 10^4 per chunk to amortise and still loses to compiled
scalar code, and it would have forced every scalar core into array form, slowing the nodes.

What the kernel does not run (:func:`check`): the carrier-resolved plant, a time-varying input rate
(plant.rate_profile: the modal decomposition changes every cycle), and a plant whose M0 + N is (nearly)
defective (the expm fallback of :class:`.plant.Propagator`); the campaign refuses those scenarios.

It runs in chunks of at most :data:`CHUNK` cycles, its state carried from one to the next (a chunked run is
a whole one, as scipy.signal's zi/zf): per chunk the noise is drawn in Python from the gyro's own generators
in the order the emulator draws it (:mod:`hrg_emulator.gyro`: the pickoff noise from its sequential generator,
the rate and force noise rows k of their streams), and the modal step of each update interval of the slowly
varying parameters the chunk spans is computed in Python (:meth:`hrg_emulator.gyro.GyroEmulator.stage`, the
node's very stages), so a noisy, drifting gyro runs the same numbers as the nodes, and the memory a run
needs does not grow with its length but for its traces.
"""

from __future__ import annotations

import functools
import sys
import time
from typing import Any

import numpy as np

from hrg_controller import compiled as controller_compiled
from hrg_controller import loops
from hrg_controller.config import controller_params, resolve_controller
from hrg_emulator import compiled as emulator_compiled
from hrg_emulator import electronics, plant
from hrg_emulator.config import build_gyro, resolve_emulator
from hrg_node.scenario import ScenarioError
from hrg_wire import compiled as wire
from hrg_wire import conventions, quantisation
from hrg_wire.contract import DEFAULT_DBC, Contract, Resolution
from hrg_wire.conventions import FORCER_OFF, ForcerCommand

from . import inprocess
from .inprocess import CONTROLLER_COLUMNS, EMULATOR_COLUMNS, DirectRun

if not wire.AVAILABLE:
    raise ImportError("the campaign kernel needs numba (pip install 'hrg-hil[fast]')")

# Every module the kernel is compiled from: the two sides' compiled cycles (their cores registered with numba
# there, and the functions compiled otherwise), the wire's quantisation and this module (the cache's digest,
# hrg_wire.compiled.cache_dir: numba itself checks only the kernel's own file).
MODULES = (*controller_compiled.MODULES, controller_compiled, electronics, plant, emulator_compiled, quantisation,
           sys.modules[__name__])


# Cycles per compiled call: the noise of a chunk is (4 + 1 + 4) x 8 bytes a cycle, 4.7 MB.
CHUNK = 1 << 16

STAGE_COLUMNS = 15  # a stage's modal scalars (10), P (4), c0 in the complex table; 1/(2 omega), the mean frequency's
# line (omega_at0, omega_per_cycle: gyro.Stage.omega), step gain in the real one


@wire.jit(MODULES)
def _kernel(p, cs, elec, k_bryan, tab, real, n_u, j0, rate, cycle_s, k0, n, every, quantise, wire, pick, rate_on,
            rnoise, force_on, fnoise, plant_state, ctl, emu):
    """One gyro's closed loop over cycles ``k0`` .. ``k0 + n - 1`` from ``plant_state`` (z0, z1, w0, w1, m0, m1,
    input angle, traced theta, the command applied over the last cycle) and controller state ``cs``: its traces
    every ``every`` cycles into rows k // every of ``ctl`` (CONTROLLER_COLUMNS) and ``emu`` (EMULATOR_COLUMNS);
    the plant's stage of update interval j (``n_u`` cycles each) in row j - ``j0`` of ``tab`` and ``real``; the
    noise of chunk cycle i in row i of ``pick`` (pickoff), ``rnoise`` (rate, with ``rate_on``), ``fnoise`` (force,
    with ``force_on``).  Returns the controller state and the plant state after the chunk."""
    (p0, p1, p2, p3), (q0, q1, q2, q3, q4) = wire
    noisy = elec.pickoff_noise_rms > 0.0
    dt = p.dt
    z0, z1, w0, w1, m0, m1, angle, prev_th, applied = plant_state
    j = -1
    sc = (0j, 0j, 0j, 0j, 0j, 0j, 0j, 0j, 0j, 0j)
    pv = (0j, 0j, 0j, 0j)
    c0, half_inv_omega, omega, omega_per_cycle, step_gain = 0j, 0.0, 0.0, 0.0, 0.0
    for i in range(n):
        k = k0 + i
        if k // n_u - j0 != j:  # a new update interval: its modal step
            j = k // n_u - j0
            r = tab[j]
            sc = (r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9])
            pv = (r[10], r[11], r[12], r[13])
            c0, half_inv_omega, omega, step_gain = r[14], real[j, 0], real[j, 1], real[j, 2]
            omega_per_cycle = real[j, 3]
        nz = (pick[i, 0], pick[i, 1], pick[i, 2], pick[i, 3]) if noisy else (0.0, 0.0, 0.0, 0.0)
        cx, sx, cy, sy = electronics.measured(elec, m0, m1, nz)
        if quantise:
            cx, sx, cy, sy = quantisation.on_wire(cx, p0), quantisation.on_wire(sx, p1), \
                quantisation.on_wire(cy, p2), quantisation.on_wire(sy, p3)
        if k == 0:
            cs, out, ro = loops.step(p, cs, cx, sx, cy, sy, None)
        else:
            cs, out, ro = loops.step(p, cs, cx, sx, cy, sy, applied)
        if quantise:
            applied = ForcerCommand(quantisation.on_wire(out.fxc, q0), quantisation.on_wire(out.fxs, q1),
                                    quantisation.on_wire(out.fyc, q2), quantisation.on_wire(out.fys, q3),
                                    quantisation.on_wire(out.nco_hz, q4))
        else:
            applied = out
        if k % every == 0:
            jt = k // every
            v = conventions.slow_variables(z0.real, z0.imag, z1.real, z1.imag)
            prev_th = conventions.track_angle(conventions.pattern_angle(v), prev_th)
            ctl[jt, 0] = k * dt
            for c in range(len(ro)):
                ctl[jt, 1 + c] = ro[c]
            emu[jt, 0] = k * dt
            emu[jt, 1], emu[jt, 2], emu[jt, 3] = v.E, v.Q, v.Li
            emu[jt, 4], emu[jt, 5], emu[jt, 6] = prev_th, conventions.phase_error(v), angle
        w, _ = electronics.forcer(elec, applied.fxc, applied.fxs, applied.fyc, applied.fys)
        if force_on:
            w = (w[0] + complex(fnoise[i, 0], fnoise[i, 1]), w[1] + complex(fnoise[i, 2], fnoise[i, 3]))
        nu = electronics.detuning(elec, omega + omega_per_cycle * k, applied.nco_hz)
        if rate_on:
            d = rnoise[i, 0]
            z0, z1 = plant.rotated(z0, z1, -k_bryan * d * cycle_s)
            angle = angle + (rate + d) * cycle_s
        else:
            angle = angle + rate * cycle_s
        z0, z1, m0, m1 = plant.step_modal(sc, pv, c0, half_inv_omega, cycle_s, z0 + step_gain * (w[0] - w0),
                                          z1 + step_gain * (w[1] - w1), w[0], w[1], nu)
        w0, w1 = w[0], w[1]
    return cs, (z0, z1, w0, w1, m0, m1, angle, prev_th, applied)


def check(emu_cfg: dict[str, Any]) -> None:
    """ScenarioError for a scenario the kernel does not run (module docstring)."""
    if emu_cfg["plant.model"] != "averaged":
        raise ScenarioError('plant.model: campaigns run the averaged model (plant.model = "averaged")')
    if emu_cfg["plant.rate_profile"]:
        raise ScenarioError("plant.rate_profile: campaigns run a constant input rate (plant.rate_deg_s)")


def run(flat: dict[str, Any], every: int = 20, dbc=DEFAULT_DBC, quantise: bool = True) -> DirectRun:
    """:func:`hrg_rig.inprocess.run` of scenario ``flat`` through the kernel (the same traces, to rounding)."""
    emu_cfg, ctl_cfg = resolve_emulator(flat), resolve_controller(flat)
    check(emu_cfg)
    gyro, state = build_gyro(emu_cfg)
    p = controller_params(ctl_cfg)
    rate = gyro.rate.constant
    n = int(round(emu_cfg["run.duration_s"] * emu_cfg["run.cycle_hz"]))
    n_u = gyro.slow.update_cycles if gyro.slow is not None else n + 1  # cycles per update interval
    ntrace = (n + every - 1) // every
    ctl, emu = np.empty((ntrace, len(CONTROLLER_COLUMNS))), np.empty((ntrace, len(EMULATOR_COLUMNS)))
    elec = gyro.elec
    cs = loops.initial_state(p)
    plant_state = (state.z[0], state.z[1], 0j, 0j, state.z[0], state.z[1], 0.0, 0.0, FORCER_OFF)
    quiet, quiet4 = np.zeros((1, 1)), np.zeros((1, 4))
    for k0 in range(0, n, CHUNK):
        m = min(CHUNK, n - k0)
        j0, j1 = k0 // n_u, (k0 + m - 1) // n_u
        tab, real = _stages(gyro, rate, j0, j1, n_u)
        pick = gyro.rng.normal(0.0, elec.pickoff_noise_rms, (m, 4)) if gyro.rng is not None else quiet4
        rnoise = gyro.rate_noise.take(k0, m) if gyro.rate_noise is not None else quiet
        fnoise = gyro.force_noise.take(k0, m) if gyro.force_noise is not None else quiet4
        cs, plant_state = _kernel(p, cs, elec, gyro.plant.k, tab, real, n_u, j0, rate, gyro.cycle_s, k0, m, every,
                                  quantise, _wire(dbc), pick, gyro.rate_noise is not None, rnoise,
                                  gyro.force_noise is not None, fnoise, plant_state, ctl, emu)
    return DirectRun({nm: ctl[:, i] for i, nm in enumerate(CONTROLLER_COLUMNS)},
                     {nm: emu[:, i] for i, nm in enumerate(EMULATOR_COLUMNS)}, cs, n)


def _stages(gyro, rate: float, j0: int, j1: int, n_u: int) -> tuple[np.ndarray, np.ndarray]:
    """The modal steps of update intervals ``j0`` .. ``j1``: (complex table, real table), a row each."""
    tab, real = np.empty((j1 - j0 + 1, STAGE_COLUMNS), complex), np.empty((j1 - j0 + 1, 4))
    for j in range(j0, j1 + 1):
        st = gyro.stage(j * n_u)
        modal = st.propagator.modal(rate)
        if modal is None:
            raise ValueError("the plant's M0 + N is (nearly) defective at this input rate (a lock-in): the kernel "
                             "runs only its modal step")
        sc, pv, c0, hio = modal
        tab[j - j0] = (*sc, *pv, c0)
        real[j - j0] = (hio, st.omega_at0, st.step_gain, st.omega_per_cycle)
    return tab, real


@functools.lru_cache(maxsize=8)
def _wire(dbc) -> tuple[tuple[Resolution, ...], tuple[Resolution, ...]]:
    """The DBC's resolutions (:func:`.inprocess.wire_resolutions`), read once per DBC and process."""
    return inprocess.wire_resolutions(Contract.load(dbc))


def compile_s() -> float:
    """Compile the kernel in this process (a no-op once done): the wall time it took [s]."""
    t0 = time.perf_counter()
    run({"run.duration_s": 0.01})
    return time.perf_counter() - t0
