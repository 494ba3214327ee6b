"""python-can's log writers (``can.Logger``, format by extension), mended where they lose frames
(python-can 4.6, checked by tests/test_logwriters.py for every format the rig writes):

- ``.trc``: ``TRCWriter`` drops every CAN FD frame ("Logging CAN FD is not implemented"), and every contract
  frame is CAN FD, so a ``--log bus.trc`` came out empty.  :class:`FdTrcWriter` writes them as PEAK's TRC 2.1
  has them: message type ``FB`` (CAN FD with bit-rate switch) or ``FD`` (without), the ``L`` column the DLC
  code (0-15), the data bytes in hex; python-can's ``TRCReader`` reads them back (``is_fd``,
  ``bitrate_switch``, the bytes, the direction).
  Error and remote frames, which python-can's writer drops with a warning, are refused (counted by
  :class:`GuardedWriter`).
- ``.db``: ``SqliteWriter`` stops its writer thread after the batch under way once ``stop()`` is called, so
  frames handed over just before (a node hands over its last ``LOG_HORIZON_S`` at the end) were lost: about
  half of a 1 s run.  :class:`DrainingSqliteWriter` lets the thread empty its queue first.  (Its format
  stores neither the direction nor the CAN FD flag.)
"""

from __future__ import annotations

import copy
import re
import time

import can
from can.util import channel2int, len2dlc

DRAIN_POLL_S = 0.01


class FdTrcWriter(can.TRCWriter):
    """python-can's ``TRCWriter`` that writes CAN FD frames, as PEAK's TRC 2.1 has them (the module's doc).

    :param file: as ``can.TRCWriter``'s
    """

    def on_message_received(self, msg: can.Message) -> None:
        """Write one frame: a CAN FD frame as type ``FB`` or ``FD``, a classic one as python-can does.

        :param msg: the frame
        :raises ValueError: for an error or a remote frame (python-can's writer drops them with a warning)
        """
        if msg.is_error_frame or msg.is_remote_frame:  # python-can's writer drops them with a warning
            raise ValueError("the TRC writer writes no error or remote frames")
        if not msg.is_fd:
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
    """python-can's ``SqliteWriter`` that writes every frame handed over before :meth:`stop` (the module's doc).

    :param file: as ``can.SqliteWriter``'s
    """

    def stop(self) -> None:
        """Let the writer thread empty its queue, then stop as python-can's writer does."""
        while not self.buffer.empty() and self._writer_thread.is_alive():
            time.sleep(DRAIN_POLL_S)
        super().stop()


def raw_writer(path: str) -> can.Listener:
    """python-can's log writer of a file, with the writers above for ``.trc`` and ``.db``.

    :param path: the log; its extension chooses the format, as ``can.Logger`` does
    :returns: the writer
    :raises ValueError: for an unknown extension (and what ``can.Logger`` raises: a missing extra, an I/O error)
    """
    suffix = path.lower().rsplit(".", 1)[-1]
    mended = {"trc": FdTrcWriter, "db": DrainingSqliteWriter}.get(suffix)
    return mended(path) if mended else can.Logger(path)


class GuardedWriter(can.Listener):
    """A log writer that no frame can break.

    The frame that goes to the writer is the bus's frame with

    - its channel, where the frame has none (the node's own frames: python-can's writers put their default
      there, ``vcan0`` in a ``.log``) or one no log format can name (not a number >= 0 nor a word of
      letters, digits and ``-_.:``: an empty name or one with a blank made a ``.log`` python-can cannot read
      back), the bus's (``channel``, as the node opened it);

    and a frame the writer still cannot write (python-can's writers raise ``struct.error``, ``ValueError`` or
    ``OverflowError`` on what their format cannot hold: a channel number above 65535 in a ``.blf``, an id
    beyond 32 bits...) is left out of the log and counted (:attr:`unwritable`, the first reason in
    :attr:`first_error`) instead of ending the run.  Time stamps are the port's to mend
    (:func:`hrg_wire.port.loggable`: a non-finite one would break the log's order before it reaches here).

    :param writer: the log writer (:func:`raw_writer`)
    :param channel: the bus's channel, as the node opened it
    """

    def __init__(self, writer: can.Listener, channel: object = None):
        self.writer = writer
        self.channel = channel
        self.unwritable = 0
        self.first_error: str | None = None

    def on_message_received(self, msg: can.Message) -> None:
        """Write one frame, its channel mended; a frame the format cannot hold is counted, not written.

        :param msg: the frame
        :raises OSError: the disk's failure, not the frame's (the node stops its run)
        """
        if not _plain_channel(msg.channel) and self.channel is not None:
            msg = copy.copy(msg)
            msg.channel = self.channel
        try:
            self.writer.on_message_received(msg)
        except OSError:
            raise   # the disk, not the frame: the node stops its run (hrg_node.cli, a full disk)
        except Exception as exc:  # noqa: BLE001 -- whatever a format cannot hold; the log goes on
            self.unwritable += 1
            if self.first_error is None:
                self.first_error = f"{type(exc).__name__}: {exc}"

    def stop(self) -> None:
        """Stop the writer (python-can's writers flush and close their file)."""
        self.writer.stop()


_CHANNEL_WORD = re.compile(r"[A-Za-z0-9_.:-]+")


def _plain_channel(channel: object) -> bool:
    """Whether every log format can name ``channel`` as it is."""
    if isinstance(channel, int) and not isinstance(channel, bool):
        return channel >= 0
    return isinstance(channel, str) and _CHANNEL_WORD.fullmatch(channel) is not None


def open_writer(path: str, channel: object = None) -> GuardedWriter:
    """The guarded log writer of a file, for a bus on a channel.

    :param path: the log; its extension chooses the format
    :param channel: the bus's channel, as the node opened it
    :returns: :func:`raw_writer`'s writer in a :class:`GuardedWriter`
    """
    return GuardedWriter(raw_writer(path), channel)
