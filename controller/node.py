"""Bus adapter of the reference controller: the HRG_CONTROLLER node.

Every HRG_PICKOFF and HRG_STATUS frame is checked end to end (AUTOSAR E2E profile 5, :mod:`hrg_wire.e2e`);
a frame whose CRC fails, or whose E2E counter is not new, is never used as data (counted by its E2E
status).  For each new pickoff sample whose ``Counter`` is ahead of the last one it runs one control cycle
(:func:`.loops.step`) and answers with HRG_FORCER echoing the counter.  The same frame again (same
``Counter``, same E2E counter) is the emulator re-sending after a lost frame: it is answered with the
cached command, without stepping, which keeps lock-step runs deterministic.  A counter jump (real-time
frame loss) is counted as missing cycles; a counter behind the last one (an old or replayed frame) is
stale and ignored.  HRG_CTRL_TELEMETRY goes out at its DBC cycle time.  An E2E-valid HRG_STATUS with Mode
DONE ends the run, Mode SAFE ends it with an error; anything else the bus yields is classified and counted
by :class:`hrg_wire.port.Port`; an emulator silent for ``run.silence_timeout_s`` (``run.startup_timeout_s``
before its first frame) ends the run with an error.

This module reads only the DBC contract (``hrg_wire``); it imports nothing of the emulator.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from hrg_node.trace import Trace
from hrg_wire import e2e
from hrg_wire.conventions import wrapped
from hrg_wire.contract import MODE_DONE, MODE_SAFE, Contract, FrameError
from hrg_wire.port import Port, cycle_loop

from .loops import ControllerParams, Output, Readout, initial_state, step


@dataclass
class FrameCounts:
    resent: int = 0     # pickoff frames answered again from the cache (the emulator re-sent them)
    missing: int = 0    # pickoff counters skipped (real-time frame loss)
    stale: int = 0      # E2E-valid pickoff frames with a counter not ahead of the last one
    status: int = 0     # E2E-valid status frames


TRACE_NAMES = ("t", "E", "Q", "Li", "theta", "dphi", "angle", "omega_c", "omega_s", "tau_c", "tau_s", "inv_tau",
               "nco_offset_hz", "f_qs_fl",
               "Fxc", "Fxs", "Fyc", "Fys", "nco_hz")


class ControllerNode:
    def __init__(self, bus: can.BusABC, contract: Contract, params: ControllerParams, cfg: dict[str, Any],
                 logger: can.Listener | None = None):
        self.contract = contract
        self.params = params
        self.state = initial_state(params)
        self.silence_timeout = cfg["run.silence_timeout_s"]
        self.startup_timeout = cfg["run.startup_timeout_s"]
        self.realtime = cfg["run.mode"] == "realtime"
        self.counts = FrameCounts()
        self.trace = Trace(TRACE_NAMES, cfg["run.cycle_hz"], cfg["run.trace_hz"])
        tele_us = contract.telemetry.cycle_us
        self.telemetry_every = max(1, int(round(tele_us * 1e-6 / params.dt))) if tele_us else 0
        self.counter_mod = contract.pickoff.modulo("Counter")
        self.echo_mod = contract.forcer.modulo("CounterEcho")
        self.tele_mod = contract.telemetry.modulo("Counter")
        self.port = Port(bus, contract, (contract.forcer, contract.telemetry), (contract.pickoff, contract.status),
                         logger)
        self.last_counter: int | None = None
        self.last_pickoff: bytes | None = None  # the pickoff frame last taken, as received
        self.cached: can.Message | None = None
        self.readout: Readout | None = None
        self.applied: Output | None = None
        self.electronics_status: dict[str, float] = {}
        self.error: str | None = None
        self.wall_s = 0.0

    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        try:
            with cycle_loop():
                self._serve()
        finally:
            self.wall_s = time.perf_counter() - t0
        return self.results()

    def _serve(self) -> None:
        """Answer pickoff frames until HRG_STATUS ends the run or the emulator falls silent; in real time
        it polls once the emulator has sent its first pickoff (:class:`hrg_wire.port.Port`)."""
        limit = self.startup_timeout
        heard = time.monotonic()
        while True:
            got = self.port.recv(limit - (time.monotonic() - heard), self.realtime and self.last_counter is not None)
            if got is None:
                self.error = f"electronics silent for {time.monotonic() - heard:.1f} s"
                return
            codec, msg = got
            status = codec.check(msg)
            if not codec.receiver.fresh(msg.data, status):
                if status != e2e.ERROR and codec is self.contract.pickoff and self._on_repeat(msg):
                    heard = time.monotonic()
                continue
            if codec is self.contract.pickoff:
                if self._on_pickoff(msg):
                    heard, limit = time.monotonic(), self.silence_timeout
            else:
                heard = time.monotonic()
                if self._on_status(msg):
                    return

    def _on_status(self, msg: can.Message) -> bool:
        """An E2E-valid status frame; True when the run is over."""
        try:
            v = self.contract.status.decode(msg)
        except FrameError:
            self.port._reject("undecodable", msg, "status payload does not decode")
            return False
        self.contract.status.receiver.take(msg.data)
        self.counts.status += 1
        self.electronics_status = v
        if v["Mode"] == MODE_SAFE:
            self.error = "electronics entered the safe state"
            return True
        return v["Mode"] == MODE_DONE

    def _on_repeat(self, msg: can.Message) -> bool:
        """A pickoff frame (CRC right) not taken as new data: if it is byte for byte the one last taken, the
        electronics re-sent it (lock-step, after a lost or late answer): answered with the cached command,
        without a control step (docs/firmware.md, section 4).  Whether it was."""
        if self.cached is None or bytes(msg.data) != self.last_pickoff:
            return False
        self.counts.resent += 1
        self.port.send(self.cached)
        return True

    def _on_pickoff(self, msg: can.Message) -> bool:
        """An E2E-fresh pickoff frame: decode, step, encode, send; only then what the reply does not need
        (the command as the wire carries it, for the next step; trace; telemetry), while the emulator steps
        the plant.  False if the frame was not used (its counter is not ahead of the last one)."""
        codec = self.contract.pickoff
        try:
            v = codec.decode(msg)
        except FrameError:
            self.port._reject("undecodable", msg, "pickoff payload does not decode")
            return False
        counter = int(v["Counter"])
        gap = 0
        if self.last_counter is not None:
            ahead = (counter - self.last_counter) % self.counter_mod
            if counter == self.last_counter and self.cached is not None:
                # the same cycle in a frame with a new E2E counter: not a re-send of the frame answered
                self.counts.stale += 1
                return False
            if ahead >= self.counter_mod // 2:
                self.counts.stale += 1   # behind the last sample: an old or replayed frame
                return False
            gap = ahead - 1
            self.counts.missing += gap
        codec.receiver.take(msg.data)
        self.last_pickoff = bytes(msg.data)
        self.last_counter = counter
        self.state, out, readout = step(self.params, self.state, v["Cx"], v["Sx"], v["Cy"], v["Sy"], self.applied,
                                        gap)
        self.readout = readout
        self.cached = self.contract.forcer.encode({
            "CounterEcho": counter % self.echo_mod, "Fxc": out.fxc, "Fxs": out.fxs, "Fyc": out.fyc,
            "Fys": out.fys, "NcoFreqOffset": out.nco_hz})
        self.port.send(self.cached)
        # the command as the electronics will apply it: what the wire carries, not our float
        f = self.contract.forcer.decode(self.cached)
        self.applied = Output(f["Fxc"], f["Fxs"], f["Fyc"], f["Fys"], f["NcoFreqOffset"])
        n = self.state.cycles - 1  # this sample's cycle; a multiple of a period in [n - gap, n] is due now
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
        r = self.readout
        return {
            "node": "controller",
            "cycles": self.state.cycles,
            "sim_s": self.state.cycles * self.params.dt,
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
            "compensation_withheld_cycles": self.state.fl_withheld,
            "electronics_status": self.electronics_status,
            "error": self.error,
        }
