"""A node's end of the bus (hrg_wire.port): whatever a bus yields, the port returns only frames the node can use
and counts the rest by kind; random frames at 3000/s in process and malformed datagrams over udp_multicast
change nothing and are all counted; a node's own echoes are told from a foreign frame on its id; frames reach
the log after answering."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
from can.interfaces.udp_multicast.utils import pack_message
from hypothesis import given, settings, strategies as st

from hrg_node.bus import free_udp_port
from hrg_node.scenario import _toml_value as toml_value
from hrg_wire.contract import DEFAULT_DBC, STATUS_COUNTERS, Contract
from hrg_wire.port import RX_KINDS, Port

from conftest import run_inprocess
from frames_support import FORCER, PICKOFF, RUN, STATUS, TELEMETRY, assert_same_run, pickoff_counter, spoil_crc
from frames_support import clean  # noqa: F401 (fixture)


UDP_GROUP = "239.74.163.2"  # python-can's UdpMulticastBus.DEFAULT_GROUP_IPv4


HARNESS = [sys.executable, "-m", "hrg_rig.harness"]


OWN = {"emulator": (PICKOFF, STATUS), "controller": (FORCER, TELEMETRY)}


TAKES = {"emulator": (FORCER, TELEMETRY), "controller": (PICKOFF, STATUS)}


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
    assert s["cycles"] == r["cycles"]
    assert s["final"] == r["final"]  # lock-step over udp_multicast: bit for bit the clean run
    for node in ("emulator", "controller"):
        f = s["frames"][node]
        assert f["undecodable"] >= n // 3 * 0.98, (node, f)
        heard = sum(f[k] for k in RX_KINDS) + sum(v["error"] for v in f["e2e"].values())
        # every datagram counted once, by kind, so all came while both nodes ran (a loopback datagram is lost
        # only when a socket buffer overflows: 2 % allowed)
        assert 0.98 * sent <= heard <= sent, (node, heard, sent, f)
    samples = json.loads((out / "emulator.json").read_text())["rx_samples"]
    assert samples and all(x["kind"] in RX_KINDS for x in samples)
    assert any(x["kind"] == "undecodable" and x["error"] for x in samples)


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


# -- no frame crashes the receive path -------------------------------------------------------------------
CONTRACT = Contract.load(DEFAULT_DBC)


IDS = [c.frame_id for c in CONTRACT.codecs.values()]


frame_strategy = st.builds(
    dict,
    arbitration_id=st.one_of(st.sampled_from(IDS), st.integers(0, 0x7FF), st.integers(0, (1 << 29) - 1)),
    is_extended_id=st.booleans(),
    is_fd=st.booleans(),
    is_error_frame=st.booleans(),
    is_remote_frame=st.booleans(),
    data=st.binary(max_size=64),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(frame_strategy, min_size=1, max_size=20))
def test_port_returns_only_usable_frames_and_counts_the_rest(specs):
    channel = f"hyp-{id(specs)}"
    a, b = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    try:
        port = Port(a, CONTRACT, (CONTRACT.pickoff, CONTRACT.status), (CONTRACT.forcer, CONTRACT.telemetry))
        sent = 0
        for spec in specs:
            spec = dict(spec)
            if not spec["is_extended_id"]:
                spec["arbitration_id"] &= 0x7FF
            if not spec["is_fd"]:
                spec["data"] = spec["data"][:8]
            if spec["is_remote_frame"]:
                spec.update(is_fd=False, data=b"", is_error_frame=False)
            try:
                msg = can.Message(**spec, check=True)
            except ValueError:
                continue  # python-can refuses to build it: not a frame any bus could carry
            b.send(msg)
            sent += 1
        taken = 0
        while (got := port.recv(0.0)) is not None:
            codec, msg = got
            assert codec in (CONTRACT.forcer, CONTRACT.telemetry)
            assert msg.arbitration_id == codec.frame_id and not msg.is_extended_id and msg.is_fd
            assert len(msg.data) == codec.message.length and not msg.is_error_frame and not msg.is_remote_frame
            taken += 1
        assert taken + sum(port.rx[k] for k in RX_KINDS) == sent
    finally:
        a.shutdown()
        b.shutdown()


def test_port_logs_received_frames_after_answering_and_on_stop(tmp_path):
    """Sent and received frames reach the log in time-stamp order, marked Tx or Rx, at the latest when the
    logger is stopped (off the lock-step critical path)."""
    from hrg_node.runtime import flush_before_stop
    from hrg_wire.port import Port
    c = Contract.load()
    channel = f"bench-port-{id(tmp_path)}"
    a, b = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    try:
        logger = can.Logger(str(tmp_path / "log.asc"))
        port = Port(a, c, (c.pickoff,), (c.forcer,), logger)
        flush_before_stop(logger, port)  # as the nodes do (hrg_node.runtime)
        pick = c.pickoff.encode({"Counter": 1, "Cx": 0.1, "Sx": 0.0, "Cy": 0.0, "Sy": 0.0})
        force = c.forcer.encode({"CounterEcho": 1, "Fxc": 1.0, "Fxs": 2.0, "Fyc": 3.0, "Fys": 4.0,
                                 "NcoFreqOffset": 0.5})
        port.send(pick)
        b.recv(1.0)
        b.send(force)
        b.send(force)
        assert port.recv(1.0)[0] is c.forcer
        port.send(pick)                       # sent after b sent its second forcer frame
        assert port.recv(1.0)[0] is c.forcer  # read last, but stamped before that pickoff
        logger.stop()
    finally:
        a.shutdown()
        b.shutdown()
    logged = list(can.LogReader(str(tmp_path / "log.asc")))
    assert [m.arbitration_id for m in logged] == [c.pickoff.frame_id, c.forcer.frame_id, c.forcer.frame_id,
                                                  c.pickoff.frame_id]
    assert [m.is_rx for m in logged] == [False, True, True, False]
    assert all(b.timestamp >= a.timestamp for a, b in zip(logged, logged[1:]))
    from hrg_wire.port import RX_KINDS
    assert port.counts() == {"sent": 2, "tx_dropped": 0, "received": 2, "echo": 0, **dict.fromkeys(RX_KINDS, 0)}
