"""How long a receive polls its socket before it sleeps in the kernel (``LocalBus(poll_us=...)``), and when not.

Why poll: a process that sleeps is woken by the kernel when a frame arrives; on a virtual machine whose
other CPU is idle that wake-up goes through the hypervisor (the idle vCPU has halted) and takes tens of
microseconds.  Measured on the 2-core reference VM, localbus round trip of a 20-byte frame between two
processes: ~90 µs sleeping, ~14 µs polling on a quiet host; under load (the CPUs busy, no halt) ~20 µs
either way.  A peer that answers within a few tens of microseconds (a lock-step controller) is best
polled for.

Why not always: polling takes a CPU from whatever else wants it, the peer included.  So polling is bounded
(``poll_us``), yields the CPU between tries, and pauses while the polling thread waits for a CPU: every
:data:`CHECK_S` it reads how long it was runnable but not running (Linux ``/proc/thread-self/schedstat``,
the run-queue wait); above :data:`HIGH` of the wall time it stops polling, below :data:`LOW` it polls
again.  Where schedstat cannot be read, it polls whenever asked.
"""

from __future__ import annotations

import time

CHECK_S = 0.02             # how often the run-queue wait is read [s]
HIGH, LOW = 0.15, 0.05     # share of wall time spent waiting for a CPU: stop polling above, poll again below
_SCHEDSTAT = ("/proc/thread-self/schedstat", "/proc/self/schedstat")


class Polling:
    """The polling time of one receiving thread now: ``poll_s`` while it has a CPU to itself, else 0."""

    def __init__(self, poll_us: float):
        self.max_s = self.poll_s = poll_us * 1e-6
        self.paused = 0  # checks that paused polling (CPU contention)
        self._stat = None
        self._opened = False
        self._next = 0.0

    def now_s(self) -> float:
        """How long to poll before sleeping, at this moment [s]."""
        if time.perf_counter() >= self._next:
            if not self._opened:
                self._open()  # here: the receiving thread's own schedstat
            elif self._stat is not None:
                self._check()
        return self.poll_s

    def _open(self) -> None:
        self._opened = True
        for path in _SCHEDSTAT:
            try:
                self._stat = open(path, "rb", buffering=0)
                self._last = (time.perf_counter(), self._waited_s())
                break
            except (OSError, ValueError, IndexError):
                self.close()
        self._next = time.perf_counter() + CHECK_S

    def _waited_s(self) -> float:
        """This thread's run-queue wait so far [s] (schedstat's second field, ns)."""
        self._stat.seek(0)
        return int(self._stat.read().split()[1]) * 1e-9

    def _check(self) -> None:
        try:
            now, waited = time.perf_counter(), self._waited_s()
        except (OSError, ValueError, IndexError):
            self.close()
            return
        t0, w0 = self._last
        self._last, self._next = (now, waited), now + CHECK_S
        share = (waited - w0) / (now - t0) if now > t0 else 0.0
        if share > HIGH and self.poll_s:
            self.poll_s = 0.0
            self.paused += 1
        elif share < LOW:
            self.poll_s = self.max_s

    def close(self) -> None:
        if self._stat is not None:
            self._stat.close()
            self._stat = None

