"""The campaign kernel: many gyros' closed loops compiled by numba from the nodes' own step functions.

Per cycle it does what :func:`hrg_rig.inprocess.run` does -- the pickoff (:func:`.electronics.measured`)
quantised as the DBC carries it (:func:`hrg_wire.quantisation.on_wire`), one controller cycle
(:func:`hrg_controller.loops.step`), the command quantised, the forcer (:func:`.electronics.forcer`) and
the exact plant step (:func:`.plant.step_modal`) -- with the very same functions: they are plain Python in
the nodes (which never import numba), and registered here with numba (``register_jitable``), which compiles
them together into one kernel per process.  So there is one source of truth for the physics and the
controller; what is specific to this module is the loop, its state in local variables, and the trace.
Three functions are spelled otherwise compiled (below, "Where the compiled function differs"): the
estimator's normal-equation update and its 6 x 6 elimination as loops doing the node's numpy operations in
the node's order (so the kernel's estimates are the node's bit for bit, tests/test_kernel.py), and the modal
exponentials without Python's exceptions.

Numba was chosen over numpy arrays of shape (N,) through the same functions: the cycle has ~1000
floating-point operations in ~150 small steps (2x2 complex blocks, a 4x9 regression, 3x3 and 6x6 solves), where
numpy's per-call overhead (~1 us a call) needs N ~ 10^4 per chunk to amortise and still loses to compiled
scalar code, and it would have forced every scalar core into array form, slowing the nodes.

What the kernel does not run (:func:`check`): the carrier-resolved plant, a time-varying input rate
(plant.rate_profile: the modal decomposition changes every cycle), and a plant whose M0 + N is (nearly)
defective (the expm fallback of :class:`.plant.Propagator`); the campaign refuses those scenarios.  Pickoff
noise is drawn beforehand from the gyro's own generator in the order the emulator draws it, so a noisy
gyro runs the same samples.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import os
import sys
import time
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numba.extending import overload, register_jitable

from hrg_controller import compensation, loops, model, observer
from hrg_controller.config import controller_params, resolve_controller
from hrg_emulator import electronics, plant
from hrg_emulator.config import build_gyro, resolve_emulator
from hrg_node.scenario import ScenarioError
from hrg_wire import conventions, quantisation
from hrg_wire.contract import DEFAULT_DBC, Contract, Resolution
from hrg_wire.conventions import FORCER_OFF, ForcerCommand

from . import inprocess
from .inprocess import CONTROLLER_COLUMNS, EMULATOR_COLUMNS, DirectRun

# The step functions the kernel calls, directly or through each other: compiled as they stand.
CORES = (
    conventions.slow_variables, conventions.pattern_angle, conventions.phase_error, conventions.track_angle,
    conventions.forces_xy,
    loops.step, loops._within,
    model.pull, model.coefficients, model.known, model.column_lists, model.rate, model.slow_rates,
    observer._root, observer.phi_omega, observer.phi_tau, observer.Phi_omega, observer.Phi_tau, observer._dot,
    observer.slow_model, observer.paper_step, observer.regression, observer.joint_step, observer.joint_solve,
    observer.condition, observer.solve, observer.back_substitute,
    compensation.fl_paper, compensation.linearising_forces, compensation._solve3, compensation._det3,
    electronics.measured, electronics._rint, electronics.forcer, electronics.detuning,
    plant.forced, plant.step_modal, plant._phi2, plant.modal_exponentials_math,
    quantisation.on_wire,
)
for _f in CORES:
    register_jitable(_f)


# Where the compiled function differs from the plain-Python one (their docstrings say why).
@overload(plant.modal_exponentials, strict=False)
def _modal_exponentials(x0, x1):
    return plant.modal_exponentials_math  # compiled, math gives the IEEE results instead of raising


@overload(observer.accumulate, strict=False)
def _accumulate(A, b, X, y, forget):
    def impl(A, b, X, y, forget):  # observer.accumulate's operations, as loops
        n = A.shape[0]
        A1, b1 = np.empty((n, n)), np.empty(n)
        x0, x1, x2, x3 = X[0], X[1], X[2], X[3]
        for i in range(n):
            a0, a1, a2, a3 = x0[i], x1[i], x2[i], x3[i]
            for j in range(n):
                A1[i, j] = forget * A[i, j] + (a0 * x0[j] + a1 * x1[j] + a2 * x2[j] + a3 * x3[j])
            b1[i] = forget * b[i] + (a0 * y[0] + a1 * y[1] + a2 * y[2] + a3 * y[3])
        return A1, b1
    return impl


@overload(observer.eliminate, strict=False)
def _eliminate(A, b):
    def impl(A, b):  # observer.eliminate's operations, as loops
        n = A.shape[0]
        M, x = A.copy(), b.copy()
        for c in range(n):
            piv = c
            for r in range(c + 1, n):
                if abs(M[r, c]) > abs(M[piv, c]):
                    piv = r
            if piv != c:
                for j in range(n):
                    M[c, j], M[piv, j] = M[piv, j], M[c, j]
                x[c], x[piv] = x[piv], x[c]
            for r in range(c + 1, n):
                f = M[r, c] / M[c, c]
                for j in range(c + 1, n):
                    M[r, j] -= f * M[c, j]
                x[r] -= f * x[c]
        return M, x
    return impl


def _cache_dir() -> str:
    """Where the compiled kernel is kept between processes (pool and Dask workers load it instead of compiling
    it again, ~25 s each): numba's cache folder (NUMBA_CACHE_DIR, else ~/.cache/hrg-hil/numba), in a
    subfolder named by a digest of the numba and numpy versions and of every source the kernel is compiled
    from (the cores' modules and the whole controller, whose constants it freezes).  numba itself checks only
    the kernel's own file: an edited core would load stale code."""
    digest = hashlib.sha256(f"{numba.__version__} {np.__version__}".encode())
    files = {Path(inspect.getsourcefile(sys.modules[name])) for name in {f.__module__ for f in CORES} | {__name__}}
    files |= set(Path(inspect.getsourcefile(loops)).parent.glob("*.py"))
    for path in sorted(files):
        digest.update(path.read_bytes())
    base = numba.config.CACHE_DIR or os.path.join(os.path.expanduser("~"), ".cache", "hrg-hil", "numba")
    return os.path.join(base, digest.hexdigest()[:16])


_user_cache_dir, numba.config.CACHE_DIR = numba.config.CACHE_DIR, _cache_dir()


@numba.njit(cache=True)
def _kernel(p, cs, elec, omega, step_gain, modal, rate, cycle_s, n, every, quantise, wire, noise, z0, z1):
    """One gyro's closed loop of ``n`` cycles from plant state (z0, z1) and controller state ``cs``: its
    traces every ``every`` cycles (CONTROLLER_COLUMNS, EMULATOR_COLUMNS) and the final controller state."""
    sc, pv, c0, half_inv_omega = modal
    (p0, p1, p2, p3), (q0, q1, q2, q3, q4) = wire
    noisy = elec.pickoff_noise_rms > 0.0
    ntrace = (n + every - 1) // every
    ctl = np.empty((ntrace, len(CONTROLLER_COLUMNS)))
    emu = np.empty((ntrace, len(EMULATOR_COLUMNS)))
    dt = p.dt
    w0, w1 = 0j, 0j         # forcer amplitudes over the last cycle
    m0, m1 = z0, z1         # the pickoff's demodulated mean: the initial state before the first cycle
    angle = 0.0
    prev_th = 0.0
    applied = FORCER_OFF
    for k in range(n):
        nz = (noise[k, 0], noise[k, 1], noise[k, 2], noise[k, 3]) if noisy else (0.0, 0.0, 0.0, 0.0)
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
            j = k // every
            v = conventions.slow_variables(z0.real, z0.imag, z1.real, z1.imag)
            prev_th = conventions.track_angle(conventions.pattern_angle(v), prev_th)
            ctl[j, 0] = k * dt
            for i in range(len(ro)):
                ctl[j, 1 + i] = ro[i]
            emu[j, 0] = k * dt
            emu[j, 1], emu[j, 2], emu[j, 3] = v.E, v.Q, v.Li
            emu[j, 4], emu[j, 5], emu[j, 6] = prev_th, conventions.phase_error(v), angle
        w, _ = electronics.forcer(elec, applied.fxc, applied.fxs, applied.fyc, applied.fys)
        nu = electronics.detuning(elec, omega, applied.nco_hz)
        z0, z1, m0, m1 = plant.step_modal(sc, pv, c0, half_inv_omega, cycle_s, z0 + step_gain * (w[0] - w0),
                                          z1 + step_gain * (w[1] - w1), w[0], w[1], nu)
        w0, w1 = w[0], w[1]
        angle = angle + rate * cycle_s
    return ctl, emu, cs


numba.config.CACHE_DIR = _user_cache_dir  # (read when the kernel was decorated; other numba code keeps its own)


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
    modal = gyro.propagator.modal(rate)
    if modal is None:
        raise ValueError("the plant's M0 + N is (nearly) defective at this input rate (a lock-in): the kernel "
                         "runs only its modal step")
    n = int(round(emu_cfg["run.duration_s"] * emu_cfg["run.cycle_hz"]))
    elec = gyro.elec
    noise = gyro.rng.normal(0.0, elec.pickoff_noise_rms, (n, 4)) if gyro.rng is not None else np.zeros((1, 4))
    ctl, emu, cs = _kernel(p, loops.initial_state(p), elec, gyro.plant.omega, gyro.step_gain, modal, rate,
                           gyro.cycle_s, n, every, quantise, _wire(dbc), noise, state.z[0], state.z[1])
    return DirectRun({nm: ctl[:, i] for i, nm in enumerate(CONTROLLER_COLUMNS)},
                     {nm: emu[:, i] for i, nm in enumerate(EMULATOR_COLUMNS)}, cs, n)


@functools.lru_cache(maxsize=8)
def _wire(dbc) -> tuple[tuple[Resolution, ...], tuple[Resolution, ...]]:
    """The DBC's resolutions (:func:`.inprocess.wire_resolutions`), read once per DBC and process."""
    return inprocess.wire_resolutions(Contract.load(dbc))


def compile_s() -> float:
    """Compile the kernel in this process (a no-op once done): the wall time it took [s]."""
    t0 = time.perf_counter()
    run({"run.duration_s": 0.01})
    return time.perf_counter() - t0
