"""The controller's cycle compiled by numba (where it is importable: :mod:`hrg_wire.compiled`): :func:`.loops.step`
and the functions it calls, as they stand, but for two spelled otherwise (below, "Where the compiled function
differs").  The node (:class:`Stepper`) and the campaign kernel (``hrg_rig.kernel``) compile the very same
functions.

A compiled function called from Python pays for its arguments: numba types and converts a NamedTuple field by
field (~130 us for a :class:`.loops.ControllerState`, more than the step itself).  So :class:`Stepper` keeps the
parameters and the state as float64 arrays (:func:`flatten`, in the NamedTuples' field order, depth first;
strings as 0, which the step does not read), and :func:`cycle` rebuilds the NamedTuples inside the compiled
code, steps, and stores the new state back in place: one call of flat arrays per cycle.  The same call packs
and protects the answer (HRG_FORCER, :class:`hrg_wire.compiled.Packer`) where the DBC's layout allows, and
gives the command as the electronics decode it.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import can
import numpy as np

from hrg_wire import compiled as wire
from hrg_wire import conventions
from hrg_wire.contract import Codec
from hrg_wire.conventions import FORCER_SIGNALS, ForcerCommand

from . import compensation, loops, model, observer
from .loops import ControllerParams, ControllerState, Readout
from .observer import LeastSquares, ObserverGains, Sample

# The step functions, called by loops.step directly or through each other: compiled as they stand.
CORES = (
    conventions.slow_variables, conventions.pattern_angle, conventions.phase_error, conventions.track_angle,
    conventions.forces_xy,
    loops.step, loops._within,
    model.pull, model.coefficients, model.known, model.column_lists, model.rate, model.slow_rates,
    observer._root, observer.phi_omega, observer.phi_tau, observer.Phi_omega, observer.Phi_tau, observer._dot,
    observer.slow_model, observer.paper_step, observer.regression, observer.joint_step, observer.shear,
    observer.joint_solve,
    observer.condition, observer.solve, observer.back_substitute,
    compensation.fl_paper, compensation.linearising_forces, compensation._solve3, compensation._det3,
)
# Every module compiled code of this side comes from (the cache's digest: hrg_wire.compiled.cache_dir).
MODULES = (conventions, loops, model, observer, compensation, wire)

# cycle's out: the command, the readout, then the command as the answer carries it
N_OUT = 2 * len(ForcerCommand._fields) + len(Readout._fields)
ANSWER = ("CounterEcho", *FORCER_SIGNALS)  # the answer's signals, in the order cycle packs them


def flatten(t: Any) -> list[float]:
    """The numbers of a NamedTuple (nested tuples, complex as real and imaginary part, a string as 0; arrays
    left out), depth first in field order: the layout :func:`cycle` reads.

    :param t: a :class:`.loops.ControllerParams` or :class:`.loops.ControllerState`
    :returns: the numbers, as floats
    """
    out: list[float] = []

    def walk(x):
        if isinstance(x, tuple):
            for y in x:
                walk(y)
        elif isinstance(x, complex):
            out.extend((x.real, x.imag))
        elif isinstance(x, str):
            out.append(0.0)
        elif not isinstance(x, np.ndarray):
            out.append(float(x))
    walk(t)
    return out


def unflatten(like: Any, x: np.ndarray, arrays: list[np.ndarray]) -> Any:
    """The NamedTuple of :func:`flatten`'s layout from ``x`` and ``arrays`` (in order), of the types of ``like``.

    :param like: a NamedTuple of the same structure (its values give the types)
    :param x: the numbers
    :param arrays: its arrays, in field order
    :returns: a NamedTuple like ``like`` holding them (copies of the arrays)
    """
    it, arr = iter(x.tolist()), iter(arrays)

    def build(t):
        if isinstance(t, tuple):
            items = [build(y) for y in t]
            return type(t)(*items) if hasattr(t, "_fields") else tuple(items)
        if isinstance(t, np.ndarray):
            return next(arr).copy()
        if isinstance(t, complex):
            re = next(it)
            return complex(re, next(it))
        if isinstance(t, str):
            next(it)
            return t
        return type(t)(next(it))
    return build(like)


if wire.AVAILABLE:
    import numba
    from numba.extending import overload

    wire.register(CORES)

    # -- where the compiled function differs from the plain-Python one (their docstrings say why) --------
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

    @numba.extending.register_jitable
    def params(x):
        """The :class:`.loops.ControllerParams` of :func:`flatten`'s layout (strings as 0), as its fields' NamedTuple
        (numba does not construct a NamedTuple through its own ``__new__``)."""
        return loops._Fields(
            x[0], x[1], x[2], x[3], x[4] != 0.0, x[5], loops.PIGains(x[6], x[7]), loops.PIGains(x[8], x[9]),
            loops.PIGains(x[10], x[11]), model.ModelParams(x[12], x[13]), x[14], x[15], x[16], 0,
            ObserverGains(x[18], x[19], x[20], x[21]), (x[22], x[23]), x[24] != 0.0, (x[25], x[26]),
            (x[27], x[28]), x[29], x[30], x[31], 0, x[33], (x[34], x[35], x[36], x[37], x[38], x[39]),
            int(x[40]), x[41], x[42], (x[43], x[44]), (x[45], x[46]), (x[47], x[48]), int(x[49]), int(x[50]),
            x[51], (x[52], x[53]), int(x[54]))

    @numba.extending.register_jitable
    def state(x, A, b):
        """The :class:`.loops.ControllerState` of :func:`flatten`'s layout and its normal equations ``A``, ``b``."""
        return ControllerState(
            x[0], x[1], x[2], x[3], x[4], int(x[5]), (x[6], x[7], x[8], x[9], x[10], x[11]),
            LeastSquares(A, b, int(x[12])),
            Sample((complex(x[13], x[14]), complex(x[15], x[16])), x[17], x[18], x[19]),
            ForcerCommand(x[20], x[21], x[22], x[23], x[24]), int(x[25]),
            ForcerCommand(x[26], x[27], x[28], x[29], x[30]), x[31] != 0.0, x[32] != 0.0, x[33] != 0.0)

    @numba.extending.register_jitable
    def store(s, x, A, b):
        """Write state ``s`` into ``x``, ``A``, ``b`` (:func:`flatten`'s layout)."""
        x[0], x[1], x[2], x[3], x[4], x[5] = s.i_E, s.i_Q, s.i_Li, s.i_theta, s.theta, s.cycles
        for i in range(6):
            x[6 + i] = s.p_hat[i]
        A[:, :] = s.joint.A
        b[:] = s.joint.b
        x[12] = s.joint.samples
        z = s.prev.z
        x[13], x[14], x[15], x[16] = z[0].real, z[0].imag, z[1].real, z[1].imag
        x[17], x[18], x[19] = s.prev.E, s.prev.Q, s.prev.theta
        o, q = s.last_out, s.before
        x[20], x[21], x[22], x[23], x[24] = o.fxc, o.fxs, o.fyc, o.fys, o.nco_hz
        x[25] = s.fl_withheld
        x[26], x[27], x[28], x[29], x[30] = q.fxc, q.fxs, q.fyc, q.fys, q.nco_hz
        x[31], x[32], x[33] = s.has_prev, s.has_last, s.has_before

    @wire.jit(MODULES + (sys.modules[__name__],))
    def cycle(px, sx, A, b, cx, sx_, cy, sy, applied, has_applied, gap, out, echo, pack, ints, conv, h, table,
              frame):
        """:func:`.loops.step` on flat arrays: parameters ``px``, state ``sx``, ``A``, ``b`` (updated in place),
        one pickoff sample, the command applied over the last cycle (``has_applied`` False: None), the samples
        missed; ``out`` gets the command, then the readout.  With ``pack``, the answer echoing ``echo`` into
        ``frame`` (:class:`hrg_wire.compiled.Packer` ``ints``, ``conv``, header ``h``; ``table``: the CRC's) and
        the command as it carries it into the rest of ``out``: returns the values clamped, -1 where one is not
        finite (``frame`` then undefined); 0 without ``pack``."""
        p, s = params(px), state(sx, A, b)
        if has_applied:
            cmd = ForcerCommand(applied[0], applied[1], applied[2], applied[3], applied[4])
            s, o, r = loops.step(p, s, cx, sx_, cy, sy, cmd, gap)
        else:
            s, o, r = loops.step(p, s, cx, sx_, cy, sy, None, gap)
        store(s, sx, A, b)
        out[0], out[1], out[2], out[3], out[4] = o.fxc, o.fxs, o.fyc, o.fys, o.nco_hz
        for i in range(len(r)):
            out[5 + i] = r[i]
        if not pack:
            return 0
        clamps = 0
        for i in range(6):
            v = echo if i == 0 else out[i - 1]
            got, decoded = wire.put(frame, ints, conv, i, v)
            if got < 0:
                return -1
            clamps += got
            if i:
                out[4 + len(r) + i] = decoded
        wire.protect(frame, h, table)
        return clamps


class Stepper:
    """:func:`.loops.step` compiled, for one controller: the parameters and the state held as flat arrays; with
    the HRG_FORCER codec, it packs and protects the answer too (where the DBC's layout allows).

    :param p: the controller's parameters
    :param s: its state to start from
    :param forcer: the HRG_FORCER codec (None: :meth:`answer` never packs)
    """

    def __init__(self, p: ControllerParams, s: ControllerState, forcer: Codec | None = None):
        self.params = np.array(flatten(p))
        self.x = np.array(flatten(s))
        self.A, self.b = s.joint.A.copy(), s.joint.b.copy()
        self._like = s
        self._applied = np.zeros(len(ForcerCommand._fields))
        self.out = np.zeros(N_OUT)
        self.packer = None if forcer is None else wire.Packer.of(forcer, ANSWER)

    def step(self, cx: float, sx: float, cy: float, sy: float, applied: ForcerCommand | None, gap: int = 0
             ) -> tuple[ForcerCommand, Readout]:
        """One control cycle (:func:`.loops.step`'s arguments but the parameters and the state).

        :returns: the command and the readout
        """
        self._cycle(cx, sx, cy, sy, applied, gap, 0, None)
        v = self.out.tolist()
        return ForcerCommand(*v[:5]), Readout(*v[5:18])

    def answer(self, cx: float, sx: float, cy: float, sy: float, applied: ForcerCommand | None, gap: int,
               echo: int) -> tuple[ForcerCommand, Readout, can.Message | None, ForcerCommand | None]:
        """:meth:`step`, and its answer echoing ``echo`` packed and protected with the next E2E counter, the clamps
        counted (:meth:`hrg_wire.contract.Codec.encode`, byte for byte).

        :returns: the command, the readout, the answer and the command as it carries it; the last two None where
            the layout is not one the compiled cycle packs, or a value is not finite (nothing counted: the codec
            encodes, and refuses, it)
        """
        clamps = self._cycle(cx, sx, cy, sy, applied, gap, echo, self.packer)
        v = self.out.tolist()
        out, readout = ForcerCommand(*v[:5]), Readout(*v[5:18])
        if self.packer is None or clamps < 0:
            return out, readout, None, None
        return out, readout, self.packer.sent(clamps), ForcerCommand(*v[18:])

    def _cycle(self, cx, sx, cy, sy, applied, gap, echo, packer) -> int:
        if applied is not None:
            self._applied[:] = applied
        if packer is not None:
            packer.before()
        k = packer or _NO_PACKER
        return cycle(self.params, self.x, self.A, self.b, float(cx), float(sx), float(cy), float(sy), self._applied,
                     applied is not None, int(gap), self.out, float(echo), packer is not None, k.ints, k.conv,
                     k.header, wire.CRC_TABLE, k.frame)

    @property
    def state(self) -> ControllerState:
        """The state as a :class:`.loops.ControllerState` (a copy)."""
        return unflatten(self._like, self.x, [self.A, self.b])

    @property
    def cycles(self) -> int:
        """The samples processed (``state.cycles``, without building the state)."""
        return int(self.x[5])


class _Unpacked:
    """The arrays :func:`cycle` takes where it packs nothing (the types it is compiled for)."""

    ints, conv = np.zeros((0, 2), np.int64), np.zeros((0, 4))
    header, frame = np.zeros(5, np.int64), np.zeros(0, np.uint8)


_NO_PACKER = _Unpacked()


def warm(progress=None) -> float:
    """Compile (or load from the cache) :func:`cycle` in this process, saying so on ``progress`` where it compiles.

    :param progress: called with one line before a compile (None: silent)
    :returns: the wall time it took [s]
    """
    if progress is not None and not wire.cached(cycle):
        progress(f"compiling the controller cycle (once per machine, ~{COMPILE_S:.0f} s)")
    t0 = time.perf_counter()
    p = loops.ControllerParams(dt=5e-4)
    Stepper(p, loops.initial_state(p)).step(0.3, 0.0, 0.0, 0.0, None)
    wire.warm_accept()  # the receive side's compiled part (hrg_wire.accept.compile_accept)
    return time.perf_counter() - t0


COMPILE_S = 20.0  # what compiling cycle took on the 2-core shared host (two at once: 21 s each)
