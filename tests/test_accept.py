"""hrg_wire.accept.accept: the E2E check, freshness and decoding both nodes put a frame through, and an
undecodable payload rejected and counted by the port (Port.reject)."""

from __future__ import annotations

import can
import cantools

from hrg_wire import e2e
from hrg_wire.accept import UNDECODABLE, accept
from hrg_wire.contract import Codec, Contract
from hrg_wire.port import RX_SAMPLES, Port

NONCE = 0x1234


def _port(contract: Contract) -> tuple[Port, can.BusABC]:
    bus = can.Bus(interface="virtual", channel=f"accept-{id(contract)}")
    return Port(bus, contract, (contract.pickoff,), (contract.forcer,)), bus


def _forcer(contract: Contract, echo: int) -> can.Message:
    return contract.forcer.encode({"CounterEcho": echo, "Fxc": 1.5, "Fxs": -2.0, "Fyc": 0.25, "Fys": 0.0,
                                   "NcoFreqOffset": 0.01})


def test_a_fresh_frame_is_decoded_a_repeated_one_refused():
    sender, receiver = Contract.load(), Contract.load()
    sender.bind_run(NONCE)
    receiver.bind_run(NONCE)
    port, bus = _port(receiver)
    try:
        msg = _forcer(sender, 7)
        status, v = accept(port, receiver.forcer, msg)
        assert status == e2e.OK and v["CounterEcho"] == 7 and v["Fxc"] == 1.5
        assert accept(port, receiver.forcer, msg) == (e2e.REPEATED, None)   # the same frame again: no new data
        receiver.forcer.receiver.take(msg.data)   # the side took it (accept does not)
        status, v = accept(port, receiver.forcer, _forcer(sender, 8))
        assert status == e2e.OK and v["CounterEcho"] == 8
        assert receiver.forcer.receiver.counts[e2e.OK] == 2 and receiver.forcer.receiver.counts[e2e.REPEATED] == 1
        assert port.rejected() == 0
    finally:
        bus.shutdown()


def test_another_runs_frame_is_refused():
    sender, receiver = Contract.load(), Contract.load()
    sender.bind_run(NONCE)
    receiver.bind_run(NONCE + 1)
    port, bus = _port(receiver)
    try:
        assert accept(port, receiver.forcer, _forcer(sender, 0)) == (e2e.ERROR, None)
        assert port.rejected() == 0  # an E2E error is the E2E check's count, not the port's
    finally:
        bus.shutdown()


def test_an_undecodable_payload_is_rejected_by_the_port():
    """A payload the codec cannot decode (cantools refuses it; the bundled DBC's byte-aligned layout
    decodes every payload of the right length) is counted ``undecodable`` with its sample."""
    db = cantools.database.load_string(
        'VERSION ""\nBU_: A B\nBO_ 1 M: 8 A\n SG_ X : 0|64@1- (1,0) [0|0] "" B\n', strict=False)
    codec = Codec(db.get_message_by_name("M"))

    class NoE2E:  # the codec's E2E check, passing: only the decoding is under test
        @staticmethod
        def fresh(data, status):
            return True

    codec.check = lambda msg: e2e.OK
    codec.receiver = NoE2E()
    port, bus = _port(Contract.load())
    try:
        msg = can.Message(arbitration_id=1, is_extended_id=False, data=b"\x00" * 4)  # 4 bytes, the DBC says 8
        assert accept(port, codec, msg) == (UNDECODABLE, None)
        assert port.rx[UNDECODABLE] == 1 and port.rejected() == 1
        assert port.rx_samples[0]["kind"] == UNDECODABLE
        assert port.rx_samples[0]["error"] == "m payload does not decode" and port.rx_samples[0]["length"] == 4
    finally:
        bus.shutdown()


def test_reject_describes_only_the_first_samples():
    port, bus = _port(Contract.load())
    try:
        for i in range(RX_SAMPLES + 5):
            port.reject("unknown_id", can.Message(arbitration_id=i, data=b"\x01"))
        port.reject("undecodable", None, "OSError: gone")
        assert port.rx["unknown_id"] == RX_SAMPLES + 5 and port.rx["undecodable"] == 1
        assert len(port.rx_samples) == RX_SAMPLES and port.rx_samples[-1]["id"] == RX_SAMPLES - 1
    finally:
        bus.shutdown()
