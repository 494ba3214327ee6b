"""The loop latency of the reference controller as ``hrg-run latency`` reports it (1, 2, 4 kHz in real time on
the default bus, ``a.repeat_loop`` runs per rate, interleaved): per rate the median over the runs of each
percentile, the pooled distribution, the deadline misses and the bare round trip of the same bus, from its
``latency.json``."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from .record import emit, note


def bench_latency(a) -> None:
    out = Path(a.latency_out) if a.latency_out else Path(tempfile.mkdtemp(prefix="hrg-bench-latency-"))
    try:
        p = subprocess.run([sys.executable, "-m", "hrg_rig.harness", "latency", "--out", str(out),
                            "--repeat", str(a.repeat_loop), "--duration-s", f"{a.latency_s:g}",
                            "--rtt-count", str(a.rtt_count // 10)], capture_output=True, text=True, timeout=3600)
        try:
            report = json.loads((out / "latency.json").read_text())
        except (OSError, ValueError):
            note(f"hrg-run latency failed (exit {p.returncode}): {p.stderr.strip().splitlines()[-1:]}")
            emit("latency", status="error", exit=p.returncode)
            return
        for rate in report["rates"].values():
            emit("latency", cycle_hz=rate["cycle_hz"], bus=report["bus"].get("interface"), clock=report["clock"],
                 duration_s=report["duration_s"], repeats=report["repeat"], median_of_runs=rate["median_of_runs"],
                 pooled=rate["latency"], deadline_misses=rate["deadline_misses"],
                 deadline_cycles=rate["deadline_cycles"],
                 rtt={k: (rate["rtt"] or {}).get(k) for k in ("p50_us", "p99_us")},
                 runs_p50_us=[r["latency"].get("p50_us") for r in rate["runs"]],
                 runs_missing=[r["deadline"]["missing"] for r in rate["runs"]], failed=report["failed"],
                 exit=p.returncode, host=report["host"])
    finally:
        if not a.latency_out:
            shutil.rmtree(out, ignore_errors=True)
