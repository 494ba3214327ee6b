"""The emulator's cycle compiled by numba (where it is importable: :mod:`hrg_wire.compiled`): the averaged gyro's
:meth:`.gyro.GyroEmulator.sense` and :meth:`.gyro.GyroEmulator.advance` (:func:`.electronics.measured`,
:func:`.electronics.forcer`, :func:`.plant.step_modal`) as they stand, but for the modal exponentials, spelled
without Python's exceptions.  The node (:class:`Advancer`) and the campaign kernel (``hrg_rig.kernel``) compile
the very same functions.

What it runs (:func:`check`, the kernel's limits too): the averaged plant at a constant input rate whose
M0 + N is not (nearly) defective (the modal step); anything else runs as plain Python (and a cycle of an
update interval whose slowly varying parameters make it defective).  The noise is drawn in Python from the
gyro's own generators, as :class:`.gyro.GyroEmulator` draws it; the rate noise's turn of the pattern
(:func:`.plant.rotated`) is applied in Python before the compiled step, the force noise inside it (after the
forcers' saturation); the modal step is reloaded at each update interval of the slowly varying parameters.
The arguments are flat arrays (a NamedTuple argument costs numba more to convert than the cycle's arithmetic).  The same call
packs and protects the next pickoff frame (:class:`hrg_wire.compiled.Packer`) where the DBC's layout allows;
it is counted (E2E counter, clamps) only when it is sent (:meth:`Advancer.frame`).
"""

from __future__ import annotations

import sys
import time

import can
import numpy as np

from hrg_wire import compiled as wire
from hrg_wire.contract import Codec
from hrg_wire.conventions import PICKOFF_SIGNALS, ForcerCommand

from . import electronics, plant
from .electronics import ElectronicsParams
from .gyro import GyroEmulator, GyroState, Stage

# The step functions the cycle calls, directly or through each other: compiled as they stand.
CORES = (electronics.measured, electronics._rint, electronics.forcer, electronics.detuning,
         plant.forced, plant.step_modal, plant._phi2, plant.modal_exponentials_math, plant.rotated)
PICKOFF = ("Counter", *PICKOFF_SIGNALS)  # the pickoff frame's signals, in the order cycle packs them


def check(gyro: GyroEmulator) -> str | None:
    """Why ``gyro`` cannot run compiled (None: it can).

    :param gyro: the emulated gyro
    :returns: the reason, one phrase, or None
    """
    if type(gyro) is not GyroEmulator:
        return "the carrier-resolved plant runs as plain Python"
    if len(gyro.rate.t):
        return "a time-varying input rate (plant.rate_profile) runs as plain Python"
    if gyro.propagator.modal(gyro.rate.constant) is None:
        return "the plant's M0 + N is (nearly) defective at this rate: its expm step runs as plain Python"
    return None


if wire.AVAILABLE:
    from numba.extending import overload

    wire.register(CORES)

    @overload(plant.modal_exponentials, strict=False)
    def _modal_exponentials(x0, x1):
        return plant.modal_exponentials_math  # compiled, math gives the IEEE results instead of raising

    @wire.jit((electronics, plant, wire, sys.modules[__name__]))
    def cycle(modal, real, elec, z, cmd, noise, force_on, fnoise, out, counter, pack, ints, conv, header, table,
              frame):
        """One cycle of the averaged gyro on flat arrays: the forcer of command ``cmd`` (5), with ``force_on`` the
        force noise ``fnoise`` (4) added, the plant's modal step from state ``z`` = (z0, z1, w0, w1), then the
        pickoff of its mean with ``noise`` (4).

        ``modal``: the modal scalars (10), P (4), c0; ``real``: 1 / (2 omega), h, the step gain, omega, the rate;
        ``elec``: :class:`.electronics.ElectronicsParams` in field order.  ``out`` (complex, 4): z0, z1, w0, w1
        after the cycle; returns the pickoff (Cx, Sx, Cy, Sy), whether the forcers saturated, the mean, and with
        ``pack`` its frame of Counter ``counter`` packed into ``frame`` (:class:`hrg_wire.compiled.Packer`
        ``ints``, ``conv``, ``header``; ``table``: the CRC's): the values clamped, -1 where one is not finite
        (0 without ``pack``)."""
        e = ElectronicsParams(elec[0], elec[1], elec[2], elec[3], elec[4])
        sc = (modal[0], modal[1], modal[2], modal[3], modal[4], modal[5], modal[6], modal[7], modal[8], modal[9])
        pv = (modal[10], modal[11], modal[12], modal[13])
        hio, h, k, omega = real[0], real[1], real[2], real[3]
        w, saturated = electronics.forcer(e, cmd[0], cmd[1], cmd[2], cmd[3])
        if force_on:
            w = (w[0] + complex(fnoise[0], fnoise[1]), w[1] + complex(fnoise[2], fnoise[3]))
        nu = electronics.detuning(e, omega, cmd[4])
        z0, z1, m0, m1 = plant.step_modal(sc, pv, modal[14], hio, h, z[0] + k * (w[0] - z[2]),
                                          z[1] + k * (w[1] - z[3]), w[0], w[1], nu)
        out[0], out[1], out[2], out[3] = z0, z1, w[0], w[1]
        cx, sx, cy, sy = electronics.measured(e, m0, m1, noise)
        clamps = 0
        if pack:
            for i in range(5):
                v = counter if i == 0 else (cx, sx, cy, sy)[i - 1]
                got, _ = wire.put(frame, ints, conv, i, v)
                if got < 0:
                    clamps = -1
                    break
                clamps += got
            if clamps >= 0:
                wire.protect(frame, header, table)
        return cx, sx, cy, sy, saturated, m0, m1, clamps


class Advancer:
    """:meth:`.gyro.GyroEmulator.advance` then :meth:`~.gyro.GyroEmulator.sense` of the state it returns, compiled,
    for one gyro that :func:`check` passes; with the HRG_PICKOFF codec, that pickoff's frame packed too.

    :param gyro: the emulated gyro
    :param pickoff: the HRG_PICKOFF codec (None: nothing packed)
    """

    def __init__(self, gyro: GyroEmulator, pickoff: Codec | None = None):
        self.gyro = gyro
        self.rate = gyro.rate.constant
        self.modal, self.real = np.zeros(15, complex), np.zeros(5)
        self._stage: Stage | None = None  # the plant's stage loaded into modal and real
        self._modal_ok = False            # whether it has a modal step (else the cycle runs as plain Python)
        self.elec = np.array(gyro.elec, float)
        self.noisy = gyro.rng is not None and gyro.elec.pickoff_noise_rms > 0.0
        self._z, self._cmd, self._out = np.zeros(4, complex), np.zeros(5), np.zeros(4, complex)
        self._quiet = np.zeros(4)
        self._fnoise = np.zeros(4)
        self.packer = None if pickoff is None else wire.Packer.of(pickoff, PICKOFF)
        self._counter_mod = 0 if pickoff is None else pickoff.modulo("Counter")
        self._packed: tuple[int, int] | None = None  # (Counter, clamps) of the frame in packer.frame
        self._unpacked = (np.zeros((0, 2), np.int64), np.zeros((0, 4)), np.zeros(5, np.int64), np.zeros(0, np.uint8))

    def advance_sense(self, s: GyroState, cmd: ForcerCommand) -> tuple[GyroState, bool, tuple[float, ...]]:
        """The state one cycle later with ``cmd`` held over it, whether the forcers saturated, and its pickoff.

        :param s: the state at the cycle's start
        :param cmd: the command applied over the cycle
        :returns: as :meth:`.gyro.GyroEmulator.advance`, then :meth:`~.gyro.GyroEmulator.sense` of the new state
        """
        gyro = self.gyro
        stage = gyro.stage(s.cycle)
        if stage is not self._stage:
            self._load(stage)
        if stage.omega_per_cycle != 0.0:   # the mean frequency moving over the interval (Stage.omega)
            self.real[3] = stage.omega(s.cycle)
        if not self._modal_ok:  # this interval's parameters make M0 + N (nearly) defective: the expm step
            self._packed = None
            state, saturated = gyro.advance(s, cmd)
            return state, saturated, gyro.sense(state)
        z = self._z
        z[0], z[1] = s.z
        z[2], z[3] = s.w
        angle = s.angle + self.rate * gyro.cycle_s
        if gyro.rate_noise is not None:
            d = gyro.rate_noise.row(s.cycle)[0]
            z[0], z[1] = plant.rotated(s.z[0], s.z[1], -gyro.plant.k * d * gyro.cycle_s)
            angle = s.angle + (self.rate + d) * gyro.cycle_s
        force_on = gyro.force_noise is not None
        if force_on:
            self._fnoise[:] = gyro.force_noise.row(s.cycle)
        self._cmd[:] = cmd
        noise = gyro.rng.normal(0.0, gyro.elec.pickoff_noise_rms, 4) if self.noisy else self._quiet
        packer, counter = self.packer, 0
        if packer is not None:
            packer.before()
            counter = (s.cycle + 1) % self._counter_mod
            ints, conv, header, frame = packer.ints, packer.conv, packer.header, packer.frame
        else:
            ints, conv, header, frame = self._unpacked
        cx, sx, cy, sy, saturated, m0, m1, clamps = cycle(self.modal, self.real, self.elec, z, self._cmd, noise,
                                                          force_on, self._fnoise, self._out, float(counter),
                                                          packer is not None, ints, conv, header, wire.CRC_TABLE,
                                                          frame)
        self._packed = (counter, clamps) if packer is not None and clamps >= 0 else None
        z0, z1, w0, w1 = self._out.tolist()
        return GyroState((z0, z1), s.cycle + 1, angle, (w0, w1), (m0, m1)), saturated, (cx, sx, cy, sy)

    def _load(self, stage: Stage) -> None:
        """The modal step of ``stage`` into :attr:`modal` and :attr:`real`."""
        self._stage = stage
        modal = stage.propagator.modal(self.rate)
        self._modal_ok = modal is not None
        if modal is not None:
            sc, pv, c0, hio = modal
            self.modal[:] = (*sc, *pv, c0)
            self.real[:] = (hio, self.gyro.cycle_s, stage.step_gain, stage.omega_at0, self.rate)


    def frame(self, k: int) -> can.Message | None:
        """The pickoff frame of cycle ``k`` the last :meth:`advance_sense` packed, now counted as sent (the E2E
        counter and the clamps, :meth:`hrg_wire.contract.Codec.encode`'s bookkeeping): byte for byte that
        encode of the pickoff it returned; None where it packed none for ``k`` (the codec encodes it).

        :param k: the cycle whose pickoff is sent
        :returns: the frame, or None
        """
        packed, self._packed = self._packed, None
        if packed is None or packed[0] != k % self._counter_mod or \
                self.packer.header[2] != self.packer.codec.sender.counter:
            return None
        return self.packer.sent(packed[1])


def warm(progress=None) -> float:
    """Compile (or load from the cache) :func:`cycle` in this process, saying so on ``progress`` where it compiles.

    :param progress: called with one line before a compile (None: silent)
    :returns: the wall time it took [s]
    """
    if progress is not None and not wire.cached(cycle):
        progress(f"compiling the emulator cycle (once per machine, ~{COMPILE_S:.0f} s)")
    t0 = time.perf_counter()
    gyro = GyroEmulator(plant.PlantParams(6283.0, 0.1, 1.0, 0.0, 0.0, 0.0, 0.3), ElectronicsParams(1000.0), 5e-4)
    Advancer(gyro).advance_sense(gyro.initial_state(0.1, 0.0, 0.0, 0.0), ForcerCommand(0.0, 0.0, 0.0, 0.0, 0.0))
    wire.warm_accept()  # the receive side's compiled part (hrg_wire.accept.compile_accept)
    return time.perf_counter() - t0


COMPILE_S = 2.0  # what compiling cycle took on the 2-core shared host
