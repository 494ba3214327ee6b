"""``hrg-controller``: the reference gyro controller as a CAN node."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from hrg_wire import scenario
from hrg_wire.bus import open_bus
from hrg_wire.cli import EXIT_FAULT, EXIT_OK, add_node_arguments, check_logger, guarded, open_logger, write_json
from hrg_wire.contract import Contract

from .config import SCHEMA, controller_params, resolve_controller
from .node import ControllerNode

PROG = "hrg-controller"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Reference HRG controller (Pi & Bang 2013, eq. 15 PI "
                                "loops and pattern-angle hold) on a CAN bus, frames per the DBC contract.")
    add_node_arguments(p)
    p.add_argument("--help-keys", action="store_true", help="list the scenario keys this node reads")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.help_keys:
        print(scenario.describe(SCHEMA))
        return EXIT_OK
    return guarded(PROG, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    cfg = resolve_controller(scenario.load(args.scenario, args.overrides))
    contract = Contract.load(args.dbc)
    if args.check:
        check_logger(args.log)
        return EXIT_OK
    logger = open_logger(args.log)
    bus = open_bus(args)
    try:
        node = ControllerNode(bus, contract, controller_params(cfg), cfg, logger)
        results = node.run()
        results["config"] = cfg
    finally:
        bus.shutdown()
        if logger is not None:
            logger.stop()
    if args.results:
        write_json(args.results, results)
    if args.trace:
        np.savez_compressed(args.trace, **node.trace.arrays())
    if results["error"]:
        print(f"{PROG}: error: {results['error']}", file=sys.stderr)
        return EXIT_FAULT
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
