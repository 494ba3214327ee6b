"""The emulator's schedules (emulator/hrg_emulator/schedule.py).  Real time: the start handshake, what it counts
as start-up, missing and late.  A firmware killed and restarted in the middle of a run takes up the stream
(docs/firmware.md, section 4, "Rejoining"): in lock-step from the emulator's re-sends (each a new frame, after a
status frame with the run nonce), in real time from the running stream; the run ends 0 in both.  Two processes
on localbus, as a firmware team runs them by hand."""

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import uuid

import can
import pytest

from hrg_emulator.config import build_gyro
from hrg_emulator.config import resolve_emulator
from hrg_emulator.node import EmulatorNode
from hrg_wire.contract import Contract

from rejoin_support import wait_for_answer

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


@pytest.mark.realtime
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


@pytest.mark.realtime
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


@pytest.mark.realtime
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


EMULATOR = [sys.executable, "-m", "hrg_emulator"]


CONTROLLER = [sys.executable, "-m", "hrg_controller"]


@pytest.mark.parametrize("mode,duration_s", [("lockstep", 40.0),
                                             pytest.param("realtime", 6.0, marks=pytest.mark.realtime)])
def test_a_killed_and_restarted_firmware_rejoins_and_the_run_ends_0(tmp_path, mode, duration_s):
    channel = f"rejoin-{uuid.uuid4().hex[:8]}"
    bus = ["-i", "localbus", "-c", channel]
    sets = ["--set", f"run.mode={mode}", "--set", f"run.duration_s={duration_s}", "--set", "run.require_lock=false"]
    listener = can.Bus(interface="localbus", channel=channel, fd=True)
    emu = subprocess.Popen([*EMULATOR, *bus, *sets, "--quiet", "--results", str(tmp_path / "emu.json")],
                           stderr=subprocess.PIPE, text=True)
    first = subprocess.Popen([*CONTROLLER, *bus, *sets, "--quiet"], stderr=subprocess.DEVNULL)
    second = None
    try:
        # kill the firmware once it has answered 2000 cycles (1 s simulated), whatever the host's load
        wait_for_answer(listener, 2000, 120.0)
        listener.shutdown()
        assert emu.poll() is None, "the run ended before the firmware was killed: lengthen it"
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        second = subprocess.Popen([*CONTROLLER, *bus, *sets, "--quiet", "--results", str(tmp_path / "ctl.json")],
                                  stderr=subprocess.PIPE, text=True)
        emu_err = emu.communicate(timeout=300)[1]
        ctl_err = second.communicate(timeout=60)[1]
    finally:
        listener.shutdown()
        for p in (emu, first, second):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert emu.returncode == 0, emu_err
    assert second.returncode == 0, ctl_err
    e, c = json.loads((tmp_path / "emu.json").read_text()), json.loads((tmp_path / "ctl.json").read_text())
    assert e["error"] is None and e["cycles"] == round(duration_s * 2000)
    assert c["run_nonce"] == e["run_nonce"] and c["error"] is None
    # the restarted firmware served the rest of the run, not all of it: it joined in the middle
    assert 0 < c["cycles"] < e["cycles"] - 1000, (c["cycles"], e["cycles"])
    if mode == "lockstep":
        # the emulator re-sent the cycle the first firmware left unanswered until the second one answered it
        # (that answer's E2E counter, 0, is as a rule WRONGSEQUENCE, and the answer to the next re-send OK; in
        # 4 of 256 runs, where 0 follows the killed firmware's last counter, the first answer is taken)
        assert e["frames"]["resent"] >= 1
    else:
        assert e["frames"]["missing"] > 0   # the command was held while no firmware ran
