"""A firmware killed and restarted in the middle of a run takes up the stream (docs/firmware.md, section 4,
"Rejoining"): in lock-step from the emulator's re-sends (each a new frame, after a status frame with the run
nonce), in real time from the running stream; the run ends 0 in both.  Two processes on localbus, as a
firmware team runs them by hand."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import uuid

import can
import pytest

from rejoin_support import wait_for_answer

EMULATOR = [sys.executable, "-m", "hrg_emulator"]
CONTROLLER = [sys.executable, "-m", "hrg_controller"]


@pytest.mark.parametrize("mode,duration_s", [("lockstep", 40.0), ("realtime", 6.0)])
def test_a_killed_and_restarted_firmware_rejoins_and_the_run_ends_0(tmp_path, mode, duration_s):
    channel = f"rejoin-{uuid.uuid4().hex[:8]}"
    bus = ["-i", "localbus", "-c", channel]
    sets = ["--set", f"run.mode={mode}", "--set", f"run.duration_s={duration_s}", "--set", "run.require_lock=false"]
    listener = can.Bus(interface="localbus", channel=channel, fd=True)
    emu = subprocess.Popen([*EMULATOR, *bus, *sets, "--quiet", "--results", str(tmp_path / "emu.json")],
                           stderr=subprocess.PIPE, text=True)
    first = subprocess.Popen([*CONTROLLER, *bus, *sets, "--quiet"], stderr=subprocess.DEVNULL)
    second = None
    try:
        # kill the firmware once it has answered 2000 cycles (1 s simulated), whatever the host's load
        wait_for_answer(listener, 2000, 120.0)
        listener.shutdown()
        assert emu.poll() is None, "the run ended before the firmware was killed: lengthen it"
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        second = subprocess.Popen([*CONTROLLER, *bus, *sets, "--quiet", "--results", str(tmp_path / "ctl.json")],
                                  stderr=subprocess.PIPE, text=True)
        emu_err = emu.communicate(timeout=300)[1]
        ctl_err = second.communicate(timeout=60)[1]
    finally:
        listener.shutdown()
        for p in (emu, first, second):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert emu.returncode == 0, emu_err
    assert second.returncode == 0, ctl_err
    e, c = json.loads((tmp_path / "emu.json").read_text()), json.loads((tmp_path / "ctl.json").read_text())
    assert e["error"] is None and e["cycles"] == round(duration_s * 2000)
    assert c["run_nonce"] == e["run_nonce"] and c["error"] is None
    # the restarted firmware served the rest of the run, not all of it: it joined in the middle
    assert 0 < c["cycles"] < e["cycles"] - 1000, (c["cycles"], e["cycles"])
    if mode == "lockstep":
        # the emulator re-sent the cycle the first firmware left unanswered until the second one answered it
        # (that answer's E2E counter, 0, is as a rule WRONGSEQUENCE, and the answer to the next re-send OK; in
        # 4 of 256 runs, where 0 follows the killed firmware's last counter, the first answer is taken)
        assert e["frames"]["resent"] >= 1
    else:
        assert e["frames"]["missing"] > 0   # the command was held while no firmware ran
