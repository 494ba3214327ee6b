"""python-can's log writers (``can.Logger``, format by extension), mended where they lose frames
(python-can 4.6, checked by tests/test_logs.py for every format the rig writes):

- ``.trc``: ``TRCWriter`` drops every CAN FD frame ("Logging CAN FD is not implemented"), and every contract
  frame is CAN FD, so a ``--log bus.trc`` came out empty.  :class:`FdTrcWriter` writes them as PEAK's TRC 2.1
  has them: message type ``FB`` (CAN FD with bit-rate switch) or ``FD`` (without), the ``L`` column the DLC
  code (0-15), the data bytes in hex; python-can's ``TRCReader`` reads them back (``is_fd``,
  ``bitrate_switch``, the bytes, the direction).
- ``.db``: ``SqliteWriter`` stops its writer thread after the batch under way once ``stop()`` is called, so
  frames handed over just before (a node hands over its last ``LOG_HORIZON_S`` at the end) were lost: about
  half of a 1 s run.  :class:`DrainingSqliteWriter` lets the thread empty its queue first.  (Its format
  stores neither the direction nor the CAN FD flag.)
"""

from __future__ import annotations

import time

import can
from can.util import channel2int, len2dlc

DRAIN_POLL_S = 0.01


class FdTrcWriter(can.TRCWriter):
    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_fd or msg.is_error_frame or msg.is_remote_frame:
            super().on_message_received(msg)
            return
        if self.first_timestamp is None:
            self.first_timestamp = msg.timestamp
        channel = channel2int(msg.channel)
        channel = self.channel if channel is None else channel + 1   # TRC counts buses from 1
        fmt = self.FORMAT_MESSAGE.replace(" DT ", " FB " if msg.bitrate_switch else " FD ")
        line = fmt.format(msgnr=self.msgnr, time=(msg.timestamp - self.first_timestamp) * 1000, channel=channel,
                          id=f"{msg.arbitration_id:07X}" if msg.is_extended_id else f"{msg.arbitration_id:04X}",
                          dir="Rx" if msg.is_rx else "Tx", dlc=len2dlc(len(msg.data)),
                          data=" ".join(f"{b:02X}" for b in msg.data))
        self.msgnr += 1
        self.log_event(line, msg.timestamp)


class DrainingSqliteWriter(can.SqliteWriter):
    def stop(self) -> None:
        while not self.buffer.empty() and self._writer_thread.is_alive():
            time.sleep(DRAIN_POLL_S)
        super().stop()


def open_writer(path: str) -> can.Listener:
    """``can.Logger(path)``, with the writers above for ``.trc`` and ``.db``."""
    suffix = path.lower().rsplit(".", 1)[-1]
    mended = {"trc": FdTrcWriter, "db": DrainingSqliteWriter}.get(suffix)
    return mended(path) if mended else can.Logger(path)
