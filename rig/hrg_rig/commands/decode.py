"""``hrg-run decode LOG``: a bus log as the physical signals of each control cycle, and the loops plot.

Any log python-can reads (:mod:`hrg_node.recording`: the project's ``--log`` files, ``candump -L`` output,
``python -m can.logger`` output), decoded with the DBC: per cycle the pickoff sample (Cx, Sx, Cy, Sy and
E, Q, Li, theta -- tracked -- and delta-phi, as :mod:`hrg_wire.conventions` and docs/firmware.md section 3
define them) and the firmware's answer to it (Fxc, Fxs, Fyc, Fys, NcoFreqOffset, and the pattern-frame
forces f_as, f_qc, f_qs rotated back by the sample's theta).  Writes ``OUT/signals.csv`` (one row per cycle,
units in the header; an unanswered cycle has empty answer cells), ``OUT/signals.npz`` (the same columns,
the trace names of ``emulator_trace.npz`` where they mean the same: t, E, Q, Li, theta and dphi in rad) and
``OUT/loops.png`` (:func:`hrg_rig.plots.plot_loops`).  CSV, not Parquet: a table of ~20 numeric columns
needs no column store, and pyarrow (~40 MB) would be the project's largest dependency for it.

Time: ``t_s`` is the cycle times the cycle period (``--cycle-hz``, default the DBC's pickoff cycle time), the
simulated time of a lock-step run; ``log_time_s`` is the sample frame's time stamp in the log.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from hrg_node import preflight
from hrg_node.cli import EXIT_OK, OutputError, add_scenario_arguments
from hrg_node.recording import cycles, read_log
from hrg_wire import conventions
from hrg_wire.contract import Contract

PROG = "hrg-run decode"
COLUMNS = (("cycle", ""), ("t_s", "s"), ("log_time_s", "s"), ("Cx", ""), ("Sx", ""), ("Cy", ""), ("Sy", ""),
           ("E", ""), ("Q", ""), ("Li", ""), ("theta_deg", "deg"), ("dphi_deg", "deg"),
           ("Fxc", "1/s^2"), ("Fxs", "1/s^2"), ("Fyc", "1/s^2"), ("Fys", "1/s^2"), ("nco_hz", "Hz"),
           ("f_as", "1/s^2"), ("f_qc", "1/s^2"), ("f_qs", "1/s^2"), ("answer_log_time_s", "s"))


def add_parser(sub) -> None:
    p = sub.add_parser("decode", help="a bus log (the project's, candump -L's, python-can's) as physical signals "
                       "per cycle (CSV) and the loops plot",
                       description="Decode a bus log with the DBC into the physical signals of each control "
                       "cycle: OUT/signals.csv, OUT/signals.npz, OUT/loops.png.")
    p.add_argument("log", metavar="LOG", help="bus log, format by extension as python-can reads it (.blf, .asc, "
                   ".log = candump -L, .csv, .trc, .mf4, ...)")
    p.add_argument("--out", default="out/decode", metavar="DIR", help="output folder (default out/decode)")
    add_scenario_arguments(p, scenario=None, overrides=None)
    p.add_argument("--cycle-hz", type=float, metavar="HZ", help="control rate of the recorded run (default: the "
                   "DBC's pickoff cycle time)")
    p.set_defaults(run=run_decode)


def decode(frames, contract: Contract, cycle_hz: float) -> dict[str, np.ndarray]:
    """Per cycle of a log's frames, every column of :data:`COLUMNS` (NaN where a cycle has no answer)."""
    rec = cycles(frames, contract)
    ks = sorted(rec.samples)
    cols: dict[str, list[float]] = {name: [] for name, _ in COLUMNS}
    theta = 0.0
    for i, k in enumerate(ks):
        msg, v = rec.samples[k]
        s = conventions.slow_variables(v["Cx"], v["Sx"], v["Cy"], v["Sy"])
        raw = conventions.pattern_angle(s)
        theta = raw if i == 0 else conventions.track_angle(raw, theta)
        row = {"cycle": k, "t_s": k / cycle_hz, "log_time_s": msg.timestamp, "Cx": v["Cx"], "Sx": v["Sx"],
               "Cy": v["Cy"], "Sy": v["Sy"], "E": s.E, "Q": s.Q, "Li": s.Li, "theta_deg": math.degrees(theta),
               "dphi_deg": math.degrees(conventions.phase_error(s))}
        answer = rec.answers.get(k)
        if answer is not None:
            m, f = answer
            f_as, f_qc, f_qs = conventions.pattern_forces(theta, f["Fxc"], f["Fxs"], f["Fyc"], f["Fys"])
            row.update(Fxc=f["Fxc"], Fxs=f["Fxs"], Fyc=f["Fyc"], Fys=f["Fys"], nco_hz=f["NcoFreqOffset"],
                       f_as=f_as, f_qc=f_qc, f_qs=f_qs, answer_log_time_s=m.timestamp)
        for name, _ in COLUMNS:
            cols[name].append(row.get(name, math.nan))
    return {name: np.asarray(vals, float) for name, vals in cols.items()}


def write_csv(path: Path, table: dict[str, np.ndarray]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([f"{name} [{unit}]" if unit else name for name, unit in COLUMNS])
        for row in zip(*(table[name] for name, _ in COLUMNS)):
            w.writerow(["" if x != x else (int(x) if i == 0 else repr(float(x))) for i, x in enumerate(row)])


def run_decode(args: argparse.Namespace) -> int:
    contract = Contract.load(args.dbc)
    hz = args.cycle_hz if args.cycle_hz is not None else 1e6 / (contract.pickoff.cycle_us or 500.0)
    if not (hz > 0 and math.isfinite(hz)):
        raise OutputError(f"--cycle-hz must be > 0, got {args.cycle_hz:g}")
    out = Path(args.out)
    preflight.check_output_dir(out, "--out")
    frames = read_log(args.log)
    table = decode(frames, contract, hz)
    if not len(table["cycle"]):
        raise OutputError(f"{args.log}: no {contract.pickoff.name} frame with a right CRC in {len(frames)} frames")
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "signals.csv", table)
    trace = {**table, "t": table["t_s"], "theta": np.radians(table["theta_deg"]),
             "dphi": np.radians(table["dphi_deg"])}
    np.savez_compressed(out / "signals.npz", **trace)
    answered = int(np.isfinite(table["Fxc"]).sum())
    span = float(table["log_time_s"][-1] - table["log_time_s"][0])
    summary: dict[str, Any] = {"config": {"scenario": {"run.cycle_hz": hz, "run.mode": f"log {Path(args.log).name}"},
                                          "bus": {"interface": "log"}},
                               "sim_s": float(table["t_s"][-1] - table["t_s"][0]), "wall_s": span}
    from ..plots import plot_loops
    plot_loops(out / "signals.npz", summary, out / "loops.png", source="pickoff signals (decoded log)")
    print(f"{PROG}: {len(frames)} frames, {len(table['cycle'])} cycles ({answered} answered) at {hz:g} Hz -> "
          f"{out / 'signals.csv'}, {out / 'loops.png'}", file=sys.stderr)
    return EXIT_OK
