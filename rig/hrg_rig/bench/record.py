"""The rows of a benchmark run: each printed as one JSON line on stdout as it is measured, kept for the
markdown, with the host's 1-minute load average and the share of the CPUs other jobs took meanwhile."""

from __future__ import annotations

import json
import os
import resource
import statistics
import sys
import time

RESULTS: list[dict] = []
BUSY_SHARE = 0.10  # rows measured while other jobs used more than this share of the CPUs are flagged


class Foreign:
    """CPU time used by other jobs on the host while a measurement ran: the CPUs' non-idle time (wall time
    minus /proc/stat idle and iowait, which the kernel measures exactly even when tickless -- its user and
    system counts are tick samples and over-count on this VM) minus this process's and its children's CPU
    time, as a share of all CPUs over the wall time (Linux)."""

    def __init__(self):
        self.last = self._sample()
        self.share: float | None = None

    @staticmethod
    def _sample():
        try:
            with open("/proc/stat") as f:
                v = [int(x) for x in f.readline().split()[1:]]
            idle = (v[3] + v[4]) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            return None
        ours = sum(getattr(resource.getrusage(w), k) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
                   for k in ("ru_utime", "ru_stime"))
        now = time.perf_counter()
        return now, (os.cpu_count() or 1) * now - idle, ours  # busy = CPUs x wall - idle (cumulative)

    def interval(self, min_wall: float = 0.5) -> float | None:
        """Foreign CPU share since the last call (the previous value for intervals under ``min_wall``)."""
        now = self._sample()
        if now is None or self.last is None:
            return None
        wall = now[0] - self.last[0]
        if wall >= min_wall and wall > 0:
            ncpu = os.cpu_count() or 1
            self.share = max(0.0, ((now[1] - self.last[1]) - (now[2] - self.last[2])) / (wall * ncpu))
            self.last = now
        return self.share


FOREIGN: Foreign | None = None  # set by a measuring run (steps.measure); None while rendering


def start() -> tuple[Foreign, Foreign]:
    """Begin a measuring run: the per-row and the whole-run foreign CPU meters."""
    global FOREIGN
    RESULTS.clear()
    FOREIGN = Foreign()
    return FOREIGN, Foreign()


def emit(bench: str, **fields) -> dict:
    row = {"bench": bench, **fields}
    if FOREIGN is not None and bench != "machine":
        share = FOREIGN.interval()
        row["foreign_cpu_share"] = None if share is None else round(share, 3)
        row["loadavg_1min"] = round(os.getloadavg()[0], 2)
    RESULTS.append(row)
    print(json.dumps(row), flush=True)
    return row


def note(text: str) -> None:
    print(f"bench: {text}", file=sys.stderr, flush=True)


def med(xs):
    return statistics.median(xs) if xs else None


def rows(bench: str, **match) -> list[dict]:
    """The rows of ``bench`` whose fields equal ``match``."""
    return [r for r in RESULTS if r["bench"] == bench and all(r.get(k) == v for k, v in match.items())]
