"""``hrg-run dbc-report``: worst-case bus load of a DBC at its declared cycle times, and its headroom for a
scenario (:mod:`hrg_wire.busload`, :mod:`hrg_wire.headroom`, :mod:`hrg_wire.quantisation`)."""

from __future__ import annotations

import argparse
import json
import math
import sys

from hrg_emulator.config import resolve_emulator
from hrg_node import scenario, sizing, table1
from hrg_node.cli import EXIT_OK, EXIT_USAGE, add_scenario_arguments, scenario_from_namespace
from hrg_wire import busload, headroom, quantisation
from hrg_wire.contract import Contract

from ..pair import PROG, resolve_controllers


def add_parser(sub) -> None:
    rep = sub.add_parser("dbc-report", help="worst-case bus load of a DBC, and its headroom for a scenario",
                         description="Bits per frame with worst-case stuffing and the bus load at the DBC's "
                         "cycle times (GenMsgCycleTimeUs, else GenMsgCycleTime); then, per signal, what the "
                         "scenario puts on it against its range and step (headroom), and the cycle counters. "
                         "Exit 2 if a signal or counter cannot carry the scenario.")
    rep.add_argument("dbc", nargs="?", metavar="DBC", help="DBC file (default: the bundled hrg.dbc)")
    rep.add_argument("--cycle-hz", type=float, metavar="HZ",
                     help="control rate to assume for the pickoff and forcer frames instead of the DBC's "
                     f"({scenario.CYCLE_HZ_RANGE[0]:g}..{scenario.CYCLE_HZ_RANGE[1]:g} Hz, as run.cycle_hz)")
    rep.add_argument("--nominal-bitrate", type=int, metavar="BIT/S", help="default: the DBC's Baudrate")
    rep.add_argument("--data-bitrate", type=int, metavar="BIT/S", help="default: the DBC's BaudrateCANFD")
    rep.add_argument("--json", action="store_true", help="print the report as JSON")
    add_scenario_arguments(rep, scenario="scenario whose values the signals must carry (headroom; default: "
                           "Table 1)", dbc=None)  # the DBC is the positional argument
    rep.set_defaults(run=dbc_report)


def dbc_report(args: argparse.Namespace) -> int:
    flat = scenario_from_namespace(args)
    emu_cfg = resolve_emulator(flat)
    ctl_cfg = resolve_controllers({"": flat})[""]
    contract = Contract.load(args.dbc)
    values = sizing.run_values(emu_cfg, ctl_cfg)
    rows, counters = headroom.report(contract, values), headroom.counter_problems(contract)
    override = None
    if args.cycle_hz is not None:
        lo, hi = scenario.CYCLE_HZ_RANGE  # the control rates a run can have (run.cycle_hz)
        if not lo <= args.cycle_hz <= hi:
            print(f"{PROG}: error: --cycle-hz must be within {lo:g}..{hi:g} Hz (run.cycle_hz's range), got "
                  f"{args.cycle_hz:g}", file=sys.stderr)
            return EXIT_USAGE
        us = 1e6 / args.cycle_hz
        override = {contract.pickoff.name: us, contract.forcer.name: us}
    try:
        report = busload.bus_load_report(contract.db, args.nominal_bitrate, args.data_bitrate, override)
    except ValueError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    report["quantisation_drift_deg_h"] = drift = quantisation.drift_bound_deg_h(
        contract, E=table1.E_CMD, Q=0.0, omega=2 * math.pi * table1.OMEGA_HZ, split=2 * math.pi * table1.SPLIT_HZ)
    report["headroom"] = {"signals": rows, "counter_problems": counters}
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(busload.format_report(report))
        print(f"wire quantisation, worst-case pattern-angle drift at Table 1 (E=0.1): pickoff LSB "
              f"{drift['pickoff_lsb']:g} -> {drift['pickoff_deg_h']:.4f} deg/h, forcer LSB {drift['forcer_lsb']:g} -> "
              f"{drift['forcer_deg_h']:.4f} deg/h, total {drift['total_deg_h']:.4f} deg/h")
        print("what the scenario puts on each signal (headroom = range / need):")
        print(headroom.format_report(rows, counters))
    headroom.check(contract, values)  # the first signal that cannot carry the run: one error line, exit 2
    return EXIT_OK
