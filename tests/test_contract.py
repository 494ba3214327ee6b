"""The DBC contract (hrg_wire.contract): loads in cantools, declares what the design needs, and round-trips every
signal; the struct layout of :class:`hrg_wire.contract.Codec` (the fast path of issue 4) against the cantools
path, for every signal of every message of both DBCs and of layouts the project's DBC does not use (big endian,
float, scale/offset, fallback for unaligned signals): same bytes, same clamp counts, same errors, same decoded
values and types."""

import binascii
import math
import struct
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from hrg_wire.contract import (DEFAULT_DBC, E2E_SIGNALS, REQUIRED_SIGNALS, STATUS_COUNTERS, Codec, Contract,
                               ContractError, FrameError)

from conftest import RESHUFFLED_DBC


@pytest.fixture(scope="module")
def contract():
    return Contract.load(DEFAULT_DBC)


def test_dbc_declares_fd_nodes_cycle_times_and_units(contract):
    db = contract.db
    assert {n.name for n in db.nodes} == {"HRG_ELECTRONICS", "HRG_CONTROLLER"}
    assert db.dbc.attributes["Baudrate"].value == 1_000_000
    assert db.dbc.attributes["BaudrateCANFD"].value == 5_000_000
    for name in REQUIRED_SIGNALS:
        msg = db.get_message_by_name(name)
        assert msg.is_fd
        us = msg.dbc.attributes["GenMsgCycleTimeUs"].value
        assert us > 0 and msg.cycle_time == max(1, round(us / 1000))  # whole ms, as the convention wants
        for sig in msg.signals:
            assert sig.comment, f"{name}.{sig.name} has no comment"
    assert contract.pickoff.cycle_us == 500 and contract.forcer.cycle_us == 500
    assert db.get_message_by_name("HRG_PICKOFF").senders == ["HRG_ELECTRONICS"]
    assert db.get_message_by_name("HRG_FORCER").senders == ["HRG_CONTROLLER"]
    assert "Hz" in db.get_message_by_name("HRG_FORCER").get_signal_by_name("NcoFreqOffset").comment


@pytest.mark.parametrize("dbc", [DEFAULT_DBC, RESHUFFLED_DBC], ids=["hrg", "reshuffled"])
def test_every_signal_round_trips_at_its_resolution(dbc):
    c = Contract.load(dbc)
    rng = np.random.default_rng(1)
    for codec in c.codecs.values():
        data_signals = [sig for sig in codec.message.signals if sig.name not in E2E_SIGNALS]
        for trial in range(200):
            values = {}
            for sig in data_signals:
                lo, hi = codec._ranges[sig.name]
                if trial == 0:
                    v = lo
                elif trial == 1:
                    v = hi
                else:
                    v = rng.uniform(lo, hi)
                values[sig.name] = int(round(v)) if sig.scale == 1 and not sig.is_float else v
            msg = codec.encode(values)
            assert codec.check(msg) in ("ok", "ok_some_lost")  # protected with the next E2E counter
            decoded = codec.decode(msg)
            for sig in data_signals:
                # at its resolution, up to the double rounding of the physical value (the 64-bit forcer signals)
                tol = sig.scale / 2 * (1 + 1e-9) + 1e-15 + 4 * float(np.spacing(abs(values[sig.name])))
                assert abs(decoded[sig.name] - values[sig.name]) <= tol, sig.name
    assert c.total_saturated() == 0


NONCE = 0x1A2B3C4D


def test_pickoff_frame_byte_for_byte(contract):
    contract.bind_run(NONCE)
    msg = contract.pickoff.encode({"Counter": 0x89ABCDEF, "Cx": 0.316227766, "Sx": -1e-9, "Cy": 0.0,
                                   "Sy": -2.0})
    raw = (316227766, -1, 0, -2_000_000_000)
    e2e_counter = contract.pickoff.sender.counter - 1
    body = struct.pack("<BI4i", e2e_counter, 0x89ABCDEF, *raw) + b"\x00"
    # E2E profile 5, run-bound: CRC-16/CCITT-FALSE over the bytes after it, then Data ID 0x0A01 low, high, then
    # the run nonce, least significant byte first; the CRC little endian
    crc = binascii.crc_hqx(body + b"\x01\x0a" + NONCE.to_bytes(4, "little"), 0xFFFF)
    assert bytes(msg.data) == struct.pack("<H", crc) + body
    assert msg.arbitration_id == 0x100 and msg.is_fd and msg.bitrate_switch and not msg.is_extended_id
    assert len(msg.data) == 24


def test_forcer_frame_byte_for_byte(contract):
    contract.bind_run(NONCE)
    msg = contract.forcer.encode({"CounterEcho": 70000, "Fxc": 1.0, "Fxs": -6860.1234, "Fyc": 0.00005,
                                  "Fys": 2.8e5, "NcoFreqOffset": -0.4923})
    body = struct.pack("<BI4qi", contract.forcer.sender.counter - 1, 70000, 10000, -68601234, 0, 2_800_000_000,
                       -49230)
    body += bytes(48 - 2 - len(body))
    crc = binascii.crc_hqx(body + b"\x02\x0a" + NONCE.to_bytes(4, "little"), 0xFFFF)
    assert bytes(msg.data) == struct.pack("<H", crc) + body


def test_status_frame_is_plain_profile_5_and_carries_the_nonce(contract):
    contract.bind_run(NONCE)
    values = {"Mode": 1, "FaultFlags": 0, "Cycle": 5, "RunNonce": NONCE, "ContractVersion": 2,
              **{sig: 0 for _, sig in STATUS_COUNTERS}}
    msg = contract.status.encode(values)
    data = bytes(msg.data)
    assert binascii.crc_hqx(data[2:] + b"\x03\x0a", 0xFFFF) == int.from_bytes(data[:2], "little")
    assert data[40:44] == NONCE.to_bytes(4, "little") and data[44] == 2


def test_a_frame_of_another_run_fails_the_check(contract):
    contract.bind_run(NONCE)
    msg = contract.forcer.encode({"CounterEcho": 1, "Fxc": 1.0, "Fxs": 0.0, "Fyc": 0.0, "Fys": 0.0,
                                  "NcoFreqOffset": 0.0})
    assert contract.forcer.crc_ok(msg.data, NONCE)
    assert not contract.forcer.crc_ok(msg.data, NONCE ^ 1) and not contract.forcer.crc_ok(msg.data)
    other = Contract.load()
    other.bind_run(NONCE + 1)
    assert other.forcer.check(msg) == "error"


def test_out_of_range_values_are_clamped_and_counted(contract):
    codec = contract.forcer
    before = codec.saturated
    v = codec.decode(codec.encode({"CounterEcho": 1, "Fxc": 1e13, "Fxs": -1e13, "Fyc": 0.0, "Fys": 0.0,
                                   "NcoFreqOffset": 0.0}))
    assert v["Fxc"] == pytest.approx(1e11) and v["Fxs"] == pytest.approx(-1e11)  # the declared range
    assert codec.saturated == before + 2


def test_non_finite_values_never_reach_the_bus(contract):
    with pytest.raises(ContractError, match="non-finite"):
        contract.forcer.encode({"CounterEcho": 1, "Fxc": math.nan, "Fxs": 0.0, "Fyc": 0.0, "Fys": 0.0,
                                "NcoFreqOffset": 0.0})


def test_wrong_length_frame_is_a_frame_error(contract):
    import can
    with pytest.raises(FrameError, match="expected 24"):
        contract.pickoff.decode(can.Message(arbitration_id=0x100, data=bytes(8), is_fd=True))


def test_reshuffled_dbc_really_differs():
    a, b = Contract.load(DEFAULT_DBC), Contract.load(RESHUFFLED_DBC)
    for ca, cb in ((a.pickoff, b.pickoff), (a.forcer, b.forcer), (a.telemetry, b.telemetry)):
        assert ca.frame_id != cb.frame_id
        assert [s.name for s in ca.message.signals] != [s.name for s in cb.message.signals]
    assert b.pickoff.message.get_signal_by_name("Cx").scale != a.pickoff.message.get_signal_by_name("Cx").scale


def test_dbc_loads_in_cantools_cli():
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(DEFAULT_DBC)], capture_output=True,
                         text=True, check=True).stdout
    assert "HRG_PICKOFF" in out and "HRG_FORCER" in out


def test_cycle_report_is_under_half_load():
    from hrg_wire.busload import bus_load_report
    rep = bus_load_report(cantools.database.load_file(str(DEFAULT_DBC)))
    assert 0.30 < rep["total_load"] <= 0.50


def test_wire_quantisation_drift_is_below_budget():
    """Issue requirement: wire quantisation adds < 0.01 deg/h of pattern-angle drift at Table 1."""
    from hrg_node import table1
    from hrg_wire.quantisation import drift_bound_deg_h
    d = drift_bound_deg_h(Contract.load(DEFAULT_DBC), table1.E_CMD, 0.0, 2 * math.pi * table1.OMEGA_HZ,
                          2 * math.pi * table1.SPLIT_HZ)
    assert d["total_deg_h"] < 0.01
    # the bound is not vacuous: 10x coarser pickoff signals would break the budget
    assert d["pickoff_deg_h"] * 10 > 0.01


def test_dbc_report_cli():
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-m", "hrg_rig.harness", "dbc-report", "--json"], capture_output=True,
                       text=True, check=True)
    import json
    rep = json.loads(p.stdout)
    assert rep["total_load"] <= 0.5 and rep["quantisation_drift_deg_h"]["total_deg_h"] < 0.01
    p4 = subprocess.run([sys.executable, "-m", "hrg_rig.harness", "dbc-report", "--cycle-hz", "4000", "--json"],
                        capture_output=True, text=True, check=True)
    assert json.loads(p4.stdout)["total_load"] > 0.5


EXTRA_DBC = '''VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 100 BIG: 16 A
 SG_ U16 : 7|16@0+ (0.5,10) [10|32777.5] "" B
 SG_ S32 : 23|32@0- (1e-3,-2) [-2147485.648|2147481.647] "" B
 SG_ U8 : 63|8@0+ (1,0) [0|200] "" B
 SG_ S64 : 71|64@0- (1,0) [-9223372036854775808|9223372036854775807] "" B
BO_ 101 FLOATS: 16 A
 SG_ F32 : 0|32@1- (1,0) [0|0] "" B
 SG_ F64 : 64|64@1- (2,1) [-1e300|1e300] "" B
 SG_ I16 : 32|16@1- (3,-7) [-98311|98297] "" B
BO_ 102 UNALIGNED: 8 A
 SG_ Nibble : 0|4@1+ (1,0) [0|15] "" B
 SG_ Rest : 8|16@1+ (0.1,0) [0|6553.5] "" B
BO_ 103 CHOICES: 8 A
 SG_ Mode : 0|8@1+ (1,0) [0|3] "" B
 SG_ Int : 8|16@1- (2,4) [-65532|65538] "" B
VAL_ 103 Mode 0 "A" 1 "B" 2 "C" 3 "D" ;
SIG_VALTYPE_ 101 F32 : 1;
SIG_VALTYPE_ 101 F64 : 2;
'''


def _codecs(tmp_path):
    out = []
    for dbc in (DEFAULT_DBC, RESHUFFLED_DBC):
        c = Contract.load(dbc)
        out += [(f"{Path(dbc).stem}.{x.name}", x.message) for x in c.codecs.values()]
    path = tmp_path / "extra.dbc"
    path.write_text(EXTRA_DBC)
    db = cantools.database.load_file(str(path), strict=True)
    out += [(f"extra.{m.name}", m) for m in db.messages]
    return out


def _pair(message):
    fast, slow = Codec(message), Codec(message)
    slow._layout = None
    return fast, slow


def _outcome(codec, values):
    try:
        msg = codec.encode(values)
    except Exception as exc:  # noqa: BLE001 -- the point is to compare whatever happens
        return ("raised", type(exc), str(exc), codec.saturated)
    return ("ok", bytes(msg.data), msg.arbitration_id, msg.is_fd, msg.bitrate_switch, msg.is_extended_id,
            codec.saturated)


def _values(message, ranges, rng, trial):
    values = {}
    for sig in message.signals:
        lo, hi = ranges[sig.name]
        lo_f, hi_f = max(lo, -1e15), min(hi, 1e15)
        pick = trial % 7
        if pick == 0:
            v = lo_f
        elif pick == 1:
            v = hi_f
        elif pick == 2:  # out of range on either side: clamped
            v = float(rng.choice([lo_f - abs(lo_f) - 1.0, hi_f + abs(hi_f) + 1.0]))
        else:
            v = float(rng.uniform(lo_f, hi_f))
        if trial % 5 == 0 and not sig.is_float:
            v = int(round(v))  # ints as well as floats
        values[sig.name] = v
    return values


def test_struct_codec_is_cantools_for_every_signal(tmp_path):
    rng = np.random.default_rng(4)
    fast_layouts = 0
    for label, message in _codecs(tmp_path):
        fast, slow = _pair(message)
        fast_layouts += fast._layout is not None
        for trial in range(300):
            values = _values(message, fast._ranges, rng, trial)
            a, b = _outcome(fast, values), _outcome(slow, values)
            assert a == b, (label, values)
            if a[0] == "ok":
                msg = can.Message(arbitration_id=message.frame_id, data=a[1], is_fd=True)
                da, db_ = fast.decode(msg), slow.decode(msg)
                assert list(da) == list(db_), label  # same signals, same order
                for k in da:
                    assert type(da[k]) is type(db_[k]) and (da[k] == db_[k] or (da[k] != da[k] and db_[k] != db_[k])), \
                        (label, k, da[k], db_[k])
        # random payloads decode to the same values as cantools
        for _ in range(300):
            msg = can.Message(arbitration_id=message.frame_id, data=rng.bytes(message.length), is_fd=True)
            da, db_ = fast.decode(msg), slow.decode(msg)
            assert list(da) == list(db_)
            for k in da:
                same = da[k] == db_[k] or (isinstance(da[k], float) and math.isnan(da[k]) and math.isnan(db_[k]))
                assert type(da[k]) is type(db_[k]) and same, (label, k, da[k], db_[k])
    # the project's messages, the reshuffled ones and the extra big-endian/float ones take the struct path
    # (HRG_STATUS, with its 4-bit Mode, and UNALIGNED do not)
    assert fast_layouts == 3 + 3 + 3


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "1.0", None, np.int64(3)])
def test_struct_codec_refuses_and_falls_back_like_cantools(tmp_path, bad):
    for label, message in _codecs(tmp_path):
        for victim in [s.name for s in message.signals][:3]:
            fast, slow = _pair(message)
            values = {s.name: 0.0 if s.is_float else int(max(fast._ranges[s.name][0], 0)) for s in message.signals}
            values[next(iter(values))] = 1e30  # a clamp counted before the bad value, in either path
            values[victim] = bad
            assert _outcome(fast, values) == _outcome(slow, values), (label, victim)
            # missing and extra signals
            missing = dict(values)
            missing.pop(victim)
            assert _outcome(fast, missing) == _outcome(slow, missing)
            extra = {**values, "NoSuchSignal": 1.0}
            assert _outcome(fast, extra) == _outcome(slow, extra)


def test_non_finite_is_still_refused_on_the_fast_path():
    c = Contract.load()
    assert c.forcer._layout is not None
    with pytest.raises(ContractError, match="non-finite"):
        c.forcer.encode({"CounterEcho": 1, "Fxc": 0.0, "Fxs": math.inf, "Fyc": 0.0, "Fys": 0.0, "NcoFreqOffset": 0.0})
