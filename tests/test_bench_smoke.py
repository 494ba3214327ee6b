"""The fast paths of issue 4 against their references, and a smoke run of scripts/bench.

- codec: the struct layout of :class:`hrg_wire.contract.Codec` against the cantools path, for every signal of
  every message of both DBCs and of layouts the project's DBC does not use (big endian, float, scale/offset,
  fallback for unaligned signals): same bytes, same clamp counts, same errors, same decoded values and types;
- plant: :meth:`Propagator.step2` against the numpy expression it replaced, and the expm fallback.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from hrg_wire.contract import DEFAULT_DBC, Codec, Contract, ContractError

from conftest import RESHUFFLED_DBC

ROOT = Path(__file__).resolve().parents[1]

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


def _numpy_step(prop, z, w, nu):
    """The numpy expression Propagator.step used before step2 (modal branch), with the forcer of (A3)."""
    lam, vec, inv = prop._modal
    w = np.asarray(w, complex)
    om = prop.params.omega
    g = (0.5j / om) * ((1 - nu / (2 * om)) * w + np.array(prop._p).reshape(2, 2) @ w)
    x = (lam + 1j * nu) * prop.h
    phi1 = np.expm1(x) / x
    return vec @ (np.exp(x) * (inv @ z) + prop.h * phi1 * (inv @ g))


@pytest.mark.parametrize("rate", [0.0, 0.3, math.radians(45)])
def test_scalar_plant_step_is_the_numpy_step(rate):
    from hrg_emulator import plant
    p = plant.PlantParams.from_table(7412, 1.0, 1e5, -0.02334, -5, 5, 0.3)
    prop = plant.Propagator(p, 5e-4)
    rng = np.random.default_rng(2)
    z = plant.state_from_slow(0.1, 0.01, 0.3, 0.1)
    for _ in range(3000):
        w = rng.normal(0, 3000, 2) + 1j * rng.normal(0, 3000, 2)
        nu = float(rng.normal(0, 3))
        got = np.array(prop.step2(complex(z[0]), complex(z[1]), complex(w[0]), complex(w[1]), nu, rate))
        ref = _numpy_step(prop, z, w, nu)
        assert np.max(np.abs(got - ref)) <= 4e-15 * np.max(np.abs(ref))
        assert np.array_equal(prop.step(z, w, nu, rate), got)
        z = got


def test_scalar_plant_step_on_the_expm_fallback():
    import scipy.linalg
    from hrg_emulator import plant
    p = plant.PlantParams(omega=1000.0, inv_tau=0.2, split=0.0, theta_omega=0.0, damping_split=0.4, theta_tau=0.0,
                          k=1.0)
    prop = plant.Propagator(p, 1e-3)
    z0, w = (0.3 + 0.1j, -0.2 + 0.05j), (3.0 + 1j, 0.5 - 2j)
    got = prop.step2(*z0, *w, 0.7, p.tau_c / 2)
    assert prop._scalars is None
    aug = np.zeros((3, 3), complex)
    aug[:2, :2] = plant.generator(p, p.tau_c / 2) + 0.7j * np.eye(2)
    aug[:2, 2] = 0.5j / p.omega * ((1 - 0.7 / (2 * p.omega)) * np.array(w) + plant.forcing(p, p.tau_c / 2) @ w)
    ex = scipy.linalg.expm(aug * 1e-3)
    assert np.allclose(got, ex[:2, :2] @ np.array(z0) + ex[:2, 2], rtol=1e-13, atol=1e-16)


@pytest.mark.skipif(not (ROOT / "scripts" / "bench").exists(), reason="scripts/bench not present")
def test_bench_quick_writes_json_lines_and_markdown(tmp_path):
    md = tmp_path / "BENCHMARKS.md"
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench"), "--smoke", "--markdown", str(md)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    lines = [json.loads(ln) for ln in p.stdout.splitlines() if ln.strip()]
    names = {ln["bench"] for ln in lines}
    assert {"machine", "codec", "plant_step", "controller_step", "lockstep", "lockstep_parallel", "transport_rtt",
            "default_loop", "inprocess_virtual", "direct_calls", "socketcan", "cycle_profile", "cycle_cprofile",
            "transport_floor", "transport_parts", "latency"} <= names, names
    assert {ln["interface"] for ln in lines if ln["bench"] == "transport_rtt"} == {"localbus", "udp_multicast"}
    # every measured row says the load it was measured at; the cycle's parts, counters and cProfile are there
    assert all(isinstance(ln["loadavg_1min"], float) for ln in lines if ln["bench"] != "machine")
    cycle = next(ln for ln in lines if ln["bench"] == "cycle_profile")
    assert set(cycle["per_cycle"]) == {"emulator", "controller"} and cycle["cycles"] > 0
    assert all(x["user_cpu_us"] > 0 for x in cycle["per_cycle"].values())
    prof = next(ln for ln in lines if ln["bench"] == "cycle_cprofile")
    assert all(prof[node]["top"] and prof[node]["profiled_us_per_cycle"] > 0 for node in ("emulator", "controller"))
    models = {(ln["bench"], ln.get("model")) for ln in lines}
    assert {("plant_step", "carrier"), ("direct_calls", "carrier")} <= models, models
    text = md.read_text()
    assert "nproc" in text and "python" in text and "numpy" in text
    assert "carrier-resolved model" in text
    # --render writes the same markdown from the JSON lines, measuring nothing
    jsonl = tmp_path / "bench.jsonl"
    jsonl.write_text(p.stdout)
    again = tmp_path / "again.md"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench"), "--render", str(jsonl), "--markdown",
                        str(again)], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert again.read_text() == text


@pytest.mark.parametrize("args, says", [(["--only", "codec,nosuch"], "--only: unknown nosuch"),
                                        (["--render", "no/such.jsonl"], "--render: cannot read JSON lines"),
                                        (["--render", "EMPTY"], "is not a complete run of scripts/bench")])
def test_bench_bad_input_is_one_line(tmp_path, args, says):
    """scripts/bench's bad options: one ``prog: error:`` line, exit 2, before anything is measured."""
    empty = tmp_path / "empty.jsonl"
    empty.write_text('{"bench": "codec"}\n')
    args = [str(empty) if x == "EMPTY" else x for x in args]
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench"), *args, "--markdown", "-"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2 and p.stdout == ""
    err = p.stderr.strip().splitlines()
    assert err[-1].startswith("scripts/bench: error: ") and says in err[-1] and "Traceback" not in p.stderr, err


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
