"""The receive side compiled (hrg_wire.compiled.Unpacker through hrg_wire.accept.compile_accept) against the
plain-Python sequence of hrg_wire.accept, the reference: random and adversarial frames (bad CRC, every counter
step, replays, another run's nonce, another message's frame) give the same verdicts, values and counters; and both
nodes over localbus's raw API, compiled, put the same frames on the bus as the plain-Python nodes."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import can
import numpy as np
import pytest

pytest.importorskip("numba")

from hrg_wire import compiled, e2e  # noqa: E402
from hrg_wire.accept import accept, compile_accept  # noqa: E402
from hrg_wire.contract import DEFAULT_DBC, E2E_SIGNALS, Contract  # noqa: E402
from hrg_wire.port import Frame, Port  # noqa: E402

from pair_support import lockstep_pair  # noqa: E402

RESHUFFLED_DBC = Path(__file__).resolve().parent / "data" / "reshuffled.dbc"
_channels = itertools.count()


def _ports(dbc, nonce, name):
    """(sender codec, another run's sender codec, (reference port, codec), (compiled port, codec), bus), bound to
    ``nonce`` (the other run to another)."""
    contracts = [Contract.load(dbc) for _ in range(4)]
    for c in contracts[:3]:
        if nonce is not None:
            c.bind_run(nonce)
    contracts[3].bind_run(0x0BADF00D)
    bus = can.Bus(interface="virtual", channel=f"rx-compiled-{os.getpid()}-{next(_channels)}")
    ref, mine = (Port(bus, c, (), (getattr(c, name),)) for c in contracts[1:3])
    assert compile_accept(mine, (getattr(contracts[2], name),)) == [getattr(contracts[2], name).name]
    codecs = [getattr(c, name) for c in contracts]
    return codecs[0], codecs[3], (ref, codecs[1]), (mine, codecs[2]), bus


def _values(codec, rng, counter):
    out = {}
    for s in codec.message.signals:
        if s.name in E2E_SIGNALS:
            continue
        lo, hi = codec._ranges[s.name]
        out[s.name] = counter % (int(hi) + 1) if s.name.startswith("Counter") else float(rng.uniform(lo, hi) *
                                                                                         10.0 ** -rng.integers(0, 6))
    return out


def adversarial(sender, foreign, rng, n):
    """``n`` frames of ``sender``'s message, each a case of the E2E check: the next frame, the same again, frames
    lost (every counter step within max delta and beyond it), any counter, an old frame replayed, a wrong CRC,
    another run's frame (``foreign``: another nonce), another message's Data ID, a random payload; the counter
    wrapping round."""
    sender.sender.counter = 250  # wraps within the first frames
    max_delta = sender.receiver.max_delta
    sent, out = [], []
    for i in range(n):
        kind = int(rng.integers(12))
        if kind <= 2 or not sent:
            msg = sender.encode(_values(sender, rng, i))
            sent.append(msg)
        elif kind == 3:
            msg = sent[-1]
        elif kind == 4:  # frames lost: only the last of 1 .. max_delta + 2 reaches the receiver
            for _ in range(int(rng.integers(1, max_delta + 3))):
                msg = sender.encode(_values(sender, rng, i))
            sent.append(msg)
        elif kind == 5:
            msg = sender.reprotect(sent[-1], int(rng.integers(256)))
        elif kind == 6:
            msg = sender.reprotect(sent[-1], (sent[-1].data[sender.e2e_offset_byte + 2]
                                              + int(rng.integers(-2, max_delta + 3))) % 256)
        elif kind == 7:
            msg = sent[int(rng.integers(len(sent)))]                    # a replay
        elif kind == 8:
            data = bytearray(sent[-1].data)
            data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
            msg = sender.frame(data)
        elif kind == 9:
            foreign.sender.counter = sender.sender.counter
            msg = foreign.encode(_values(foreign, rng, i))             # another run's frame
        elif kind == 10:
            data = bytearray(sent[-1].data)
            msg = sender.frame(e2e.protect(data, sender.e2e_offset_byte, sender.data_id ^ 0x5A5A,
                                           data[sender.e2e_offset_byte + 2], sender.sender.nonce))
        else:
            msg = sender.frame(bytearray(rng.bytes(sender.message.length)))
        out.append(msg)
    return out


@pytest.mark.parametrize("dbc", [DEFAULT_DBC, RESHUFFLED_DBC], ids=["dbc", "reshuffled_dbc"])
@pytest.mark.parametrize("name", ["pickoff", "forcer"])
@pytest.mark.parametrize("nonce", [None, 0x89ABCDEF])
def test_the_compiled_accept_gives_the_plain_ones_verdicts_values_and_counters(dbc, name, nonce):
    """4000 adversarial frames, as bytearray (a can.Message's) and bytes (a raw Frame's), taken when new and (as a
    node judges) mostly: per frame the same status, the same values (bit for bit, of the same types), the same
    stored and taken counters; at the end the same counts of every status."""
    sender, foreign, (ref_port, ref), (my_port, mine), bus = _ports(dbc, nonce, name)
    rng = np.random.default_rng(5)
    names = [s.name for s in ref.message.signals if s.name not in E2E_SIGNALS]
    try:
        for i, msg in enumerate(adversarial(sender, foreign, rng, 4000)):
            frame = msg if i % 2 else Frame(msg.arbitration_id, False, True, True, bytes(msg.data), 0.0)
            want_status, want = accept(ref_port, ref, msg)
            got_status, got = accept(my_port, mine, frame)
            assert got_status == want_status, i
            if want is None:
                assert got is None, i
            else:
                want = {k: want[k] for k in names}
                assert list(got) == names and got == want, i
                assert [type(v) for v in got.values()] == [type(v) for v in want.values()], i
                assert all(np.float64(a).tobytes() == np.float64(b).tobytes() for a, b in zip(got.values(),
                                                                                            want.values())), i
                if rng.random() < 0.9:
                    ref.receiver.take(msg.data)
                    mine.receiver.take(frame.data)
            assert (mine.receiver.counter, mine.receiver.taken) == (ref.receiver.counter, ref.receiver.taken), i
    finally:
        bus.shutdown()
    assert mine.receiver.counts == ref.receiver.counts
    assert all(ref.receiver.counts[s] > 50 for s in e2e.STATUSES if s != e2e.NO_NEW_DATA), ref.receiver.counts
    assert my_port.counts() == ref_port.counts()


def test_a_layout_the_compiled_part_does_not_decode_stays_plain():
    """HRG_STATUS (a 4-bit Mode: no byte-aligned layout) is not taken compiled: accept runs it as plain Python."""
    c = Contract.load()
    bus = can.Bus(interface="virtual", channel=f"rx-compiled-status-{os.getpid()}")
    try:
        port = Port(bus, c, (), (c.status,))
        assert compiled.Unpacker.of(c.status, ["Mode"]) is None
        assert compile_accept(port, (c.status,)) == [] and port.unpackers == {}
    finally:
        bus.shutdown()


def test_an_unsigned_64_bit_or_huge_integer_signal_is_not_decoded_compiled():
    c = Contract.load()
    unpacker = compiled.Unpacker.of(c.forcer, ["CounterEcho", "Fxc"])
    assert unpacker is not None and unpacker.whole == ("CounterEcho",)
    sig = c.forcer.message.get_signal_by_name("Fxc")
    sig.is_signed = False
    assert compiled.Unpacker.of(c.forcer, ["Fxc"]) is None


def _lockstep_on_localbus(mode: str):
    def raw_ports(ctl, emu):
        assert ctl.port.raw and emu.port.raw
        assert (list(ctl.port.unpackers), list(emu.port.unpackers)) == (
            (["HRG_PICKOFF"], ["HRG_FORCER"]) if mode == "on" else ([], []))
    return lockstep_pair({"run.duration_s": 1.0, "run.nonce": 91, "run.compiled": mode}, interface="localbus",
                         check=raw_ports, poll_us=300)


def test_compiled_nodes_on_the_raw_api_put_the_plain_nodes_frames_on_the_bus():
    """Both nodes on localbus (the raw API), lock-step, compiled (the receive side too) against plain Python: every
    frame byte for byte, the same counts of every frame kind and E2E status, the same estimates."""
    on, emu_on, ctl_on = _lockstep_on_localbus("on")
    off, emu_off, ctl_off = _lockstep_on_localbus("off")
    assert emu_on["error"] is None and ctl_on["error"] is None
    assert set(on) == set(off) and len(on[Contract.load().forcer.frame_id]) == ctl_on["cycles"] > 1000
    for frame_id in on:
        assert on[frame_id] == off[frame_id], hex(frame_id)
    for key in ("frames", "final"):
        assert emu_on[key] == emu_off[key], key
    assert ctl_on["frames"] == ctl_off["frames"] and ctl_on["estimates"] == ctl_off["estimates"]
