"""Decimated recording of named per-cycle values, for a node's ``--trace`` file, in bounded memory.

A run may last :data:`hrg_node.scenario.MAX_DURATION_S` at any rate, so nothing a node records grows in
memory with the run: rows go to a :class:`Spool`, a buffer of :data:`SPOOL_BUFFER_VALUES` numbers that is
written to an unnamed temporary file (in ``TMPDIR``, removed when the node exits) each time it fills, and
read back as a memory map at the end (``np.savez_compressed`` writes it out in chunks).  Disk, not memory,
holds the rows: 8 bytes per number (the longest run's emulator trace, 2e7 samples of 11 signals: 1.8 GB of
temporary disk, its compressed ``.npz`` less).
"""

from __future__ import annotations

import tempfile
from array import array
from typing import Iterable

import numpy as np

SPOOL_BUFFER_VALUES = 1 << 16  # numbers held in memory before they are written to the spool file (512 kB)


def trace_every(cycle_hz: float, trace_hz: float) -> int:
    """Cycles between trace samples: ``run.trace_hz`` as a whole number of cycles, one sample per cycle at most.

    :param cycle_hz: the control rate ``run.cycle_hz`` [Hz]
    :param trace_hz: the trace rate ``run.trace_hz`` [Hz] (above ``cycle_hz``: every cycle is recorded)
    :returns: the number of cycles, >= 1
    """
    return max(1, int(round(cycle_hz / trace_hz)))


class Spool:
    """Rows of numbers appended one by one, in bounded memory (see the module's doc).

    :param width: numbers per row
    :param typecode: :mod:`array`'s type code of the numbers: "d" float64, "f" float32
    """

    def __init__(self, width: int, typecode: str = "d"):
        self.width = width
        self.rows = 0
        self._buf = array(typecode)
        self._file = None

    def append(self, values: Iterable[float]) -> None:
        """Append one row.

        :param values: the row's ``width`` numbers
        """
        self._buf.extend(values)
        self.rows += 1
        if len(self._buf) >= SPOOL_BUFFER_VALUES:
            self._spill()

    def _spill(self) -> None:
        if self._file is None:
            self._file = tempfile.TemporaryFile(prefix="hrg-trace-")
        self._buf.tofile(self._file)
        del self._buf[:]

    def array(self) -> np.ndarray:
        """The rows so far.

        :returns: shape (rows, width): a read-only memory map of the spool file (a copy while they still fit in
            the buffer)
        """
        dtype = np.dtype(self._buf.typecode)
        if self._file is None:
            return np.array(self._buf, dtype).reshape(-1, self.width)
        self._spill()
        self._file.flush()
        return np.memmap(self._file, dtype, mode="r", shape=(self.rows, self.width))


class Trace:
    """Rows of named values recorded every :attr:`every` cycles (:func:`trace_every`), in a :class:`Spool`.

    :param names: the values' names, in the order of :meth:`record`'s arguments
    :param cycle_hz: the control rate [Hz]
    :param trace_hz: the trace rate [Hz]
    """

    def __init__(self, names: tuple[str, ...], cycle_hz: float, trace_hz: float):
        self.names = names
        self.every = trace_every(cycle_hz, trace_hz)
        self._rows = Spool(len(names))

    def record(self, *values: float) -> None:
        """Record one row (the caller calls it every :attr:`every` cycles).

        :param values: one number per name
        """
        self._rows.append(values)

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded rows, per name.

        :returns: ``{name: 1-d array}`` (views of the spool)
        """
        data = self._rows.array()
        return {n: data[:, i] for i, n in enumerate(self.names)}
