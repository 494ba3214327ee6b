"""Bus adapter of the emulator: the HRG_ELECTRONICS node.

Each control cycle k it sends HRG_PICKOFF (Counter = k mod 2^16) with the demodulated signals and takes
the HRG_FORCER frame that echoes k.  The two schedules differ only in the clock:

- **lockstep** (simulated time): send pickoff k, wait for forcer k, then step the plant over the cycle with
  that command.  A lost frame either way shows as silence: after ``run.resend_timeout_ms`` pickoff k is
  sent again (the controller answers a repeated counter with its cached command, without stepping), so a
  run is deterministic and survives frame loss.
- **realtime** (wall clock): pickoff k goes out at t0 + k h; the command applied over cycle k is the answer
  to pickoff k-1 that arrived before tick k (one cycle of transport delay, as on real hardware).  Answers
  after their deadline are counted late, cycles without one missing (the previous command is held) --
  from the controller's first answer on; the ticks before it, while the controller process starts, are
  counted apart (``startup_unanswered``), so that missing and late describe the steady state.

Every forcer frame is checked end to end (AUTOSAR E2E profile 5, :mod:`hrg_wire.e2e`) and taken only if
its CRC is right, its E2E counter new and its ``CounterEcho`` the cycle awaited: a command that fails is
never applied (lock-step waits on, re-sending; real time holds the last good command), and is counted by
its E2E status.  Anything else the bus yields is classified and counted by :class:`hrg_wire.port.Port`.
HRG_STATUS says Mode STARTUP until the controller's first valid answer (``run.startup_timeout_s``), RUN
after it.  A controller silent for ``run.silence_timeout_s`` puts the electronics in the safe state
(forcers off, HRG_STATUS Mode SAFE) and ends the run with an error.  Scripted faults (``faults.inject``,
:mod:`.faults`) act on the frames and signals at the points named there.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable

import can
import numpy as np

from hrg_wire import conventions, e2e
from hrg_wire.contract import (FAULT_BAD_FRAME, FAULT_E2E, FAULT_INJECTING, FAULT_LATE, FAULT_PEER_SILENT,
                               FAULT_SATURATED, MODE_DONE, MODE_RUN, MODE_SAFE, MODE_STARTUP, STATUS_COUNTERS,
                               Contract, ContractError, FrameError)
from hrg_wire.port import Port, cycle_loop
from hrg_wire.trace import Trace

from .faults import FaultPlan
from .gyro import SAFE_COMMAND, Command, GyroEmulator, GyroState
from .injector import Injector

DONE_REPEATS = 3  # HRG_STATUS Mode DONE is sent this many times at the end, to survive a lost frame
STATUS_SATURATION = 65535  # HRG_STATUS counters are 16-bit, saturating
_new = tuple.__new__


class PeerSilent(Exception):
    """The controller stopped answering."""


@dataclass
class FrameCounts:
    resent: int = 0              # lock-step: pickoff frames re-sent after silence
    resent_startup: int = 0      # the same for pickoff 0, while the controller starts
    stale: int = 0               # E2E-valid forcer frames for another cycle than the one awaited
    late: int = 0                # realtime: answers after their deadline
    missing: int = 0             # realtime: cycles without a valid answer (after the first one)
    telemetry: int = 0
    startup_unanswered: int = 0  # realtime: ticks before the controller's first answer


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
        self.resend_timeout = cfg["run.resend_timeout_ms"] * 1e-3
        self.silence_timeout = cfg["run.silence_timeout_s"]
        self.startup_timeout = cfg["run.startup_timeout_s"]
        self.faults = FaultPlan(cfg["faults.inject"], gyro.cycle_s,
                                {"pickoff": contract.pickoff, "status": contract.status, "forcer": contract.forcer},
                                cfg["electronics.seed"])
        self.counts = FrameCounts()
        self.trace = Trace(TRACE_NAMES, cfg["run.cycle_hz"], cfg["run.trace_hz"])
        status_us = contract.status.cycle_us or 100_000
        self.status_every = max(1, int(round(status_us * 1e-6 * cfg["run.cycle_hz"])))
        self.counter_mod = contract.pickoff.modulo("Counter")
        self.echo_mod = contract.forcer.modulo("CounterEcho")
        self.port = Port(bus, contract, (contract.pickoff, contract.status), (contract.forcer, contract.telemetry),
                         logger)
        self.link = Injector(self.port, self.faults, contract.forcer)
        self.progress = progress
        self.saturated_cycles = 0
        self.flags = 0             # HRG_STATUS FaultFlags, sticky
        self.error: str | None = None
        self.wall_s = 0.0
        self._realtime = self.mode == "realtime"
        self._k = 0                              # the cycle being run (fault windows of received frames)
        self._started_at = 0.0                   # monotonic start of the run (start-up timeout)
        self._answered_at: float | None = None   # when the controller last answered validly (realtime: poll)
        self._wall_next = 0.0                    # lock-step silence: when the next silent cycle ends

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

    def _receive(self, timeout: float) -> tuple[int, Command, bytes] | None | bool:
        """One frame: (echoed counter, command, payload) for a forcer frame that passes the E2E check and is
        new data, True for any other frame heard, None on timeout.  In real time it polls once the
        controller has answered (:class:`hrg_wire.port.Port`)."""
        forcer = self.contract.forcer
        got = self.link.recv(self._k, timeout, self._realtime and self._answered_at is not None)
        if got is None:
            return None
        codec, msg = got
        status = codec.check(msg)
        if codec is not forcer:
            self.counts.telemetry += 1
            return True
        if not codec.receiver.fresh(msg.data, status):
            if status in (e2e.ERROR, e2e.WRONG_SEQUENCE):
                self.flags |= FAULT_E2E
            return True
        try:
            v = codec.decode(msg)
        except FrameError:
            self.port._reject("undecodable", msg, "forcer payload does not decode")
            return True
        # on the critical path: tuple.__new__ is Command(...) without its Python-level __new__
        return (int(v["CounterEcho"]), _new(Command, (v["Fxc"], v["Fxs"], v["Fyc"], v["Fys"], v["NcoFreqOffset"])),
                msg.data)

    def _answered(self, data: bytes) -> None:
        """A forcer frame was taken: the controller runs."""
        self.contract.forcer.receiver.take(data)
        self._answered_at = time.monotonic()

    # -- schedules ------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        try:
            with cycle_loop():
                self._run_cycles()
            self._send_status(MODE_DONE, DONE_REPEATS)
        except PeerSilent as exc:
            self.error = str(exc)
            self.flags |= FAULT_PEER_SILENT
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
                self.flags |= FAULT_BAD_FRAME
            self.link.send(k, "status", self._status_frame(MODE_RUN if self._answered_at is not None else MODE_STARTUP))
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
        return out

    def _advance(self, cmd: Command) -> None:
        self.state, saturated = self.gyro.advance(self.state, cmd)
        if saturated:
            self.saturated_cycles += 1
            self.flags |= FAULT_SATURATED

    def _run_cycles(self) -> None:
        """Both schedules: cycle k sends pickoff k, does the periodic work of cycle k (trace, HRG_STATUS,
        progress) while the controller computes, steps the plant over the cycle with the command for cycle
        k and senses and encodes pickoff k+1 at once.  They differ only in the clock, i.e. in where the
        command comes from: lockstep waits for the forcer frame echoing k (re-sending pickoff k on
        silence), so only the reply's work (plant step, sense, encode) lies between receiving forcer k and
        sending pickoff k+1; realtime waits for tick k = t0 + k h and applies the answer to pickoff k-1
        that arrived before it (the last command held if none did).  Scripted faults act at the marked
        points (:mod:`.faults`)."""
        realtime = self._realtime
        faults = self.faults
        h = self.gyro.cycle_s
        t_wall0 = time.perf_counter()
        t_start = t_wall0 + 0.05   # realtime: tick 0
        self._started_at = time.monotonic()
        cmd = applied = SAFE_COMMAND   # the command applied over the last cycle / over this one
        frame = self._pickoff_frame(0)
        last = self.cycles - 1
        for k in range(self.cycles):
            self._k = k
            silent = False
            if faults:
                silent = faults.silent(k)
                if faults.active_any(k):
                    self.flags |= FAULT_INJECTING
            if realtime:
                applied = self._command_at_tick(k, t_start + k * h, cmd, silent)
            if not silent:
                self.link.send(k, "pickoff", frame)
                if faults:
                    self.link.send_extra(k)
            else:
                self.contract.pickoff.release(frame)  # never sent: its E2E counter goes to the next frame
            self._periodic(k, cmd, t_wall0, silent)
            if realtime:
                cmd = applied
            elif silent:
                self._silent_cycle(h)
            else:
                cmd = self._exchange(k, frame)
            if faults:
                cmd = self.link.applied(k, cmd)
            self._advance(cmd)
            if faults:
                step = faults.perturbation(k + 1)
                if step is not None:
                    self.state = self.gyro.perturbed(self.state, *step)
            if k < last:
                frame = self._pickoff_frame(k + 1)
        if realtime:  # the run lasts its simulated time: up to tick N, where the last state is
            self._command_at_tick(self.cycles, t_start + self.cycles * h, cmd, False)
        self._record(cmd)

    def _silent_cycle(self, h: float) -> None:
        """Lock-step, electronics off the bus: the cycle takes its real duration (firmware timeouts)."""
        now = time.perf_counter()
        self._wall_next = max(self._wall_next, now) + h
        time.sleep(max(self._wall_next - now, 0.0))
        if self._answered_at is not None:
            self._answered_at = time.monotonic()

    def _exchange(self, k: int, frame: can.Message) -> Command:
        """Lockstep: the forcer command that echoes pickoff k (sent already as ``frame``), re-sending on
        silence (the re-sent frame is the cycle's frame as encoded, without the faults of its first send)."""
        want = k % self.echo_mod
        limit = self.startup_timeout if self._answered_at is None else self.silence_timeout
        waiting_since = time.monotonic()
        next_resend = waiting_since + self.resend_timeout
        while True:
            got = self._receive(self.link.wait_limit(k, next_resend - time.monotonic()))
            if isinstance(got, tuple):
                counter, cmd, data = got
                if counter == want:
                    self._answered(data)
                    return cmd
                self.counts.stale += 1
            now = time.monotonic()
            if now < next_resend:
                continue
            if now - waiting_since > limit:
                raise PeerSilent(f"controller silent for {now - waiting_since:.1f} s at cycle {k} (no valid "
                                 f"forcer frame echoing it)")
            self.port.send(frame)
            if self._answered_at is None:
                self.counts.resent_startup += 1
            else:
                self.counts.resent += 1
            next_resend = now + self.resend_timeout

    def _command_at_tick(self, k: int, tick: float, held: Command, silent: bool) -> Command:
        """Realtime: receive until wall time ``tick`` (tick k); the command for cycle k is the answer to
        pickoff k-1 received by then, else ``held``.

        Any other answer (to an older pickoff, or a repeat) is late.  A tick without an answer is missing
        once the controller has answered at all; before its first answer (its process still starting) it
        is counted apart, as startup_unanswered, so that missing and late measure the steady state.  Ticks
        in a silence fault (the electronics off the bus) are neither."""
        want = (k - 1) % self.echo_mod
        answer = None
        while True:
            remaining = self.link.wait_limit(k, tick - time.perf_counter())
            if remaining <= 0.0:
                if tick - time.perf_counter() <= 0.0:
                    break
                continue
            got = self._receive(remaining)
            if not isinstance(got, tuple):
                continue
            counter, cmd, data = got
            self._answered(data)
            if k > 0 and counter == want and answer is None:
                answer = cmd
            else:
                self.counts.late += 1
                self.flags |= FAULT_LATE
        if k == 0 or k == self.cycles or silent:
            if silent and self._answered_at is not None:
                self._answered_at = time.monotonic()
        elif answer is not None:
            held = answer
        elif self._answered_at is not None:
            self.counts.missing += 1
            self.contract.forcer.receiver.no_new_data()
            self.flags |= FAULT_LATE
        else:
            self.counts.startup_unanswered += 1
        heard, limit = ((self._started_at, self.startup_timeout) if self._answered_at is None else
                        (self._answered_at, self.silence_timeout))
        if time.monotonic() - heard > limit:
            raise PeerSilent(f"controller silent for {time.monotonic() - heard:.1f} s at cycle {k}")
        return held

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
            "saturated_cycles": self.saturated_cycles,
            "codec_clamps": self.contract.total_saturated(),
            "final": {"E": v.E, "Q": v.Q, "Li": v.Li, "theta_deg": math.degrees(theta),
                      "dphi_deg": math.degrees(conventions.phase_error(v))},
            "error": self.error,
        }


def stderr_progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


__all__ = ["EmulatorNode", "PeerSilent", "slow_traces", "ContractError"]
