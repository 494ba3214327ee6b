"""Issue 19, "Your firmware, supervised": every command that starts a firmware (``hrg-run loop --firmware``,
``conformance``, ``replay``, ``latency``) starts, watches and stops it the same way (rig/hrg_rig/firmware.py):
a missing program is one line and exit code 2 before anything starts; a firmware that exits ends the command
at once with exit code 3 naming its exit, its output in ``firmware.log`` and its last lines in the error; its
status in every result file.  ``hrg-emulator --results`` carries the lock verdict of ``hrg-run loop``."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

HARNESS = [sys.executable, "-m", "hrg_rig.harness"]
# the reference controller locks within ~6 s with 30x start-up gains for the whole run (Table 1 needs ~72 s)
FAST = {"controller.startup_s": 1000.0, "controller.startup_gain": 30.0}
FAST_SETS = [a for k, v in FAST.items() for a in ("--set", f"{k}={v}")]
RUN_SETS = ["--set", "run.duration_s=10", "--set", "run.lock_window_s=2"]


def harness(*argv, timeout=300, cwd=None):
    return subprocess.run([*HARNESS, *argv], capture_output=True, text=True, timeout=timeout, cwd=cwd)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A short lock-step run's bus log, for replay."""
    out = tmp_path_factory.mktemp("rec")
    p = harness("loop", "--out", str(out), "--log", "bus.blf", "--set", "run.duration_s=0.5",
                "--set", "run.require_lock=false")
    assert p.returncode == 0, p.stderr
    return out / "bus.blf"


def commands(recording, out):
    """Each command that starts a firmware, with its result file."""
    return {
        "loop": (["loop", "--out", str(out)], out / "summary.json"),
        "replay": (["replay", str(recording), "--out", str(out)], out / "replay.json"),
        "conformance": (["conformance", "--out", str(out)], out / "conformance.json"),
        "latency": (["latency", "--out", str(out), "--rates", "1000", "--duration-s", "1", "--rtt-count", "50"],
                    out / "latency.json"),
    }


@pytest.mark.parametrize("command", ["loop", "replay", "conformance", "latency"])
@pytest.mark.parametrize("firmware, words", [("./nonexistent_fw", "./nonexistent_fw: no such file"),
                                             ("nonexistent_fw_on_path", "no such program on PATH"),
                                             ("{notexec}", "not an executable file")])
def test_a_missing_or_non_executable_firmware_is_one_line_and_exit_2(tmp_path, recording, command, firmware, words):
    notexec = tmp_path / "fw.py"
    notexec.write_text("print('hello')\n")  # not chmod +x
    out = tmp_path / "out"
    argv, _ = commands(recording, out)[command]
    p = harness(*argv, "--firmware", firmware.format(notexec=notexec), cwd=tmp_path)
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2, p.stderr
    assert len(err) == 1 and err[0].startswith("hrg-run: error: --firmware ") and words in err[0], err
    assert not out.exists()  # nothing started, nothing written


@pytest.mark.parametrize("command", ["loop", "replay", "conformance", "latency"])
def test_a_firmware_that_exits_ends_the_command_naming_its_exit(tmp_path, recording, command):
    """`--firmware false` used to cost 10 minutes (replay), 63 s and 13 unexplained FAILs (conformance), a
    table of nan (latency); now each command ends at once with exit code 3 and says why."""
    out = tmp_path / "out"
    argv, result = commands(recording, out)[command]
    p = harness(*argv, "--firmware", "false")
    assert p.returncode == 3, p.stderr
    assert f"hrg-run{'' if command == 'loop' else ' ' + command}: error: the firmware (false) exited with code 1 " \
           f"before the run ended" in p.stderr
    status = json.loads(result.read_text())["firmware_status"]
    assert status["exit_code"] == 1 and status["signal"] is None and not status["stopped_by_rig"]
    assert status["command"][0] == "false" and "--interface" in status["command"]  # the bus options appended
    assert os.path.exists(status["log"]) and os.path.basename(status["log"]) == "firmware.log"


def test_the_firmwares_output_and_signal_are_reported(tmp_path):
    fw = tmp_path / "fw.sh"
    fw.write_text("#!/bin/sh\necho \"fw: listening on $*\"\necho 'fw: cannot open the bus' >&2\nkill -SEGV $$\n")
    fw.chmod(0o755)
    out = tmp_path / "out"
    p = harness("conformance", "-q", "--firmware", str(fw), "--out", str(out))   # -q: no progress lines
    assert p.returncode == 3, p.stderr
    lines = p.stderr.splitlines()
    assert lines[0] == f"hrg-run conformance: error: the firmware ({fw}) was killed by SIGSEGV before the run " \
                       f"ended ({out / 'lockstep' / 'firmware.log'})"
    assert "  | fw: cannot open the bus" in lines and any(ln.startswith("  | fw: listening on --interface localbus")
                                                          for ln in lines)
    rep = json.loads((out / "conformance.json").read_text())
    assert rep["firmware_status"]["signal"] == "SIGSEGV" and rep["firmware_status"]["exit_code"] is None
    assert not rep["passed"] and rep["clauses"] == {}
    assert "fw: cannot open the bus" in (out / "lockstep" / "firmware.log").read_text()


def test_a_firmware_that_leaves_mid_run_with_code_0_is_a_fault(tmp_path):
    out = tmp_path / "out"
    p = harness("loop", "--out", str(out), "--firmware", "sh -c 'exit 0'", *RUN_SETS)
    assert p.returncode == 3, p.stderr
    assert "the firmware (sh -c 'exit 0') exited with code 0 before the run ended" in p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["firmware_status"]["exit_code"] == 0 and not s["lock"]["locked"]
    assert "the run ended after 0 of its 20000 cycles" in s["lock"]["reason"]


@pytest.fixture(scope="module")
def default_loop(tmp_path_factory):
    out = tmp_path_factory.mktemp("default")
    p = harness("loop", "--out", str(out), *RUN_SETS, *FAST_SETS)
    assert p.returncode == 0, p.stderr
    return json.loads((out / "summary.json").read_text())


def verdict(s):
    return {k: s[k] for k in ("lock", "converged", "settled_s", "commands", "final")}


def test_loop_with_the_reference_controller_as_a_users_firmware_gives_the_default_verdict(tmp_path, default_loop):
    out = tmp_path / "out"
    firmware = "hrg-controller " + " ".join(FAST_SETS)  # its bus options appended, as every firmware's
    p = harness("loop", "--out", str(out), "--firmware", firmware, *RUN_SETS, *FAST_SETS)
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert default_loop["lock"]["locked"] and default_loop["converged"]
    assert verdict(s) == verdict(default_loop)  # lock-step: the same run, bit for bit
    assert s["firmware_status"]["exit_code"] == 0 and s["firmware_status"]["failure"] is None
    assert s["exit_codes"] == {"emulator": 0, "firmware": 0}
    assert "hrg-controller: bus" in (out / "firmware.log").read_text()  # its stderr, kept
    # the emulator's own results carry the same verdict (hrg-emulator --results)
    emu = json.loads((out / "emulator.json").read_text())
    keys = ("lock", "converged", "settled_s")
    assert {k: emu[k] for k in keys} == {k: s[k] for k in keys}


def test_hrg_emulator_results_carry_the_lock_verdict_for_a_firmware_started_by_hand(tmp_path, default_loop):
    """An outside firmware against `hrg-emulator` (README, "Running"): the results have `lock`, `converged`,
    `settled_s`, judged against the scenario's controller keys, as `hrg-run loop`'s summary."""
    channel = f"c1-byhand-{os.getpid()}"
    sets = [*RUN_SETS, *FAST_SETS]
    emu = subprocess.Popen([sys.executable, "-m", "hrg_emulator", "-c", channel, "--quiet", *sets,
                            "--results", str(tmp_path / "emu.json")], stderr=subprocess.PIPE, text=True)
    ctl = subprocess.run([sys.executable, "-m", "hrg_controller", "-c", channel, "--quiet", *FAST_SETS],
                         capture_output=True, text=True, timeout=300)
    _, err = emu.communicate(timeout=300)
    assert emu.returncode == 0 and ctl.returncode == 0, (err, ctl.stderr)
    res = json.loads((tmp_path / "emu.json").read_text())
    assert {k: res[k] for k in ("lock", "converged", "settled_s", "commands")} == \
        {k: default_loop[k] for k in ("lock", "converged", "settled_s", "commands")}


def test_an_interrupted_loop_stops_the_firmware_and_writes_its_status(tmp_path):
    out = tmp_path / "out"
    p = subprocess.Popen([*HARNESS, "loop", "--out", str(out), "--firmware", "hrg-controller"],
                         stderr=subprocess.PIPE, text=True)
    log = out / "firmware.log"
    for _ in range(600):  # until the firmware has opened its bus (its first line)
        if log.exists() and "hrg-controller: bus" in log.read_text():
            break
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] == "SIGINT" and not s["lock"]["locked"]
    status = s["firmware_status"]
    assert not status["running"] and status["failure"] is None  # stopped by the rig, or ended on the SAFE/DONE
    assert status["exit_code"] is not None or status["signal"] is not None


@pytest.mark.slow
def test_replay_to_a_firmware_that_never_answers_waits_its_start_up_once(tmp_path, recording):
    """It waited the 30 s start-up for every cycle (a 10 000-cycle log: ~83 h); now once, then exit 3."""
    out = tmp_path / "out"
    p = harness("replay", str(recording), "--out", str(out), "--firmware", "sh -c 'sleep 1000'")
    assert p.returncode == 3, p.stderr
    assert "error: the firmware (sh -c 'sleep 1000') answered no pickoff frame in 30 s" in p.stderr
    status = json.loads((out / "replay.json").read_text())["firmware_status"]
    assert status["stopped_by_rig"] and status["signal"] == "SIGTERM" and not status["running"]
