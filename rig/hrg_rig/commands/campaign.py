"""``hrg-run campaign SPEC --out DIR``: a Monte Carlo campaign of gyros (:mod:`hrg_rig.campaign`; the spec
file: :mod:`hrg_rig.campaign.spec`)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from hrg_emulator.config import resolve_emulator
from hrg_node import preflight, sizing
from hrg_node.cli import EXIT_OK, EXIT_UNLOCKED, write_json
from hrg_node.preflight import OutputError
from hrg_node.scenario import ScenarioError
from hrg_wire import headroom
from hrg_wire.contract import Contract, ContractError

from ..campaign import report
from ..campaign.spec import Spec, load, member
from ..pair import exclusive

PROG = "hrg-run campaign"


def add_parser(sub) -> None:
    p = sub.add_parser("campaign", help="Monte Carlo campaign: many gyros drawn from distributions, in-process",
                       description="Run every gyro of a campaign spec (TOML: base scenario, distributions, N, "
                       "seed, figures of merit and fail limits) as a closed loop of the emulator's and the "
                       "reference controller's cores compiled together by numba (no bus: hrg_rig.kernel), "
                       "in chunks that are stored as they finish; a rerun on the same --out does only the "
                       "missing chunks.  Writes OUT/gyros.csv, OUT/summary.json, OUT/figures.png, OUT/scatter.png.  "
                       "Exit 0, or 4 if any gyro failed a limit.")
    p.add_argument("spec", metavar="SPEC", help="campaign spec (TOML; e.g. scenarios/campaign.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (resumed if it holds this spec)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N",
                   help="worker processes (default: the CPU count; 1: in this process)")
    p.add_argument("--dask", metavar="ADDRESS", help="run the chunks on a Dask cluster: a scheduler address "
                   "(tcp://host:8786), or 'local' for a LocalCluster of --jobs workers on 127.0.0.1")
    p.add_argument("--restart", action="store_true", help="discard the finished chunks in --out")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    p.set_defaults(run=run)


def validate(spec: Spec) -> None:
    """Every gyro's scenario, both sides, and the DBC's headroom for it, before the first runs."""
    from hrg_controller.config import resolve_controller  # in-process: the campaign holds both sides

    from ..kernel import check
    contract = Contract.load(None)
    for i in range(spec.gyros):
        flat = member(spec, i)
        try:
            emu, ctl = resolve_emulator(flat), resolve_controller(flat)
            headroom.check(contract, sizing.run_values(emu, ctl))
            check(emu)
        except (ScenarioError, ContractError) as exc:
            raise type(exc)(f"{exc} (gyro {i} of {spec.path})") from None
        end = emu["run.duration_s"]
        if spec.estimates_at_s is not None and spec.estimates_at_s > end:
            raise ScenarioError(f"{spec.path}: figures.estimates_at_s = {spec.estimates_at_s:g} s is after the "
                                f"run's end ({end:g} s, gyro {i})")
        if spec.drift_window_s is not None and spec.drift_window_s[1] > end:
            raise ScenarioError(f"{spec.path}: figures.drift_window_s ends after the run's end ({end:g} s, gyro {i})")


def run(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        raise OutputError(f"--jobs must be >= 1, got {args.jobs}")
    import importlib.util
    if importlib.util.find_spec("numba") is None:
        raise OutputError("campaigns need numba, which compiles the gyro cores (pip install 'hrg-hil[campaign]')")
    if args.dask is not None:
        if importlib.util.find_spec("distributed") is None:
            raise OutputError("--dask: needs the distributed package (pip install 'hrg-hil[campaign]')")
    from ..campaign import execute  # the campaign kernel: the reference controller in this process
    spec = load(args.spec)
    out = Path(args.out)
    preflight.check_output_dir(out, "--out")
    validate(spec)
    with exclusive(out):
        todo = execute.prepare(spec, out, args.restart)
        done = spec.gyros - sum(len(spec.chunks()[k]) for k in todo)
        if done and not args.quiet:
            print(f"{PROG}: resuming {out}: {done} of {spec.gyros} gyros done", file=sys.stderr)
        compiled: dict[str, float | None] = {}
        progress = execute.Progress(spec.gyros, done) if not args.quiet else None

        def before() -> None:  # the executor is there: the kernel, then the clock of this invocation's work
            compiled["s"] = _compile(todo, args.quiet)
            compiled["t0"] = time.perf_counter()
            if progress:
                progress.start()
        execute.execute(spec, todo, out, args.jobs, args.dask, progress.update if progress else (lambda rows: None),
                       before)
        wall = time.perf_counter() - compiled["t0"]
        compile_s = compiled.get("s")
        rows = execute.load_rows(spec, out)
        report.write_table(spec, rows, out / report.TABLE)
        executor = "dask " + args.dask if args.dask else ("in-process" if args.jobs == 1 else "processes")
        ran = {i for k in todo for i in spec.chunks()[k]}
        s = report.summary(spec, rows, wall, args.jobs, executor, sum(r["sim_s"] for r in rows if r["gyro"] in ran))
        s["resumed_gyros"] = done
        s["compile_s"] = compile_s
        write_json(out / report.SUMMARY, s)
        report.plot(spec, rows, out)
    _print(s, out)
    return EXIT_UNLOCKED if s["failed"] else EXIT_OK


def _compile(todo: list[int], quiet: bool) -> float | None:
    """Compile (or load from numba's cache) the kernel here, before the chunks: said while it happens, and
    the workers then load it from the cache.  Its wall time [s], None with nothing to run."""
    if not todo:
        return None
    from .. import kernel
    if not quiet:
        print(f"{PROG}: compiling the kernel (numba; ~30 s the first time, then loaded from its cache) ...",
              file=sys.stderr, flush=True)
    took = kernel.compile_s()
    if not quiet:
        print(f"{PROG}: kernel ready in {took:.1f} s", file=sys.stderr, flush=True)
    return took


def _print(s: dict, out: Path) -> None:
    speed = (f"{s['gyro_s_per_wall_s']:.0f} gyro-s per wall s" if s["gyro_s_per_wall_s"] is not None
             else "no gyro run by this invocation")
    print(f"{s['gyros']} gyros, {s['failed']} failed ({s['errors']} raised), {s['wall_s']:.1f} s wall, "
          f"{speed} ({s['executor']}, {s['workers']} workers)")
    for name, f in s["figures"].items():
        if f["n"]:
            print(f"  {name:14s} median {f['median']:.4g}  p5 {f['p5']:.4g}  p95 {f['p95']:.4g}  "
                  f"max {f['max']:.4g} [{f['unit']}]  ({f['n']} gyros)")
    print(f"table: {out / report.TABLE}, summary: {out / report.SUMMARY}, plots: {out / report.HISTOGRAMS}")
