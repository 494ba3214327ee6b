"""Issue "Trustworthy under bad, forged and replayed frames": each numbered defect of the issue, and the fuzz
run of its "Done when".

In-process runs (``run_inprocess``, python-can's lossless virtual bus) carry a third node that injects
frames, so that every injected frame can be accounted for exactly; the udp_multicast runs (two processes, as
``hrg-run loop`` starts them) add raw datagrams, which only an IP bus can carry.  Lock-step is
deterministic, so "nothing was applied" is checked as: the final state and the traces equal the clean run's
bit for bit.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from hrg_node.bus import free_udp_port
from hrg_node.scenario import _toml_value as toml_value
from hrg_wire import e2e
from hrg_wire.contract import DEFAULT_DBC, FAULT_REPLAYED, MODE_DONE, MODE_SAFE, STATUS_COUNTERS, Contract
from hrg_wire.port import RX_KINDS

from conftest import run_inprocess

UDP_GROUP = "239.74.163.2"  # python-can's UdpMulticastBus.DEFAULT_GROUP_IPv4

HARNESS = [sys.executable, "-m", "hrg_rig.harness"]
RUN = {"run.duration_s": 1.0}
CONTRACT = Contract.load(DEFAULT_DBC)
PICKOFF, FORCER, STATUS, TELEMETRY = (CONTRACT.pickoff, CONTRACT.forcer, CONTRACT.status, CONTRACT.telemetry)
OWN = {"emulator": (PICKOFF, STATUS), "controller": (FORCER, TELEMETRY)}
TAKES = {"emulator": (FORCER, TELEMETRY), "controller": (PICKOFF, STATUS)}


@pytest.fixture(scope="module")
def clean():
    """The reference: the same lock-step run with nobody else on the bus."""
    return run_inprocess(RUN)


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


# -- the fuzz run of "Done when" ---------------------------------------------------------------------------
def random_frame(rng: np.random.Generator) -> can.Message:
    """One frame of a random kind: error, remote, unknown 11-bit id, a contract id as 29-bit id, classic
    frame on a contract id, wrong length, right layout with a random payload (its CRC made wrong)."""
    codec = [PICKOFF, FORCER, STATUS, TELEMETRY][rng.integers(4)]
    kind = rng.integers(7)
    fd = dict(is_fd=True, bitrate_switch=True, is_extended_id=False)
    if kind == 0:
        return can.Message(arbitration_id=int(rng.integers(0x800)), is_error_frame=True, **fd)
    if kind == 1:
        return can.Message(arbitration_id=codec.frame_id, is_extended_id=False, is_remote_frame=True, dlc=8)
    if kind == 2:
        ids = {c.frame_id for c in (PICKOFF, FORCER, STATUS, TELEMETRY)}
        arb = int(rng.integers(0x800))
        while arb in ids:
            arb = int(rng.integers(0x800))
        return can.Message(arbitration_id=arb, data=rng.bytes(int(rng.choice([0, 8, 24, 64]))), **fd)
    if kind == 3:
        return can.Message(arbitration_id=codec.frame_id, data=rng.bytes(codec.message.length),
                           **{**fd, "is_extended_id": True})
    if kind == 4:
        return can.Message(arbitration_id=codec.frame_id, is_extended_id=False, data=rng.bytes(int(rng.integers(9))))
    if kind == 5:
        n = int(rng.choice([n for n in (8, 12, 16, 20, 24, 32, 48, 64) if n != codec.message.length]))
        return can.Message(arbitration_id=codec.frame_id, data=rng.bytes(n), **fd)
    return can.Message(arbitration_id=codec.frame_id, data=spoil_crc(codec, bytearray(rng.bytes(codec.message.length))),
                       **fd)


def expected_kind(msg: can.Message, node: str) -> str:
    """How ``node`` must classify ``msg`` (the rules of hrg_wire.port, restated from its documentation)."""
    if msg.is_error_frame:
        return "error_frame"
    if msg.is_remote_frame:
        return "remote_frame"
    if not msg.is_extended_id and msg.arbitration_id in {c.frame_id for c in OWN[node]}:
        return "foreign_own_id"
    codec = next((c for c in TAKES[node] if c.frame_id == msg.arbitration_id and not msg.is_extended_id), None)
    if codec is None:
        return "unknown_id"
    if not msg.is_fd:
        return "wrong_format"
    if len(msg.data) != codec.message.length:
        return "wrong_length"
    return f"e2e:{codec.name}"


class Fuzzer:
    """A third node: random frames at ``rate_hz`` (wall clock) until it has seen pickoff ``until_cycle``, so
    that the nodes have taken all of them before the run ends."""

    def __init__(self, rate_hz: float, until_cycle: int, seed: int = 7):
        self.rate_hz, self.until = rate_hz, until_cycle
        self.rng = np.random.default_rng(seed)
        self.sent: list[can.Message] = []

    def __call__(self, bus: can.BusABC, stop: threading.Event) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.perf_counter()
        seen = 0
        while not stop.is_set() and seen < self.until:
            msg = bus.recv(timeout=0.0)
            while msg is not None:
                c = pickoff_counter(msg)
                seen = max(seen, c or 0)
                msg = bus.recv(timeout=0.0)
            frame = random_frame(self.rng)
            bus.send(frame)
            self.sent.append(frame)
            next_t += period
            time.sleep(max(next_t - time.perf_counter(), 0.0))


def test_random_frames_at_3000_per_s_change_nothing_and_are_all_counted(clean):
    fuzz = Fuzzer(rate_hz=3000.0, until_cycle=1600)
    got = run_inprocess(RUN, third=fuzz)
    assert_same_run(got, clean)
    assert len(fuzz.sent) > 300  # the run lasts > 0.1 s of wall time
    emu, ctl, _ = got
    for node, res in (("emulator", emu), ("controller", ctl)):
        want = {k: 0 for k in RX_KINDS}
        e2e_errors: dict[str, int] = {}
        for m in fuzz.sent:
            kind = expected_kind(m, node)
            if kind.startswith("e2e:"):
                e2e_errors[kind[4:]] = e2e_errors.get(kind[4:], 0) + 1
            else:
                want[kind] += 1
        assert {k: res["frames"][k] for k in RX_KINDS} == want, node
        for name, n in e2e_errors.items():
            assert res["frames"]["e2e"][name]["error"] == n, (node, name)
        assert sum(want.values()) + sum(e2e_errors.values()) == len(fuzz.sent)
    # HRG_STATUS carries the emulator's counts: the controller saw them (last status before DONE)
    status = ctl["electronics_status"]
    for name, sig in STATUS_COUNTERS:
        assert status[sig] == min(emu["status_counters"][name], 65535), sig


# -- 1. one malformed datagram crashed both nodes ----------------------------------------------------------
def _udp_run(tmp_path: Path, name: str, port: int, sets: dict, env=None):
    out = tmp_path / name
    cmd = [*HARNESS, "loop", "--out", str(out), "-i", "udp_multicast", "-c", UDP_GROUP, "--bus-kwargs",
           f"port={port}", "--set", "run.require_lock=false"]
    for k, v in sets.items():
        cmd += ["--set", f"{k}={toml_value(v)}"]
    return out, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env={**os.environ, **(env or {})})


def _send_datagrams(port: int, datagrams: list[bytes], until: threading.Event, every_s: float = 0.002,
                    count: int | None = None) -> int:
    """Send the datagrams round robin to the run's group (TTL 0: they never leave the host), every
    ``every_s`` on average, until ``until`` is set or ``count`` are sent; the number sent."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    n = 0
    next_t = time.perf_counter()
    try:
        while not until.is_set() and (count is None or n < count):
            s.sendto(datagrams[n % len(datagrams)], (UDP_GROUP, port))
            n += 1
            next_t += every_s
            time.sleep(max(next_t - time.perf_counter(), 0.0))
    finally:
        s.close()
    return n


def _wait_for_forcer(port: int, timeout: float = 60.0) -> None:
    """Return once a forcer frame is on the run's bus: both nodes run."""
    bus = can.Bus(interface="udp_multicast", channel=UDP_GROUP, port=port, hop_limit=0, fd=True)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                msg = bus.recv(0.5)
            except can.CanError:
                continue
            if msg is not None and msg.arbitration_id == FORCER.frame_id:
                return
        raise AssertionError("the run never started")
    finally:
        bus.shutdown()


def test_malformed_datagrams_and_random_frames_at_3000_per_s_are_counted_and_change_nothing(tmp_path):
    """Over udp_multicast (two processes): a mix of datagrams that are no python-can frame at all, a frame
    python-can refuses (id 0xFFF as an 11-bit id) and the random frames of the fuzz run, 1500 of them at
    3000/s while both nodes run."""
    sets = {"run.duration_s": 20.0}
    ref_out, ref = _udp_run(tmp_path, "clean", free_udp_port(), sets)
    _, err = ref.communicate(timeout=600)
    assert ref.returncode == 0, err
    port = free_udp_port()
    rng = np.random.default_rng(11)
    bad_id = can.Message(arbitration_id=0xFFF, is_extended_id=False, data=bytes(8), check=False)
    garbage = [b"not msgpack at all", b"\x81\xa3foo\xa3bar", pack_message(bad_id), b""]
    n = 1500
    datagrams = [garbage[i % 4] if i % 3 == 0 else pack_message(random_frame(rng)) for i in range(n)]
    out, proc = _udp_run(tmp_path, "fuzzed", port, sets)
    _wait_for_forcer(port)
    sent = _send_datagrams(port, datagrams, threading.Event(), 1 / 3000, count=n)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    r = json.loads((ref_out / "summary.json").read_text())
    assert s["cycles"] == r["cycles"] and s["wall_s"] > 1.0   # the datagrams all came while both ran
    assert s["final"] == r["final"]  # lock-step over udp_multicast: bit for bit the clean run
    for node in ("emulator", "controller"):
        f = s["frames"][node]
        assert f["undecodable"] >= n // 3 * 0.98, (node, f)
        heard = sum(f[k] for k in RX_KINDS) + sum(v["error"] for v in f["e2e"].values())
        # every datagram counted once, by kind (a loopback datagram is lost only when a socket buffer
        # overflows: 2 % allowed)
        assert 0.98 * sent <= heard <= sent, (node, heard, sent, f)
    samples = json.loads((out / "emulator.json").read_text())["rx_samples"]
    assert samples and all(x["kind"] in RX_KINDS for x in samples)
    assert any(x["kind"] == "undecodable" and x["error"] for x in samples)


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


# -- 5. ids compared by number; a foreign frame on an own id; stale frames not in HRG_STATUS ----------------
def test_extended_id_foreign_own_id_and_stale_frames_are_told_apart(clean):
    sent = {"ext": 0, "own": 0}

    def third(bus, stop):
        while not stop.is_set() and sent["ext"] < 300:
            msg = bus.recv(timeout=0.05)
            if msg is None or msg.arbitration_id != FORCER.frame_id:
                continue
            # a genuine forcer frame's bytes, on the 29-bit id 0x00000110
            bus.send(can.Message(arbitration_id=FORCER.frame_id, is_extended_id=True, data=msg.data, is_fd=True))
            # the same on the 11-bit pickoff id: a frame on the emulator's own id from someone else
            bus.send(can.Message(arbitration_id=PICKOFF.frame_id, data=bytes(PICKOFF.message.length), is_fd=True,
                                 is_extended_id=False))
            sent["ext"] += 1
            sent["own"] += 1

    emu, ctl, _ = got = run_inprocess(RUN, third=third)
    assert_same_run(got, clean)
    assert emu["frames"]["unknown_id"] == sent["ext"] > 100
    assert emu["frames"]["foreign_own_id"] == sent["own"]
    assert ctl["frames"]["unknown_id"] == sent["ext"]   # the controller does not take a 29-bit id either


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


def test_a_counter_frozen_for_a_second_is_survived():
    """faults.inject freeze_counter on the pickoff for 1 s (version 1 deadlocked past 255 cycles: the clean
    re-send carried the frozen counter); each frozen cycle goes on with its re-send, a new frame."""
    base = {"run.duration_s": 2.5, "run.resend_timeout_ms": 1.0}
    ref = run_inprocess(base)
    emu, ctl, tr = got = run_inprocess({**base, "faults.inject": [
        {"fault": "freeze_counter", "frame": "pickoff", "from_s": 1.0, "to_s": 2.0}]})
    assert_same_run(got, ref)
    # each of the 2000 frozen frames is REPEATED or behind the frame taken last, and its cycle goes on with the
    # re-send; now and then (as the re-sends move the E2E counter round) a frozen counter lands 1..3 ahead of
    # the frame taken last: a genuine frame, taken without a re-send
    assert 1900 <= emu["frames"]["resent"] <= 2000 and ctl["frames"]["e2e"]["HRG_PICKOFF"]["repeated"] >= 1


# -- 6. SIGTERM or SIGHUP to hrg-run left the nodes running ----------------------------------------------
def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if text.encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def _start_long_run(out: Path) -> subprocess.Popen:
    proc = subprocess.Popen([*HARNESS, "loop", "--out", str(out), "--set", "run.duration_s=600"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    for line in proc.stderr:  # wait until the emulator runs (it prints its bus)
        if line.startswith("hrg-emulator: bus"):
            break
    time.sleep(1.0)
    return proc


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_signals_stop_the_nodes_and_write_an_interrupted_summary(tmp_path, sig):
    out = tmp_path / "run"
    proc = _start_long_run(out)
    assert len(_processes_mentioning(str(out))) == 3  # hrg-run and its two nodes
    proc.send_signal(sig)
    rest = proc.stderr.read()
    proc.wait(timeout=60)
    assert proc.returncode == 130, rest
    assert "Traceback" not in rest
    deadline = time.monotonic() + 10
    while _processes_mentioning(str(out)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _processes_mentioning(str(out)) == []
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] == signal.Signals(sig).name
    assert 0 < s["cycles"] < 600 * 2000
    emu = json.loads((out / "emulator.json").read_text())
    assert emu["interrupted"]


# -- 7. two runs shared one --out; CAN_INTERFACE=udp_multicast chose no private port (localbus: channel) ---
def test_a_second_run_on_the_same_out_is_refused(tmp_path):
    out = tmp_path / "run"
    first = _start_long_run(out)
    try:
        t0 = time.monotonic()
        second = subprocess.run([*HARNESS, "loop", "--out", str(out), "--set", "run.duration_s=1"],
                                capture_output=True, text=True, timeout=60)
        assert second.returncode == 2
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and "another hrg-run" in lines[0] and f"pid {first.pid}" in lines[0], lines
        assert time.monotonic() - t0 < 10
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=60)
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["scenario"]["run.duration_s"] == 600  # the first run's, untouched


@pytest.mark.parametrize("env, key, shared", [
    ({"CAN_INTERFACE": "udp_multicast"}, "port", 43113),           # python-can's default port
    ({"CAN_INTERFACE": "localbus", "CAN_CHANNEL": "shared"}, "channel", "shared"),
], ids=["udp_multicast", "localbus"])
def test_a_bus_named_by_environment_gets_a_private_channel(tmp_path, env, key, shared):
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        runs.append((out, subprocess.Popen([*HARNESS, "loop", "--out", str(out), "--set", "run.duration_s=1",
                                            "--set", "run.require_lock=false"], stderr=subprocess.PIPE, text=True,
                                           env={**os.environ, **env})))
    got = []
    for out, p in runs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        s = json.loads((out / "summary.json").read_text())
        if key == "port":
            assert s["config"]["bus"]["hop_limit"] == 0
        got.append(s["config"]["bus"][key])
        emu = json.loads((out / "emulator.json").read_text())
        assert emu["bus"][key] == s["config"]["bus"][key]  # the node records the bus it used
    assert got[0] != got[1] and shared not in got  # what the environment names is shared by all runs


# -- 8. a run that lost lock exited 0 --------------------------------------------------------------------
FAST_LOCK = {"run.duration_s": 10.0, "controller.startup_s": 1000.0, "controller.startup_gain": 30.0,
             "run.lock_window_s": 2.0}  # x30 gains: locked from 6.2 s on (measured)


def test_lost_lock_is_exit_code_4_and_said_in_the_summary(tmp_path):
    def run(name, sets):
        out = tmp_path / name
        cmd = [*HARNESS, "loop", "--out", str(out)]
        for k, v in sets.items():
            cmd += ["--set", f"{k}={toml_value(v)}"]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        return p, json.loads((out / "summary.json").read_text())

    p, s = run("locked", FAST_LOCK)
    assert p.returncode == 0, p.stderr
    assert s["lock"]["locked"] and s["lock"]["checks"] == {"E": True, "Q": True, "Li": True, "theta": True}
    # 20 cycles (10 ms) of command delay from 7 s: the PLL (~1000 1/s) cannot hold
    p, s = run("delayed", {**FAST_LOCK, "faults.inject": [{"fault": "delay", "frame": "forcer", "delay_cycles": 20,
                                                          "from_s": 7.0}]})
    assert p.returncode == 4, p.stderr
    assert not s["lock"]["locked"] and not s["lock"]["checks"]["Li"]
    assert "did not hold lock" in p.stderr


# -- 9. summary.json was not JSON ------------------------------------------------------------------------
def test_results_are_strict_json(tmp_path):
    out = tmp_path / "run"
    p = subprocess.run([*HARNESS, "loop", "--out", str(out), "--set", "run.duration_s=0.2",
                        "--set", "run.require_lock=false"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr

    def refuse(name):
        raise ValueError(f"non-JSON constant {name}")

    for name in ("summary.json", "emulator.json", "controller.json"):
        data = json.loads((out / name).read_text(), parse_constant=refuse)
        assert data
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["scenario"]["controller.theta_hold_until_s"] == "inf"


def test_own_echoes_are_known_after_a_backlog_and_taken_back_once():
    """On a bus that loops a node's frames back to it (here python-can's virtual bus with
    receive_own_messages, as udp_multicast always does): 300 frames sent before the node reads any (a node
    behind on a loaded host) are all its own echoes, the same frame sent twice comes back twice, and a third
    node replaying one of them after its echo is foreign."""
    from hrg_wire.port import Port
    c = Contract.load()
    channel = f"trust-echo-{os.getpid()}"
    a = can.Bus(interface="virtual", channel=channel, receive_own_messages=True)
    b = can.Bus(interface="virtual", channel=channel)
    try:
        port = Port(a, c, (c.pickoff,), (c.forcer,))
        frames = [c.pickoff.encode({"Counter": k, "Cx": 0.1, "Sx": 0.0, "Cy": 0.0, "Sy": 0.0}) for k in range(300)]
        for m in frames:
            port.send(m)
        port.send(frames[-1])                 # a lock-step re-send: byte for byte the last frame
        assert port.recv(0.2) is None         # every frame read back is an echo, none usable
        assert port.counts()["echo"] == 301 and port.counts()["foreign_own_id"] == 0
        b.send(frames[-1])                    # a replay of a frame whose echoes came back
        assert port.recv(0.2) is None
        assert port.counts()["echo"] == 301 and port.counts()["foreign_own_id"] == 1
    finally:
        a.shutdown()
        b.shutdown()
