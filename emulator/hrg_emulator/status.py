"""HRG_STATUS of the emulator node: its Mode, sticky FaultFlags and counters (docs/firmware.md, sections 4-6).

Sent before the first pickoff, every ``GenMsgCycleTimeUs`` of HRG_STATUS (100 ms if the DBC has none) while
the run goes on, and before each re-sent pickoff (:meth:`StatusReport.announce`: a firmware that (re)joins
learns the run nonce at once): Mode STARTUP until the controller's first valid answer, RUN after it; at the
end Mode DONE (or SAFE, the controller silent) :data:`DONE_REPEATS` times, each a new frame with the next E2E
counter.  Every status frame carries the run nonce (``RunNonce``) and the contract version.
"""

from __future__ import annotations

from typing import Any

import can

from hrg_wire import e2e
from hrg_wire.contract import CONTRACT_VERSION, FAULT_BAD_FRAME, MODE_RUN, MODE_STARTUP, STATUS_COUNTERS, Contract
from hrg_wire.port import Port

from .injector import Injector
from .schedule import Inbox

DONE_REPEATS = 3  # HRG_STATUS Mode DONE is sent this many times at the end, to survive a lost frame
STATUS_SATURATION = 65535  # HRG_STATUS counters are 16-bit, saturating


class StatusReport:
    """The node's HRG_STATUS: FaultFlags (the node's, raised by :meth:`raise_flag`, and the inbox's), the
    counters of what the node took and rejected, the frame of a cycle and the closing frames."""

    def __init__(self, contract: Contract, port: Port, link: Injector, inbox: Inbox, cfg: dict[str, Any]):
        self.contract = contract
        self.port = port
        self.link = link
        self.inbox = inbox
        status_us = contract.status.cycle_us or 100_000
        self.every = max(1, int(round(status_us * 1e-6 * cfg["run.cycle_hz"])))
        self._flags = 0  # raised by the node, sticky (the inbox raises its own)

    def raise_flag(self, flag: int) -> None:
        self._flags |= flag

    @property
    def flags(self) -> int:
        """HRG_STATUS FaultFlags: sticky, the node's and the inbox's."""
        return self._flags | self.inbox.flags

    def counts(self) -> dict[str, int]:
        """The HRG_STATUS counters (:data:`hrg_wire.contract.STATUS_COUNTERS`), unsaturated."""
        c = self.inbox.counts
        e2e_counts = [self.contract.forcer.receiver.counts, self.contract.telemetry.receiver.counts]
        return {"resent": c.resent + c.resent_startup, "late": c.late, "missing": c.missing, "stale": c.stale,
                "replayed": c.replayed,
                **{f"e2e_{s}": sum(x[s] for x in e2e_counts)
                   for s in (e2e.ERROR, e2e.REPEATED, e2e.WRONG_SEQUENCE, e2e.OK_SOME_LOST)},
                **self.port.rx}

    def frame(self, mode: int, cycle: int) -> can.Message:
        """HRG_STATUS with ``mode`` at plant cycle ``cycle`` (the next E2E counter)."""
        values: dict[str, float] = {"Mode": mode, "FaultFlags": self.flags, "Cycle": cycle,
                                    "RunNonce": self.contract.run_nonce, "ContractVersion": CONTRACT_VERSION}
        totals = self.counts()
        for name, signal in STATUS_COUNTERS:
            values[signal] = min(totals[name], STATUS_SATURATION)
        return self.contract.status.encode(values)

    def on_cycle(self, k: int, cycle: int) -> None:
        """Cycle k's HRG_STATUS, if one is due (through the fault injector): STARTUP or RUN, a rejected
        reception since the start raising FAULT_BAD_FRAME.  Cycle 0's went out before its pickoff
        (:meth:`first`)."""
        if k % self.every == 0 and k:
            self.link.send(k, "status", self._current(cycle))

    def first(self) -> None:
        """The run's first frame, before pickoff 0 (through the fault injector): STARTUP, the run nonce."""
        self.link.send(0, "status", self._current(0))

    def announce(self) -> None:
        """The current status straight to the bus, before a re-sent pickoff."""
        self.port.send(self._current(self.inbox.k))

    def _current(self, cycle: int) -> can.Message:
        if self.port.rejected():
            self._flags |= FAULT_BAD_FRAME
        return self.frame(MODE_RUN if self.inbox.answered_at is not None else MODE_STARTUP, cycle)

    def close(self, mode: int, cycle: int) -> None:
        """The closing frames (DONE or SAFE), :data:`DONE_REPEATS` of them, straight to the bus: one the bus
        refuses is lost, not an error."""
        for _ in range(DONE_REPEATS):
            try:
                self.port.send(self.frame(mode, cycle))
            except can.CanError:
                pass
