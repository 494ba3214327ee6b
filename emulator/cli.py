"""``hrg-emulator``: the HRG plant and its electronics as a CAN node."""

from __future__ import annotations

import math
import sys

from hrg_node.cli import node_main

from .carrier import CarrierGyroEmulator, CarrierState
from .config import SCHEMA, electronics_params, plant_params, rate_profile, resolve_emulator, samples_per_cycle
from .gyro import GyroEmulator, GyroState
from .node import EmulatorNode, stderr_progress
from .runner import finish_controller_check, start_controller_check

PROG = "hrg-emulator"
DESCRIPTION = ("HRG resonator and electronics emulator on a CAN bus: sends demodulated pickoff frames, applies "
               "forcer frames (DBC contract).")


def build_gyro(cfg: dict) -> tuple[GyroEmulator | CarrierGyroEmulator, GyroState | CarrierState]:
    """The gyro core of ``plant.model`` and its initial state."""
    h = 1.0 / cfg["run.cycle_hz"]
    if cfg["plant.model"] == "carrier":
        gyro = CarrierGyroEmulator(plant_params(cfg), electronics_params(cfg), h, samples_per_cycle(cfg),
                                   rate_profile(cfg), seed=cfg["electronics.seed"], adc_lsb=cfg["electronics.adc_lsb"])
    else:
        gyro = GyroEmulator(plant_params(cfg), electronics_params(cfg), h, rate_profile(cfg),
                            seed=cfg["electronics.seed"])
    state = gyro.initial_state(cfg["plant.initial.E"], cfg["plant.initial.Q"],
                               math.radians(cfg["plant.initial.theta_deg"]),
                               math.radians(cfg["plant.initial.dphi_deg"]))
    return gyro, state


def make_node(bus, contract, cfg, logger, quiet, commands=None):
    gyro, state = build_gyro(cfg)
    return EmulatorNode(bus, contract, gyro, state, cfg, logger, None if quiet else stderr_progress, commands)


def controller_keys(flat: dict):
    """The scenario's controller keys as the controller resolves them: the commands a run is judged by.
    ``hrg-controller --check-each`` (a subprocess: the emulator imports nothing of hrg_controller) is started
    now, beside the run, so that its answer is there when the run ends; the returned function waits for it."""
    check = start_controller_check({"": flat})
    return lambda: finish_controller_check(check)[""]


def main(argv: list[str] | None = None) -> int:
    raw: dict = {}  # the scenario as given: its controller keys are the commands the lock verdict judges by

    def resolve(flat: dict) -> dict:
        raw.clear()
        raw.update(flat)
        return resolve_emulator(flat)

    def make(bus, contract, cfg, logger, quiet):
        return make_node(bus, contract, cfg, logger, quiet, controller_keys(raw))
    return node_main(PROG, DESCRIPTION, SCHEMA, resolve, make, argv)


if __name__ == "__main__":
    sys.exit(main())
