"""``hrg-emulator``: the HRG plant and its electronics as a CAN node."""

from __future__ import annotations

import math
import sys

from hrg_wire.cli import node_main

from .config import SCHEMA, electronics_params, plant_params, rate_profile, resolve_emulator
from .gyro import GyroEmulator, GyroState
from .node import EmulatorNode, stderr_progress

PROG = "hrg-emulator"
DESCRIPTION = ("HRG resonator and electronics emulator on a CAN bus: sends demodulated pickoff frames, applies "
               "forcer frames (DBC contract).")


def build_gyro(cfg: dict) -> tuple[GyroEmulator, GyroState]:
    gyro = GyroEmulator(plant_params(cfg), electronics_params(cfg), 1.0 / cfg["run.cycle_hz"], rate_profile(cfg),
                        seed=cfg["electronics.seed"])
    state = gyro.initial_state(cfg["plant.initial.E"], cfg["plant.initial.Q"],
                               math.radians(cfg["plant.initial.theta_deg"]),
                               math.radians(cfg["plant.initial.dphi_deg"]))
    return gyro, state


def make_node(bus, contract, cfg, logger, quiet):
    gyro, state = build_gyro(cfg)
    return EmulatorNode(bus, contract, gyro, state, cfg, logger, None if quiet else stderr_progress)


def main(argv: list[str] | None = None) -> int:
    return node_main(PROG, DESCRIPTION, SCHEMA, resolve_emulator, make_node, argv)


if __name__ == "__main__":
    sys.exit(main())
