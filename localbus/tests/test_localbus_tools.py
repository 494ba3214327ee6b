"""python-can's and cantools' own tools on localbus, unchanged: ``python -m can.logger -i localbus -c
CHANNEL`` records what a member sends, and ``cantools decode`` decodes the log."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import can
import pytest

from can_localbus import members

from localbus_fixtures import localbuses  # noqa: F401 (fixture)

cantools = pytest.importorskip("cantools")

DBC = '''VERSION ""
NS_ :
BS_:
BU_: A
BO_ 256 SPEED: 8 A
 SG_ Speed : 0|16@1+ (0.1,0) [0|6553.5] "km/h" Vector__XXX
BO_ 512 WIDE: 24 A
 SG_ Counter : 0|16@1+ (1,0) [0|65535] "" Vector__XXX
 SG_ Level : 16|32@1- (0.001,0) [-2000000|2000000] "m" Vector__XXX
BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","StandardCAN_FD","ExtendedCAN_FD";
BA_DEF_DEF_ "VFrameFormat" "StandardCAN";
BA_ "VFrameFormat" BO_ 512 14;
'''


def wait_for_members(channel: str, n: int, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while len(members.members(channel)) < n:
        assert time.monotonic() < end, f"no {n} members on {channel} after {timeout} s"
        time.sleep(0.02)


def test_can_logger_records_and_cantools_decodes(localbuses, tmp_path):
    dbc = tmp_path / "t.dbc"
    dbc.write_text(DBC)
    db = cantools.database.load_file(dbc)
    log = tmp_path / "bus.log"
    # SIGINT ends can.logger cleanly; a test run started in the background inherits it ignored: restore it
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "localbus", "-c", localbuses.channel,
                               "-f", str(log)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        wait_for_members(localbuses.channel, 1)
        tx = localbuses()
        speed, wide = db.get_message_by_name("SPEED"), db.get_message_by_name("WIDE")
        for k in range(20):
            tx.send(can.Message(arbitration_id=speed.frame_id, is_extended_id=False,
                                data=speed.encode({"Speed": 12.5 + k})))
            tx.send(can.Message(arbitration_id=wide.frame_id, is_extended_id=False, is_fd=True, bitrate_switch=True,
                                data=wide.encode({"Counter": k, "Level": -3.25})))
        time.sleep(0.3)
    finally:
        logger.send_signal(signal.SIGINT)
        out, err = logger.communicate(timeout=30)
    assert "localbus" in out, out + err
    lines = log.read_text().splitlines()
    assert len(lines) == 40, lines[:3]
    assert all(f" {localbuses.channel} " in line and line.endswith(" R") for line in lines)
    assert "200##1" in lines[1]  # CAN FD with BRS, candump -L style
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc)],
                             input=log.read_text(), capture_output=True, text=True, timeout=60)
    assert decoded.returncode == 0, decoded.stderr
    text = decoded.stdout
    assert "SPEED(Speed: 12.5 km/h)" in text and "SPEED(Speed: 31.5 km/h)" in text, text[:500]
    assert "WIDE(Counter: 19, Level: -3.25 m)" in text, text[:500]
