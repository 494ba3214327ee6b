"""What a node process runs under, apart from the wire: its cycle loop's interpreter and timer settings, and
its bus log flushed before the log is closed.

Both nodes use it (:mod:`hrg_emulator.node`, :mod:`hrg_controller.node`), in both schedules.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import sys
from typing import Iterator

import can

from hrg_wire.port import Port

# Timer slack (Linux prctl): how late the kernel may end a timed wait to batch wake-ups; 50 us by default.
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30
CYCLE_TIMER_SLACK_NS = 1000


def flush_before_stop(logger: can.Listener, port: Port) -> None:
    """Make ``logger.stop()`` log the frames ``port`` still holds first (whoever stops the logger).

    :param logger: the listener ``port`` logs to
    :param port: the node's port (:meth:`hrg_wire.port.Port.flush_log`)
    """
    stop = logger.stop

    def stop_after_flush() -> None:
        port.flush_log()
        stop()

    logger.stop = stop_after_flush  # type: ignore[method-assign]


@contextlib.contextmanager
def cycle_loop() -> Iterator[None]:
    """What a node's cycle loop runs under (both nodes, both schedules), undone on exit:

    - the cyclic garbage collector paused: in a node its collections took 0.3-1.2 ms each (several per
      20 s run), more than a 4 kHz cycle; the nodes make no reference cycles per cycle (checked: the
      unreachable objects found after a run do not grow with its length), so memory does not grow;
    - on Linux a timer slack of 1 us for this thread instead of 50 us: a timed wait (the real-time tick)
      then ends ~30 us after its deadline instead of ~90 us (measured on the 2-core reference VM).
    """
    gc_was_enabled = gc.isenabled()
    gc.disable()
    slack = _timer_slack(CYCLE_TIMER_SLACK_NS)
    try:
        yield
    finally:
        if slack is not None:
            _timer_slack(slack)
        if gc_was_enabled:
            gc.enable()


def _timer_slack(ns: int) -> int | None:
    """Set this thread's timer slack.

    :param ns: the slack [ns]
    :returns: the previous slack, or None where it cannot be set
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
        old = prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
        if old < 0 or prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
            return None
        return old
    except (OSError, AttributeError):
        return None
