"""AUTOSAR E2E profile 5 (hrg_wire/e2e.py): the CRC against independent implementations (cantools' and the
C reference in examples/e2e/), the check states, the take-as-new-data rule, error detection, the test
vectors of docs/firmware.md, and a receive path that no frame can crash (hypothesis)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import can
import pytest
from cantools.autosar.end_to_end import compute_profile5_crc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hrg_wire import e2e
from hrg_wire.contract import DEFAULT_DBC, Contract
from hrg_wire.port import RX_KINDS, Port

ROOT = Path(__file__).resolve().parents[1]
C_DIR = ROOT / "examples" / "e2e"
CODE = {e2e.OK: 0x00, e2e.NO_NEW_DATA: 0x01, e2e.ERROR: 0x07, e2e.REPEATED: 0x08, e2e.OK_SOME_LOST: 0x20,
        e2e.WRONG_SEQUENCE: 0x40}


def test_crc_is_crc16_ccitt_false():
    # the catalogue check value of CRC-16/CCITT-FALSE (AUTOSAR Crc_CalculateCRC16): "123456789" -> 0x29B1
    from binascii import crc_hqx
    assert crc_hqx(b"123456789", e2e.CRC_START) == 0x29B1


@given(st.binary(min_size=4, max_size=64), st.integers(0, 0xFFFF))
def test_crc_equals_cantools_profile5(payload, data_id):
    """cantools computes profile 5 with crccheck, independently of binascii (header at offset 0)."""
    assert e2e.crc(payload, 0, data_id) == compute_profile5_crc(payload, data_id)


@given(st.binary(min_size=3, max_size=64), st.data())
def test_protect_then_check_is_ok_and_any_burst_up_to_16_bits_is_an_error(payload, data):
    offset = data.draw(st.integers(0, len(payload) - 3))
    data_id = data.draw(st.integers(0, 0xFFFF))
    frame = e2e.protect(bytearray(payload), offset, data_id, 0)
    rx = e2e.Receiver(offset, data_id, 3)
    assert rx.check(frame) == e2e.OK
    # CRC-16 detects every burst of <= 16 bits (and every single-bit error): flip one
    start = data.draw(st.integers(0, 8 * len(frame) - 1))
    width = data.draw(st.integers(1, min(16, 8 * len(frame) - start)))
    pattern = data.draw(st.integers(1 << (width - 1), (1 << width) - 1))  # first and last bit of the burst set
    pattern |= 1
    bad = bytearray(frame)
    for i in range(width):
        if pattern >> i & 1:
            bit = start + i
            bad[bit // 8] ^= 1 << (bit % 8)
    assert e2e.Receiver(offset, data_id, 3).check(bad) == e2e.ERROR


def test_another_messages_frame_fails_the_check():
    """The Data ID is implicit: a valid pickoff frame is an ERROR for the forcer's check (masquerade)."""
    c = Contract.load()
    msg = c.pickoff.encode({"Counter": 1, "Cx": 0.1, "Sx": 0.0, "Cy": 0.0, "Sy": 0.0})
    other = e2e.Receiver(0, c.forcer.data_id, 3)
    assert other.check(msg.data) == e2e.ERROR


def frames(counters, offset=0, data_id=0x0A01, length=24):
    return [bytes(e2e.protect(bytearray(length), offset, data_id, c)) for c in counters]


def test_check_states_follow_the_profile():
    rx = e2e.Receiver(0, 0x0A01, 3)
    statuses = [rx.check(f) for f in frames([0, 1, 1, 3, 6, 7, 5, 200, 201, 255, 0])]
    assert statuses == [e2e.OK, e2e.OK, e2e.REPEATED, e2e.OK_SOME_LOST, e2e.OK_SOME_LOST, e2e.OK,
                        e2e.WRONG_SEQUENCE, e2e.WRONG_SEQUENCE, e2e.OK, e2e.WRONG_SEQUENCE, e2e.OK]
    assert rx.counts[e2e.WRONG_SEQUENCE] == 3
    first = e2e.Receiver(0, 0x0A01, 3)
    assert first.check(frames([57])[0]) == e2e.WRONG_SEQUENCE  # E2E_P05CheckInit: counter 0xFF
    # a CRC error leaves the stored counter as it was
    rx = e2e.Receiver(0, 0x0A01, 3)
    good = frames([0, 1])
    bad = bytearray(good[1])
    bad[5] ^= 0x10
    assert [rx.check(good[0]), rx.check(bad), rx.check(good[1])] == [e2e.OK, e2e.ERROR, e2e.OK]


def run_receiver(fs, data_id=0x0A01, max_delta=3):
    """(status, taken) per frame of a receiver that takes every fresh frame."""
    rx = e2e.Receiver(0, data_id, max_delta)
    out = []
    for f in fs:
        s = rx.check(f)
        fresh = rx.fresh(f, s)
        if fresh:
            rx.take(f)
        out.append((s, fresh))
    return out


def test_a_replay_costs_nothing_and_a_copy_of_the_last_frame_is_never_taken_again():
    f = frames([10, 11, 12, 13])
    old = frames([3])[0]
    got = run_receiver([f[0], f[1], old, f[2], f[1], f[3]])
    # the replayed frame rewinds the check's counter: the genuine frame after it is WRONGSEQUENCE, but
    # it is ahead of the last frame taken, so it is taken; the copy of f[1] after that looks OK to the
    # check (11 after 12? no: 11 after 12 is WRONGSEQUENCE) and is refused
    assert [fresh for _, fresh in got] == [False, True, False, True, False, True]
    assert got[3][0] == e2e.WRONG_SEQUENCE
    # the rewind case: old (3), then a copy of the frame taken last (11): OK to the check, still refused
    got = run_receiver([f[0], f[1], frames([10])[0], f[1]])
    assert got[3] == (e2e.OK, False)


def test_a_receiver_takes_up_the_stream_after_a_long_gap():
    got = run_receiver(frames([0, 1, 50, 51, 52]))
    assert [fresh for _, fresh in got] == [True, True, False, True, True]


# -- the test vectors of docs/firmware.md ------------------------------------------------------------------
def vectors_from_docs():
    text = (ROOT / "docs" / "firmware.md").read_text()
    rows = re.findall(r"^\| `(\w+)` \| (0x[0-9A-F]{4}) \| (\d+) \| `([0-9a-f]+)` \| `([0-9a-f]+)` \|$", text, re.M)
    assert len(rows) >= 4, "docs/firmware.md lost its test vectors"
    return rows


def test_the_documented_vectors_hold():
    c = Contract.load()
    for name, data_id, counter, unprotected, protected in vectors_from_docs():
        codec = {x.name: x for x in c.codecs.values()}[name]
        assert int(data_id, 16) == codec.data_id
        frame = e2e.protect(bytearray.fromhex(unprotected), codec.e2e_offset_byte, codec.data_id, int(counter))
        assert frame.hex() == protected, name


# -- the C reference ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def c_tool(tmp_path_factory):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler (cc) on this machine: the C reference is not checked")
    exe = tmp_path_factory.mktemp("e2e") / "e2e_tool"
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-o", str(exe),
                    str(C_DIR / "e2e_tool.c"), str(C_DIR / "hrg_e2e_p05.c")], check=True)
    return exe


def test_c_reference_protects_like_python(c_tool):
    c = Contract.load()
    for name, data_id, counter, unprotected, protected in vectors_from_docs():
        out = subprocess.run([str(c_tool), "protect", "0", data_id, counter, unprotected], capture_output=True,
                             text=True, check=True).stdout.strip()
        assert out == protected, name


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.integers(0, 255), min_size=1, max_size=12), st.lists(st.booleans(), min_size=12, max_size=12))
def test_c_reference_checks_like_python(c_tool, counters, corrupt):
    fs = []
    for c, bad in zip(counters, corrupt):
        f = bytearray(e2e.protect(bytearray(range(24)), 0, 0x0A02, c))
        if bad:
            f[7] ^= 0x40
        fs.append(bytes(f))
    out = subprocess.run([str(c_tool), "check", "3", "0", "0x0A02", *(f.hex() for f in fs)], capture_output=True,
                         text=True, check=True).stdout.split("\n")
    got = [tuple(int(x) for x in line.split()) for line in out if line]
    want = [(CODE[s], int(fresh)) for s, fresh in run_receiver(fs, 0x0A02)]
    assert got == want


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
