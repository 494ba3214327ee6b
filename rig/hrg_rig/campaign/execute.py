"""Running a campaign: chunks of gyros as independent tasks, each finished chunk stored at once.

A chunk is a range of gyro indices; its task (:func:`run_chunk`) needs nothing but the spec and the range,
so it runs the same in this process (``jobs = 1``), in a local process pool, or on a Dask cluster
(``distributed``: an existing scheduler, or a ``LocalCluster`` on 127.0.0.1).  Finished chunks are written
to ``OUT/chunks/NNNNNN.json`` (atomically: a chunk file is whole or absent), beside ``OUT/campaign.json``
with the spec's digest; a second run on the same folder and spec does only the chunks still missing, a
different spec is refused.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, Callable, Iterable

from hrg_controller.config import resolve_controller
from hrg_emulator.config import resolve_emulator
from hrg_node.cli import write_json
from hrg_node.preflight import OutputError
from hrg_node.trace import trace_every

from .. import kernel
from . import figures as fom
from .spec import Spec, draw, member

CHUNKS_DIR = "chunks"
MANIFEST = "campaign.json"


def run_chunk(spec: Spec, indices: range) -> list[dict[str, Any]]:
    """One row per gyro of ``indices``: its index, drawn values, figures, failures, simulated seconds and
    the error of a run that raised (one line; the campaign goes on)."""
    rows = []
    for i in indices:
        row: dict[str, Any] = {"gyro": i, **draw(spec, i)}
        flat = member(spec, i)
        try:
            emu_cfg, ctl_cfg = resolve_emulator(flat), resolve_controller(flat)
            every = trace_every(emu_cfg["run.cycle_hz"], emu_cfg["run.trace_hz"])
            r = kernel.run(flat, every=every)
            fig = fom.figures(r, emu_cfg, ctl_cfg, spec.estimates_at_s, spec.drift_window_s)
            row.update(fig)
            row["sim_s"] = r.cycles / emu_cfg["run.cycle_hz"]
            bad = fom.failures(fig, spec.fail)
            row["error"] = None
        except Exception as exc:  # a gyro whose run raised is a failed gyro, not a failed campaign
            bad = ["error"]
            row["sim_s"] = 0.0
            row["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        row["failed"] = bool(bad)
        row["fail_reasons"] = " ".join(bad)
        rows.append(row)
    return rows


def chunk_path(out: Path, k: int) -> Path:
    return out / CHUNKS_DIR / f"{k:06d}.json"


def prepare(spec: Spec, out: Path, restart: bool) -> list[int]:
    """The chunks still to run in ``out``; writes the manifest.  ``restart`` discards finished chunks."""
    (out / CHUNKS_DIR).mkdir(parents=True, exist_ok=True)
    manifest = out / MANIFEST
    digest = spec.digest()
    if manifest.exists() and not restart:
        try:
            old = json.loads(manifest.read_text()).get("digest")
        except (OSError, ValueError, AttributeError):
            old = None
        if old != digest:
            raise OutputError(f"--out {out}: holds a campaign of another spec (digest {old}, this one {digest}); "
                              f"use another folder, or --restart to discard it")
    if restart:
        for f in (out / CHUNKS_DIR).glob("*.json"):
            f.unlink()
    write_json(manifest, {"digest": digest, "spec": str(spec.path), "gyros": spec.gyros,
                          "chunk": spec.chunk, "chunks": len(spec.chunks())})
    return [k for k in range(len(spec.chunks())) if not chunk_path(out, k).exists()]


def store(out: Path, k: int, rows: list[dict[str, Any]]) -> None:
    path = chunk_path(out, k)
    tmp = path.with_suffix(".tmp")
    write_json(tmp, rows)
    os.replace(tmp, path)


def load_rows(spec: Spec, out: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for k in range(len(spec.chunks())):
        rows += json.loads(chunk_path(out, k).read_text())
    return rows


class Progress:
    """One line per finished chunk (rewritten in place on a terminal): gyros done, failed, rate, time left."""

    def __init__(self, total: int, done: int, stream=None):
        self.total, self.done, self.failed = total, done, 0
        self.start_done = done
        self.t0 = time.perf_counter()
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()

    def start(self) -> None:
        """Start the clock now (the work begins: the kernel is compiled)."""
        self.t0 = time.perf_counter()

    def update(self, rows: list[dict[str, Any]]) -> None:
        self.done += len(rows)
        self.failed += sum(r["failed"] for r in rows)
        wall = time.perf_counter() - self.t0
        rate = (self.done - self.start_done) / wall if wall > 0 else math.inf
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        line = (f"campaign: {self.done}/{self.total} gyros ({100 * self.done / self.total:.0f} %), "
                f"{self.failed} failed, {wall:.0f} s, ~{_duration(left)} left")
        self.stream.write(("\r" + line + " " * 8) if self.tty else line + "\n")
        if self.tty and self.done == self.total:
            self.stream.write("\n")
        self.stream.flush()


def _duration(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min"


def execute(spec: Spec, todo: list[int], out: Path, jobs: int, dask: str | None,
            progress: Callable[[list[dict[str, Any]]], None], before: Callable[[], None] = lambda: None) -> None:
    """Run the chunks ``todo``, storing each as it finishes; ``before()`` once the executor is there (a Dask
    scheduler reached), before the first chunk."""
    chunks = spec.chunks()
    if dask is not None:
        _on_dask(spec, todo, chunks, out, jobs, dask, progress, before)
        return
    before()
    if jobs == 1 or len(todo) <= 1:
        for k in todo:
            rows = run_chunk(spec, chunks[k])
            store(out, k, rows)
            progress(rows)
    else:
        import multiprocessing
        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            pending = {pool.submit(run_chunk, spec, chunks[k]): k for k in todo}
            try:
                while pending:
                    finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for f in finished:
                        k = pending.pop(f)
                        rows = f.result()
                        store(out, k, rows)
                        progress(rows)
            except BaseException:
                for f in pending:
                    f.cancel()
                raise


def _on_dask(spec: Spec, todo: Iterable[int], chunks: list[range], out: Path, jobs: int, address: str,
             progress, before: Callable[[], None]) -> None:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise OutputError("--dask: needs the distributed package (pip install 'hrg-hil[campaign]')") from None
    cluster = None
    if address == "local":
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(address, timeout=10)
        except (OSError, TimeoutError, ValueError) as exc:
            raise OutputError(f"--dask {address}: cannot reach the scheduler: {str(exc).splitlines()[0]}") from None
    try:
        before()
        futures = {client.submit(run_chunk, spec, chunks[k], pure=False): k for k in todo}
        for f in as_completed(futures):
            rows = f.result()
            store(out, futures[f], rows)
            progress(rows)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
