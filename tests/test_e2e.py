"""AUTOSAR E2E profile 5 (hrg_wire/e2e.py): the CRC against independent implementations (cantools' for plain
profile 5, the C reference in examples/e2e/ for plain and run-bound), the check states, the take-as-new-data
rule, error detection, the run nonce (a frame of another run fails), the test vectors of docs/firmware.md.
The receive path that no frame can crash: tests/test_port.py."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
from cantools.autosar.end_to_end import compute_profile5_crc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hrg_wire import e2e
from hrg_wire.contract import Contract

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


def run_receiver(fs, data_id=0x0A01, max_delta=3, nonce=None):
    """(status, taken) per frame of a receiver that takes every fresh frame."""
    rx = e2e.Receiver(0, data_id, max_delta, nonce)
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
def docs_nonce() -> int:
    """The run nonce the docs' test vectors are bound to ("with the run nonce 0x...")."""
    m = re.search(r"with the run nonce (0x[0-9A-F]{8})", (ROOT / "docs" / "firmware.md").read_text())
    assert m, "docs/firmware.md lost the run nonce of its test vectors"
    return int(m.group(1), 16)


def vectors_from_docs():
    """(message, Data ID, counter, payload, protected frame, the nonce its CRC is bound to or None) per row."""
    text = (ROOT / "docs" / "firmware.md").read_text()
    rows = re.findall(r"^\| `(\w+)` \| (0x[0-9A-F]{4}) \| (\d+) \| `([0-9a-f]+)` \| `([0-9a-f]+)` \|$", text, re.M)
    assert len(rows) >= 4, "docs/firmware.md lost its test vectors"
    c = Contract.load()
    c.bind_run(docs_nonce())   # the contract's own choice of which messages are run-bound
    codecs = {x.name: x for x in c.codecs.values()}
    return [(*row, codecs[row[0]].sender.nonce) for row in rows]


def test_the_documented_vectors_hold():
    c = Contract.load()
    codecs = {x.name: x for x in c.codecs.values()}
    bound = {name for name, *_, nonce in vectors_from_docs() if nonce is not None}
    assert bound == {"HRG_PICKOFF", "HRG_FORCER", "HRG_CTRL_TELEMETRY"}   # all but HRG_STATUS (section 2)
    for name, data_id, counter, unprotected, protected, nonce in vectors_from_docs():
        codec = codecs[name]
        assert int(data_id, 16) == codec.data_id
        frame = e2e.protect(bytearray.fromhex(unprotected), codec.e2e_offset_byte, codec.data_id, int(counter), nonce)
        assert frame.hex() == protected, name
        # the docs' one-line recipe for the run-bound CRC (header at offset 0) says the same
        from binascii import crc_hqx
        value = crc_hqx(bytes(frame[2:]), 0xFFFF)
        value = crc_hqx(codec.data_id.to_bytes(2, "little"), value)
        if nonce is not None:
            value = crc_hqx(nonce.to_bytes(4, "little"), value)
        assert value == e2e.received_crc(frame, 0), name


def test_the_documented_status_vector_is_plain_profile_5_as_cantools_computes_it():
    """HRG_STATUS is not run-bound: its protected row's CRC is cantools' own profile-5 CRC, and it carries
    the nonce in its RunNonce signal (ContractVersion 2)."""
    c = Contract.load()
    (row,) = [r for r in vectors_from_docs() if r[0] == c.status.name]
    frame = bytes.fromhex(row[4])
    assert e2e.received_crc(frame, 0) == compute_profile5_crc(frame, int(row[1], 16))
    values = c.status.message.decode(frame)
    assert values["RunNonce"] == docs_nonce() and values["ContractVersion"] == 2


def nonce_burst(nonce: int, start: int, width: int, pattern: int) -> int:
    """``nonce`` with a burst of ``width`` bits flipped, ``start`` bits into the nonce's bytes as the CRC reads
    them (least significant byte first, each from its top bit)."""
    stream = int.from_bytes(nonce.to_bytes(4, "little"), "big") ^ (pattern << (32 - start - width))
    return int.from_bytes(stream.to_bytes(4, "big"), "little")


@given(st.binary(min_size=3, max_size=64), st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF), st.data())
def test_a_frame_of_one_run_fails_the_check_of_another(payload, data_id, nonce, data):
    """The nonce is implicit like the Data ID: a frame protected for one run is an ERROR for a receiver bound to
    a nonce that differs in a burst of up to 16 bits (CRC-16 detects every such burst), and for a plain
    profile-5 receiver (and a plain frame for a bound one)."""
    width = data.draw(st.integers(1, 16))
    start = data.draw(st.integers(0, 32 - width))
    pattern = data.draw(st.integers(1 << (width - 1), (1 << width) - 1)) | 1
    other = nonce_burst(nonce, start, width, pattern)
    frame = e2e.protect(bytearray(payload), 0, data_id, 0, nonce)
    assert e2e.Receiver(0, data_id, 3, nonce).check(frame) == e2e.OK
    assert e2e.Receiver(0, data_id, 3, other).check(frame) == e2e.ERROR
    assert e2e.Receiver(0, data_id, 3).check(frame) == e2e.ERROR
    plain = e2e.protect(bytearray(payload), 0, data_id, 0)
    assert e2e.Receiver(0, data_id, 3, nonce).check(plain) == e2e.ERROR


def test_two_nonces_that_differ_by_the_crc_polynomial_bind_alike():
    """The limit of a 16-bit CRC over the nonce: the CRC is linear, so whether a frame of one run passes the
    check of another depends on the two nonces alone, not on the frame; for one nonce pair in 65536 (those
    that differ by a multiple of the polynomial) every frame passes.  That is why a firmware also compares
    the status frames' RunNonce (docs/firmware.md section 2) rather than rely on the CRC alone."""
    nonce = 0x1A2B3C4D
    other = nonce_burst(nonce, 15, 17, 0x11021)    # x^16 + x^12 + x^5 + 1 itself
    for payload in (bytes(24), bytes(range(24)), b"\xff" * 48):
        frame = e2e.protect(bytearray(payload), 0, 0x0A01, 0, nonce)
        assert e2e.Receiver(0, 0x0A01, 3, other).check(frame) == e2e.OK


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


def nonce_arg(nonce: int | None) -> str:
    return "-" if nonce is None else hex(nonce)


def c_protect(c_tool, offset, data_id, counter, nonce, payload: bytes) -> bytes:
    out = subprocess.run([str(c_tool), "protect", str(offset), str(data_id), str(counter), nonce_arg(nonce),
                          payload.hex()], capture_output=True, text=True, check=True).stdout.strip()
    return bytes.fromhex(out)


def c_check(c_tool, max_delta, offset, data_id, nonce, fs) -> list[tuple[int, int]]:
    out = subprocess.run([str(c_tool), "check", str(max_delta), str(offset), str(data_id), nonce_arg(nonce),
                          *(bytes(f).hex() for f in fs)], capture_output=True, text=True, check=True).stdout
    return [tuple(int(x) for x in line.split()) for line in out.split("\n") if line]


def test_c_reference_protects_like_the_docs(c_tool):
    for name, data_id, counter, unprotected, protected, nonce in vectors_from_docs():
        assert c_protect(c_tool, 0, data_id, counter, nonce, bytes.fromhex(unprotected)).hex() == protected, name


def test_c_reference_refuses_a_frame_of_another_run(c_tool):
    """A documented pickoff frame (nonce 0x1A2B3C4D) is OK for the C check bound to that nonce, ERROR bound to
    any other, and ERROR for a plain profile-5 check."""
    (row,) = [r for r in vectors_from_docs() if r[0] == "HRG_PICKOFF"]
    frame = bytes.fromhex(row[4])
    nonce = row[5]
    assert c_check(c_tool, 3, 0, row[1], nonce, [frame]) == [(CODE[e2e.OK], 1)]
    for other in (nonce ^ 1, nonce ^ 0x80000000, 0, None):
        assert c_check(c_tool, 3, 0, row[1], other, [frame]) == [(CODE[e2e.ERROR], 0)], other


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(min_size=3, max_size=64), st.data())
def test_c_reference_protects_like_python(c_tool, payload, data):
    offset = data.draw(st.integers(0, len(payload) - 3))
    data_id = data.draw(st.integers(0, 0xFFFF))
    counter = data.draw(st.integers(0, 255))
    nonce = data.draw(st.one_of(st.none(), st.integers(0, 0xFFFFFFFF)))
    want = e2e.protect(bytearray(payload), offset, data_id, counter, nonce)
    assert c_protect(c_tool, offset, data_id, counter, nonce, payload) == want


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.integers(0, 255), min_size=1, max_size=12), st.lists(st.booleans(), min_size=12, max_size=12),
       st.one_of(st.none(), st.integers(0, 0xFFFFFFFF)))
def test_c_reference_checks_like_python(c_tool, counters, corrupt, nonce):
    fs = []
    for c, bad in zip(counters, corrupt):
        f = bytearray(e2e.protect(bytearray(range(24)), 0, 0x0A02, c, nonce))
        if bad:
            f[7] ^= 0x40
        fs.append(bytes(f))
    want = [(CODE[s], int(fresh)) for s, fresh in run_receiver(fs, 0x0A02, nonce=nonce)]
    assert c_check(c_tool, 3, 0, 0x0A02, nonce, fs) == want
