"""Bus adapter of the emulator: the HRG_ELECTRONICS node.

Each control cycle k it sends HRG_PICKOFF (Counter = k mod 2^16) with the demodulated signals and takes
the HRG_FORCER frame that echoes k.  The two schedules differ only in the clock (:mod:`.schedule`):
lockstep (simulated time, re-sending on silence: deterministic, survives frame loss) and realtime (wall
clock, one cycle of transport delay as on real hardware, late and missing answers counted).

Every forcer frame is checked end to end (AUTOSAR E2E profile 5, :mod:`hrg_wire.e2e`) and taken only if
its CRC is right, its E2E counter new and its ``CounterEcho`` the cycle awaited (:class:`.schedule.Inbox`):
a command that fails is never applied (lock-step waits on, re-sending; real time holds the last good
command), and is counted by its E2E status.  Anything else the bus yields is classified and counted by :class:`hrg_wire.port.Port`.
HRG_STATUS says Mode STARTUP until the controller's first valid answer (``run.startup_timeout_s``), RUN
after it.  A controller silent for ``run.silence_timeout_s`` puts the electronics in the safe state
(forcers off, HRG_STATUS Mode SAFE) and ends the run with an error.  Scripted faults (``faults.inject``,
:mod:`.faults`) act on the frames and signals at the points named there.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Callable

import can
import numpy as np

from hrg_node.trace import Trace
from hrg_wire import conventions, e2e
from hrg_wire.contract import (FAULT_BAD_FRAME, FAULT_INJECTING, FAULT_PEER_SILENT, FAULT_SATURATED, MODE_DONE,
                               MODE_RUN, MODE_SAFE, MODE_STARTUP, STATUS_COUNTERS, Contract, ContractError)
from hrg_wire.port import Port, cycle_loop

from .faults import FaultPlan
from .gyro import SAFE_COMMAND, Command, GyroEmulator, GyroState
from .injector import Injector
from .schedule import Inbox, Lockstep, PeerSilent, Realtime
from .stopwatch import Stopwatch, receive_clock

DONE_REPEATS = 3  # HRG_STATUS Mode DONE is sent this many times at the end, to survive a lost frame
STATUS_SATURATION = 65535  # HRG_STATUS counters are 16-bit, saturating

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


class EmulatorNode:
    def __init__(self, bus: can.BusABC, contract: Contract, gyro: GyroEmulator, state: GyroState,
                 cfg: dict[str, Any], logger: can.Listener | None = None,
                 progress: Callable[[str], None] | None = None):
        self.contract = contract
        self.gyro = gyro
        self.state = state
        self.cycles = int(round(cfg["run.duration_s"] * cfg["run.cycle_hz"]))
        self.mode = cfg["run.mode"]
        self.faults = FaultPlan(cfg["faults.inject"], gyro.cycle_s,
                                {"pickoff": contract.pickoff, "status": contract.status, "forcer": contract.forcer},
                                cfg["electronics.seed"])
        self.trace = Trace(TRACE_NAMES, cfg["run.cycle_hz"], cfg["run.trace_hz"])
        status_us = contract.status.cycle_us or 100_000
        self.status_every = max(1, int(round(status_us * 1e-6 * cfg["run.cycle_hz"])))
        self.counter_mod = contract.pickoff.modulo("Counter")
        self.port = Port(bus, contract, (contract.pickoff, contract.status), (contract.forcer, contract.telemetry),
                         logger)
        self.link = Injector(self.port, self.faults, contract.forcer)
        self.progress = progress
        self.stopwatch = Stopwatch(self.cycles, receive_clock(bus))  # answer latency per cycle
        self.inbox = Inbox(contract, self.link, self.stopwatch, cfg)
        self.counts = self.inbox.counts
        self.saturated_cycles = 0
        self._flags = 0            # HRG_STATUS FaultFlags raised by the node, sticky (the inbox raises its own)
        self.error: str | None = None
        self.wall_s = 0.0
        self._realtime = self.mode == "realtime"

    @property
    def flags(self) -> int:
        """HRG_STATUS FaultFlags: sticky, the node's and the inbox's."""
        return self._flags | self.inbox.flags

    # -- frames ---------------------------------------------------------------------------------------
    def _pickoff_frame(self, k: int) -> can.Message:
        cx, sx, cy, sy = self.gyro.sense(self.state)
        if self.faults:
            cx, sx, cy, sy = self.faults.signal(k, (cx, sx, cy, sy))
        return self.contract.pickoff.encode(
            {"Counter": k % self.counter_mod, "Cx": cx, "Sx": sx, "Cy": cy, "Sy": sy})

    def _status_frame(self, mode: int) -> can.Message:
        values: dict[str, float] = {"Mode": mode, "FaultFlags": self.flags, "Cycle": self.state.cycle}
        totals = self.status_counts()
        for name, signal in STATUS_COUNTERS:
            values[signal] = min(totals[name], STATUS_SATURATION)
        return self.contract.status.encode(values)

    def status_counts(self) -> dict[str, int]:
        """The HRG_STATUS counters (:data:`hrg_wire.contract.STATUS_COUNTERS`), unsaturated."""
        c = self.counts
        e2e_counts = [self.contract.forcer.receiver.counts, self.contract.telemetry.receiver.counts]
        out = {"resent": c.resent + c.resent_startup, "late": c.late, "missing": c.missing, "stale": c.stale,
               **{f"e2e_{s}": sum(x[s] for x in e2e_counts)
                  for s in (e2e.ERROR, e2e.REPEATED, e2e.WRONG_SEQUENCE, e2e.OK_SOME_LOST)},
               **self.port.rx}
        return out

    # -- schedules ------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        try:
            with cycle_loop():
                self._run_cycles()
            self._send_status(MODE_DONE, DONE_REPEATS)
        except PeerSilent as exc:
            self.error = str(exc)
            self._flags |= FAULT_PEER_SILENT
            self._send_status(MODE_SAFE, DONE_REPEATS)
        finally:
            self.wall_s = time.perf_counter() - t0
        return self.results()

    def _send_status(self, mode: int, repeats: int = 1) -> None:
        for _ in range(repeats):
            try:
                self.port.send(self._status_frame(mode))
            except can.CanError:
                pass

    def _periodic(self, k: int, cmd: Command, t_wall0: float, silent: bool) -> None:
        if k % self.trace.every == 0:
            self._record(cmd)
        if k % self.status_every == 0 and not silent:
            if self.port.rejected():
                self._flags |= FAULT_BAD_FRAME
            self.link.send(k, "status", self._status_frame(MODE_RUN if self.inbox.answered_at is not None
                                                           else MODE_STARTUP))
        if self.progress is not None and k % 20000 == 0 and k:
            sim = self.gyro.time(self.state)
            wall = time.perf_counter() - t_wall0
            self.progress(f"emulator: {sim:7.1f} / {self.cycles * self.gyro.cycle_s:.1f} s simulated, "
                          f"{sim / wall:5.2f}x real time")

    def _record(self, cmd: Command) -> None:
        z = self.state.z
        self.trace.record(self.gyro.time(self.state), z[0].real, z[0].imag, z[1].real, z[1].imag, *cmd,
                          self.state.angle)

    def traces(self) -> dict[str, np.ndarray]:
        """The recorded traces, with the slow variables of the plant truth."""
        out = self.trace.arrays()
        out.update(slow_traces(out["Cx"], out["Sx"], out["Cy"], out["Sy"]))
        if self._realtime:  # per cycle, not per trace sample: the answer latency [us] (NaN: unanswered)
            out["latency_us"] = (self.stopwatch.latency_s() * 1e6).astype(np.float32)
        return out

    def _advance(self, cmd: Command) -> None:
        self.state, saturated = self.gyro.advance(self.state, cmd)
        if saturated:
            self.saturated_cycles += 1
            self._flags |= FAULT_SATURATED

    def _run_cycles(self) -> None:
        """Both schedules (:mod:`.schedule`): cycle k sends pickoff k, does the periodic work of cycle k
        (trace, HRG_STATUS, progress) while the controller computes, steps the plant over the cycle with the
        command for cycle k and senses and encodes pickoff k+1 at once.  Only the clock says where the
        command comes from: lockstep waits for the forcer frame echoing k after the send (so only the
        reply's work -- plant step, sense, encode -- lies between receiving forcer k and sending pickoff
        k+1); realtime waits for tick k before the send and applies the answer to pickoff k-1 that arrived
        by then (the last command held if none did).  Scripted faults act at the marked points
        (:mod:`.faults`)."""
        faults = self.faults
        stopwatch = self.stopwatch
        h = self.gyro.cycle_s
        t_wall0 = time.perf_counter()
        self.inbox.started_at = time.monotonic()
        clock = (Realtime(self.inbox, self.port, self.cycles, h) if self._realtime
                 else Lockstep(self.inbox, self.port, h))
        cmd = SAFE_COMMAND   # the command applied over the last cycle
        frame = self._pickoff_frame(0)
        last = self.cycles - 1
        for k in range(self.cycles):
            self.inbox.k = k
            silent = False
            if faults:
                silent = faults.silent(k)
                if faults.active_any(k):
                    self._flags |= FAULT_INJECTING
            clock.before_send(k, cmd, silent)
            if not silent:
                before = stopwatch.before_send()
                self.link.send(k, "pickoff", frame)
                stopwatch.on_sent(k, frame, before)
                if faults:
                    self.link.send_extra(k)
            else:
                self.contract.pickoff.release(frame)  # never sent: its E2E counter goes to the next frame
            self._periodic(k, cmd, t_wall0, silent)
            cmd = clock.after_send(k, frame, cmd, silent)
            if faults:
                cmd = self.link.applied(k, cmd)
            self._advance(cmd)
            if faults:
                step = faults.perturbation(k + 1)
                if step is not None:
                    self.state = self.gyro.perturbed(self.state, *step)
            if k < last:
                frame = self._pickoff_frame(k + 1)
        clock.finish(cmd)
        self._record(cmd)

    # -- results --------------------------------------------------------------------------------------
    def results(self) -> dict[str, Any]:
        cx, sx, cy, sy = (float(x) for x in (self.state.z[0].real, self.state.z[0].imag,
                                              self.state.z[1].real, self.state.z[1].imag))
        v = conventions.slow_variables(cx, sx, cy, sy)
        tr = self.traces()
        theta = float(tr["theta"][-1]) if len(tr["theta"]) else conventions.pattern_angle(v)
        return {
            "node": "emulator",
            "mode": self.mode,
            "cycles": self.state.cycle,
            "sim_s": self.gyro.time(self.state),
            "wall_s": self.wall_s,
            "frames": {**self.port.counts(), **vars(self.counts),
                       "e2e": {c.name: dict(c.receiver.counts) for c in (self.contract.forcer,
                                                                           self.contract.telemetry)}},
            "status_counters": self.status_counts(),
            "fault_flags": self.flags,
            "rx_samples": self.port.rx_samples,
            "faults": self.faults.results(),
            "latency": self.stopwatch.summary(self.gyro.cycle_s),
            "saturated_cycles": self.saturated_cycles,
            "codec_clamps": self.contract.total_saturated(),
            "final": {"E": v.E, "Q": v.Q, "Li": v.Li, "theta_deg": math.degrees(theta),
                      "dphi_deg": math.degrees(conventions.phase_error(v))},
            "error": self.error,
        }


def stderr_progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


__all__ = ["EmulatorNode", "PeerSilent", "slow_traces", "ContractError"]
