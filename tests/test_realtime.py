"""Real-time schedule of the emulator node: the start handshake, what it counts as start-up, missing and late."""

import itertools
import os
import threading

import can
import pytest

from hrg_emulator.config import build_gyro
from hrg_emulator.config import resolve_emulator
from hrg_emulator.node import EmulatorNode
from hrg_wire.contract import Contract

_channels = itertools.count()


def run_with_scripted_controller(flat: dict, answer) -> dict:
    """The emulator node in real time against a scripted controller on a virtual bus: for each pickoff
    counter k it sends the forcer frames echoing the counters ``answer(k)`` returns (none, k, k twice, an
    older one...)."""
    channel = f"hrg-rt-test-{os.getpid()}-{next(_channels)}"
    cfg = resolve_emulator(flat)
    emu_bus, ctl_bus = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    contract = Contract.load()
    stop = threading.Event()

    def controller():
        while not stop.is_set():
            msg = ctl_bus.recv(0.05)
            if msg is None or msg.arbitration_id != contract.pickoff.frame_id:
                continue
            for echo in answer(int(contract.pickoff.decode(msg)["Counter"])):
                ctl_bus.send(contract.forcer.encode({"CounterEcho": echo, "Fxc": 0.0, "Fxs": 0.0, "Fyc": 0.0,
                                                     "Fys": 0.0, "NcoFreqOffset": 0.0}))

    th = threading.Thread(target=controller, daemon=True)
    th.start()
    try:
        gyro, state = build_gyro(cfg)
        return EmulatorNode(emu_bus, contract, gyro, state, cfg).run()
    finally:
        stop.set()
        th.join(5)
        emu_bus.shutdown()
        ctl_bus.shutdown()


def test_the_clock_starts_at_the_first_answer_then_counts_misses_and_late_answers():
    """The controller ignores the first 5 copies of pickoff 0 (its process still starting): the electronics
    re-send it until the 6th is answered, and only then start the clock, so no tick goes unanswered for the
    start.  Then it never answers pickoffs 150 and 151, answers pickoff 200 twice and, with pickoff 250,
    pickoff 240 once more: ticks 151 and 152 are missing, the repeat and the old answer late."""
    copies_of_0 = itertools.count()

    def answer(k):
        if k == 0:
            return [] if next(copies_of_0) < 5 else [0]
        if k in (150, 151):
            return []
        return {200: [200, 200], 250: [250, 240]}.get(k, [k])

    r = run_with_scripted_controller({"run.mode": "realtime", "run.cycle_hz": 200.0, "run.duration_s": 2.0,
                                      "run.resend_timeout_ms": 10.0}, answer)
    f = r["frames"]
    assert r["error"] is None and r["cycles"] == 400
    assert f["resent_startup"] >= 5 and f["startup_unanswered"] == 0
    assert f["missing"] >= 2 and f["late"] >= 2
    # the scripted controller answers within its 5 ms cycle: a handful of misses on a loaded host, not tens
    assert f["missing"] < 40, f
    assert r["latency"]["answered"] <= r["latency"]["sent"] - 1  # cycle 0, the handshake, is not timed


def test_without_a_handshake_the_ticks_before_the_first_answer_are_start_up():
    """Cycle 0 silent (the electronics off the bus from the start, 0.1 s): no handshake, the clock starts at
    once; the ticks before the controller's first answer are counted apart, not as misses."""
    r = run_with_scripted_controller({"run.mode": "realtime", "run.cycle_hz": 200.0, "run.duration_s": 1.0,
                                      "faults.inject": [{"fault": "silence", "from_s": 0.0, "to_s": 0.1}]},
                                     lambda k: [k])
    f = r["frames"]
    assert r["error"] is None and r["cycles"] == 200
    assert f["resent_startup"] == 0 and 1 <= f["startup_unanswered"] < 40
    assert f["missing"] < 40, f


@pytest.mark.parametrize("interface", ["virtual", "localbus"])
def test_polling_receive_waits_out_its_timeout(interface):
    """Port.recv(poll=True) asks the bus again and again without waiting: a frame arriving 20 ms later is
    still received (the tries do not end the wait); with no frame it returns None after its timeout."""
    from hrg_wire.port import Port
    contract = Contract.load()
    channel = f"hrg-rt-test-{os.getpid()}-{next(_channels)}"
    a, b = can.Bus(interface=interface, channel=channel), can.Bus(interface=interface, channel=channel)
    try:
        port = Port(a, contract, (contract.pickoff,), (contract.forcer,))
        frame = contract.forcer.encode({"CounterEcho": 1, "Fxc": 0.0, "Fxs": 0.0, "Fyc": 0.0, "Fys": 0.0,
                                        "NcoFreqOffset": 0.0})
        timer = threading.Timer(0.02, b.send, (frame,))
        timer.start()
        got = port.recv(10.0, poll=True)
        timer.join()
        assert got is not None and got[0] is contract.forcer
        assert port.recv(0.004, poll=True) is None
    finally:
        a.shutdown()
        b.shutdown()
