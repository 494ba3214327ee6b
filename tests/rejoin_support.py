"""What the rejoin tests of the example firmwares share (tests/test_firmware_c.py, tests/test_firmware_py.py):
stopping a firmware in the middle of a run, once the run is well under way."""

from __future__ import annotations

import subprocess
import time

import can

from hrg_wire.contract import Contract


def wait_for_answer(bus: can.BusABC, counter_echo: int, timeout_s: float = 120.0) -> None:
    """Listen on ``bus`` until a forcer frame answers pickoff ``counter_echo`` or a later one (AssertionError
    after ``timeout_s``)."""
    forcer = Contract.load().forcer
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = bus.recv(1.0)
        if (msg is not None and msg.arbitration_id == forcer.frame_id and len(msg.data) == forcer.message.length
                and forcer.message.decode(msg.data)["CounterEcho"] >= counter_echo):
            return
    raise AssertionError(f"no answer to pickoff {counter_echo} within {timeout_s} s")


def stop_after_answer(rig, firmware: subprocess.Popen, counter_echo: int, timeout_s: float = 120.0) -> None:
    """Listen on the rig's bus until a forcer frame answers pickoff ``counter_echo``, then SIGTERM
    ``firmware`` (so that it is stopped in the middle of the run, however slow the host is)."""
    bus = can.Bus(**rig.bus_config)
    try:
        wait_for_answer(bus, counter_echo, timeout_s)
    finally:
        bus.shutdown()
    firmware.terminate()


def rejoin_status(sent_before: int, max_delta: int = 3) -> str:
    """The E2E status the electronics give a restarted firmware's first forcer frame (E2E counter 0) after
    ``sent_before`` frames of the stopped one (the last with counter sent_before - 1): WRONGSEQUENCE unless
    0 happens to be 0 .. max_delta ahead of it (4 in 256 runs)."""
    delta = (0 - (sent_before - 1)) % 256
    return "repeated" if delta == 0 else "wrong_sequence" if delta > max_delta else "ok"
