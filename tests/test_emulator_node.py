"""The emulator's receive rules (hrg_emulator.node): forged forcer frames are never applied, replayed ones reach
HRG_STATUS, genuine frames replayed a counter wrap later are never used; the lock-step run is unchanged bit for
bit."""

from __future__ import annotations

import can
import pytest

from hrg_wire import e2e
from hrg_wire.contract import DEFAULT_DBC, FAULT_REPLAYED, Contract

from conftest import run_inprocess
from frames_support import FORCER, PICKOFF, RUN, assert_same_run, pickoff_counter, pickoffs_with_last_forcer, spoil_crc
from frames_support import clean  # noqa: F401 (fixture)


# -- 4. a forcer frame with one flipped bit, arriving first, was applied ----------------------------------
class ForcerForger:
    """For each pickoff k: the genuine forcer frame of cycle k-1 with CounterEcho set to k and one bit of
    Fxc flipped, (a) with its CRC as it was (wrong now) and (b) protected again with its old E2E counter (a
    valid CRC on a REPEATED counter)."""

    def __init__(self, until_cycle: int = 1600):
        self.until = until_cycle
        self.sent = {"crc": 0, "counter": 0}

    def __call__(self, bus, stop):
        codec = Contract.load(DEFAULT_DBC).forcer
        seen = {}
        for k, last in pickoffs_with_last_forcer(bus, stop, self.until, seen):
            codec.bind(seen["nonce"])   # the forger knows the run: it read the nonce off a status frame
            v = codec.decode(last)
            data = bytearray(last.data)
            fxc = codec.message.get_signal_by_name("Fxc").start // 8
            echo = codec.message.get_signal_by_name("CounterEcho").start // 8
            data[echo:echo + 4] = k.to_bytes(4, "little")
            data[fxc + 1] ^= 0x04
            bus.send(can.Message(arbitration_id=FORCER.frame_id, data=spoil_crc(codec, bytearray(data)), is_fd=True,
                                 bitrate_switch=True, is_extended_id=False))
            bus.send(can.Message(arbitration_id=FORCER.frame_id, is_fd=True, bitrate_switch=True, is_extended_id=False,
                                 data=e2e.protect(bytearray(data), codec.e2e_offset_byte, codec.data_id,
                                                  v["E2eCounter"], seen["nonce"])))
            self.sent["crc"] += 1
            self.sent["counter"] += 1


def test_forged_forcer_frames_are_never_applied(clean):
    forger = ForcerForger()
    emu, ctl, tr = got = run_inprocess(RUN, third=forger)
    assert_same_run(got, clean)
    e = emu["frames"]["e2e"]["HRG_FORCER"]
    assert forger.sent["crc"] > 500
    assert e["error"] == forger.sent["crc"]
    # every forcer frame went through the E2E check: the genuine ones (one per cycle, and the controller's
    # re-sends) and both kinds of copy; the copies with a valid CRC carry the counter of the frame taken
    # last, which is never taken again (whatever the check says of it after a rewind: hrg_wire.e2e)
    genuine = ctl["cycles"] + ctl["frames"]["resent"]
    assert sum(e.values()) == genuine + forger.sent["crc"] + forger.sent["counter"]
    # the controller saw its own id used by someone else
    assert ctl["frames"]["foreign_own_id"] == forger.sent["crc"] + forger.sent["counter"]


def test_replayed_frames_reach_hrg_status(clean):
    """E2E-valid forcer frames (next counter, right CRC, the run's nonce) echoing another cycle: replayed, in
    HRG_STATUS, FaultFlags bit 6."""
    sent = {"n": 0}

    def third(bus, stop):
        codec = Contract.load(DEFAULT_DBC).forcer
        seen = {}
        for k, last in pickoffs_with_last_forcer(bus, stop, 1600, seen):
            data = bytearray(last.data)
            echo = codec.message.get_signal_by_name("CounterEcho").start // 8
            # a cycle the run never reaches (a valid frame echoing the awaited cycle would be a forgery E2E
            # cannot tell from the genuine one: hrg_wire.e2e)
            data[echo:echo + 4] = (k + 30000).to_bytes(4, "little")
            counter = (codec.decode(last)["E2eCounter"] + 1) % 256
            bus.send(can.Message(arbitration_id=FORCER.frame_id, is_fd=True, bitrate_switch=True, is_extended_id=False,
                                 data=e2e.protect(data, codec.e2e_offset_byte, codec.data_id, counter, seen["nonce"])))
            sent["n"] += 1

    emu, ctl, _ = got = run_inprocess(RUN, third=third)
    assert_same_run(got, clean)
    # each went through the E2E check: taken as fresh and then replayed, or (when it came after the genuine
    # frame of its cycle: the counter of the frame taken last) not fresh
    assert sum(emu["frames"]["e2e"]["HRG_FORCER"].values()) == ctl["cycles"] + ctl["frames"]["resent"] + sent["n"]
    assert sent["n"] > 500 and emu["frames"]["replayed"] > 100 and emu["frames"]["stale"] == 0
    assert emu["status_counters"]["replayed"] == emu["frames"]["replayed"]
    assert ctl["electronics_status"]["ReplayedFrames"] == emu["frames"]["replayed"]
    assert emu["fault_flags"] & FAULT_REPLAYED and ctl["electronics_status"]["FaultFlags"] & FAULT_REPLAYED


# -- freshness that outlives a counter (contract version 2) ----------------------------------------------
LONG = {"run.duration_s": 33.0, "run.nonce": 0x1A2B3C4D}   # 66000 cycles at 2 kHz: past 65536


@pytest.fixture(scope="module")
def clean_long():
    return run_inprocess(LONG)


class LateReplayer:
    """A third node that records the genuine frames of ``frame`` ("pickoff": two in a row; "forcer": one) at
    cycle ``at`` and replays them byte for byte when the pickoff of cycle ``at + lag`` goes by (a forcer frame:
    when the answer to the cycle before goes by, so that it comes before the genuine answer)."""

    def __init__(self, frame: str, at: int, lag: int):
        self.frame, self.at, self.lag = frame, at, lag
        self.replayed = 0

    def __call__(self, bus, stop):
        kept: list[can.Message] = []
        codec = PICKOFF if self.frame == "pickoff" else FORCER
        want = 2 if self.frame == "pickoff" else 1
        while not stop.is_set():
            msg = bus.recv(timeout=0.05)
            if msg is None:
                continue
            echo = None
            if msg.arbitration_id == FORCER.frame_id and not msg.is_extended_id:
                echo = int(FORCER.decode(msg)["CounterEcho"])
            if len(kept) < want and msg.arbitration_id == codec.frame_id and not msg.is_extended_id:
                if int(codec.decode(msg)["Counter"] if codec is PICKOFF else echo) >= self.at:
                    kept.append(msg)
                continue
            if (pickoff_counter(msg) if codec is PICKOFF else echo) == self.at + self.lag - (codec is FORCER):
                for m in kept:
                    bus.send(m)
                    self.replayed += 1
                return


@pytest.mark.parametrize("frame,lag", [("pickoff", 33_000), ("forcer", 65_536)])
def test_genuine_frames_replayed_a_counter_wrap_later_are_never_used(clean_long, frame, lag):
    """Two pickoffs 33 000 cycles later (the 16-bit Counter of version 1 took them as a jump ahead) and a
    forcer frame 65 536 cycles later (version 1's CounterEcho and E2E counter both wrapped: applied)."""
    rep = LateReplayer(frame, 100, lag)
    emu, ctl, tr = got = run_inprocess(LONG, third=rep)
    assert rep.replayed == (2 if frame == "pickoff" else 1)
    assert_same_run(got, clean_long)
    if frame == "pickoff":
        # the first is WRONGSEQUENCE to the E2E check, the second in sequence with it, but behind the Counter
        assert ctl["frames"]["replayed"] == 1 and ctl["frames"]["e2e"]["HRG_PICKOFF"]["wrong_sequence"] >= 1
    else:
        # before the genuine answer (as a rule), E2E says OK (its counter wrapped with the run's) and its
        # CounterEcho is 65 536 cycles behind: replayed, and the genuine answer after it repeats its E2E counter
        # (REPEATED to the check, new to the frame taken: taken); after the genuine answer (a thread switch may
        # let it through first) the replay is the REPEATED one: either way one more REPEATED than the clean run
        repeated = (emu["frames"]["e2e"]["HRG_FORCER"]["repeated"]
                    - clean_long[0]["frames"]["e2e"]["HRG_FORCER"]["repeated"])
        assert repeated == 1 and emu["frames"]["replayed"] in (0, 1)
        assert bool(emu["fault_flags"] & FAULT_REPLAYED) == (emu["frames"]["replayed"] == 1)
