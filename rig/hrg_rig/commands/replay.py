"""``hrg-run replay LOG --firmware CMD``: a regression test between two firmware versions.

The electronics' frames of a recorded run (:mod:`hrg_node.recording`: pickoff and status frames, byte for
byte, in the log's order -- a lock-step run's re-sends included) are fed to a firmware started with the bus
options appended, in lock-step: after each pickoff frame the replay waits for the forcer frame echoing it
(up to ``--wait-ms``; the first frame up to :data:`STARTUP_S`, while the firmware starts).  The firmware is
supervised (:mod:`hrg_rig.firmware`, its output in ``OUT/firmware.log``): one that exits, or answers
nothing in its first :data:`STARTUP_S`, ends the replay at once with exit code 3.  Its
answer for each cycle is compared with the recorded one, signal by signal: a difference of more than
``--tolerance-lsb`` times the signal's scale in the DBC (its resolution) is a mismatch, and so is a cycle
answered in one and not in the other.  ``OUT/replay.json`` has the counts, the largest difference of each
signal (in LSB) and the first mismatching cycles; exit code 0 when every cycle matches, 5 when one does not.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import can

from hrg_node import preflight
from hrg_node.bus import add_bus_arguments, open_bus_config
from hrg_node.cli import EXIT_OK, OutputError, add_scenario_arguments, strict, write_json
from hrg_node.recording import cycles, read_log
from hrg_wire.contract import E2E_SIGNALS, Contract

from ..firmware import LOG_NAME as FIRMWARE_LOG
from ..firmware import POLL_S, Firmware, FirmwareFailed, add_firmware_argument, firmware_command, report_failure
from ..pair import child_bus_args

PROG = "hrg-run replay"
EXIT_MISMATCH = 5
WAIT_MS = 50.0
STARTUP_S = 30.0
FIRST_MISMATCHES = 10


def add_parser(sub) -> None:
    p = sub.add_parser("replay", help="feed a log's pickoff frames to a firmware and compare its answers with "
                       "the recording",
                       description="Replay the electronics' frames of a recorded run to a firmware and compare "
                       "its forcer answers with the recorded ones (tolerance: the DBC's resolution). Exit code 0 "
                       f"if every cycle matches, {EXIT_MISMATCH} if one does not.")
    p.add_argument("log", metavar="LOG", help="bus log of the run (any format python-can reads)")
    add_firmware_argument(p, "Required.")
    p.add_argument("--out", default="out/replay", metavar="DIR", help="output folder (default out/replay)")
    add_scenario_arguments(p, scenario=None, overrides=None)
    p.add_argument("--tolerance-lsb", type=float, default=1.0, metavar="N",
                   help="allowed difference per signal, in units of its DBC scale (default 1)")
    p.add_argument("--wait-ms", type=float, default=WAIT_MS, metavar="MS",
                   help=f"wait this long for each answer (default {WAIT_MS:g} ms)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    add_bus_arguments(p)
    p.set_defaults(run=run_replay)


def run_replay(args: argparse.Namespace) -> int:
    firmware = firmware_command(args)
    if firmware is None:
        raise OutputError("--firmware CMD is required (the firmware to replay the log to)")
    if not (args.tolerance_lsb >= 0 and args.wait_ms > 0):
        raise OutputError("--tolerance-lsb must be >= 0 and --wait-ms > 0")
    contract = Contract.load(args.dbc)
    recorded = cycles(read_log(args.log), contract)
    if not recorded.samples:
        raise OutputError(f"{args.log}: no {contract.pickoff.name} frame with a right CRC")
    out = Path(args.out)
    preflight.check_output_dir(out, "--out")
    bus_args, cfg = child_bus_args(args)
    fw = Firmware(firmware, bus_args, out / FIRMWARE_LOG)
    try:
        replayed = _replay(recorded, contract, cfg, fw, args.wait_ms * 1e-3)
    except FirmwareFailed as exc:
        return report_failure(PROG, exc, out / "replay.json", {"log": str(args.log), "firmware": args.firmware})
    report = compare(recorded.answers, replayed, contract, args.tolerance_lsb)
    report.update(log=str(args.log), firmware=args.firmware, firmware_status=fw.status(),
                  bus={k: v for k, v in cfg.items() if k != "can_filters"})
    write_json(out / "replay.json", report)
    if args.json:
        print(json.dumps(strict(report), indent=2))
    else:
        worst = ", ".join(f"{k} {v:.3g}" for k, v in report["max_diff_lsb"].items())
        print(f"{PROG}: {report['cycles_compared']} cycles compared, {report['mismatches']} mismatches "
              f"({report['unanswered']} unanswered, {report['extra']} answered only now); largest difference "
              f"[LSB]: {worst} -> {'PASS' if report['passed'] else 'FAIL'}; {out / 'replay.json'}", file=sys.stderr)
    return EXIT_OK if report["passed"] else EXIT_MISMATCH


def _replay(rec, contract: Contract, cfg: dict[str, Any], firmware: Firmware, wait_s: float
            ) -> dict[int, dict[str, float]]:
    """Send the recording's electronics frames to the firmware (supervised: :mod:`..firmware`); its first
    valid answer per cycle.  A firmware that exits, or answers nothing in its first :data:`STARTUP_S`, ends
    the replay (:class:`FirmwareFailed`)."""
    pick, status, forcer = contract.pickoff, contract.status, contract.forcer
    ours = {pick.frame_id, status.frame_id}
    echo_mod = forcer.modulo("CounterEcho")
    bus = open_bus_config(cfg)
    answers: dict[int, dict[str, float]] = {}
    last_status = None    # re-sent before a pickoff while the firmware starts: it gives the run nonce
    try:
        firmware.start()
        started = False   # the firmware has answered once: it listens
        for i, msg in enumerate(rec.frames):
            if msg.arbitration_id not in ours or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
                continue
            frame = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, is_fd=msg.is_fd,
                                bitrate_switch=msg.bitrate_switch, data=bytes(msg.data))
            bus.send(frame)
            if frame.arbitration_id == status.frame_id:
                last_status = frame
            k = rec.sample_of.get(i)
            if k is None:
                continue
            now = time.monotonic()
            deadline, resend_at = now + (wait_s if started else STARTUP_S), now + wait_s
            while True:
                got = bus.recv(max(min(deadline, resend_at, now + POLL_S) - time.monotonic(), 0.0))
                if got is not None and got.arbitration_id == forcer.frame_id \
                        and len(got.data) == forcer.message.length and forcer.crc_ok(got.data, rec.nonce):
                    v = forcer.decode(got)
                    if int(v["CounterEcho"]) == k % echo_mod:
                        answers.setdefault(k, v)
                        started = True
                        break
                now = time.monotonic()
                if firmware.poll() is not None:  # it exited: nothing more will be answered
                    firmware.ended_run = True
                    raise firmware.failed()
                if now >= deadline:
                    if not started:
                        raise FirmwareFailed(f"the firmware ({shlex.join(firmware.cmd)}) answered no pickoff frame "
                                             f"in {STARTUP_S:g} s ({firmware.log})", firmware)
                    break
                if not started and now >= resend_at:  # the firmware may not listen yet: the same frames again
                    if last_status is not None:
                        bus.send(last_status)
                    bus.send(frame)
                    resend_at = now + wait_s
    finally:
        bus.shutdown()
        firmware.stop()
    return answers


def compare(recorded: dict[int, tuple], replayed: dict[int, dict[str, float]], contract: Contract,
            tolerance_lsb: float) -> dict[str, Any]:
    """Cycle by cycle, the replayed answers against the recorded ones (the E2E header aside)."""
    msg = contract.forcer.message
    names = [s.name for s in msg.signals if s.name not in E2E_SIGNALS]
    scale = {s.name: abs(s.scale) or 1.0 for s in msg.signals}
    worst = dict.fromkeys(names, 0.0)
    bad: list[dict[str, Any]] = []
    unanswered = extra = 0
    for k in sorted(set(recorded) | set(replayed)):
        if k not in replayed:
            unanswered += 1
            bad.append({"cycle": k, "what": "recorded answer, none on replay"})
            continue
        if k not in recorded:
            extra += 1
            bad.append({"cycle": k, "what": "answered on replay, not in the recording"})
            continue
        rv, nv = recorded[k][1], replayed[k]
        diffs = {n: abs(nv[n] - rv[n]) / scale[n] for n in names}
        for n, d in diffs.items():
            worst[n] = max(worst[n], d)
        over = {n: d for n, d in diffs.items() if d > tolerance_lsb + 1e-9}
        if over:
            bad.append({"cycle": k, "what": "signals differ", "diff_lsb": over,
                        "recorded": {n: rv[n] for n in over}, "replayed": {n: nv[n] for n in over}})
    return {"cycles_recorded": len(recorded), "cycles_replayed": len(replayed),
            "cycles_compared": len(set(recorded) & set(replayed)), "tolerance_lsb": tolerance_lsb,
            "scale": {n: scale[n] for n in names}, "max_diff_lsb": worst, "mismatches": len(bad),
            "unanswered": unanswered, "extra": extra, "first_mismatches": bad[:FIRST_MISMATCHES],
            "passed": not bad and bool(replayed)}
