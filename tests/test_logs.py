"""The emulator's bus log in every python-can writer format the rig writes: frames marked Tx (sent by the
electronics: pickoff, status) and Rx (received: forcer, telemetry) as they happened, where the format
stores a direction, and time stamps that never go backwards."""

import subprocess
import sys

import can
import pytest

HARNESS = [sys.executable, "-m", "hrg_rig.harness"]
TX_IDS, RX_IDS = {0x100, 0x200}, {0x110, 0x300}   # dbc/hrg.dbc: electronics' frames, the firmware's
WITH_DIRECTION = (".blf", ".asc", ".log", ".trc")   # python-can's .csv and .db (SQLite) store no direction


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".csv", ".trc", ".db"])
def test_log_marks_direction_and_is_monotonic(tmp_path, suffix):
    p = subprocess.run([*HARNESS, "loop", "--out", str(tmp_path), "--log", f"bus{suffix}", "--set",
                        "run.duration_s=0.5", "--set", "run.require_lock=false"], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    with can.LogReader(str(tmp_path / f"bus{suffix}")) as reader:
        frames = list(reader)
    ids = [m.arbitration_id for m in frames]
    assert ids.count(0x100) >= 1000 and ids.count(0x110) >= 1000   # 0.5 s at 2 kHz: every cycle's frames
    stamps = [m.timestamp for m in frames]
    back = [(i, b - a) for i, (a, b) in enumerate(zip(stamps, stamps[1:])) if b < a]
    assert not back, f"{len(back)} steps back in {len(frames)} frames, first {back[:3]}"
    if suffix in WITH_DIRECTION:
        wrong = [(hex(m.arbitration_id), m.is_rx) for m in frames
                 if (m.arbitration_id in TX_IDS and m.is_rx) or (m.arbitration_id in RX_IDS and not m.is_rx)]
        assert not wrong, f"{len(wrong)} of {len(frames)} frames marked the wrong way, e.g. {wrong[:3]}"
