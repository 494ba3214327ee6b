"""What the tests of the nodes' receive rules share (tests/test_port.py, tests/test_controller_node.py,
tests/test_emulator_node.py, tests/test_faults.py): the lock-step run they compare with, the check that a run is
that run bit for bit, and a third node's view of the frames on the bus."""

from __future__ import annotations

import can
import numpy as np
import pytest

from hrg_wire import e2e
from hrg_wire.contract import DEFAULT_DBC, Contract

from conftest import run_inprocess


RUN = {"run.duration_s": 1.0}


CONTRACT = Contract.load(DEFAULT_DBC)


PICKOFF, FORCER, STATUS, TELEMETRY = (CONTRACT.pickoff, CONTRACT.forcer, CONTRACT.status, CONTRACT.telemetry)


def assert_same_run(got, ref):
    (emu, ctl, tr), (remu, rctl, rtr) = got, ref
    assert emu["error"] is None and ctl["error"] is None, (emu["error"], ctl["error"])
    assert emu["cycles"] == remu["cycles"] and ctl["cycles"] == rctl["cycles"]
    assert emu["final"] == remu["final"]
    for key in ("E", "Q", "theta", "dphi", "Fxc", "Fys", "nco_hz"):
        assert np.array_equal(tr[key], rtr[key]), key


def pickoff_counter(msg: can.Message) -> int | None:
    """The cycle counter of a genuine pickoff frame seen on the bus, else None."""
    if msg.arbitration_id != PICKOFF.frame_id or msg.is_extended_id or len(msg.data) != PICKOFF.message.length:
        return None
    return int(PICKOFF.decode(msg)["Counter"])


def run_nonce(msg: can.Message) -> int | None:
    """The RunNonce of a genuine status frame seen on the bus (any node may read it: it is no secret, it binds
    frames to the run), else None."""
    if msg.arbitration_id != STATUS.frame_id or msg.is_extended_id or not STATUS.crc_ok(msg.data):
        return None
    return int(STATUS.decode(msg)["RunNonce"])


def pickoffs_with_last_forcer(bus, stop, until_cycle: int, seen: dict | None = None):
    """For a third node: (k, the last genuine forcer frame seen) for each pickoff frame k seen, until cycle
    ``until_cycle`` or ``stop``; ``seen["nonce"]``: the run nonce of the status frames seen."""
    last = None
    seen = {} if seen is None else seen
    while not stop.is_set():
        msg = bus.recv(timeout=0.05)
        if msg is None:
            continue
        nonce = run_nonce(msg)
        if nonce is not None:
            seen["nonce"] = nonce
            continue
        if msg.arbitration_id == FORCER.frame_id and not msg.is_extended_id:
            last = msg
            continue
        k = pickoff_counter(msg)
        if k is None or last is None:
            continue
        if k >= until_cycle:
            return
        yield k, last


def spoil_crc(codec, data: bytearray) -> bytearray:
    """``data`` with a CRC that is certainly wrong for ``codec``'s Data ID."""
    o = codec.e2e_offset_byte
    if e2e.received_crc(data, o) == e2e.crc(data, o, codec.data_id):
        data[o] ^= 0x01
    return data


@pytest.fixture(scope="module")
def clean():
    """The reference: the same lock-step run with nobody else on the bus."""
    return run_inprocess(RUN)
