"""A whole benchmark run: the measurements in order (:data:`STEPS`, the names ``--only`` takes), their sizes
(default, ``--long``, ``--smoke``), the machine lines around them, and the markdown written at the end; or the
markdown of an earlier run from its JSON lines (:func:`render`)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from . import cores, inprocess, lockstep, realtime, record, scenarios
from .cycle import bench_cycle
from .latency_rates import bench_latency
from .machine import ROOT, machine
from .wiretime import bench_wiretime
from .markdown import markdown

STEPS = (("codec", cores.bench_codec), ("plant", cores.bench_plant), ("controller", cores.bench_controller),
         ("direct", inprocess.bench_direct), ("nodes", inprocess.bench_nodes),
         ("inprocess", inprocess.bench_inprocess), ("lockstep", lockstep.bench_lockstep), ("cycle", bench_cycle),
         ("parallel", lockstep.bench_parallel), ("default", scenarios.bench_default),
         ("paper", scenarios.bench_paper), ("realtime", realtime.bench_realtime), ("latency", bench_latency),
         ("socketcan", lockstep.bench_socketcan), ("wiretime", bench_wiretime))
NAMES = tuple(name for name, _ in STEPS)
DEFAULT_MARKDOWN = ROOT / "BENCHMARKS.md"
BUSY_LOAD = 0.7  # a 1-minute load average above this at the start is said on stderr


# BENCHMARKS.md from this heading on is scripts/bench_campaign's (its rows pasted with their dates): kept
CAMPAIGN_HEADING = "## Monte Carlo campaigns"


def write_markdown(path: Path, text: str) -> None:
    """Write this run's markdown to ``path``, keeping the campaign section (:data:`CAMPAIGN_HEADING` on) that
    ``path`` has."""
    old = path.read_text() if path.exists() else ""
    at = old.find("\n" + CAMPAIGN_HEADING)
    path.write_text(text.rstrip("\n") + "\n\n" + old[at + 1:] if at >= 0 else text)


class BenchError(Exception):
    """A run that cannot be done or rendered; the message is one line."""


def sizes(a) -> None:
    """Set the repeats, call counts and run lengths of ``a`` from its ``--long`` / ``--smoke``."""
    a.repeat_micro, a.n_codec, a.n_plant, a.n_controller = 7, 20000, 20000, 4000
    a.repeat_loop, a.direct_s, a.inprocess_s, a.rtt_count = 5, 10.0, 5.0, 20000
    a.lockstep_s, a.paper_s, a.realtime_s, a.default_s, a.repeat_default = 20.0, 120.0, 60.0, 120.0, 5
    a.latency_s = 20.0
    if a.long:
        a.repeat_loop, a.lockstep_s = 7, 30.0
    if a.smoke:
        a.repeat_micro, a.n_codec, a.n_plant, a.n_controller = 2, 500, 500, 200
        a.repeat_loop, a.direct_s, a.inprocess_s, a.rtt_count = 1, 0.2, 0.2, 300
        a.lockstep_s, a.paper_s, a.realtime_s, a.default_s, a.repeat_default = 0.5, 0.5, 0.5, 0.5, 1
        a.latency_s = 0.5


def measure(a) -> int:
    """Run the steps of ``a.only`` (all if empty), print their JSON lines, write ``a.markdown`` unless '-'."""
    sizes(a)
    started = time.perf_counter()
    whole_run = record.start()[1]
    m = machine()
    if m["loadavg_start"][0] > BUSY_LOAD:
        record.note(f"load average {m['loadavg_start'][0]:.2f}: other jobs may be running (rows measured while "
                    "they take CPU are flagged)")
    for name, fn in STEPS:
        if a.only and name not in a.only:
            continue
        record.note(f"{name} ...")
        fn(a)
    m["loadavg_end"] = list(os.getloadavg())
    m["foreign_cpu_share"] = whole_run.interval(min_wall=0.0)
    elapsed = time.perf_counter() - started
    record.emit("machine_end", loadavg_end=m["loadavg_end"], elapsed_s=elapsed,
                foreign_cpu_share_whole_run=m["foreign_cpu_share"], argv=a.argv)
    if a.markdown != "-":
        write_markdown(Path(a.markdown), markdown(a, elapsed))
        record.note(f"wrote {a.markdown}")
    return 0


def render(a) -> str:
    """The markdown of a finished run, from its JSON lines (``a.render``)."""
    try:
        lines = [json.loads(line) for line in Path(a.render).read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as exc:
        raise BenchError(f"--render: cannot read JSON lines from {a.render}: {exc}") from None
    record.RESULTS[:] = lines
    machine_rows, end = record.rows("machine"), record.rows("machine_end")
    if not machine_rows or not end:
        raise BenchError(f"--render: {a.render} is not a complete run of scripts/bench (no machine / "
                         "machine_end line)")
    machine_rows[0]["loadavg_end"] = end[0]["loadavg_end"]
    machine_rows[0]["foreign_cpu_share"] = end[0]["foreign_cpu_share_whole_run"]
    a.argv = end[0].get("argv", [])
    return markdown(a, end[0]["elapsed_s"])
