"""The reference controller's receive rules (hrg_controller.node): replayed and extreme pickoffs, forged
status frames and an old run's DONE frames are never used, each counted; the lock-step run is unchanged bit for
bit."""

from __future__ import annotations

import time

import can
import numpy as np

from hrg_wire import e2e
from hrg_wire.contract import DEFAULT_DBC, MODE_DONE, MODE_SAFE, Contract

from conftest import run_inprocess
from frames_support import RUN, STATUS, assert_same_run, pickoff_counter, run_nonce, spoil_crc
from frames_support import clean  # noqa: F401 (fixture)


# -- 2. random, extreme or replayed pickoff frames destroyed the loop --------------------------------------
class Replayer:
    """A third node replaying genuine frames it recorded ``lag`` cycles earlier (valid CRC, old counters),
    and sending extreme pickoff values re-encoded with a fresh E2E counter but a spoiled CRC."""

    def __init__(self, lag: int = 50, until_cycle: int = 1600):
        self.lag, self.until = lag, until_cycle
        self.replayed = self.forged = 0

    def __call__(self, bus, stop):
        history: list[can.Message] = []
        forge = Contract.load(DEFAULT_DBC).pickoff
        while not stop.is_set():
            msg = bus.recv(timeout=0.05)
            if msg is None:
                continue
            k = pickoff_counter(msg)
            if k is None:
                continue
            if k >= self.until:
                return
            history.append(msg)
            if len(history) > self.lag:
                bus.send(history[-1 - self.lag])  # the frame of lag cycles ago, byte for byte
                self.replayed += 1
            extreme = forge.encode({"Counter": k + 1, "Cx": 2.1, "Sx": -2.1, "Cy": 2.1, "Sy": -2.1})
            bus.send(can.Message(arbitration_id=extreme.arbitration_id, data=spoil_crc(forge, bytearray(extreme.data)),
                                 is_extended_id=False, is_fd=True, bitrate_switch=True))
            self.forged += 1


def test_replayed_and_extreme_pickoffs_are_never_used(clean):
    rep = Replayer()
    emu, ctl, tr = got = run_inprocess(RUN, third=rep)
    assert_same_run(got, clean)
    assert rep.replayed > 1000 and rep.forged > 1000
    e = ctl["frames"]["e2e"]["HRG_PICKOFF"]
    assert e["error"] == rep.forged                   # the extreme ones: CRC spoiled
    # the replays: old E2E counters (WRONGSEQUENCE), or, two replays in a row, a counter that looks new to the
    # E2E check but an old cycle counter (replayed)
    assert e["wrong_sequence"] + ctl["frames"]["replayed"] >= rep.replayed
    assert emu["frames"]["foreign_own_id"] == rep.replayed + rep.forged  # the emulator saw its ids used


# -- 3. a random HRG_STATUS (SAFE, DONE) from a third node ended the controller ---------------------------
def genuine_done(bus) -> bool:
    """Whether the frames waiting on ``bus`` hold a genuine (CRC right) DONE status frame."""
    o = STATUS.e2e_offset_byte
    while (msg := bus.recv(timeout=0)) is not None:
        if (msg.arbitration_id == STATUS.frame_id and len(msg.data) == STATUS.message.length
                and msg.data[3] & 0x0F == MODE_DONE and e2e.received_crc(msg.data, o) == e2e.crc(msg.data, o, STATUS.data_id)):
            return True
    return False


def test_forged_status_frames_do_not_end_the_run(clean):
    sent = {"n": 0}

    def forger(bus, stop):
        rng = np.random.default_rng(3)
        while not stop.is_set() and sent["n"] < 200 and not genuine_done(bus):
            for mode in (MODE_SAFE, MODE_DONE):
                data = bytearray(rng.bytes(STATUS.message.length))
                data[3] = mode   # Mode in the low nibble of byte 3, as hrg.dbc lays it out
                bus.send(can.Message(arbitration_id=STATUS.frame_id, data=spoil_crc(STATUS, data), is_fd=True,
                                     bitrate_switch=True, is_extended_id=False))
                sent["n"] += 1
            time.sleep(0.002)

    emu, ctl, tr = got = run_inprocess(RUN, third=forger)
    assert_same_run(got, clean)
    # every forged frame the controller read was rejected; the two of the forger's last round may arrive after
    # the genuine DONE it ended on (the forger stops when it sees that DONE)
    assert sent["n"] - 2 <= ctl["frames"]["e2e"]["HRG_STATUS"]["error"] <= sent["n"] and sent["n"] > 50
    assert ctl["cycles"] == clean[1]["cycles"]   # it served every cycle, and ended on the genuine DONE


def test_an_old_runs_done_frames_do_not_end_a_run(clean):
    """The three DONE frames of an earlier run (another run nonce), replayed in the middle of this one."""
    done: list[can.Message] = []

    def recorder(bus, stop):
        while not stop.is_set():
            msg = bus.recv(timeout=0.05)
            if msg is not None and run_nonce(msg) is not None and STATUS.decode(msg)["Mode"] == MODE_DONE:
                done.append(msg)

    run_inprocess({**RUN, "run.duration_s": 0.2}, third=recorder)
    assert len(done) == 3

    def replayer(bus, stop):
        while not stop.is_set():
            msg = bus.recv(timeout=0.05)
            if msg is not None and pickoff_counter(msg) == 1000:
                for m in done:
                    bus.send(m)
                return

    emu, ctl, tr = got = run_inprocess(RUN, third=replayer)
    assert_same_run(got, clean)
    assert ctl["frames"]["foreign_run"] == 3 and ctl["cycles"] == clean[1]["cycles"]
    assert ctl["electronics_status"]["Mode"] == MODE_DONE and ctl["electronics_status"]["RunNonce"] == emu["run_nonce"]
