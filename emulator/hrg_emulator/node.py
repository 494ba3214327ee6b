"""Bus adapter of the emulator: the HRG_ELECTRONICS node.

Each control cycle k it sends HRG_PICKOFF (Counter = k) with the demodulated signals and takes
the HRG_FORCER frame that echoes k.  Every frame but HRG_STATUS is bound to the run nonce, drawn at start
(``run.nonce`` fixes it) and announced in HRG_STATUS (docs/firmware.md, section 2).  The two schedules differ only in the clock (:mod:`.schedule`):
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

The node wires its pieces, one job each: :class:`.cycles.CycleLoop` (the cycles under the schedule's
clock), :class:`.status.StatusReport` (HRG_STATUS: Mode, FaultFlags, counters), :class:`.plant_trace.PlantTrace`
(the ``--trace`` of the plant truth) and :class:`.stopwatch.Stopwatch` (answer latency per cycle).
Given ``commands`` (``hrg-emulator``: the scenario's set-points, :func:`hrg_node.setpoints.resolve_setpoints`)
the results carry the run's verdict as ``hrg-run loop``'s ``summary.json`` does
(:func:`.verdict.judge`: ``lock``, ``converged``, ``settled_s``), whoever the firmware was.
"""

from __future__ import annotations

import math
import secrets
import sys
import time
from typing import Any, Callable

import can
import numpy as np

from hrg_node.cycletimes import CycleTimes
from hrg_node.runtime import cycle_loop, flush_before_stop, may_poll
from hrg_node.scenario import ScenarioError
from hrg_wire import compiled as wire_compiled
from hrg_wire import conventions
from hrg_wire.accept import compile_accept
from hrg_wire.contract import FAULT_PEER_SILENT, MODE_DONE, MODE_SAFE, Contract, ContractError
from hrg_wire.port import Port

from .cycles import CycleLoop
from .faults import FaultPlan
from .gyro import GyroEmulator, GyroState
from .injector import Injector
from .plant_trace import PlantTrace
from .schedule import Inbox, PeerSilent
from .status import StatusReport
from .stopwatch import Stopwatch, receive_clock
from .verdict import judge


class EmulatorNode:
    def __init__(self, bus: can.BusABC, contract: Contract, gyro: GyroEmulator, state: GyroState,
                 cfg: dict[str, Any], logger: can.Listener | None = None,
                 progress: Callable[[str], None] | None = None,
                 commands: Callable[[], dict[str, Any]] | None = None):
        self.contract = contract
        self.cfg = cfg
        self.commands = commands  # the controller keys to judge the run by (lock verdict in the results)
        self._verdict: dict[str, Any] | None = None
        self.gyro = gyro
        contract.bind_run(cfg["run.nonce"] or run_nonce())
        cycles = int(round(cfg["run.duration_s"] * cfg["run.cycle_hz"]))
        self.mode = cfg["run.mode"]
        self.faults = FaultPlan(cfg["faults.inject"], gyro.cycle_s,
                                {"pickoff": contract.pickoff, "status": contract.status, "forcer": contract.forcer},
                                cfg["electronics.seed"])
        self.trace = PlantTrace(gyro, cfg)
        self.port = Port(bus, contract, (contract.pickoff, contract.status), (contract.forcer, contract.telemetry),
                         logger)
        if wire_compiled.wanted(cfg["run.compiled"]):  # the forcer's E2E check and decoding compiled
            compile_accept(self.port, (contract.forcer,))
        if logger is not None:
            flush_before_stop(logger, self.port)
        link = Injector(self.port, self.faults, contract.forcer)
        # answer latency per cycle (kept per cycle in real time, for the trace's latency_us)
        self.stopwatch = Stopwatch(cycles, receive_clock(bus), gyro.cycle_s, per_cycle=self.mode == "realtime")
        self.inbox = Inbox(contract, link, self.stopwatch, cfg)
        self.status = StatusReport(contract, self.port, link, self.inbox, cfg)
        self.inbox.announce = self.status.announce
        self.loop = CycleLoop(gyro=gyro, state=state, contract=contract, cycles=cycles,
                              realtime=self.mode == "realtime", faults=self.faults, port=self.port, link=link,
                              inbox=self.inbox, stopwatch=self.stopwatch, status=self.status, trace=self.trace,
                              progress=progress, compiled=cfg["run.compiled"])
        self.error: str | None = None
        self.wall_s = 0.0

    def run(self) -> dict[str, Any]:
        """The run: its cycles, then HRG_STATUS DONE (SAFE if the controller fell silent); :meth:`results`."""
        t0 = time.perf_counter()
        self.inbox.may_poll = may_poll()   # not under SCHED_FIFO (run.rt): every wait sleeps
        try:
            with cycle_loop():
                self.loop.run()
            self.status.close(MODE_DONE, self.loop.state.cycle)
        except PeerSilent as exc:
            self.error = str(exc)
            self.status.raise_flag(FAULT_PEER_SILENT)
            self.status.close(MODE_SAFE, self.loop.state.cycle)
        finally:
            self.wall_s = time.perf_counter() - t0
        return self.results()

    def traces(self) -> dict[str, np.ndarray]:
        """The recorded traces, with the slow variables of the plant truth."""
        out = dict(self.trace.arrays())
        if self.loop.realtime:  # per cycle, not per trace sample: the answer latency [us] (NaN: unanswered)
            out["latency_us"] = self.stopwatch.latency_us()
        return out

    def results(self) -> dict[str, Any]:
        state = self.loop.state
        cx, sx, cy, sy = (float(x) for x in (state.z[0].real, state.z[0].imag, state.z[1].real, state.z[1].imag))
        v = conventions.slow_variables(cx, sx, cy, sy)
        tr = self.traces()
        theta = float(tr["theta"][-1]) if len(tr["theta"]) else conventions.pattern_angle(v)
        out = {
            "node": "emulator",
            "mode": self.mode,
            "run_nonce": self.contract.run_nonce,
            "cycles": state.cycle,
            "compiled": self.loop.advancer is not None,
            "sim_s": self.gyro.time(state),
            "wall_s": self.wall_s,
            "frames": {**self.port.counts(), **vars(self.inbox.counts),
                       "e2e": {c.name: dict(c.receiver.counts) for c in (self.contract.forcer,
                                                                           self.contract.telemetry)}},
            "status_counters": self.status.counts(),
            "fault_flags": self.status.flags,
            "rx_samples": self.port.rx_samples,
            "faults": self.faults.results(),
            "latency": self.stopwatch.summary(),
            "saturated_cycles": self.loop.saturated_cycles,
            "codec_clamps": self.contract.total_saturated(),
            "final": {"E": v.E, "Q": v.Q, "Li": v.Li, "theta_deg": math.degrees(theta),
                      "dphi_deg": math.degrees(conventions.phase_error(v))},
            "error": self.error,
        }
        if self.loop.realtime:
            out["timing"] = self.timing()
        if self.commands is not None:
            out.update(self.verdict(out))
        return out

    def timing(self) -> dict[str, Any]:
        """Real time, per cycle, as distributions (:meth:`hrg_node.cycletimes.CycleTimes.summary`): ``wake_late``,
        when the electronics woke for tick k minus tick k's time; ``compute``, their own work per cycle (plant
        step, sense, encode); ``answer``, the firmware's answer latency (:meth:`.stopwatch.Stopwatch.summary`)."""
        clock = self.loop.clock
        return {"wake_late": clock.wake_late.summary() if clock is not None else CycleTimes(0).summary(),
                "compute": self.loop.compute.summary(), "answer": self.stopwatch.summary()}

    def verdict(self, results: dict[str, Any]) -> dict[str, Any]:
        """The lock verdict of :func:`hrg_emulator.verdict.judge` on this run, against :attr:`commands`
        (computed once, at the first call after the run)."""
        if self._verdict is None:
            try:
                ctl_cfg = self.commands()
            except ScenarioError as exc:
                return {"lock": {"locked": False, "reason": f"no commands to judge by: {exc}"}}
            self._verdict = judge(self.cfg, ctl_cfg, results, self.traces())
        return self._verdict


def run_nonce() -> int:
    """A run nonce drawn at random: 1 .. 2**32 - 1 (0 is ``run.nonce``'s "draw one")."""
    return 1 + secrets.randbelow(2**32 - 1)


def stderr_progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


__all__ = ["EmulatorNode", "PeerSilent", "ContractError"]
