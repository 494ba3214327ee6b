"""``hrg-run latency``: the loop latency of a firmware in real time, and its latency budget.

Latency (default).  For each rate (1, 2, 4 kHz) a real-time run of the emulator against the firmware -- the
reference controller unless ``--firmware`` gives one (started, watched and stopped by :mod:`hrg_rig.firmware`,
as for ``conformance``) -- on the bus the options name (python-can's, as every subcommand's), and
before it, on the same bus, the bare transport round trip (:mod:`hrg_rig.bench.roundtrip`).  Per cycle the
emulator measures the time from the pickoff frame's send to the matching forcer frame's arrival
(:mod:`hrg_emulator.stopwatch`: kernel time stamps where the bus gives them, else one monotonic clock; the
report names which); the report has its distribution (p50, p90, p99, p99.9, max), the deadline misses (the
cycles without an answer by their tick) and the round trip beside it: ``OUT/latency.json``,
``OUT/latency.png``.  Per rate also the per-cycle times of the runs, as cyclictest measures them (the
electronics' wake-up lateness and compute time, the answer latency, the controller's compute time:
:mod:`hrg_node.cycletimes`): ``timing`` in the report, a table, ``OUT/timing.png``; with ``--rt`` under
SCHED_FIFO (README, "Real time").

Budget (``--budget``).  The same loop with the forcer ``delay`` fault (:mod:`hrg_emulator.faults`: each
command applied d cycles late) swept over d, in lock-step and in real time, each run with a 1 deg step of the
resonator's dphi (the ``perturb`` fault) whose decay is fitted (:func:`hrg_rig.budget.measured_pole`),
beside the theory of :mod:`hrg_rig.budget` for every loop: ``OUT/budget.json``, ``OUT/budget.png``.
The theory uses the reference controller's gains (``--set controller.gains...``), so with another firmware
it holds only as far as its loops are those.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from hrg_emulator.stopwatch import distribution_us
from hrg_node.bus import add_bus_arguments
from hrg_node.cli import (EXIT_FAULT, EXIT_OK, EXIT_USAGE, add_rt_argument, add_scenario_arguments, scenario_argv,
                          scenario_from_namespace, write_json)
from hrg_node.cycletimes import pooled

from can_localbus.bittime import fd_bits_range, wire_bits
from hrg_wire.contract import Contract

from .. import budget
from ..bench import roundtrip
from ..firmware import FirmwareFailed, add_firmware_argument, firmware_command, report_failure
from ..pair import cpu_argv, emulator_command, exclusive, node_cpus, run_with_firmware, validate_runs

PROG = "hrg-run latency"
RATES_HZ = "1000,2000,4000"
DURATION_S = 20.0
RTT_COUNT = 2000
BUDGET_RUN_S = 2.6       # simulated seconds per budget run
BUDGET_STEP_S = 2.0      # when dphi is stepped: once the start-up transient of a barely damped loop (2 kHz,
                         # two cycles of delay: |z| = 0.983) is below 1 % of the step
BUDGET_STEP_DEG = 1.0    # by this much (small: sin 2 dphi stays linear)
BUDGET_TAIL_CYCLES = 50  # a step not down to half of itself in the run's last cycles: the loop lost it
MAX_MISSING = 0.01        # real time: a run with more missed deadlines is no point of the sweep (lock criterion)
BUDGET_BEYOND = 2        # default sweep: up to the theory's first unstable delay + this many cycles
SCHEDULES = ("lockstep", "realtime")


def add_parser(sub) -> None:
    p = sub.add_parser("latency", help="loop latency of a firmware in real time (1, 2, 4 kHz), latency budget",
                       description="Real-time runs of the emulator against a firmware: per cycle the time from "
                       "the pickoff frame's send to the matching forcer frame's arrival, its distribution, deadline "
                       "misses and the bare transport round trip (OUT/latency.json, OUT/latency.png); with "
                       "--budget the loop with an added command delay swept to where it loses stability, beside "
                       "the theory (OUT/budget.json, OUT/budget.png).")
    add_firmware_argument(p, "Without it the reference controller (hrg-controller, on the run's scenario) is "
                          "started.")
    p.add_argument("--rates", default=RATES_HZ, metavar="HZ,...", help=f"control rates (default {RATES_HZ})")
    p.add_argument("--duration-s", type=float, default=DURATION_S, metavar="S",
                   help=f"real-time run length per rate (default {DURATION_S:g} s)")
    p.add_argument("--repeat", type=int, default=1, metavar="N", help="runs per rate, interleaved (default 1)")
    p.add_argument("--rtt-count", type=int, default=RTT_COUNT, metavar="N",
                   help=f"bare round trips measured before each run (default {RTT_COUNT})")
    p.add_argument("--budget", action="store_true", help="sweep an added command delay instead (lock-step and "
                   "real time)")
    p.add_argument("--delays", metavar="D,...", help="--budget: added delays [cycles] (default: 0 up to the "
                   f"theory's first unstable delay + {BUDGET_BEYOND}, per rate)")
    p.add_argument("--schedules", default=",".join(SCHEDULES), metavar="S,...",
                   help="--budget: lockstep, realtime or both (default both)")
    p.add_argument("--out", default="out/latency", metavar="DIR", help="output folder (default out/latency)")
    add_scenario_arguments(p, scenario=None, overrides="a scenario key for every run (repeatable)")
    add_rt_argument(p)
    add_bus_arguments(p)
    p.set_defaults(run=run_latency)


def _numbers(text: str, what: str, kind=float) -> list | None:
    try:
        vals = [kind(x) for x in text.split(",") if x.strip()]
    except ValueError:
        vals = []
    return vals if vals and all(v >= 0 for v in vals) and (what != "--rates" or all(v > 0 for v in vals)) else None


def _usage(text: str) -> int:
    print(f"{PROG}: error: {text}", file=sys.stderr)
    return EXIT_USAGE


def run_latency(args: argparse.Namespace) -> int:
    rates = _numbers(args.rates, "--rates")
    if rates is None:
        return _usage(f"--rates: expected rates in Hz > 0, comma-separated, got {args.rates!r}")
    if not (args.duration_s > 0 and math.isfinite(args.duration_s)):
        return _usage(f"--duration-s must be > 0, got {args.duration_s:g}")
    if args.repeat < 1 or args.rtt_count < 1:
        return _usage("--repeat and --rtt-count must be >= 1")
    schedules = [s.strip() for s in args.schedules.split(",") if s.strip()]
    if not schedules or any(s not in SCHEDULES for s in schedules):
        return _usage(f"--schedules: expected {' and/or '.join(SCHEDULES)}, got {args.schedules!r}")
    delays = None
    if args.delays is not None:
        delays = _numbers(args.delays, "--delays", int)
        if delays is None:
            return _usage(f"--delays: expected cycles >= 0, comma-separated, got {args.delays!r}")
    firmware = firmware_command(args)
    base = scenario_from_namespace(args)
    out = Path(args.out)
    try:
        if args.budget:
            return _budget(args, base, rates, schedules, delays, firmware, out)
        return _latency(args, base, rates, firmware, out)
    except FirmwareFailed as exc:  # the firmware exited: no run can be measured
        return report_failure(PROG, exc, out / ("budget.json" if args.budget else "latency.json"),
                              {"firmware": args.firmware or "reference controller (hrg-controller)"})


def _firmware(folder: Path, firmware: list[str] | None, dbc: str | None, rt: bool = False) -> list[str]:
    """The firmware's command: ``--firmware``, or the reference controller on the run's scenario (under
    ``run.rt``, ``rt``, on a CPU of its own: :func:`hrg_rig.pair.node_cpus`)."""
    if firmware:
        return firmware
    return [sys.executable, "-m", "hrg_controller", "--quiet", *scenario_argv(folder / "scenario.toml", dbc),
            *cpu_argv(node_cpus(rt)["controller"]), "--results", str(folder / "controller.json")]


def _loadavg() -> list[float] | None:
    try:
        return list(os.getloadavg())
    except OSError:
        return None


def _progress(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)


# -- latency --------------------------------------------------------------------------------------------
def _latency(args, base: dict, rates: list[float], firmware, out: Path) -> int:
    runs = {f"{hz:g}hz_{i}": {**base, "run.mode": "realtime", "run.cycle_hz": hz, "run.duration_s": args.duration_s}
            for i in range(args.repeat) for hz in rates}
    checked = validate_runs(runs, args, args.dbc, out=out, run_dirs=True)
    with exclusive(out):
        t0, load0 = time.perf_counter(), _loadavg()
        per_rate: dict[str, dict[str, Any]] = {f"{hz:g}": {"cycle_hz": hz, "cycle_us": 1e6 / hz, "runs": [],
                                                           "_lat": [], "_rtt": []} for hz in rates}
        failed = []
        for n, (name, sets) in enumerate(runs.items(), 1):
            hz = sets["run.cycle_hz"]
            folder = out / name
            _progress(f"[{n}/{len(runs)}] {hz:g} Hz: {args.rtt_count} bare round trips, then "
                      f"{args.duration_s:g} s in real time ({time.perf_counter() - t0:.0f} s elapsed)")
            rtt = roundtrip.ping(checked.bus_cfg, checked.bus_args, args.rtt_count)
            emu_cmd = emulator_command(folder, sets, checked.bus_args, args.dbc, log=False, trace=True)
            emu = run_with_firmware(folder, emu_cmd, checked.bus_args,
                                    _firmware(folder, firmware, args.dbc, bool(sets.get("run.rt"))),
                                    firmware_first=True)
            row = _run_row(folder, emu, rtt)
            row["timing"] = _timing_row(folder, emu)
            rate = per_rate[f"{hz:g}"]
            rate["runs"].append(row)
            if emu.get("error") or row["latency"].get("answered", 0) == 0:
                failed.append(name)
            else:
                rate["_lat"].append(np.load(folder / "emulator_trace.npz")["latency_us"])
                rate["_rtt"].extend(rtt["rtt_s"])
            _progress(f"      {hz:g} Hz: latency p50 {_us(row['latency'].get('p50_us'))}, p99.9 "
                      f"{_us(row['latency'].get('p99.9_us'))}, max {_us(row['latency'].get('max_us'))}; "
                      f"{row['deadline']['missing']} deadline misses; bare round trip p50 "
                      f"{_us(row['rtt']['p50_us'])}" + (f"; {emu['error']}" if emu.get("error") else ""))
        hists = {}
        for key, rate in per_rate.items():
            lat = np.concatenate(rate.pop("_lat")) if rate["_lat"] else np.zeros(0)
            ok = lat[np.isfinite(lat)] * 1e-6
            rtt = rate.pop("_rtt")
            rate["latency"] = distribution_us(ok)
            rate["rtt"] = roundtrip.percentiles_us(rtt) if rtt else None
            rate["median_of_runs"] = {k: float(np.median([r["latency"][k] for r in rate["runs"]
                                                          if r["latency"].get(k) is not None] or [math.nan]))
                                      for k in ("p50_us", "p90_us", "p99_us", "p99.9_us", "max_us")}
            rate["deadline_misses"] = sum(r["deadline"]["missing"] for r in rate["runs"])
            rate["deadline_cycles"] = sum(r["deadline"]["answered_cycles"] for r in rate["runs"])
            rate["timing"] = _pooled_timing(rate["runs"])
            hists[key] = (ok * 1e6, np.asarray(rtt) * 1e6, rate["cycle_us"])
        clocks = sorted({r["latency"].get("clock_detail") for rate in per_rate.values() for r in rate["runs"]} - {None})
        report = {"firmware": args.firmware or "reference controller (hrg-controller)",
                  "bus": {k: v for k, v in checked.bus_cfg.items() if k != "can_filters"},
                  "clock": clocks[0] if len(clocks) == 1 else clocks,
                  "duration_s": args.duration_s, "repeat": args.repeat,
                  "host": {"nproc": os.cpu_count(), "loadavg_start": load0, "loadavg_end": _loadavg()},
                  "wall_s": time.perf_counter() - t0, "rates": per_rate, "failed": failed}
        _add_wire(report, checked.bus_cfg, args.dbc)
        write_json(out / "latency.json", report)
        from ..plots import plot_latency, plot_timing
        plot_latency(hists, report, out / "latency.png")
        plot_timing(report, out / "timing.png")
    print(format_latency(report, out), file=sys.stderr)
    print(format_timing(report, out), file=sys.stderr)
    return EXIT_FAULT if failed else EXIT_OK


def _us(v) -> str:
    return "-" if v is None else f"{v:.0f} us"


def _run_row(folder: Path, emu: dict[str, Any], rtt: dict[str, Any]) -> dict[str, Any]:
    f = emu.get("frames") or {}
    answered = max((emu.get("cycles") or 0) - f.get("startup_unanswered", 0), 0)
    return {"folder": str(folder), "error": emu.get("error"), "firmware_status": emu.get("firmware_status"),
            "latency": emu.get("latency") or {},
            "deadline": {"missing": f.get("missing", 0), "late": f.get("late", 0),
                         "startup_unanswered": f.get("startup_unanswered", 0), "answered_cycles": answered,
                         "missing_fraction": f.get("missing", 0) / answered if answered else None},
            "rtt": {**roundtrip.percentiles_us(rtt["rtt_s"]), "resent": rtt["resent"]}}


# the per-cycle times of a real-time run (hrg_node.cycletimes), as the report names them: emulator's, controller's
TIMING = (("wake_late", "emulator", "wake_late"), ("compute", "emulator", "compute"),
          ("answer", "emulator", "answer"), ("controller_compute", "controller", "compute"))


def _timing_row(folder: Path, emu: dict[str, Any]) -> dict[str, Any]:
    """One run's per-cycle times: the emulator's wake-up lateness, compute time and the answer latency
    (``timing`` of its results), the reference controller's compute time (its ``controller.json``), and what
    of ``run.rt`` was in effect in each."""
    nodes = {"emulator": emu, "controller": _read_results(folder / "controller.json")}
    row: dict[str, Any] = {name: (nodes[node].get("timing") or {}).get(key) for name, node, key in TIMING}
    row["rt"] = {node: r.get("rt") for node, r in nodes.items() if r}
    return row


def _read_results(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _pooled_timing(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """A rate's per-cycle times over its runs (:func:`hrg_node.cycletimes.pooled`), and the runs' SCHED_FIFO."""
    out: dict[str, Any] = {name: pooled([r["timing"].get(name) for r in runs]) for name, _, _ in TIMING}
    out["sched"] = sorted({(r["timing"]["rt"].get(node) or {}).get("sched") for r in runs
                           for node in r["timing"]["rt"]} - {None})
    return out


def format_timing(r: dict[str, Any], out: Path) -> str:
    """The per-cycle times of the report as a table: per rate and quantity p50 ... max [us]."""
    rows = [f"{PROG}: per cycle, measured as cyclictest does [us]",
            f"  {'rate':>7s} {'':20s} {'count':>8s} {'p50':>8s} {'p90':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>8s}"]
    names = {"wake_late": "wake-up lateness", "compute": "emulator compute", "answer": "answer latency",
             "controller_compute": "controller compute"}
    for rate in r["rates"].values():
        timing = rate.get("timing") or {}
        for name, _, _ in TIMING:
            d = timing.get(name) or {}
            cells = [f"{d.get(k) if d.get(k) is not None else math.nan:8.1f}"
                     for k in ("p50_us", "p90_us", "p99_us", "p99.9_us", "max_us")]
            rows.append(f"  {rate['cycle_hz']:5g}Hz {names[name]:20s} {d.get('count', 0):8d} {' '.join(cells)}")
        rows.append(f"  {'':7s} scheduling: {', '.join(timing.get('sched') or ['-'])}")
    rows.append(f"  {out / 'timing.png'}")
    return "\n".join(rows)


def format_latency(r: dict[str, Any], out: Path) -> str:
    rows = [f"{PROG}: {r['firmware']}, bus {r['bus'].get('interface')}; clock: {r['clock']}",
            f"  {'rate':>7s} {'p50':>8s} {'p90':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>8s}  {'misses':>14s}  "
            f"{'RTT p50':>8s} {'RTT p99':>8s}   [us]"]
    for rate in r["rates"].values():
        lat, rtt = rate["latency"], rate["rtt"] or {}
        cells = [f"{lat.get(k) or math.nan:8.0f}" for k in ("p50_us", "p90_us", "p99_us", "p99.9_us", "max_us")]
        misses = f"{rate['deadline_misses']:6d}/{rate['deadline_cycles']:<7d}"
        rows.append(f"  {rate['cycle_hz']:5g}Hz {' '.join(cells)}  {misses}  "
                    f"{rtt.get('p50_us') or math.nan:8.0f} {rtt.get('p99_us') or math.nan:8.0f}")
    rows += _wire_rows(r)
    rows.append(f"  {out / 'latency.json'}, {out / 'latency.png'}")
    return "\n".join(rows)


# -- wire time (a localbus with bitrate=: each frame delivered after its time on the wire) ----------------
def wire_times(bus_cfg: dict[str, Any], dbc: str | None) -> dict[str, Any] | None:
    """On a bus that models wire time (localbus with ``bitrate``): the bit rates and ``frame_us`` per message
    of the contract, ``{min, max}`` over every payload of its length (the exact arithmetic,
    :func:`can_localbus.bittime.fd_bits_range`: the id and length fixed, the data field's stuff bits from
    fewest to most; the run's frames lie within), and ``loop_us``, the pickoff's and the forcer's together;
    None on any other bus."""
    if bus_cfg.get("interface") != "localbus" or not bus_cfg.get("bitrate"):
        return None
    rate = float(bus_cfg["bitrate"])
    data_rate = float(bus_cfg.get("data_bitrate") or rate)
    contract = Contract.load(dbc)
    frame_us = {}
    for c in contract.codecs.values():
        m = c.message
        lo, hi = fd_bits_range(m.frame_id, m.length, extended=m.is_extended_frame, brs=m.is_fd)
        frame_us[m.name] = {"min": _wire_us(lo, rate, data_rate), "max": _wire_us(hi, rate, data_rate)}
    pick, force = frame_us[contract.pickoff.message.name], frame_us[contract.forcer.message.name]
    return {"bitrate": rate, "data_bitrate": data_rate, "frame_us": frame_us,
            "frame_us_is": "min/max over every payload of the message's length (exact arithmetic)",
            "loop_us": {"min": pick["min"] + force["min"], "max": pick["max"] + force["max"]}}


def _wire_us(bits: tuple[int, int], rate: float, data_rate: float) -> float:
    """The wire time [us] of (arbitration-phase bits, data-phase bits) at the two bit rates [bit/s]."""
    return (bits[0] / rate + bits[1] / data_rate) * 1e6


def _add_wire(report: dict[str, Any], bus_cfg: dict[str, Any], dbc: str | None) -> None:
    """On a bus that models wire time, ``report["wire"]`` (:func:`wire_times`) and per rate ``wire`` in
    ``report["rates"]``: the bare round trip (the one measured on this bus, less its two frames' exact wire
    time), the theory (that + the pickoff's and the forcer's wire time, min and max) and the measured latency
    p50 beside it."""
    wire = wire_times(bus_cfg, dbc)
    if wire is None:
        return
    rate, data_rate = wire["bitrate"], wire["data_bitrate"]
    rtt_frames_us = sum(_wire_us(wire_bits(roundtrip.frame(i, n)), rate, data_rate)
                        for i, n in ((roundtrip.PING_ID, 20), (roundtrip.PONG_ID, 24)))
    loop = wire["loop_us"]
    report["wire"] = {k: v for k, v in wire.items() if k != "loop_us"}
    for r in report["rates"].values():
        rtt = (r.get("rtt") or {}).get("p50_us")
        if rtt is None:
            continue
        bare = rtt - rtt_frames_us
        lat = r["latency"].get("p50_us")
        r["wire"] = {"bare_rtt_p50_us": bare, "theory_p50_us": [bare + loop["min"], bare + loop["max"]],
                     "latency_p50_us": lat}


def _wire_rows(r: dict[str, Any]) -> list[str]:
    """The text lines of ``r["wire"]`` (none without wire time)."""
    w = r.get("wire")
    if not w:
        return []
    rows = [f"  wire time at {w['bitrate'] / 1e6:g} / {w['data_bitrate'] / 1e6:g} Mbit/s, frame_us (min-max over "
            "payloads): " + ", ".join(f"{k} {v['min']:.1f}-{v['max']:.1f}" for k, v in w["frame_us"].items())]
    for rate in r["rates"].values():
        x = rate.get("wire")
        if x:
            rows.append(f"  {rate['cycle_hz']:5g}Hz latency p50 {x['latency_p50_us'] or math.nan:.0f} us vs theory "
                        f"(bare round trip {x['bare_rtt_p50_us']:.0f} + pickoff + forcer) "
                        f"{x['theory_p50_us'][0]:.0f}-{x['theory_p50_us'][1]:.0f} us")
    return rows


# -- budget ---------------------------------------------------------------------------------------------
def _budget_runs(base: dict, rates, schedules, delays) -> dict[str, dict[str, Any]]:
    runs = {}
    for sched in schedules:
        for hz in rates:
            for d in delays[hz]:
                faults = [{"fault": "perturb", "dphi_deg": BUDGET_STEP_DEG, "at_cycles": [round(BUDGET_STEP_S * hz)]}]
                if d:
                    faults.append({"fault": "delay", "frame": "forcer", "delay_cycles": d})
                runs[f"{sched}_{hz:g}hz_d{d}"] = {
                    **base, "run.mode": sched, "run.cycle_hz": hz, "run.duration_s": BUDGET_RUN_S,
                    "run.trace_hz": hz, "faults.inject": faults}
    return runs


def _budget(args, base: dict, rates, schedules, delays, firmware, out: Path) -> int:
    probe = validate_runs({f"{hz:g}": {**base, "run.cycle_hz": hz} for hz in rates}, args, args.dbc, out=out)
    theory_cfg = {hz: {**probe.emulator[f"{hz:g}"], **probe.controller[f"{hz:g}"]} for hz in rates}
    pll = {hz: budget.loops(theory_cfg[hz])[0] for hz in rates}
    sweep = {hz: delays if delays is not None else list(range(budget.first_unstable(pll[hz]) + BUDGET_BEYOND + 1))
             for hz in rates}
    runs = _budget_runs(base, rates, schedules, sweep)
    checked = validate_runs(runs, args, args.dbc, out=out, run_dirs=True)
    t0 = time.perf_counter()
    results: dict[str, dict[str, Any]] = {}
    with exclusive(out):
        for n, (name, sets) in enumerate(runs.items(), 1):
            sched, hz = sets["run.mode"], sets["run.cycle_hz"]
            d = int(name.rsplit("_d", 1)[1])
            folder = out / name
            emu = run_with_firmware(folder, emulator_command(folder, sets, checked.bus_args, args.dbc, log=False,
                                                             trace=True),
                                    checked.bus_args,
                                    _firmware(folder, firmware, args.dbc, bool(sets.get("run.rt"))),
                                    firmware_first=True)
            row = _budget_row(folder, emu, theory_cfg[hz], sched, hz, d)
            sweep = results.setdefault(f"{sched}_{hz:g}", {"schedule": sched, "cycle_hz": hz, "delays": []})
            sweep["delays"].append(row)
            _progress(f"[{n}/{len(runs)}] {sched} {hz:g} Hz, +{d} cycles ({d * 1e3 / hz:g} ms): |z| measured "
                      f"{_z(row['measured_pole'])}, theory {_z(row.get('theory_pole_at_step'))} at the step's E, Q "
                      f"({row['theory_pole']:.4f} at E_cmd, Q_cmd)"
                      f"{', lost' if row['lost'] else ''}"
                      f"{'' if row['valid'] else _misses(row)}"
                      f" ({time.perf_counter() - t0:.0f} s elapsed)")
        for key, res in results.items():
            sched, hz = res["schedule"], res["cycle_hz"]
            extra = 1 if sched == "realtime" else 0
            res["theory_first_unstable_d"] = budget.first_unstable(pll[hz], extra)
            # a real-time run whose answers missed their tick more often than the lock criterion allows had
            # another delay than d + 1 cycles (a held command is a cycle older): not a point of the sweep
            valid = [r for r in res["delays"] if r["valid"]]
            res["invalid_runs"] = [r["d"] for r in res["delays"] if not r["valid"]]
            lost = [r["d"] for r in valid if r["lost"]]
            res["measured_first_unstable_d"] = min(lost) if lost else None
            gap = None if not lost else abs(res["measured_first_unstable_d"] - res["theory_first_unstable_d"])
            res["agrees_within_one_cycle"] = None if gap is None else gap <= 1
        loops = {f"{hz:g}": [{"loop": lp.name, "gain_per_cycle": lp.a,
                              "critical_delay_cycles": budget.critical_delay(lp),
                              "critical_delay_ms": budget.critical_delay(lp) * 1e3 / hz,
                              "first_unstable_d_lockstep": budget.first_unstable(lp, 0),
                              "first_unstable_d_realtime": budget.first_unstable(lp, 1)}
                             for lp in budget.loops(theory_cfg[hz])] for hz in rates}
        report = {"firmware": args.firmware or "reference controller (hrg-controller)",
                  "bus": {k: v for k, v in checked.bus_cfg.items() if k != "can_filters"},
                  "step": {"dphi_deg": BUDGET_STEP_DEG, "at_s": BUDGET_STEP_S, "run_s": BUDGET_RUN_S},
                  "theory": loops, "sweeps": results,
                  "max_missing_fraction": MAX_MISSING,
                  "agrees_within_one_cycle": all(r["agrees_within_one_cycle"] is not False for r in results.values())
                  and any(r["agrees_within_one_cycle"] for r in results.values()),
                  "wall_s": time.perf_counter() - t0}
        wire = wire_times(checked.bus_cfg, args.dbc)
        if wire is not None:  # the frames' own time on the wire, of each cycle (real time: of the answer's slack)
            wire["loop_share_of_cycle"] = {f"{hz:g}": {k: v * 1e-6 * hz for k, v in wire["loop_us"].items()}
                                           for hz in rates}
            report["wire"] = wire
        write_json(out / "budget.json", report)
        from ..plots import plot_budget
        plot_budget(report, {hz: pll[hz] for hz in rates}, out / "budget.png")
    print(format_budget(report, out), file=sys.stderr)
    return EXIT_OK


def _misses(row: dict[str, Any]) -> str:
    return f", {100 * row['missing_fraction']:.0f} % deadline misses (not counted)"


def _z(v) -> str:
    return "-" if v is None else f"{v:.4f}"


def _budget_row(folder: Path, emu: dict, cfg: dict[str, Any], sched: str, hz: float, d: int) -> dict[str, Any]:
    """One run of the sweep: the PLL's measured decay after the step, the theory's at the commanded operating
    point and at the one the step met (the cold start moves E and Q within seconds), and whether the loop
    lost lock: dphi out of the linear range at any time of the run, or the step not decayed by its end."""
    D = d + (1 if sched == "realtime" else 0)
    design = budget.fast_pole(budget.loops(cfg)[0], D)
    row: dict[str, Any] = {"d": d, "D": D, "delay_ms": d * 1e3 / hz, "theory_pole": design,
                           "theory_settling_ms": budget.settling_cycles(design) * 1e3 / hz,
                           "error": emu.get("error"), "firmware_status": emu.get("firmware_status"),
                           "measured_pole": None, "lost": True, "valid": True}
    try:
        tr = np.load(folder / "emulator_trace.npz")
    except OSError:
        return row
    k0 = round(BUDGET_STEP_S * hz)
    dphi = tr["dphi"]
    f = emu.get("frames") or {}
    answered = (emu.get("cycles") or 0) - f.get("startup_unanswered", 0)
    share = f.get("missing", 0) / answered if sched == "realtime" and answered > 0 else None
    at_step = budget.fast_pole(budget.loops(cfg, float(tr["E"][k0 - 1]), float(tr["Q"][k0 - 1]))[0], D)
    rho = budget.measured_pole(dphi, k0, D)
    left = bool(np.max(np.abs(dphi)) > budget.LINEAR_RAD)
    decayed = bool(np.max(np.abs(dphi[-BUDGET_TAIL_CYCLES:] - dphi[k0 - 1])) < 0.5 * math.radians(BUDGET_STEP_DEG))
    row.update(measured_pole=rho, theory_pole_at_step=at_step, E_at_step=float(tr["E"][k0 - 1]),
               Q_at_step=float(tr["Q"][k0 - 1]), max_dphi_deg=math.degrees(float(np.max(np.abs(dphi)))),
               decayed=decayed, lost=left or not decayed or (rho is not None and rho >= 1.0),
               measured_settling_ms=budget.settling_cycles(rho) * 1e3 / hz if rho is not None else None,
               missing_fraction=share, valid=share is None or share <= MAX_MISSING)
    return row


def format_budget(r: dict[str, Any], out: Path) -> str:
    rows = [f"{PROG} --budget: {r['firmware']}; PLL first unstable added delay [cycles], measured vs theory:"]
    for res in r["sweeps"].values():
        verdict = {True: "agree within one cycle", False: "DISAGREE", None: "no valid unstable run"}
        rows.append(f"  {res['schedule']:8s} {res['cycle_hz']:5g} Hz: measured {res['measured_first_unstable_d']}, "
                    f"theory {res['theory_first_unstable_d']} -> {verdict[res['agrees_within_one_cycle']]}"
                    + (f" (not counted, > {100 * MAX_MISSING:g} % deadline misses: d = {res['invalid_runs']})"
                       if res["invalid_runs"] else ""))
    for hz, loops in r["theory"].items():
        rows.append(f"  theory at {hz} Hz, critical delay: " + ", ".join(
            f"{lp['loop']} {lp['critical_delay_cycles']:.1f} cycles ({lp['critical_delay_ms']:.3g} ms)"
            for lp in loops))
    w = r.get("wire")
    if w:
        rows.append(f"  wire time at {w['bitrate'] / 1e6:g} / {w['data_bitrate'] / 1e6:g} Mbit/s: pickoff + forcer "
                    f"{w['loop_us']['min']:.1f}-{w['loop_us']['max']:.1f} us a cycle, " + ", ".join(
                        f"{100 * x['min']:.0f}-{100 * x['max']:.0f} % of the {hz} Hz cycle"
                        for hz, x in w["loop_share_of_cycle"].items()))
    rows.append(f"  {out / 'budget.json'}, {out / 'budget.png'}")
    return "\n".join(rows)
