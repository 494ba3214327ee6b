"""The firmware's answer latency as the electronics see it: per control cycle k, the time from the send of
pickoff frame k (its first transmission) to the arrival of the first valid forcer frame echoing k.

Clock: where the bus stamps received frames in the kernel (SocketCAN and udp_multicast: ``SO_TIMESTAMPNS``,
on CLOCK_REALTIME, in ``msg.timestamp``), the arrival is that stamp and the send is ``time.time()`` taken by
:meth:`hrg_wire.port.Port.send` just before the frame is handed to the bus: one clock, and the time the
electronics' process takes to wake up for the answer is not in the figure.  On any other bus both ends are
``time.perf_counter()`` (CLOCK_MONOTONIC) in the emulator's process, the arrival taken when the node reads
the frame.  :func:`receive_clock` names which.

Real time: the answer to pickoff k must arrive before tick k + 1 (its deadline), a cycle after the send;
lock-step has no deadline, the figure is the round trip through the firmware.
"""

from __future__ import annotations

import math
import time
from array import array
from typing import Any

import can
import numpy as np

KERNEL = "kernel"
MONOTONIC = "monotonic"
PERCENTILES = (50.0, 90.0, 99.0, 99.9)


def receive_clock(bus: can.BusABC) -> str:
    """:data:`KERNEL` where ``bus`` stamps received frames in the kernel, else :data:`MONOTONIC`."""
    from can.interfaces.udp_multicast import UdpMulticastBus
    if isinstance(bus, UdpMulticastBus):
        return KERNEL if getattr(getattr(bus, "_multicast", None), "timestamp_nanosecond", False) else MONOTONIC
    try:
        from can.interfaces.socketcan import SocketcanBus
    except ImportError:  # not on Linux
        return MONOTONIC
    return KERNEL if isinstance(bus, SocketcanBus) else MONOTONIC


CLOCK_TEXT = {KERNEL: "kernel receive time stamp of the forcer frame (SO_TIMESTAMPNS, CLOCK_REALTIME) minus "
                      "time.time() at the pickoff frame's send",
              MONOTONIC: "time.perf_counter() (CLOCK_MONOTONIC) in the emulator's process, at the pickoff "
                         "frame's send and when the forcer frame was read"}


class Stopwatch:
    """Send and answer times of each cycle of a run of ``cycles`` cycles (NaN: not sent / never answered)."""

    def __init__(self, cycles: int, clock: str):
        self.clock = clock
        self.kernel = clock == KERNEL
        self.sent = array("d", [math.nan]) * cycles
        self.answered = array("d", [math.nan]) * cycles

    def before_send(self) -> float:
        """The monotonic send time (taken just before the send; unused with kernel stamps)."""
        return 0.0 if self.kernel else time.perf_counter()

    def on_sent(self, k: int, frame: can.Message, before: float) -> None:
        """Pickoff frame k went out (``frame.timestamp``: Port.send's stamp; 0 if a fault held it back)."""
        if self.kernel:
            self.sent[k] = frame.timestamp or math.nan
        else:
            self.sent[k] = before

    def on_answer(self, k: int, msg_timestamp: float) -> None:
        """A valid forcer frame echoing cycle k arrived (the first one counts)."""
        if 0 <= k < len(self.answered) and self.answered[k] != self.answered[k]:  # NaN: not yet answered
            self.answered[k] = msg_timestamp if self.kernel else time.perf_counter()

    def latency_s(self) -> np.ndarray:
        """Per cycle: answer minus send [s], NaN where either is missing."""
        return np.frombuffer(self.answered, float) - np.frombuffer(self.sent, float)

    def summary(self, cycle_s: float) -> dict[str, Any]:
        lat = self.latency_s()
        ok = lat[np.isfinite(lat)]
        out: dict[str, Any] = {"clock": self.clock, "clock_detail": CLOCK_TEXT[self.clock],
                               "sent": int(np.isfinite(np.frombuffer(self.sent, float)).sum()),
                               "answered": int(ok.size)}
        out.update(distribution_us(ok))
        out["over_one_cycle"] = int((ok > cycle_s).sum())
        return out


def distribution_us(latency_s: np.ndarray) -> dict[str, float | None]:
    """p50, p90, p99, p99.9, max and mean of latencies given in [s], in [us] (None for no samples)."""
    us = np.asarray(latency_s, float) * 1e6
    keys = [f"p{p:g}_us" for p in PERCENTILES] + ["max_us", "mean_us"]
    if not us.size:
        return dict.fromkeys(keys)
    vals = [*np.percentile(us, PERCENTILES), us.max(), us.mean()]
    return {k: float(v) for k, v in zip(keys, vals)}
