"""``hrg-run characterise SPEC --out DIR``: the procedures of a characterisation spec (IEEE Std 1431's:
static run and Allan deviation, rate table, angle-dependent bias, maximum rate, turn-on repeatability; and the
bias under a temperature profile, estimates held and tracked online) with
the reference controller in the compiled kernel or over the bus with any firmware (:mod:`hrg_rig.characterise`)."""

from __future__ import annotations

import argparse
import math
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

from hrg_node import preflight
from hrg_node.bus import add_bus_arguments
from hrg_node.cli import EXIT_OK, write_json
from hrg_node.preflight import OutputError

from ..characterise import figures as plots
from ..characterise import procedures, report
from ..characterise.backends import BusBackend, KernelBackend, Record
from ..characterise.spec import load
from ..firmware import add_firmware_argument, firmware_command
from ..pair import exclusive

PROG = "hrg-run characterise"
EXIT_LIMIT_FAILED = 5  # a figure failed its limit on the spec sheet (or was not measured): as a failed conformance clause
RESULTS = (report.REPORT, report.RATE, plots.ALLAN, plots.SCALE_FACTOR, plots.BIAS_VS_THETA, plots.THERMAL)


def add_parser(sub) -> None:
    p = sub.add_parser("characterise", help="characterise firmware + gyro as IEEE Std 1431 does (Allan deviation, "
                       "scale factor, angle-dependent bias, max rate, turn-on, temperature)",
                       description="Run the procedures a characterisation spec (TOML) names -- static run (Allan "
                       "deviation: ARW, bias instability, RRW), rate table (scale factor, SFN, asymmetry), bias over "
                       "theta0, maximum rate before loss of lock, turn-on repeatability, the bias under a temperature "
                       "profile (estimates held, and tracked online) -- and judge the figures "
                       "against the spec sheet's limits.  Writes OUT/report.json, OUT/rate.npz, OUT/allan.png, "
                       "OUT/scale_factor.png, OUT/bias_vs_theta.png, OUT/thermal.png.  Exit 0 if every limit passes, "
                       f"{EXIT_LIMIT_FAILED} if one fails, 2 on bad input.")
    p.add_argument("spec", metavar="SPEC", help="characterisation spec (TOML; e.g. scenarios/characterise.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--backend", choices=("kernel", "bus"), help="kernel: the reference controller in the compiled "
                   "campaign kernel, hours of simulated time in minutes, constant rates only (the default); bus: "
                   "both nodes over the bus, in lock-step or real time as the scenario says (the default with "
                   "--firmware)")
    add_firmware_argument(p, "Its angle readout (HRG_CTRL_TELEMETRY.AngleReadout) is what the procedures read; "
                          "runs over the bus. Without it: the reference controller.")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="runs at a time (default 1; kernel: worker "
                   "processes, bus: pairs of nodes)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    add_bus_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        raise OutputError(f"--jobs must be >= 1, got {args.jobs}")
    firmware = firmware_command(args)
    name = args.backend or ("bus" if firmware else "kernel")
    if name == "kernel" and firmware:
        raise OutputError("--firmware runs over the bus: leave out --backend kernel")
    spec = load(args.spec)
    out = Path(args.out)
    preflight.check_output_dir(out, "--out")
    if name == "kernel":
        import importlib.util
        if importlib.util.find_spec("numba") is None:
            raise OutputError("--backend kernel needs numba (pip install 'hrg-hil[campaign]'); or --backend bus")
    backend = KernelBackend() if name == "kernel" else BusBackend(out, args, firmware)
    planned = procedures.plan(spec, backend.profiles)
    checked = {n: f for runs in planned.values() for n, f in runs.items()}
    if "max_rate" in spec.procedures:
        mr = spec.procedures["max_rate"].params
        checked.update(dict(procedures.max_rate_run(spec, r) for r in (mr["from_deg_s"], mr["to_deg_s"])))
    backend.check(checked)
    handed = {n for n, p in spec.procedures.items() if p.params.get("static_estimates")}
    say = (lambda line: None) if args.quiet else (lambda line: print(f"{PROG}: {line}", file=sys.stderr, flush=True))
    with exclusive(out, RESULTS):
        if name == "kernel":
            say("compiling the kernel (numba; ~30 s the first time, then loaded from its cache) ...")
            from .. import kernel
            say(f"kernel ready in {kernel.compile_s():.1f} s")
        t0 = time.perf_counter()
        first = {n: f for proc, runs in planned.items() if proc not in handed for n, f in runs.items()}
        records, errors = execute(backend, first, args.jobs, say)
        estimates = None
        if handed:
            estimates = records["static"].estimates if "static" in records else None
            if estimates is None:
                for proc in handed:
                    errors[proc] = ("static_estimates: the static run " + ("failed" if "static" not in records else
                                    "gave no estimates (a firmware's are not read)"))
            else:
                say("handing the static run's estimates to " + ", ".join(sorted(handed)))
                second = procedures.plan(spec, backend.profiles, estimates)
                more, errs = execute(backend, {n: f for proc in handed if proc != "max_rate"
                                               for n, f in second.get(proc, {}).items()}, args.jobs, say)
                records.update(more)
                errors.update(errs)
        ran = {n: f for runs in procedures.plan(spec, backend.profiles, estimates).values() for n, f in runs.items()}
        sim = {"s": sum(f["run.duration_s"] for n, f in ran.items() if n in records)}

        def one(n: str, flat: dict[str, Any]) -> Record:
            rec = backend.run(n, flat)
            sim["s"] += flat["run.duration_s"]
            ok, _, why = procedures.rate_held(spec, flat["plant.rate_deg_s"], rec)
            say(f"max_rate: {flat['plant.rate_deg_s']:g} deg/s: {'held' if ok else 'not held: ' + why}")
            return rec
        results, rate = analyse(spec, backend, records, errors, one, estimates, handed)
        wall = time.perf_counter() - t0
        r = report.build(spec, name, firmware, results, errors, wall, sim["s"])
        write_json(out / report.REPORT, r)
        if rate is not None:
            report.write_rate(out / report.RATE, rate)
        written = plots.plot(results, out, Path(args.spec).name, spec.limits)
    _print(r, out, written)
    return EXIT_OK if r["passed"] else EXIT_LIMIT_FAILED


def execute(backend, runs: dict[str, dict[str, Any]], jobs: int, say) -> tuple[dict[str, Record], dict[str, str]]:
    """Every run of ``runs``, ``jobs`` at a time: the records by name, and the error of each run that raised."""
    records: dict[str, Record] = {}
    errors: dict[str, str] = {}
    t0 = time.perf_counter()
    say(f"{len(runs)} runs on the {backend.name} backend, {sum(f['run.duration_s'] for f in runs.values()):.0f} s "
        f"simulated, {jobs} at a time ...")

    def done(n: str, rec: Record | None, exc: BaseException | None) -> None:
        if exc is not None:
            errors[n] = _line(exc)
        else:
            records[n] = rec
        state = f"error: {errors[n]}" if exc is not None else _lock_state(rec)
        say(f"{len(records) + len(errors)}/{len(runs)} runs, {n} ({runs[n]['run.duration_s']:g} s simulated, "
            f"{state}), {time.perf_counter() - t0:.0f} s")
    if jobs == 1 or len(runs) <= 1:
        for n, flat in runs.items():
            try:
                done(n, backend.run(n, flat), None)
            except (ValueError, ArithmeticError, OutputError) as exc:
                done(n, None, exc)
        return records, errors
    if backend.name == "kernel":
        import multiprocessing
        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))
    else:
        pool = ThreadPoolExecutor(max_workers=jobs)
    with pool:
        pending = {pool.submit(backend.run, n, flat): n for n, flat in runs.items()}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    n = pending.pop(f)
                    exc = f.exception()
                    if exc is not None and not isinstance(exc, (ValueError, ArithmeticError, OutputError)):
                        raise exc
                    done(n, None if exc else f.result(), exc)
        except BaseException:
            for f in pending:
                f.cancel()
            raise
    return records, errors


def analyse(spec, backend, records: dict[str, Record], errors: dict[str, str], run_one, estimates, handed):
    """Each procedure's results from its runs' records (a procedure whose run failed has its error in
    ``errors`` and no results); the max_rate bisection runs here, through ``run_one`` (with the static run's
    ``estimates`` if max_rate is among the procedures ``handed`` them).  Returns the results by procedure
    and the static run's rate record (None without one)."""
    results: dict[str, Any] = {}
    rate = None
    for name in spec.procedures:
        if name in errors:
            continue
        try:
            if name == "static":
                results[name], rate = procedures.static(spec, records["static"])
            elif name == "rate_table":
                results[name] = procedures.rate_table(spec, records)
                results["ramp"] = procedures.ramp(spec, records.get("ramp"), backend.profiles)
            elif name == "theta_bias":
                results[name] = procedures.theta_bias(spec, records)
            elif name == "turn_on":
                results[name] = procedures.turn_on(spec, records)
            elif name == "thermal":
                results[name] = procedures.thermal(spec, records)
            else:
                results[name] = procedures.max_rate(spec, run_one, estimates if name in handed else None)
        except KeyError as exc:
            errors[name] = f"its run {exc.args[0]} failed: {errors.get(exc.args[0], '?')}"
        except (ValueError, ArithmeticError, OutputError) as exc:
            errors[name] = _line(exc)
    return results, rate


def _lock_state(rec: Record) -> str:
    """A run's lock verdict for its progress line: held, or lost and on which variables (under rotation the
    stationary tolerance of Li fails first: the max_rate procedure does not judge it)."""
    if rec.locked:
        return "lock held"
    out = [k for k, ok in (rec.checks or {}).items() if not ok]
    return "lock LOST" + (f" ({', '.join(out)} out of tolerance)" if out else "")


def _line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def _fmt(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.4g}"


def _print(r: dict[str, Any], out: Path, written: list[Path]) -> None:
    lines = [f"{PROG}: {r['backend']}, {r['sim_s']:.0f} s simulated in {r['wall_s']:.1f} s wall"]
    for name, v in r["figures"].items():
        if v is not None:
            lines.append(f"  {name:24s} {_fmt(v)}")
    for name in ("thermal_bias_untracked_deg_h", "thermal_lag_s"):   # beside thermal_bias_deg_h
        if r.get(name) is not None:
            lines.append(f"  {name:24s} {_fmt(r[name])}")
    for name, v in r["limits"].items():
        lines.append(f"  limit {name} {v['kind']} {v['limit']:g} {v['unit']}: {_fmt(v['value'])} "
                     f"{'pass' if v['pass'] else 'FAIL'}")
    for name, e in r["errors"].items():
        lines.append(f"  {name}: {e}")
    lines.append(f"  {'PASS' if r['passed'] else 'FAIL'}: {out / report.REPORT}"
                 + "".join(f", {p}" for p in written))
    print("\n".join(lines), file=sys.stderr)
