"""What the tests that run both bus nodes in one process share (tests/test_compiled.py,
tests/test_receive_compiled.py, tests/test_noise.py): a lock-step run of the emulator and the controller in two
threads of this process, and every frame the emulator's port logged."""

from __future__ import annotations

import itertools
import os
import threading
from typing import Any, Callable

import can

from hrg_controller.config import controller_params, resolve_controller
from hrg_controller.node import ControllerNode
from hrg_emulator.config import build_gyro, resolve_emulator
from hrg_emulator.node import EmulatorNode
from hrg_wire.contract import DEFAULT_DBC, Contract

_channels = itertools.count()


class Frames(can.Listener):
    """Every frame the emulator's port logs (sent and received): the payloads per message id, in order."""

    def __init__(self):
        self.by_id: dict[int, list[bytes]] = {}

    def on_message_received(self, msg: can.Message) -> None:
        self.by_id.setdefault(msg.arbitration_id, []).append(bytes(msg.data))


def lockstep_pair(flat: dict, interface: str = "virtual", dbc=DEFAULT_DBC,
                  check: Callable[[ControllerNode, EmulatorNode], None] | None = None,
                  **bus_kwargs: Any) -> tuple[dict[int, list[bytes]], dict, dict]:
    """Both nodes of scenario ``flat`` on a channel of their own of ``interface``, the controller in a thread.

    :param flat: the scenario's keys (lock-step unless it says otherwise)
    :param interface: the python-can interface, opened twice with ``bus_kwargs``
    :param dbc: the contract
    :param check: called with the two nodes once built, before they run
    :returns: the frames by id, the emulator's results, the controller's results
    """
    channel = f"hrg-pair-{os.getpid()}-{next(_channels)}"
    emu_cfg, ctl_cfg = resolve_emulator(flat), resolve_controller(flat)
    emu_bus = can.Bus(interface=interface, channel=channel, **bus_kwargs)
    ctl_bus = can.Bus(interface=interface, channel=channel, **bus_kwargs)
    frames = Frames()
    try:
        ctl = ControllerNode(ctl_bus, Contract.load(dbc), controller_params(ctl_cfg), ctl_cfg)
        gyro, state = build_gyro(emu_cfg)
        emu = EmulatorNode(emu_bus, Contract.load(dbc), gyro, state, emu_cfg, frames)
        if check is not None:
            check(ctl, emu)
        box = {}
        th = threading.Thread(target=lambda: box.update(r=ctl.run()), daemon=True)
        th.start()
        emu_results = emu.run()
        emu.port.flush_log()
        th.join(timeout=60)
        assert not th.is_alive()
    finally:
        emu_bus.shutdown()
        ctl_bus.shutdown()
    return frames.by_id, emu_results, box["r"]
