"""``hrg-run decode`` and ``hrg-run replay`` on the log of a real two-process run: the decoded traces are the
run's own (within the DBC's resolution), from the project's BLF log and from the same frames written as a
candump ``-L`` log; a replay to the unchanged reference controller matches the recording, one to a controller
whose quadrature gain is 1 % higher does not."""

import json
import subprocess
import sys

import can
import numpy as np
import pytest

HARNESS = [sys.executable, "-m", "hrg_rig.harness"]
CYCLE_HZ = 2000.0
PICKOFF_LSB, FORCER_LSB = 1e-9, 1e-4   # dbc/hrg.dbc: Cx..Sy, Fxc..Fys scales


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("decode_run")
    p = subprocess.run([*HARNESS, "loop", "--out", str(out), "--log", "bus.blf", "--set", "run.duration_s=2",
                        "--set", "run.require_lock=false"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return out


def decode(log, out):
    p = subprocess.run([*HARNESS, "decode", str(log), "--out", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    assert (out / "loops.png").stat().st_size > 0 and (out / "signals.csv").read_text().startswith("cycle,")
    return dict(np.load(out / "signals.npz"))


def test_decode_of_the_run_log_gives_the_runs_own_trace(run, tmp_path):
    dec = decode(run / "bus.blf", tmp_path)
    tr = dict(np.load(run / "emulator_trace.npz"))
    assert len(dec["cycle"]) == 2 * CYCLE_HZ and np.isfinite(dec["Fxc"]).all()
    k = np.round(tr["t"] * CYCLE_HZ).astype(int)
    k = k[k < len(dec["cycle"])]
    at = np.searchsorted(dec["cycle"], k)
    assert (dec["cycle"][at] == k).all()
    # the pickoff sample of cycle k is the demodulated mean over cycle k - 1 (docs/firmware.md, section 3): the
    # plant's state at k less half a cycle of its rate (central differences of the trace, 10 cycles apart),
    # to O(h^2): within 2e-7 where the state moves by 1.7e-5 a cycle in this cold start (from the third
    # trace sample on: the first command's step at cycle 0 is no smooth rate)
    h = 1.0 / CYCLE_HZ
    inner = slice(2, len(k) - 1)
    for name in ("Cx", "Sx", "Cy", "Sy"):
        x, t = tr[name][:len(k)], tr["t"][:len(k)]
        rate = (x[3:] - x[1:-2]) / (t[3:] - t[1:-2])
        mean = x[inner] - 0.5 * h * rate
        assert np.max(np.abs(dec[name][at][inner] - mean)) < 2e-7, name
        assert np.max(np.abs(dec[name][at][inner] - x[inner])) > 5 * 2e-7, name  # the half cycle is resolved
    assert dec["Cx"][at][0] == pytest.approx(tr["Cx"][0], abs=0.5 * PICKOFF_LSB)  # cycle 0: the initial state
    # the trace's command at cycle k was applied over cycle k - 1: the answer to pickoff k - 1
    k1, at1 = k[1:], at[1:] - 1
    for dname, tname in (("Fxc", "Fxc"), ("Fxs", "Fxs"), ("Fyc", "Fyc"), ("Fys", "Fys"), ("nco_hz", "nco_hz")):
        assert np.max(np.abs(dec[dname][at1] - tr[tname][1:len(k1) + 1])) <= 0.5 * FORCER_LSB, dname


def test_a_candump_log_of_the_same_frames_decodes_to_the_same_signals(run, tmp_path):
    log = tmp_path / "candump.log"
    with can.LogReader(str(run / "bus.blf")) as reader, can.CanutilsLogWriter(str(log)) as w:
        for msg in reader:
            w.on_message_received(msg)
    # python-can marks each line " T" / " R"; candump -L writes no direction: take it off, as candump has it
    lines = [ln.rsplit(" ", 1)[0] for ln in log.read_text().splitlines()]
    log.write_text("\n".join(lines) + "\n")
    # candump -L's CAN FD form; a run's first frame is HRG_STATUS (the run nonce), then pickoff 0
    assert " 200##" in lines[0] and " 100##" in lines[1] and lines[0].startswith("(")
    a, b = decode(run / "bus.blf", tmp_path / "blf"), decode(log, tmp_path / "candump")
    for name in ("cycle", "Cx", "Sx", "Cy", "Sy", "E", "Q", "theta", "dphi", "Fxc", "Fxs", "Fyc", "Fys", "nco_hz",
                 "f_as", "f_qc", "f_qs"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def replay(run, tmp_path, *controller_sets):
    fw = [sys.executable, "-m", "hrg_controller", "--quiet", "--scenario", str(run / "scenario.toml"),
          *(x for s in controller_sets for x in ("--set", s))]
    p = subprocess.run([*HARNESS, "replay", str(run / "bus.blf"), "--firmware", " ".join(fw), "--out",
                        str(tmp_path)], capture_output=True, text=True, timeout=300)
    return p, json.loads((tmp_path / "replay.json").read_text())


def test_replay_passes_the_unchanged_controller(run, tmp_path):
    p, rep = replay(run, tmp_path)
    assert p.returncode == 0, p.stderr
    assert rep["passed"] and rep["cycles_compared"] == 2 * CYCLE_HZ and rep["mismatches"] == 0
    assert max(rep["max_diff_lsb"].values()) == 0.0


def test_replay_detects_a_quadrature_gain_changed_by_one_percent(run, tmp_path):
    p, rep = replay(run, tmp_path, "controller.gains.K_Q=202000.0")
    assert p.returncode == 5, p.stderr
    assert not rep["passed"] and rep["mismatches"] > 0 and rep["first_mismatches"][0]["what"] == "signals differ"
    assert rep["max_diff_lsb"]["Fyc"] > 1.0 and rep["max_diff_lsb"]["NcoFreqOffset"] <= 1.0


@pytest.mark.parametrize("argv, words", [
    (["decode", "/nonexistent/bus.blf"], "cannot read the log"),
    (["decode", "bus.unknownformat"], "cannot read the log"),
    (["replay", "/nonexistent/bus.blf"], "--firmware CMD is required"),
])
def test_bad_input_is_one_line(tmp_path, argv, words):
    p = subprocess.run([*HARNESS, *argv, "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)
    assert p.returncode == 2
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("hrg-run: error: ") and words in err[0], err
