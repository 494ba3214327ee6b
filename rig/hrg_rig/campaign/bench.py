"""The campaign's benchmark (``scripts/bench_campaign``): one JSON line per figure, the load average with each.

- ``compile``: numba compiling the kernel in a fresh process with an empty cache, then loading it from the
  cache in another (what every pool or Dask worker does), wall seconds;
- ``per_core``: the first ``--gyros`` gyros of the spec run in this process, one core, the kernel already
  compiled: gyro-seconds simulated per wall second (setup, figures and all), and the kernel's own share;
- ``cycle``: the kernel's cost per control cycle for each controller mode on throughout (Table 1, 10 s gyros,
  median of 5 runs): where the per-core figure's microseconds go;
- ``executors``: the same gyros as a campaign (chunks, stored and resumable) on ``--jobs`` local processes
  and on a Dask LocalCluster of ``--jobs`` workers, wall seconds with the pool's or cluster's start-up, and
  their ratio (the issue's goal: Dask within 1.3x of local processes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[3]
DEFAULT_SPEC = ROOT / "scenarios" / "campaign.toml"


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def emit(row: dict[str, Any]) -> dict[str, Any]:
    row["load_average"] = load()
    print(json.dumps(row), flush=True)
    return row


def machine() -> dict[str, Any]:
    import numba
    import numpy
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), platform.processor()) if Path("/proc/cpuinfo").exists() else ""
    return {"what": "machine", "nproc": os.cpu_count(), "affinity": len(os.sched_getaffinity(0)), "cpu": cpu,
            "python": platform.python_version(), "numpy": numpy.__version__, "numba": numba.__version__}


def compile_times() -> dict[str, Any]:
    """The kernel compiled in a fresh process with an empty cache, then loaded from that cache [s]."""
    code = "from hrg_rig import kernel; print(kernel.compile_s())"
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        times = [float(subprocess.run([sys.executable, "-W", "ignore", "-c", code], env=env, check=True,
                                      capture_output=True, text=True).stdout.split()[-1]) for _ in range(2)]
    return {"what": "compile", "compile_s": times[0], "cached_load_s": times[1]}


def per_core(spec, gyros: int) -> dict[str, Any]:
    from .. import kernel
    from .execute import run_chunk
    kernel.compile_s()
    kernel_s = []
    inner = kernel._kernel

    def timed(*args):
        t = time.perf_counter()
        try:
            return inner(*args)
        finally:
            kernel_s.append(time.perf_counter() - t)

    kernel._kernel = timed
    try:
        t0 = time.perf_counter()
        rows = run_chunk(spec, range(gyros))
        wall = time.perf_counter() - t0
    finally:
        kernel._kernel = inner
    sim = sum(r["sim_s"] for r in rows)
    return {"what": "per_core", "gyros": gyros, "sim_s": sim, "wall_s": wall, "gyro_s_per_wall_s": sim / wall,
            "kernel_s": sum(kernel_s), "kernel_gyro_s_per_wall_s": sim / sum(kernel_s),
            "errors": sum(r["error"] is not None for r in rows)}


# The controller modes of the ``cycle`` rows, each on from the first cycle (scenario keys over Table 1).
CYCLE_MODES = {
    "pi": {},
    "estimator": {"controller.estimator": "improved", "controller.improved_window_s": [0.0, 1e9]},
    "compensation": {"controller.compensation": "improved"},
    "estimator_compensation": {"controller.estimator": "improved", "controller.improved_window_s": [0.0, 1e9],
                               "controller.compensation": "improved"},
    "paper": {"controller.estimator": "paper", "controller.omega_observer_s": [0.0, 5.0],
              "controller.tau_observer_s": [5.0, 1e9], "controller.compensation": "paper"},
}
CYCLE_LABELS = {"pi": "PI loops only", "estimator": "improved estimator on throughout",
                "compensation": "improved compensation on throughout",
                "estimator_compensation": "improved estimator and compensation on throughout",
                "paper": "the paper's observers and compensation on throughout"}
CYCLE_GYRO_S = 10.0
CYCLE_REPEATS = 5


def cycle_costs() -> list[dict[str, Any]]:
    """The kernel's wall time per control cycle [us] for each of CYCLE_MODES (compiled beforehand)."""
    import numpy as np

    from .. import kernel
    kernel.compile_s()
    out = []
    for mode, keys in CYCLE_MODES.items():
        flat = {**keys, "run.duration_s": CYCLE_GYRO_S}
        kernel.run(flat)
        times, cycles = [], 0
        for _ in range(CYCLE_REPEATS):
            t0 = time.perf_counter()
            cycles = kernel.run(flat).cycles
            times.append(time.perf_counter() - t0)
        out.append(emit({"what": "cycle", "mode": mode, "gyro_s": CYCLE_GYRO_S, "repeats": CYCLE_REPEATS,
                         "us_per_cycle": float(np.median(times)) / cycles * 1e6}))
    return out


def executors(spec, gyros: int, jobs: int) -> list[dict[str, Any]]:
    from .execute import execute, load_rows, prepare
    out = []
    for name, dask in (("processes", None), ("dask_local", "local")):
        with tempfile.TemporaryDirectory() as d:
            todo = prepare(spec, Path(d), restart=False)
            t0 = time.perf_counter()
            execute(spec, todo, Path(d), jobs, dask, lambda rows: None)
            wall = time.perf_counter() - t0
            sim = sum(r["sim_s"] for r in load_rows(spec, Path(d)))
        out.append(emit({"what": "executor", "executor": name, "workers": jobs, "gyros": gyros, "wall_s": wall,
                         "gyro_s_per_wall_s": sim / wall, "gyro_s_per_wall_s_per_worker": sim / wall / jobs}))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_campaign", description=__doc__.split("\n\n")[0])
    p.add_argument("--spec", default=str(DEFAULT_SPEC), help="campaign spec (default: scenarios/campaign.toml)")
    p.add_argument("--gyros", type=int, default=100, help="the first N gyros of the spec (default 100)")
    p.add_argument("--per-core-gyros", type=int, default=20, help="gyros of the one-core figure (default 20)")
    p.add_argument("--jobs", type=int, default=2, help="local processes and Dask workers (default 2)")
    a = p.parse_args(argv)
    from .spec import load as load_spec
    spec = load_spec(a.spec)
    if not 1 <= a.gyros <= spec.gyros or not 1 <= a.per_core_gyros <= spec.gyros or a.jobs < 1:
        p.error(f"--gyros and --per-core-gyros in [1, {spec.gyros}], --jobs >= 1")
    sub = dataclasses.replace(spec, gyros=a.gyros)
    m, c, core = emit(machine()), emit(compile_times()), emit(per_core(spec, a.per_core_gyros))
    cycles = cycle_costs()
    pool, dask = executors(sub, a.gyros, a.jobs)
    ratio = emit({"what": "executor_ratio", "dask_over_processes": dask["wall_s"] / pool["wall_s"]})
    print(markdown(Path(a.spec).name, m, c, core, cycles, pool, dask, ratio), file=sys.stderr)
    return 0


def markdown(spec: str, m, c, core, cycles, pool, dask, ratio) -> str:
    """The BENCHMARKS.md rows of one run."""
    la = lambda r: ", ".join(f"{x:.2f}" for x in r["load_average"])  # noqa: E731
    return "\n".join([
        f"Machine: nproc {m['nproc']}, `{m['cpu']}`, python {m['python']}, numpy {m['numpy']}, numba {m['numba']}.",
        "",
        "| figure | measured | load average |",
        "|---|---|---|",
        f"| numba compile of the kernel (fresh process, empty cache) | {c['compile_s']:.1f} s | {la(c)} |",
        f"| kernel loaded from the cache (every pool / Dask worker) | {c['cached_load_s']:.2f} s | {la(c)} |",
        f"| one core, {core['gyros']} gyros of {spec} ({core['sim_s']:.0f} gyro-s) | "
        f"**{core['gyro_s_per_wall_s']:.0f} gyro-s per wall s** (kernel alone {core['kernel_gyro_s_per_wall_s']:.0f}) "
        f"| {la(core)} |",
        *[f"| kernel cycle, {CYCLE_LABELS[r['mode']]} (Table 1, {r['gyro_s']:.0f} s gyros) | "
          f"{r['us_per_cycle']:.2f} us | {la(r)} |" for r in cycles],
        f"| {pool['gyros']} gyros, {pool['workers']} local processes | {pool['wall_s']:.1f} s wall, "
        f"{pool['gyro_s_per_wall_s_per_worker']:.0f} gyro-s per wall s per worker | {la(pool)} |",
        f"| {dask['gyros']} gyros, Dask LocalCluster of {dask['workers']} workers | {dask['wall_s']:.1f} s wall, "
        f"{dask['gyro_s_per_wall_s_per_worker']:.0f} gyro-s per wall s per worker | {la(dask)} |",
        f"| Dask / local processes (goal <= 1.3) | **{ratio['dask_over_processes']:.2f}x** | {la(ratio)} |",
    ])
