"""examples/firmware_py (a firmware written from docs/firmware.md alone) on contract version 2, against the
emulator over localbus: a firmware restarted in the middle of a run rejoins it (docs section 4,
"Rejoining").  Its self-test and its lock are in tests/test_conformance.py."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from rejoin_support import rejoin_status, stop_after_answer

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = [sys.executable, str(ROOT / "examples" / "firmware_py" / "firmware.py"), "--quiet"]
CYCLE_HZ = 2000
SIM_S = 10.0


def test_firmware_restarted_in_the_middle_of_a_run_rejoins(hrg_rig, tmp_path):
    """Stopped (SIGTERM) in the middle of a lock-step run, a new process started: it learns the nonce from the
    status frame before a re-send and takes a re-sent pickoff; its first answer (E2E counter 0) is
    WRONGSEQUENCE for the electronics (unless 0 happens to follow the stopped one's last counter:
    rejoin_status), the next re-send is answered from its cache, no CRC error, and the run completes every
    cycle, ending on DONE (exit 0)."""
    rig = hrg_rig({"run.duration_s": SIM_S, "run.cycle_hz": CYCLE_HZ})

    def start(name: str) -> subprocess.Popen:
        return subprocess.Popen([*FIRMWARE, "--results", str(tmp_path / name), *rig.cli_args()],
                                stderr=subprocess.PIPE, text=True)

    first = start("fw1.json")
    stop_after_answer(rig, first, 2000)   # 1 s simulated of the 10
    _, err = first.communicate(timeout=30)
    assert first.returncode == 130, err   # interrupted in the middle of the run (not at its end)
    second = start("fw2.json")
    res = rig.wait(timeout=600)
    _, err = second.communicate(timeout=60)
    assert second.returncode == 0, err
    assert res.error is None and res.raw["cycles"] == round(SIM_S * CYCLE_HZ)
    fw1, fw2 = (json.loads((tmp_path / n).read_text()) for n in ("fw1.json", "fw2.json"))
    forcer = res.frames["e2e"]["HRG_FORCER"]
    first_answer = rejoin_status(fw1["frames"]["forcer_sent"])
    assert forcer["wrong_sequence"] == (first_answer == "wrong_sequence"), (first_answer, forcer)
    assert forcer["repeated"] == (first_answer == "repeated") and forcer["error"] == 0 and res.frames["replayed"] == 0
    assert fw1["end"] == "interrupted" and fw2["end"] == "DONE" and fw1["run_nonce"] == fw2["run_nonce"]
    assert fw2["frames"]["resent_answers"] >= 1 or first_answer == "ok"   # its answer refused: the re-send
    assert fw2["frames"]["replayed"] == fw2["frames"]["foreign_run"] == 0
    # the cycles were taken by one or the other; the one in flight at the stop by both, by the second, or by
    # the first, answered but not yet counted when the signal came (its count follows its send)
    assert fw1["frames"]["pickoff_taken"] + fw2["frames"]["pickoff_taken"] - res.raw["cycles"] in (-1, 0, 1)
