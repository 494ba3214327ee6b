"""Bus adapter of the reference controller: the HRG_CONTROLLER node.

The run nonce comes from HRG_STATUS (any frame whose CRC is right, the latest one until the first pickoff is
taken, then fixed; docs/firmware.md section 2); until then no other frame can be checked and none is used
(``no_nonce``).  Every HRG_PICKOFF and HRG_STATUS frame is checked end to end (AUTOSAR E2E profile 5, the
pickoff's bound to the nonce, :mod:`hrg_wire.e2e`); a frame whose CRC fails, or whose E2E counter is not new,
is never used as data (counted by its E2E status).  A new pickoff is judged by its 32-bit ``Counter`` against
the last one taken, L (docs/firmware.md, section 4): ahead by 1..W (W = ``run.silence_timeout_s`` x
``run.cycle_hz``), one control cycle (:func:`.loops.step`) and an HRG_FORCER echoing it, the cycles skipped
counted ``missing``; equal, the emulator re-sent it after a lost or late answer: the cached command again,
with the next E2E counter, without stepping (lock-step runs stay deterministic); behind, ``replayed``;
further ahead, ``out_of_window``; neither is used.  HRG_CTRL_TELEMETRY goes out at its DBC cycle time.  An
E2E-valid HRG_STATUS of this run (its nonce, its ``Cycle`` not behind L) with Mode DONE ends the run, Mode
SAFE ends it with an error; anything else the bus yields is classified and counted by
:class:`hrg_wire.port.Port`; an emulator silent for ``run.silence_timeout_s`` (``run.startup_timeout_s``
before its first frame) ends the run with an error.

This module reads only the DBC contract (``hrg_wire``); it imports nothing of the emulator.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable

import can
import numpy as np

from hrg_node.cycletimes import CycleTimes
from hrg_node.runtime import cycle_loop, flush_before_stop, may_poll, poll_window_s
from hrg_node.trace import Trace
from hrg_wire import compiled as wire_compiled
from hrg_wire.accept import accept, compile_accept
from hrg_wire.contract import CONTRACT_VERSION, MODE_DONE, MODE_SAFE, Contract, FrameError
from hrg_wire.conventions import ForcerCommand, wrapped
from hrg_wire.port import Port

from .loops import ControllerParams, ControllerState, Readout, initial_state, step


@dataclass
class ControllerFrameCounts:
    """What the controller counts of the electronics' frames: its judgement of them (module doc)."""

    resent: int = 0         # pickoff frames answered again from the cache (the emulator re-sent them)
    missing: int = 0        # pickoff counters skipped (real-time frame loss)
    replayed: int = 0       # E2E-valid pickoff frames behind the last one taken, status frames behind it
    out_of_window: int = 0  # E2E-valid pickoff frames further ahead than any silence survived
    foreign_run: int = 0    # CRC-valid status frames of another run (another RunNonce)
    no_nonce: int = 0       # pickoff frames before any status frame gave the run nonce
    status: int = 0         # E2E-valid status frames taken
    superseded: int = 0     # real time: pickoffs not answered, a newer one was waiting (in missing too)


NEWEST_OF = 64  # real time: pickoff frames read at most at once to answer the newest (localbus queues ~11)

TRACE_NAMES = ("t", "E", "Q", "Li", "theta", "dphi", "angle", "omega_c", "omega_s", "tau_c", "tau_s", "inv_tau",
               "nco_offset_hz", "f_qs_fl",
               "Fxc", "Fxs", "Fyc", "Fys", "nco_hz")


def stderr_line(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


class ControllerNode:
    """The controller node on ``bus``; its control cycle compiled where ``run.compiled`` asks for it
    (:mod:`.compiled`; ``progress`` hears that it compiles, or that numba is missing: None, nobody)."""

    def __init__(self, bus: can.BusABC, contract: Contract, params: ControllerParams, cfg: dict[str, Any],
                 logger: can.Listener | None = None, progress: Callable[[str], None] | None = None):
        self.contract = contract
        self.params = params
        self._state = initial_state(params)
        self.stepper = None  # the compiled step (hrg_controller.compiled.Stepper), holding the state; None: Python
        if wire_compiled.wanted(cfg["run.compiled"]):
            from . import compiled
            compiled.warm(progress)
            self.stepper = compiled.Stepper(params, self._state, contract.forcer)
        elif cfg["run.compiled"] == "auto" and progress is not None:
            progress(f"controller: {wire_compiled.NOT_AVAILABLE}")
        self.silence_timeout = cfg["run.silence_timeout_s"]
        self.startup_timeout = cfg["run.startup_timeout_s"]
        self.realtime = cfg["run.mode"] == "realtime"
        self.counts = ControllerFrameCounts()
        self.trace = Trace(TRACE_NAMES, cfg["run.cycle_hz"], cfg["run.trace_hz"])
        tele_us = contract.telemetry.cycle_us
        self.telemetry_every = max(1, int(round(tele_us * 1e-6 / params.dt))) if tele_us else 0
        self.counter_mod = contract.pickoff.modulo("Counter")
        # the largest Counter step a genuine pickoff makes: the electronics off the bus (or frames lost) for
        # longer than our own silence timeout would have ended the run
        self.window = max(1, math.ceil(self.silence_timeout * cfg["run.cycle_hz"]))
        self.echo_mod = contract.forcer.modulo("CounterEcho")
        self.tele_mod = contract.telemetry.modulo("Counter")
        self.port = Port(bus, contract, (contract.forcer, contract.telemetry), (contract.pickoff, contract.status),
                         logger)
        if self.stepper is not None:  # the pickoff's E2E check and decoding compiled too
            compile_accept(self.port, (contract.pickoff,))
        if logger is not None:
            flush_before_stop(logger, self.port)
        self.last_counter: int | None = None
        self.cached: can.Message | None = None  # the answer to the pickoff last taken
        self.readout: Readout | None = None
        self.applied: ForcerCommand | None = None
        self.electronics_status: dict[str, float] = {}
        self.error: str | None = None
        self.wall_s = 0.0
        # real time, per pickoff answered [ns] (hrg_node.cycletimes): the frame's age when read (from its bus
        # time stamp) and the node's own work on it (read to answer sent and booked)
        cycles = int(round(cfg["run.duration_s"] * cfg["run.cycle_hz"])) + 1
        self.wake_late = CycleTimes(cycles) if self.realtime else None
        self.compute = CycleTimes(cycles) if self.realtime else None
        self.poll = self.realtime
        self._pushed: tuple | None = None  # a frame read while looking for a newer pickoff, handled next

    @property
    def state(self) -> ControllerState:
        """The controller's state (after the last pickoff taken)."""
        return self._state if self.stepper is None else self.stepper.state

    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        self.poll = self.realtime and may_poll()   # not under SCHED_FIFO (run.rt): every wait sleeps
        try:
            with cycle_loop():
                self._serve()
        finally:
            self.wall_s = time.perf_counter() - t0
        return self.results()

    def _serve(self) -> None:
        """Answer pickoff frames until HRG_STATUS ends the run or the emulator falls silent; in real time
        it polls once the emulator has sent its first pickoff (:class:`hrg_wire.port.Port`; not under
        SCHED_FIFO, :func:`hrg_node.runtime.may_poll`) and answers the newest pickoff waiting
        (:meth:`_newest_pickoff`)."""
        limit = self.startup_timeout
        heard = time.monotonic()
        pickoff, now_ns = self.contract.pickoff, time.perf_counter_ns
        # under SCHED_FIFO (no polling between frames): sleep to a window around the next pickoff's due time
        # (a cycle after the last one was read), poll through it (_recv_around)
        window = poll_window_s(self.params.dt) if self.realtime and not self.poll else 0.0
        due: float | None = None
        while True:
            got, self._pushed = self._pushed, None
            if got is None:
                left = limit - (time.monotonic() - heard)
                if window and due is not None:
                    got = self._recv_around(left, due, window)
                else:
                    got = self.port.recv(left, self.poll and self.last_counter is not None)
            if got is None:
                self.error = f"electronics silent for {time.monotonic() - heard:.1f} s"
                return
            if self.realtime and got[0] is pickoff:
                t_read = now_ns()
                taken = self._newest_pickoff(got[1])
                if taken == "pickoff":
                    due = t_read * 1e-9 + self.params.dt
                    self.compute.add(now_ns() - t_read)
                    self.wake_late.add(int((time.time() - got[1].timestamp) * 1e9))
            else:
                taken = self.handle(*got)
            if taken == "pickoff":
                heard, limit = time.monotonic(), self.silence_timeout
            elif taken == "status":
                heard = time.monotonic()
            elif taken == "end":
                return

    def _recv_around(self, timeout: float, due: float, window: float) -> tuple | None:
        """Real time under SCHED_FIFO: the next frame within ``timeout`` [s], sleeping until ``window`` [s]
        before ``due`` (the next pickoff's expected time, ``time.perf_counter`` [s]) and polling from there
        to ``window`` after it (a bounded poll), then sleeping again (:func:`hrg_node.runtime.poll_window_s`)."""
        now = time.perf_counter()
        end = now + max(timeout, 0.0)
        if now < due - window:
            got = self.port.recv(min(due - window, end) - now)
            if got is not None:
                return got
        stop = min(due + window, end)
        while time.perf_counter() < stop:
            got = self.port.recv(0.0)
            if got is not None:
                return got
        left = end - time.perf_counter()
        return self.port.recv(left) if left > 0.0 else None

    def _newest_pickoff(self, msg: can.Message) -> str | None:
        """Real time: the pickoff ``msg`` and those waiting behind it, read now (at most :data:`NEWEST_OF`
        frames, none waited for): each goes through the E2E check in turn, and of those new and ahead of the
        last one taken only the newest is answered, the others counted ``superseded`` (their Counters are
        skipped: ``missing`` too; docs/firmware.md, section 4).  Any other pickoff is judged as ever; the
        first frame that is no pickoff is handled next.  What :meth:`handle` returns, for the answer."""
        codec = self.contract.pickoff
        best: tuple[can.Message, dict[str, float]] | None = None
        for n in range(NEWEST_OF):
            if n:
                got = self.port.recv(0.0)
                if got is None:
                    break
                if got[0] is not codec:
                    self._pushed = got
                    break
                msg = got[1]
            if self.contract.run_nonce is None:
                self.counts.no_nonce += 1
                continue
            v = accept(self.port, codec, msg)[1]
            if v is None:
                continue
            if self._ahead(int(v["Counter"])):
                if best is not None:
                    self.counts.superseded += 1
                best = (msg, v)
            else:
                self._on_pickoff(msg, v)   # a re-send (answered from the cache), a replay, out of window
        if best is None:
            return None
        return "pickoff" if self._on_pickoff(*best) else None

    def _ahead(self, counter: int) -> bool:
        """Whether a pickoff's ``Counter`` is a new cycle: the first, or 1..W ahead of the last taken."""
        if self.last_counter is None:
            return True
        return 0 < (counter - self.last_counter) % self.counter_mod <= self.window

    def handle(self, codec, msg: can.Message) -> str | None:
        """One frame the port returned (a contract frame of the right format): what it was to the run --
        ``"pickoff"`` (answered), ``"status"`` (taken), ``"end"`` (a status that ends the run) or None (not used:
        no run nonce yet, another run's, E2E not new or undecodable (:func:`hrg_wire.accept.accept`), or judged
        by its counters, module doc)."""
        if codec is self.contract.status:
            if not self._of_this_run(msg):
                return None
        elif self.contract.run_nonce is None:
            self.counts.no_nonce += 1
            return None
        v = accept(self.port, codec, msg)[1]
        if v is None:
            return None
        if codec is self.contract.pickoff:
            return "pickoff" if self._on_pickoff(msg, v) else None
        return "end" if self._on_status(msg, v) else "status"

    def _of_this_run(self, msg: can.Message) -> bool:
        """Whether a status frame may go on to the E2E check: the run nonce of one whose CRC is right (E2E-new
        or not) is followed until the first pickoff is taken, and fixed from then on; a frame of another run
        is counted (``foreign_run``) and touches nothing, not even the E2E check's counter (docs/firmware.md,
        section 2)."""
        status = self.contract.status
        if not status.crc_ok(msg.data):
            return True   # the E2E check counts it (ERROR)
        try:
            v = status.decode(msg)
        except FrameError:
            return True
        nonce = int(v["RunNonce"])
        if nonce == self.contract.run_nonce or int(v["ContractVersion"]) != CONTRACT_VERSION:
            return True
        if self.last_counter is None:
            self.contract.bind_run(nonce)
            return True
        self.counts.foreign_run += 1
        return False

    def _on_status(self, msg: can.Message, v: dict[str, float]) -> bool:
        """An E2E-valid status frame ``msg`` of values ``v``; True when the run is over."""
        if int(v["ContractVersion"]) != CONTRACT_VERSION:
            self.error = (f"the electronics speak contract version {int(v['ContractVersion'])}, this controller "
                          f"{CONTRACT_VERSION} (docs/firmware.md)")
            return True
        if self.last_counter is not None and int(v["Cycle"]) < self.last_counter:
            self.counts.replayed += 1   # an old status frame of this run
            return False
        self.contract.status.receiver.take(msg.data)
        self.counts.status += 1
        self.electronics_status = v
        if v["Mode"] == MODE_SAFE:
            self.error = "electronics entered the safe state"
            return True
        return v["Mode"] == MODE_DONE

    def _on_pickoff(self, msg: can.Message, v: dict[str, float]) -> bool:
        """An E2E-fresh pickoff frame ``msg`` of values ``v``, judged by its Counter (module doc): step, encode,
        send; only then what the reply does not need (the command as the wire carries it, for the next step;
        trace; telemetry), while the emulator steps the plant.  A re-send is answered from the cache.  False if
        the frame was not used."""
        codec = self.contract.pickoff
        counter = int(v["Counter"])
        gap = 0
        if self.last_counter is not None:
            ahead = (counter - self.last_counter) % self.counter_mod
            if ahead == 0:
                # the electronics re-sent the pickoff answered (lock-step, a lost or late answer)
                codec.receiver.take(msg.data)
                self.counts.resent += 1
                self.port.send(self.contract.forcer.renew(self.cached))
                return True
            if ahead >= self.counter_mod // 2:
                self.counts.replayed += 1   # behind the last sample: an old frame replayed
                return False
            if ahead > self.window:
                self.counts.out_of_window += 1
                return False
            gap = ahead - 1
            self.counts.missing += gap
        codec.receiver.take(msg.data)
        self.last_counter = counter
        if self.stepper is None:
            self._state, out, readout = step(self.params, self._state, v["Cx"], v["Sx"], v["Cy"], v["Sy"],
                                             self.applied, gap)
            n = self._state.cycles - 1  # this sample's cycle; a multiple of a period in [n - gap, n] is due now
            answer = None
        else:  # the answer packed and protected by the same compiled call, where the DBC's layout allows
            out, readout, answer, carried = self.stepper.answer(v["Cx"], v["Sx"], v["Cy"], v["Sy"], self.applied,
                                                                gap, counter % self.echo_mod)
            n = self.stepper.cycles - 1
        self.readout = readout
        self.cached = answer or self.contract.forcer.encode({
            "CounterEcho": counter % self.echo_mod, "Fxc": out.fxc, "Fxs": out.fxs, "Fyc": out.fyc,
            "Fys": out.fys, "NcoFreqOffset": out.nco_hz})
        self.port.send(self.cached)
        # the command as the electronics will apply it: what the wire carries, not our float
        if answer is None:
            f = self.contract.forcer.decode(self.cached)
            carried = ForcerCommand(f["Fxc"], f["Fxs"], f["Fyc"], f["Fys"], f["NcoFreqOffset"])
        self.applied = carried
        if n // self.trace.every != (n - gap - 1) // self.trace.every:
            self.trace.record(n * self.params.dt, *readout, *out)
        if self.telemetry_every and n // self.telemetry_every != (n - gap - 1) // self.telemetry_every:
            self.port.send(self._telemetry(counter, readout))
        return True

    def _telemetry(self, counter: int, r: Readout) -> can.Message:
        return self.contract.telemetry.encode({
            "Counter": counter % self.tele_mod, "E": r.E, "Q": r.Q, "Theta": wrapped(r.theta, 2.0 * math.pi),
            "DeltaPhi": r.dphi, "OmegaCHat": r.omega_c, "OmegaSHat": r.omega_s, "TauCHat": r.tau_c,
            "TauSHat": r.tau_s, "AngleReadout": wrapped(math.degrees(r.angle), 360.0)})

    def traces(self) -> dict[str, np.ndarray]:
        return self.trace.arrays()

    def results(self) -> dict[str, Any]:
        r, state = self.readout, self.state
        return {
            "node": "controller",
            "run_nonce": self.contract.run_nonce,
            "cycles": state.cycles,
            "sim_s": state.cycles * self.params.dt,
            "compiled": self.stepper is not None,
            "wall_s": self.wall_s,
            "frames": {**self.port.counts(), **vars(self.counts),
                       "e2e": {c.name: dict(c.receiver.counts) for c in (self.contract.pickoff,
                                                                           self.contract.status)}},
            "rx_samples": self.port.rx_samples,
            "codec_clamps": self.contract.total_saturated(),
            "final": None if r is None else {"E": r.E, "Q": r.Q, "Li": r.Li, "theta_deg": math.degrees(r.theta),
                                             "dphi_deg": math.degrees(r.dphi)},
            "estimates": None if r is None else {
                "omega_c": r.omega_c, "omega_s": r.omega_s, "tau_c": r.tau_c, "tau_s": r.tau_s,
                "damping_offset_per_s": r.inv_tau - self.params.model.inv_tau, "inv_tau": r.inv_tau,
                "nco_offset_hz": r.nco_offset_hz},
            **({"timing": {"wake_late": self.wake_late.summary(), "compute": self.compute.summary()}}
               if self.realtime else {}),
            "compensation_withheld_cycles": state.fl_withheld,
            "electronics_status": self.electronics_status,
            "error": self.error,
        }
