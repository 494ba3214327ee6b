"""A node's end of the bus: sends and receives contract frames, drops its own echoes, logs, counts.

python-can's ``udp_multicast`` (opened by :mod:`hrg_wire.bus` with hop_limit=0) delivers every frame to its sender too (IP multicast loop-back is what lets
the other process on this host hear it), so frames with the ids this node sends are dropped here as echoes
rather than counted as unexpected (the bus :mod:`hrg_wire.bus` opens drops them in the kernel already;
other buses may not).  Every frame sent and every frame received from the peer goes to the optional
``can.Listener`` (a ``can.Logger``), stamped with the wall-clock time.

Logging is kept off the lock-step critical path: a received frame is handed to the logger just after this
node's next send (or at its next receive, or when the logger is stopped), so the log has every frame, in the
same order and with the same time stamps, but the node answers first.
"""

from __future__ import annotations

import time

import can

from .contract import Codec, Contract


class Port:
    def __init__(self, bus: can.BusABC, contract: Contract, sends: tuple[Codec, ...],
                 logger: can.Listener | None = None):
        self.bus = bus
        self.contract = contract
        self.own_ids = frozenset(c.frame_id for c in sends)
        self.logger = logger
        self.sent = 0
        self.received = 0
        self.echo = 0
        self._unlogged: list[can.Message] = []  # received, not yet handed to the logger
        if logger is not None:
            _flush_before_stop(logger, self)

    def send(self, msg: can.Message) -> None:
        msg.timestamp = time.time()
        self.bus.send(msg)
        self.sent += 1
        if self.logger is not None:
            if self._unlogged:
                self.flush_log()
            self.logger.on_message_received(msg)

    def recv(self, timeout: float) -> tuple[Codec | None, can.Message] | None:
        """The next frame from the peer within ``timeout`` seconds, with its codec (None: not in the
        contract, or an error/remote frame); None on timeout."""
        if self._unlogged:
            self.flush_log()
        deadline = time.monotonic() + max(timeout, 0.0)
        while True:
            msg = self.bus.recv(timeout=max(deadline - time.monotonic(), 0.0))
            if msg is None:
                return None
            if msg.arbitration_id in self.own_ids and not msg.is_error_frame:
                self.echo += 1
                continue
            self.received += 1
            if self.logger is not None:
                self._unlogged.append(msg)
            codec = None if (msg.is_error_frame or msg.is_remote_frame) else \
                self.contract.codecs.get(msg.arbitration_id)
            return codec, msg

    def flush_log(self) -> None:
        """Hand the received frames not yet logged to the logger."""
        pending, self._unlogged = self._unlogged, []
        for msg in pending:
            self.logger.on_message_received(msg)

    def counts(self) -> dict[str, int]:
        return {"sent": self.sent, "received": self.received, "echo": self.echo}


def _flush_before_stop(logger: can.Listener, port: Port) -> None:
    """Make ``logger.stop()`` log this port's pending frames first (whoever stops the logger)."""
    stop = logger.stop

    def stop_after_flush() -> None:
        if port._unlogged:
            port.flush_log()
        stop()

    logger.stop = stop_after_flush  # type: ignore[method-assign]
