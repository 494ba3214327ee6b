"""hrg-run latency on a bus with wire time (localbus ``bitrate=``): ``wire.frame_us`` per message of the
contract and each rate's latency against bare round trip + pickoff + forcer wire time
(``hrg_rig.commands.latency._add_wire``, its text lines)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from can_localbus.bittime import frame_bits
from hrg_rig.commands import latency

BUS = {"interface": "localbus", "channel": "x", "bitrate": 1000000, "data_bitrate": 5000000}


def _report(rtt_us=300.0, p50_us=400.0):
    return {"firmware": "fw", "bus": BUS, "clock": "c",
            "rates": {"2000": {"cycle_hz": 2000.0, "latency": {"p50_us": p50_us}, "rtt": {"p50_us": rtt_us},
                               "deadline_misses": 0, "deadline_cycles": 10}}}


def us(cid, n, data=None):
    return frame_bits(cid, bytes(n) if data is None else data, fd=True, brs=True).time_s(1e6, 5e6) * 1e6


def test_frame_times_and_the_theory():
    r = _report()
    latency._add_wire(r, BUS, None)
    w = r["wire"]
    assert (w["bitrate"], w["data_bitrate"]) == (1e6, 5e6)
    assert set(w["frame_us"]) == {"HRG_PICKOFF", "HRG_FORCER", "HRG_STATUS", "HRG_CTRL_TELEMETRY"}
    pick, force = w["frame_us"]["HRG_PICKOFF"], w["frame_us"]["HRG_FORCER"]
    assert pick["min"] == pytest.approx(us(0x100, 24, b"\x55" * 24))  # 0101...: no stuff bit in the data
    assert pick["min"] < us(0x100, 24, bytes(range(24))) < pick["max"]
    assert force["min"] == pytest.approx(us(0x110, 48, b"\x55" * 48))
    assert us(0x110, 48) < force["max"]
    bare = 300.0 - us(0x100, 20) - us(0x110, 24)  # the round trip's own frames: 20 and 24 zero bytes
    x = r["rates"]["2000"]["wire"]
    assert x["bare_rtt_p50_us"] == pytest.approx(bare)
    assert x["theory_p50_us"] == pytest.approx([bare + pick["min"] + force["min"], bare + pick["max"] + force["max"]])
    assert x["latency_p50_us"] == 400.0
    text = latency.format_latency(r, Path("out"))
    assert "HRG_PICKOFF 77.0-86.6" in text and "latency p50 400 us vs theory" in text


@pytest.mark.parametrize("bus", [{"interface": "localbus", "channel": "x"},
                                 {"interface": "virtual", "channel": "x", "bitrate": 500000}])
def test_no_wire_report_without_wire_time(bus):
    r = _report()
    latency._add_wire(r, bus, None)
    assert "wire" not in r and "wire" not in r["rates"]["2000"]
    assert "wire time" not in latency.format_latency(r, Path("out"))


def test_the_round_trip_frames_are_the_ones_counted():
    """The bare round trip's frames are what _add_wire subtracts: 20 and 24 zero bytes, FD with BRS."""
    from hrg_rig.bench import roundtrip
    for arb_id, n in ((roundtrip.PING_ID, 20), (roundtrip.PONG_ID, 24)):
        f = roundtrip.frame(arb_id, n)
        assert (bytes(f.data), f.is_fd, f.bitrate_switch, f.is_extended_id) == (bytes(n), True, True, False)


def test_budget_sweep_as_on_a_1m_5m_bus(tmp_path):
    """``hrg-run latency --budget`` on a localbus with wire time: lock-step's verdict is the bare bus's (the
    theory's first unstable delay, 3 cycles at 2 kHz), and budget.json says what the two frames' wire time takes
    of each cycle (the arithmetic of frame_us)."""
    p = subprocess.run([sys.executable, "-m", "hrg_rig.harness", "latency", "--budget", "--rates", "2000", "--schedules",
                        "lockstep", "--delays", "2,3", "--out", str(tmp_path), "--bus-kwargs", "bitrate=1000000",
                        "data_bitrate=5000000"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads((tmp_path / "budget.json").read_text(), parse_constant=_no_constant)
    sweep = r["sweeps"]["lockstep_2000"]
    assert sweep["theory_first_unstable_d"] == 3 and sweep["measured_first_unstable_d"] == 3
    w = r["wire"]
    pick, force = w["frame_us"]["HRG_PICKOFF"], w["frame_us"]["HRG_FORCER"]
    assert pick["min"] == pytest.approx(us(0x100, 24, b"\x55" * 24))
    assert w["loop_us"] == pytest.approx({"min": pick["min"] + force["min"], "max": pick["max"] + force["max"]})
    assert w["loop_share_of_cycle"]["2000"] == pytest.approx({k: v * 2000e-6 for k, v in w["loop_us"].items()})
    assert "wire time at 1 / 5 Mbit/s: pickoff + forcer 191.4-220.0 us a cycle, 38-44 % of the 2000 Hz cycle" \
        in p.stderr


def _no_constant(name):
    raise ValueError(f"not strict JSON: {name}")
