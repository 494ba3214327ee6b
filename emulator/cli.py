"""``hrg-emulator``: the HRG plant and its electronics as a CAN node."""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from hrg_wire import scenario
from hrg_wire.bus import open_bus
from hrg_wire.cli import EXIT_FAULT, EXIT_OK, add_node_arguments, check_logger, guarded, open_logger, write_json
from hrg_wire.contract import Contract

from .config import SCHEMA, electronics_params, plant_params, rate_rad_s, resolve_emulator
from .gyro import GyroEmulator
from .node import EmulatorNode, stderr_progress

PROG = "hrg-emulator"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="HRG resonator and electronics emulator on a CAN bus: "
                                "sends demodulated pickoff frames, applies forcer frames (DBC contract).")
    add_node_arguments(p)
    p.add_argument("--help-keys", action="store_true", help="list the scenario keys this node reads")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.help_keys:
        print(scenario.describe(SCHEMA))
        return EXIT_OK
    return guarded(PROG, lambda: _run(args))


def build_gyro(cfg: dict) -> tuple[GyroEmulator, object]:
    gyro = GyroEmulator(plant_params(cfg), electronics_params(cfg), 1.0 / cfg["run.cycle_hz"], rate_rad_s(cfg),
                        seed=cfg["electronics.seed"])
    state = gyro.initial_state(cfg["plant.initial.E"], cfg["plant.initial.Q"],
                               math.radians(cfg["plant.initial.theta_deg"]),
                               math.radians(cfg["plant.initial.dphi_deg"]))
    return gyro, state


def _run(args: argparse.Namespace) -> int:
    cfg = resolve_emulator(scenario.load(args.scenario, args.overrides))
    contract = Contract.load(args.dbc)
    if args.check:
        check_logger(args.log)
        return EXIT_OK
    gyro, state = build_gyro(cfg)
    logger = open_logger(args.log)
    bus = open_bus(args)
    try:
        node = EmulatorNode(bus, contract, gyro, state, cfg, logger, None if args.quiet else stderr_progress)
        results = node.run()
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
