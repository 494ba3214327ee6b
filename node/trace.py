"""Decimated recording of named per-cycle values, for a node's ``--trace`` file."""

from __future__ import annotations

import numpy as np


class Trace:
    """Rows of ``names`` recorded every ``every`` cycles (cycle rate / trace rate, at least 1)."""

    def __init__(self, names: tuple[str, ...], cycle_hz: float, trace_hz: float):
        self.names = names
        self.every = max(1, int(round(cycle_hz / trace_hz)))
        self.rows: list[tuple[float, ...]] = []

    def record(self, *values: float) -> None:
        self.rows.append(values)

    def arrays(self) -> dict[str, np.ndarray]:
        data = np.array(self.rows, float).reshape(-1, len(self.names))
        return {n: data[:, i] for i, n in enumerate(self.names)}
