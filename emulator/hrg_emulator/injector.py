"""The fault injector between the electronics and the bus: applies a :class:`.faults.FaultPlan` to the
frames the emulator node sends and takes, as a bus-level injector (a VH6501) sits between an ECU and its
bus.  The node talks to the bus only through it; without faults it is the bare :class:`hrg_wire.port.Port`.

State it keeps for the faults: frames delayed to a later cycle or wall time, forcer frames to take again
(duplicate), and the commands of the last cycles (forcer delay).
"""

from __future__ import annotations

import time
from collections import deque

import can

from hrg_wire.contract import Codec
from hrg_wire.conventions import ForcerCommand
from hrg_wire.port import Port

from .faults import MAX_DELAY_CYCLES, FaultPlan


class Injector:
    def __init__(self, port: Port, plan: FaultPlan, forcer: Codec):
        self.port = port
        self.plan = plan
        self.forcer = forcer
        self._pending: list[can.Message] = []    # forcer frames a fault makes the node take again
        self._later: list[tuple[int, float | None, can.Message]] = []  # delayed: (cycle, wall time, frame)
        self._history: deque[ForcerCommand] = deque(maxlen=MAX_DELAY_CYCLES + 1)  # commands by cycle

    def send(self, k: int, name: str, frame: can.Message) -> None:
        """Send ``frame`` (message ``name``) of cycle k, as the faults of cycle k make of it."""
        if not self.plan:
            self.port.send(frame)
            return
        now, later = self.plan.outgoing(k, name, frame)
        for m in now:
            self.port.send(m)
        for due, delay_s, m in later:
            self._later.append((due, time.monotonic() + delay_s if delay_s else None, m))

    def send_extra(self, k: int) -> None:
        """After the cycle's own frame: the babbled frames of cycle k and the delayed frames now due."""
        if self.plan:
            for m in self.plan.babble(k):
                self.port.send(m)
        if self._later:
            self.send_due(k)

    def send_due(self, k: int) -> float | None:
        """Send the delayed frames due by cycle k and now; the monotonic time the next one is due, if any
        (a wait for frames must end by then)."""
        if not self._later:
            return None
        now, keep, next_at = time.monotonic(), [], None
        for due, at, m in self._later:
            if due <= k and (at is None or at <= now):
                self.port.send(m)
            else:
                keep.append((due, at, m))
                if due <= k and at is not None:
                    next_at = at if next_at is None else min(next_at, at)
        self._later = keep
        return next_at

    def wait_limit(self, k: int, timeout: float) -> float:
        """``timeout``, shortened to the next delayed frame's wall time (sending those now due)."""
        if self._later:
            due = self.send_due(k)
            if due is not None:
                return min(timeout, due - time.monotonic())
        return timeout

    def recv(self, k: int, timeout: float, poll: bool) -> tuple[Codec, can.Message] | None:
        """The next usable frame (:meth:`hrg_wire.port.Port.recv`), forcer frames as the faults of cycle k
        make of them (dropped: the node hears nothing of it, and waits on)."""
        if self._pending:
            return self.forcer, self._pending.pop(0)
        while True:
            got = self.port.recv(timeout, poll)
            if got is None or got[0] is not self.forcer or not self.plan:
                return got
            taken = self.plan.incoming(k, got[1])
            if taken:
                self._pending = taken[1:]
                return self.forcer, taken[0]
            timeout = 0.0  # dropped: return what else is there, or nothing

    def applied(self, k: int, cmd: ForcerCommand) -> ForcerCommand:
        """The command applied over cycle k: ``cmd``, or under a forcer delay fault the one of cycle k - N."""
        if not self.plan:
            return cmd
        self._history.append(cmd)
        n = self.plan.command_delay(k)
        return self._history[-1 - min(n, len(self._history) - 1)] if n else cmd
